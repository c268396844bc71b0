"""`formation-jax design`: bounded J2 formation initial conditions from the command line."""

import time

from ._cli_args import integer, plot_path, real

# The design is an optimization over the whole horizon: these bound it to minutes.
MAX_DESIGN_FOLLOWERS = 24
MAX_DESIGN_ORBITS = 200.0
_METHODS = (("hcw", "Hill/CW"), ("ss", "Schweighart-Sedwick"), ("mean", "mean elements"))


def add_design_parser(subparsers):
    """Add the `design` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser(
        "design",
        help="initial conditions for a bounded projected circular orbit under J2",
        description=(
            "Design a projected circular orbit (PCO) that does not drift in the full "
            "nonlinear J2 model: prints the Hill/CW, Schweighart-Sedwick and mean-element "
            "initial conditions and the optimized ones, with their drift, and with --plot "
            "writes a figure."
        ),
    )
    p.add_argument("--alt", type=real(100.0, 100_000.0, unit="km"), default=700.0,
                   help="leader altitude, km (circular), 100 to 100000 (default 700)")
    p.add_argument("--inc", type=real(0.0, 180.0, unit="deg"), default=45.0,
                   help="leader inclination, deg, 0 to 180 (default 45)")
    p.add_argument("--raan", type=real(-360.0, 360.0, unit="deg"), default=0.0,
                   help="leader node, deg (default 0)")
    p.add_argument("--pco", type=real(0.0, 100.0, lo_open=True, unit="km"), default=1.0,
                   metavar="KM", help="PCO radius, km, > 0 and <= 100 (default 1)")
    p.add_argument(
        "--phase",
        type=real(-360.0, 360.0, unit="deg"),
        default=90.0,
        metavar="DEG",
        help="PCO phase alpha at the start, deg (of the first follower; default 90)",
    )
    p.add_argument(
        "--followers",
        type=integer(1, MAX_DESIGN_FOLLOWERS),
        default=1,
        help=f"followers evenly phased on the PCO, designed together, 1 to "
        f"{MAX_DESIGN_FOLLOWERS} (default 1)",
    )
    p.add_argument("--orbits", type=real(2.0, MAX_DESIGN_ORBITS, unit="orbits"), default=15.0,
                   help=f"design horizon, orbits, 2 to {MAX_DESIGN_ORBITS:g} (default 15)")
    p.add_argument(
        "--plot",
        "--out",
        dest="plot",
        metavar="FILE",
        type=plot_path,
        default=None,
        help="write a figure of the drift and the PCO to FILE (needs matplotlib; none by "
        "default)",
    )
    p.set_defaults(func=run_design)
    return p


def _fmt_state(rel):
    x, y, z, dx, dy, dz = rel
    return (
        f"{x * 1e3:9.2f} {y * 1e3:9.2f} {z * 1e3:9.2f}   "
        f"{dx * 1e6:9.4f} {dy * 1e6:9.4f} {dz * 1e6:9.4f}"
    )


def run_design(args) -> int:
    """Run the `design` subcommand (after `setup_jax`); returns the exit status."""
    import jax.numpy as jnp
    import numpy as np

    from ._body import EARTH
    from ._design import design_bounded
    from ._drift import trajectory_drift
    from ._elements import leader_from_elements
    from ._geometry import evenly_phased_pco
    from ._initial_conditions import initial_conditions
    from ._propagate import propagate

    deg = np.pi / 180
    a = float(EARTH.radius) + args.alt
    start = time.perf_counter()
    # A ValueError from here on (a combination the flags allow one by one) is reported
    # by main() in one line, with status 2.
    leader0 = leader_from_elements(a, 0.0, args.inc * deg, args.raan * deg, 0.0, 0.0)
    geometry = evenly_phased_pco(args.pco, args.followers, args.phase * deg)
    n_f = args.followers
    print(
        f"Leader: circular {args.alt:g} km, i = {args.inc:g} deg. Geometry: {n_f} follower(s) on a "
        f"{args.pco:g} km projected circular orbit, alpha = {args.phase:g} deg"
        + (" + 360/N steps" if n_f > 1 else "")
        + f". Horizon {args.orbits:g} orbits, "
        "full nonlinear J2 model, float64."
    )
    print("Designing (the first run compiles for ~10-20 s) ...", flush=True)
    res = design_bounded(leader0, geometry, n_orbits=args.orbits, progress=True)
    design_s = res.seconds

    guesses = [
        np.atleast_2d(np.asarray(initial_conditions(leader0, geometry, m))) for m, _ in _METHODS
    ]
    designed = np.atleast_2d(np.asarray(res.rel0))
    rows = guesses + [designed]
    names = [label for _, label in _METHODS] + ["optimized"]
    period = 2 * np.pi * np.sqrt(a**3 / float(EARTH.mu))
    ts = jnp.linspace(0.0, args.orbits * period, int(round(args.orbits * 40)) + 1)
    # One propagation for every method and follower, checked at the default tolerance.
    traj = propagate(leader0, jnp.asarray(np.concatenate(rows)), ts)
    d = trajectory_drift(traj)
    along = np.asarray(d.along_track).reshape(len(rows), n_f) * 1e3
    cross = np.asarray(d.cross_track).reshape(len(rows), n_f) * 1e3
    rel = np.asarray(traj.relative).reshape(ts.shape[0], len(rows), n_f, 6)

    print(
        "\nInitial conditions (LVLH: x radial, y along-track, z cross-track; rotating-frame "
        "velocity) and drift over the horizon, nonlinear J2:"
    )
    head = (
        f"{'method':>20} {'sat':>3} {'x m':>9} {'y m':>9} {'z m':>9}   {'dx mm/s':>9} "
        f"{'dy mm/s':>9} {'dz mm/s':>9} {'along m/orbit':>14} {'cross m/orbit':>14}"
    )
    print(head)
    print("-" * len(head))
    for k, name in enumerate(names):
        for j in range(n_f):
            print(
                f"{name:>20} {j:>3} {_fmt_state(rows[k][j])} {along[k, j]:14.5f} "
                f"{cross[k, j]:14.4f}"
            )
    geo = res.drift_after.geometry
    y_amp = np.atleast_1d(np.asarray(geo.y_amplitude))
    z_amp = np.atleast_1d(np.asarray(geo.z_amplitude))
    z_phase = np.atleast_1d(np.asarray(geo.z_phase)) / deg
    print("\nGeometry kept by the optimized conditions (fit over the horizon, mid-horizon values):")
    for j in range(n_f):
        print(
            f"  follower {j}: along-track amplitude {y_amp[j]:.4f} km, cross-track amplitude "
            f"{z_amp[j]:.4f} km (requested {args.pco:g}), cross-track phase {z_phase[j]:.2f} deg"
        )
    print(
        f"\nOptimized in {res.iterations} L-BFGS iteration(s), {design_s:.2f} s "
        f"(including compilation); total {time.perf_counter() - start:.2f} s."
    )
    print(
        "'cross' is the drift of the cross-track oscillation: an inclination difference "
        "(alpha != 90 deg) makes it, and no initial condition can remove it without "
        "shrinking the cross-track motion."
    )
    if args.plot:
        _plot(ts / period, rel, names, along, args.plot)
        print(f"Figure written to {args.plot}")
    return 0


def _plot(orbits, rel, names, along, path):
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    per_orbit = int(round(1 / (orbits[1] - orbits[0])))
    window = np.ones(per_orbit) / per_orbit
    for k, name in enumerate(names):
        # The running one-orbit mean removes the oscillation and leaves the drift.
        y = np.convolve(rel[:, k, 0, 1], window, mode="valid")
        axes[0].plot(
            orbits[: y.size] + 0.5,
            (y - y[0]) * 1e3,
            lw=1.2,
            label=f"{name} ({along[k, 0]:+.3f} m/orbit)",
        )
        axes[1].plot(rel[:, k, 0, 1], rel[:, k, 0, 2], lw=0.8, label=name)
    axes[0].set_xlabel("orbits")
    axes[0].set_ylabel("one-orbit mean of y, change (m), follower 0")
    axes[0].set_title("Along-track drift, nonlinear J2")
    axes[0].legend(fontsize=8)
    axes[0].grid(alpha=0.3)
    axes[1].set_xlabel("y along-track (km)")
    axes[1].set_ylabel("z cross-track (km)")
    axes[1].set_title("y-z projection (the PCO circle)")
    axes[1].set_aspect("equal", adjustable="datalim")
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
