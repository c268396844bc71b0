"""The `formation-jax` command line."""

import argparse
import sys
import time


def _enable_x64():
    import jax

    # The command line owns its process, so unlike the library it may set float64.
    jax.config.update("jax_enable_x64", True)


def _demo_formation(alt_km, inc_deg, radius_km, n_followers):
    """A leader in a near-circular orbit and followers evenly phased on a projected
    circular orbit, from the Hill/CW conditions (y'0 = -2 n x0)."""
    import jax.numpy as jnp
    import numpy as np

    import formation_jax as fj

    a = float(fj.EARTH.radius) + alt_km
    leader0 = fj.leader_from_elements(a, 1e-3, np.radians(inc_deg), 0.5, 0.0, 0.0)
    n = np.sqrt(float(fj.EARTH.mu) / a**3)
    alpha = 2 * np.pi * np.arange(n_followers) / n_followers
    rel0 = np.stack(
        [
            0.5 * radius_km * np.sin(alpha),
            radius_km * np.cos(alpha),
            radius_km * np.sin(alpha),
            0.5 * radius_km * n * np.cos(alpha),
            -radius_km * n * np.sin(alpha),
            radius_km * n * np.cos(alpha),
        ],
        axis=-1,
    )
    return leader0, jnp.asarray(rel0), 2 * np.pi / n


def demo(args) -> int:
    _enable_x64()
    if args.plot:
        _require_matplotlib()
    import diffrax
    import jax.numpy as jnp
    import numpy as np

    import formation_jax as fj

    leader0, rel0, period = _demo_formation(args.alt, args.inc, args.radius, args.followers)
    ts = jnp.linspace(0.0, args.orbits * period, 40 * args.orbits + 1)
    print(
        f"Leader: {args.alt:g} km altitude, i = {args.inc:g} deg, e = 0.001; "
        f"{args.followers} followers on a {args.radius:g} km projected circular orbit "
        f"(Hill/CW initial conditions); {args.orbits} orbits, nonlinear J2 model, float64."
    )
    start = time.perf_counter()
    traj = fj.propagate(leader0, rel0, ts, progress_meter=diffrax.TqdmProgressMeter())
    traj.relative.block_until_ready()
    elapsed = time.perf_counter() - start

    sep = np.asarray(traj.separation())
    r_f, v_f = traj.follower_eci()
    r_l, v_l = fj.eci_from_leader(traj.leader)
    e_f = np.asarray(fj.orbital_energy(r_f, v_f))
    e_l = np.asarray(fj.orbital_energy(r_l, v_l))
    drift_f = np.abs(e_f - e_f[0]).max(axis=0) / np.abs(e_f[0])
    drift_l = np.abs(e_l - e_l[0]).max() / abs(e_l[0])
    rel = np.asarray(traj.relative)
    along = (rel[-1, :, 1] - rel[0, :, 1]) * 1e3 / args.orbits

    print(f"\nPropagated in {elapsed:.2f} s (including compilation), {int(traj.num_steps)} steps.")
    header = (
        f"{'sat':>6} {'min sep km':>11} {'max sep km':>11} {'final sep km':>13} "
        f"{'y drift m/orbit':>16} {'max |dE/E|':>11}"
    )
    print(header)
    print("-" * len(header))
    print(f"{'leader':>6} {'':>11} {'':>11} {'':>13} {'':>16} {drift_l:11.2e}")
    for j in range(rel.shape[1]):
        print(
            f"{j:>6d} {sep[:, j].min():11.4f} {sep[:, j].max():11.4f} {sep[-1, j]:13.4f} "
            f"{along[j]:16.3f} {drift_f[j]:11.2e}"
        )
    print(
        "\n'y drift' is the along-track change per orbit: Hill/CW initial conditions ignore J2, "
        "so the formation drifts; `formation-jax design` finds conditions that do not."
    )
    if args.plot:
        _plot_relative(rel, args.plot)
        print(f"Figure of the relative orbits written to {args.plot}")
    return 0


def _require_matplotlib():
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        sys.exit("--plot needs matplotlib: pip install 'formation-jax[plot]'")


def _plot_relative(rel, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    pairs = [(1, 0, "y along-track (km)", "x radial (km)"),
             (1, 2, "y along-track (km)", "z cross-track (km)"),
             (0, 2, "x radial (km)", "z cross-track (km)")]
    for ax, (i, j, xl, yl) in zip(axes, pairs, strict=True):
        for k in range(rel.shape[1]):
            ax.plot(rel[:, k, i], rel[:, k, j], lw=0.8, label=f"follower {k}")
            ax.plot(rel[0, k, i], rel[0, k, j], "k.", ms=4)
        ax.plot(0, 0, "r*", ms=10)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Relative orbits in the leader's LVLH frame (nonlinear J2)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="formation-jax", description="Satellite formation flying under J2, in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="propagate a default four-follower LEO formation")
    p.add_argument("--alt", type=float, default=700.0, help="leader altitude, km")
    p.add_argument("--inc", type=float, default=45.0, help="leader inclination, deg")
    p.add_argument("--radius", type=float, default=1.0, help="formation radius, km")
    p.add_argument("--followers", type=int, default=4)
    p.add_argument("--orbits", type=int, default=10)
    p.add_argument("--plot", metavar="FILE", help="write a figure of the relative orbits")
    p.set_defaults(func=demo)
    try:
        from ._cli_design import add_design_parser
    except ImportError:
        pass
    else:
        add_design_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
