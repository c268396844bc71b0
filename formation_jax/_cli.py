"""The `formation-jax` command line.

Only the standard library is imported here: `--help` and argument errors answer at
once, and JAX, diffrax and the library's modules are imported by the command that
needs them. Every argument is checked by argparse before anything is computed: a bad
one exits with status 2 and one line naming the flag, never a traceback.
"""

import argparse
import os
import sys
import time

from ._cli_args import integer, plot_path, real
from ._cli_design import add_design_parser

# Largest demo run: 40 outputs per orbit, so 1000 orbits is 40,001 output times and a
# few minutes of solving; anything longer belongs in a script calling propagate.
MAX_DEMO_ORBITS = 1000
MAX_FOLLOWERS = 100


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # One line (argparse would add the whole usage), with argparse's status 2.
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def setup_jax(args):
    """float64 and the persistent compilation cache, for a command that computes."""
    import jax

    from ._cache import enable_compilation_cache

    # The command line owns its process, so unlike the library it may set float64, and
    # one CPU device per core (JAX gives the CPU one device unless told before it
    # starts): propagate then splits large formations over every core.
    jax.config.update("jax_enable_x64", True)
    try:
        jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    except RuntimeError:  # the backend was already started (e.g. main() called twice)
        pass
    if args.compilation_cache:
        # A second run then loads the compiled solves instead of compiling them again.
        enable_compilation_cache()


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
    if args.drag:
        from ._cli_drag import drag_demo

        return drag_demo(args)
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
    # A progress bar is a host callback, which keeps the solve out of the persistent
    # compilation cache: shown only for runs long enough to need it.
    meter = diffrax.TqdmProgressMeter() if args.orbits > 50 else None
    traj = fj.propagate(leader0, rel0, ts, progress_meter=meter)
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


def _plot_relative(rel, rel_designed, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    n = rel.shape[1]
    colors = plt.get_cmap("tab10" if n <= 10 else "viridis")(
        [k / max(n - 1, 1) if n > 10 else k for k in range(n)]
    )
    markers = "osD^vP*X<>"
    fig, axes_all = plt.subplots(2, 3, figsize=(13, 8.8))
    rows = ((rel, "Hill/CW initial conditions"), (rel_designed, "designed (design_bounded)"))
    for axes, (states, label) in zip(axes_all, rows, strict=True):
        _plot_row(axes, states, label, colors, markers)
    handles = [
        Line2D([], [], color=colors[k], marker=markers[k % len(markers)], ms=5, lw=1.2,
               mfc="none", ls=_LINE_STYLES[k % len(_LINE_STYLES)], label=f"follower {k}")
        for k in range(n)
    ]
    handles += [
        Line2D([], [], color="k", marker="*", ms=11, ls="none", label="leader (LVLH origin)"),
        Line2D([], [], color="0.3", marker="o", ms=6, ls="none", mfc="none",
               label="start of each follower"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 7), fontsize=8,
               frameon=False)
    fig.suptitle(
        "Relative orbits in the leader's LVLH frame (nonlinear J2): x radial, y along-track, "
        "z cross-track"
    )
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


_LINE_STYLES = ("-", "--", ":", "-.")


def _plot_row(axes, rel, label, colors, markers):
    pairs = [(1, 0, "y along-track (km)", "x radial (km)"),
             (1, 2, "y along-track (km)", "z cross-track (km)"),
             (0, 2, "x radial (km)", "z cross-track (km)")]
    for ax, (i, j, xl, yl) in zip(axes, pairs, strict=True):
        for k in range(rel.shape[1]):
            # Evenly phased followers share one relative orbit: line styles keep each
            # visible where they overlap.
            ax.plot(rel[:, k, i], rel[:, k, j], lw=1.1, color=colors[k],
                    ls=_LINE_STYLES[k % len(_LINE_STYLES)])
            # Hollow marker at the start, in the follower's colour and its own shape.
            ax.plot(rel[0, k, i], rel[0, k, j], marker=markers[k % len(markers)], ms=7,
                    mfc="none", mew=1.4, color=colors[k], ls="none")
        ax.plot(0, 0, "k*", ms=11)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_title(f"{label}: {yl.split()[0]} vs {xl.split()[0]}", fontsize=9)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="formation-jax", description="Satellite formation flying under J2, in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="propagate a default four-follower LEO formation")
    p.add_argument("--alt", type=real(100.0, 100_000.0, unit="km"), default=700.0,
                   help="leader altitude, km, 100 to 100000 (default 700)")
    p.add_argument("--inc", type=real(0.0, 180.0, unit="deg"), default=45.0,
                   help="leader inclination, deg, 0 to 180 (default 45)")
    p.add_argument("--radius", type=real(0.0, 100.0, lo_open=True, unit="km"), default=1.0,
                   help="formation radius, km, > 0 and <= 100 (default 1)")
    p.add_argument("--followers", type=integer(1, MAX_FOLLOWERS), default=4,
                   help=f"number of followers, 1 to {MAX_FOLLOWERS} (default 4)")
    p.add_argument("--orbits", type=integer(2, MAX_DEMO_ORBITS), default=10,
                   help=f"orbits to propagate, 2 to {MAX_DEMO_ORBITS} (default 10); a progress bar "
                   "shows runs over 50 orbits")
    p.add_argument("--plot", metavar="FILE", type=plot_path,
                   help="write a figure of the relative orbits (needs matplotlib)")
    p.add_argument("--drag", action="store_true",
                   help="differential drag at 400 km instead (followers with other B)")
    p.set_defaults(func=demo)
    add_design_parser(sub)
    return parser


def main(argv=None) -> int:
    """Entry point of `formation-jax`; returns the exit status."""
    # The persistent compilation cache is JAX-global configuration: it is switched on
    # in a process of its own (the `formation-jax` program), not for a caller that has
    # already imported JAX and called main() in-process (a test, a notebook).
    fresh_process = "jax" not in sys.modules
    parser = build_parser()
    args = parser.parse_args(argv)
    args.compilation_cache = fresh_process
    try:
        # Every command computes; set up here, so no command module imports this one.
        setup_jax(args)
        return args.func(args)
    except ValueError as err:
        # The library rejected a combination the flags allow one by one (its message
        # names its own argument); still a user error, so status 2 and no traceback.
        print(f"{parser.prog} {args.command}: error: {str(err).splitlines()[0]}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as err:
        # A solve that failed (equinox.EquinoxRuntimeError: max_steps, below the surface).
        print(f"{parser.prog} {args.command}: failed: {str(err).strip().splitlines()[0]}",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
