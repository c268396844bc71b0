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
    import numpy as np

    import formation_jax as fj

    a = float(fj.EARTH.radius) + alt_km
    leader0 = fj.leader_from_elements(a, 1e-3, np.radians(inc_deg), 0.5, 0.0, 0.0)
    rel0 = fj.hcw_initial_conditions(leader0, fj.evenly_phased_pco(radius_km, n_followers))
    return leader0, rel0, 2 * np.pi / float(fj.leader_mean_motion(leader0))


def _table(traj, fj, np):
    """Rows of (min, max, final separation km, along/cross-track drift m/orbit, |dE/E|)."""
    sep = np.asarray(traj.separation())
    r_f, v_f = traj.follower_eci()
    r_l, v_l = fj.eci_from_leader(traj.leader)
    e_f = np.asarray(fj.orbital_energy(r_f, v_f))
    e_l = np.asarray(fj.orbital_energy(r_l, v_l))
    d = fj.trajectory_drift(traj)
    rows = [
        (sep[:, j].min(), sep[:, j].max(), sep[-1, j],
         1e3 * float(d.along_track[j]), 1e3 * float(d.cross_track[j]),
         np.abs(e_f[:, j] - e_f[0, j]).max() / abs(e_f[0, j]))
        for j in range(sep.shape[1])
    ]
    return rows, np.abs(e_l - e_l[0]).max() / abs(e_l[0])


def _print_table(title, rows, leader_drift):
    print(f"\n{title}")
    header = (
        f"{'sat':>6} {'min sep km':>11} {'max sep km':>11} {'final sep km':>13} "
        f"{'along m/orbit':>14} {'cross m/orbit':>14} {'max |dE/E|':>11}"
    )
    print(header)
    print("-" * len(header))
    print(f"{'leader':>6} {'':>11} {'':>11} {'':>13} {'':>14} {'':>14} {leader_drift:11.2e}")
    for j, (lo, hi, last, along, cross, de) in enumerate(rows):
        print(
            f"{j:>6d} {lo:11.4f} {hi:11.4f} {last:13.4f} {along:14.4f} {cross:14.4f} {de:11.2e}"
        )


def demo(args) -> int:
    _enable_x64()
    if getattr(args, "drag", False):
        from ._cli_drag import drag_demo

        return drag_demo(args)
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
        f"{args.followers} followers evenly phased on a {args.radius:g} km projected circular "
        f"orbit; {args.orbits} orbits, nonlinear J2 model, float64."
    )
    start = time.perf_counter()
    traj = fj.propagate(leader0, rel0, ts, progress_meter=diffrax.TqdmProgressMeter())
    traj.relative.block_until_ready()
    elapsed = time.perf_counter() - start
    rows, leader_drift = _table(traj, fj, np)
    _print_table(
        f"Hill/CW initial conditions (y'0 = -2 n x0): propagated in {elapsed:.2f} s "
        f"(including compilation), {int(traj.num_steps)} steps",
        rows,
        leader_drift,
    )

    start = time.perf_counter()
    design = fj.design_bounded(
        leader0,
        fj.evenly_phased_pco(args.radius, args.followers),
        n_orbits=min(args.orbits, 15),
        progress=True,
    )
    design_time = time.perf_counter() - start
    designed = fj.propagate(leader0, design.rel0, ts)
    rows_d, leader_drift = _table(designed, fj, np)
    _print_table(
        f"Designed for no along-track drift (formation_jax.design_bounded, {design.guess} "
        f"guess, {design.iterations} iterations, {design_time:.1f} s including compilation)",
        rows_d,
        leader_drift,
    )
    print(
        "\nDrifts are fitted secular rates over the run (formation_jax.drift). The designed "
        "followers keep the requested radius and phase; cross-track drift caused by the "
        "inclination difference a PCO needs cannot be removed by initial conditions."
    )
    if args.plot:
        _plot_relative(np.asarray(traj.relative), np.asarray(designed.relative), args.plot)
        print(f"Figure of the relative orbits written to {args.plot}")
    return 0


def _require_matplotlib():
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        sys.exit("--plot needs matplotlib: pip install 'formation-jax[plot]'")


def _plot_relative(rel, rel_designed, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes_all = plt.subplots(2, 3, figsize=(13, 8.4))
    rows = ((rel, "Hill/CW initial conditions"), (rel_designed, "designed"))
    for axes, (states, label) in zip(axes_all, rows, strict=True):
        _plot_row(axes, states, label)
    fig.suptitle("Relative orbits in the leader's LVLH frame (nonlinear J2)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_row(axes, rel, label):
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
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=7)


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
    p.add_argument("--drag", action="store_true",
                   help="differential drag at 400 km instead (followers with other B)")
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
