"""`formation-jax demo --drag`: differential drag at 400 km.

Followers with different ballistic coefficients B about a leader with its own: each
drifts along-track at the rate the Hill/CW equations give for a constant differential
along-track acceleration f, y(t) ~ -(3/2) f t^2. Then the classic differential-drag
manoeuvre: a follower opens its drag panel (B high) for T and closes it (B low) for T,
moving along-track by -3 f T^2 and ending without secular drift.
"""

import time


def scenario(n_followers=4, inc_deg=51.6, alt_km=400.0):
    """Leader state, followers' initial LVLH states (along-track offsets 1, 2, ... km),
    ballistic coefficients (m^2/kg) of the leader and the followers, and the period."""
    import jax.numpy as jnp
    import numpy as np

    import formation_jax as fj

    leader0 = fj.leader_from_elements(float(fj.EARTH.radius) + alt_km, 1e-3,
                                      np.radians(inc_deg), 0.5, 0.0, 0.0)
    b_leader = 0.01
    b_followers = b_leader * 2.0 ** np.linspace(-1, 2, n_followers)
    offsets = np.arange(1, n_followers + 1, dtype=float)
    rel0 = jnp.zeros((n_followers, 6)).at[:, 1].set(-offsets)
    period = 2 * np.pi / float(fj.leader_mean_motion(leader0))
    return leader0, rel0, b_leader, b_followers, period


def along_track_acceleration(leader0, b, b_leader):
    """Differential along-track drag acceleration (km/s^2) of a satellite with ballistic
    coefficient `b` at the leader's position, relative to the leader."""
    import jax.numpy as jnp

    import formation_jax as fj

    r, v = fj.eci_from_leader(leader0)
    c = fj.lvlh_to_eci_matrix(leader0[3], leader0[4], leader0[5])
    a = fj.Drag(jnp.asarray(b))(0.0, r, v, None) - fj.Drag(b_leader)(0.0, r, v, None)
    return float((c.T @ a)[1])


def drag_disturbance(b_leader, b_followers):
    import jax.numpy as jnp

    import formation_jax as fj

    return fj.FormationDisturbance(
        leader=fj.Drag(b_leader),
        followers=fj.Drag(jnp.asarray(b_followers, dtype=float)),
        per_follower=("ballistic",),
    )


def differential_drag_manoeuvre(leader0, b_leader, b_high, b_low, t_half, n_out=201):
    """Follower starting on the leader's orbit 1 km behind: B = b_high on [0, T], b_low
    on [T, 2T]. Returns (ts (2 n_out - 1,), relative states (T, 6))."""
    import jax.numpy as jnp
    import numpy as np

    import formation_jax as fj

    rel = jnp.array([0.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    ts1 = np.linspace(0.0, t_half, n_out)
    d1 = drag_disturbance(b_leader, [b_high])
    first = fj.propagate(leader0, rel, ts1, disturbance=d1)
    # The leader's disturbance is unchanged, so the relative state carries over as is.
    ts2 = np.linspace(t_half, 2 * t_half, n_out)
    d2 = drag_disturbance(b_leader, [b_low])
    second = fj.propagate(first.leader[-1], first.relative[-1], ts2, disturbance=d2)
    ts = np.concatenate([ts1, ts2[1:]])
    relative = np.concatenate([np.asarray(first.relative), np.asarray(second.relative)[1:]])
    return ts, relative


def drag_demo(args) -> int:
    import jax.numpy as jnp
    import numpy as np

    import formation_jax as fj

    leader0, rel0, b_l, b_f, period = scenario(args.followers, args.inc)
    ts = jnp.linspace(0.0, args.orbits * period, 20 * args.orbits + 1)
    d = drag_disturbance(b_l, b_f)
    print(
        f"Differential drag at 400 km, i = {args.inc:g} deg, e = 0.001: leader B = {b_l:g} "
        f"m^2/kg, {args.followers} followers with other B (Vallado's piecewise exponential "
        f"atmosphere, co-rotating); {args.orbits} orbits, nonlinear J2 + drag, float64."
    )
    start = time.perf_counter()
    traj = fj.propagate(leader0, rel0, ts, disturbance=d)
    traj.relative.block_until_ready()
    print(f"propagated in {time.perf_counter() - start:.2f} s (including compilation), "
          f"{int(traj.num_steps)} steps\n")
    t = float(ts[-1])
    header = (f"{'sat':>4} {'B m^2/kg':>9} {'f km/s^2':>11} {'along-track shift km':>21} "
              f"{'HCW -(3/2) f t^2 km':>20} {'radial shift km':>16}")
    print(header)
    print("-" * len(header))
    rel = np.asarray(traj.relative)
    for j, b in enumerate(b_f):
        f = along_track_acceleration(leader0, b, b_l)
        dy = rel[-1, j, 1] - rel[0, j, 1]
        dx = rel[-1, j, 0] - rel[0, j, 0]
        print(f"{j:>4d} {b:9.4f} {f:11.3e} {dy:21.4f} {-1.5 * f * t**2:20.4f} {dx:16.4f}")
    print("\n(f: differential along-track acceleration at t0; the HCW estimate takes it "
          "constant, while the density varies along the slightly eccentric orbit.)")

    t_half = 5 * period
    b_high, b_low = 2 * b_l, 0.0
    ts_m, rel_m = differential_drag_manoeuvre(leader0, b_l, b_high, b_low, t_half)
    f = along_track_acceleration(leader0, b_high, b_l)
    last_orbit = ts_m >= ts_m[-1] - period
    drift = np.polyfit(ts_m[last_orbit], rel_m[last_orbit, 1], 1)[0] * period
    print(
        f"\nDifferential-drag manoeuvre: B = {b_high:g} for 5 orbits, then {b_low:g} for 5: "
        f"along-track {rel_m[0, 1]:.3f} km -> {rel_m[-1, 1]:.3f} km (HCW estimate of the "
        f"shift -3 f T^2 = {-3 * f * t_half**2:.3f} km); drift over the last orbit "
        f"{drift * 1e3:.1f} m/orbit."
    )
    if args.plot:
        _plot(ts_m / period, rel_m, args.plot)
        print(f"Figure of the manoeuvre written to {args.plot}")
    return 0


def _plot(orbits, rel, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    ax1.plot(orbits, rel[:, 1], label="along-track y")
    ax1.axvline(orbits[len(orbits) // 2], color="k", ls="--", lw=0.8, label="panel closed")
    ax1.set_xlabel("orbits")
    ax1.set_ylabel("km")
    ax1.set_title("Differential-drag along-track manoeuvre")
    ax1.legend()
    ax2.plot(rel[:, 1], rel[:, 0])
    ax2.set_xlabel("along-track y, km")
    ax2.set_ylabel("radial x, km")
    ax2.set_title("Relative path (LVLH)")
    fig.savefig(path, dpi=120)
