"""Benchmark of issue 9: the cost of general perturbations, and of the reconfiguration.

1. `propagate` of a leader and N followers over 2 orbits at 400 km with drag (Vallado's
   piecewise exponential density, a co-rotating atmosphere, one ballistic coefficient
   per follower) plus zonal J3..J6 on every satellite, compared with `propagate` of the
   same formation under J2 alone (`disturbance=None`), same process, same tolerances, at
   N = 1, 100, 10,000. Reported: the median wall time of repeated warm calls (compile
   excluded, shown apart), accepted steps, and the ratio perturbed / J2.
2. `reconfigure`: PCO (1 km, 0) -> PCO (2 km, 90 deg) in 3 orbits with 60 thrust
   segments: first call (compile included) and a warm second call.

    python benchmarks/bench_perturbations.py            # N = 1, 100, 10000
    python benchmarks/bench_perturbations.py --quick    # N = 1, 100
    python benchmarks/bench_perturbations.py --breakdown 10000   # each model alone
"""

import argparse
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out.relative)
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def formation(n, seed=0):
    leader0 = fj.leader_from_elements(fj.EARTH.radius + 400.0, 1e-3, np.radians(51.6),
                                      0.3, 0.5, 0.1)
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.2, 5.0, n)
    phases = rng.uniform(0, 2 * np.pi, n)
    rel0 = fj.hcw_initial_conditions(leader0, fj.pco(jnp.asarray(radii), jnp.asarray(phases)))
    period = 2 * np.pi / float(fj.leader_mean_motion(leader0))
    return leader0, jnp.atleast_2d(rel0), np.linspace(0.0, 2 * period, 3), rng


def bench_propagate(n, repeats):
    leader0, rel0, ts, rng = formation(n)
    b = jnp.asarray(rng.uniform(0.005, 0.03, n))
    dist = fj.FormationDisturbance(
        leader=fj.Drag(0.01) + fj.ZonalHarmonics(),
        followers=fj.Drag(b) + fj.ZonalHarmonics(),
        per_follower=("ballistic",),
    )
    rows = {}
    for name, d in (("J2", None), ("drag+J3..J6", dist)):
        t = time.perf_counter()
        jax.block_until_ready(fj.propagate(leader0, rel0, ts, disturbance=d).relative)
        first = time.perf_counter() - t
        wall, traj = _timed(lambda d=d: fj.propagate(leader0, rel0, ts, disturbance=d), repeats)
        rows[name] = (first, wall, int(traj.num_steps))
    (f0, w0, s0), (f1, w1, s1) = rows["J2"], rows["drag+J3..J6"]
    print(f"N = {n:6d}  J2: {w0 * 1e3:9.1f} ms ({s0} steps, first call {f0:.1f} s)   "
          f"drag+J3..J6: {w1 * 1e3:9.1f} ms ({s1} steps, first call {f1:.1f} s)   "
          f"ratio {w1 / w0:.2f}x  (per step {(w1 / s1) / (w0 / s0):.2f}x)")


def breakdown(n, repeats=3):
    """ms per solver step, one model at a time, at N followers (best of `repeats`)."""
    leader0, rel0, ts, rng = formation(n)
    b = jnp.asarray(rng.uniform(0.005, 0.03, n))
    per = ("ballistic",)
    cases = [
        ("J2 alone", None),
        ("follower thrust",
         fj.FormationDisturbance(followers=fj.ConstantThrust(jnp.array([1e-9, 0.0, 0.0])))),
        ("leader drag only", fj.FormationDisturbance(leader=fj.Drag(0.01))),
        ("J3..J6", fj.ZonalHarmonics()),
        ("drag, exponential", fj.Drag(0.01, density=fj.ExponentialDensity())),
        ("drag, Vallado table", fj.FormationDisturbance(leader=fj.Drag(0.01), followers=fj.Drag(b),
                                                        per_follower=per)),
        ("drag + J3..J6", fj.FormationDisturbance(leader=fj.Drag(0.01) + fj.ZonalHarmonics(),
                                                  followers=fj.Drag(b) + fj.ZonalHarmonics(),
                                                  per_follower=per)),
    ]
    for name, d in cases:
        def run(d=d):
            return fj.propagate(leader0, rel0, ts, disturbance=d)

        jax.block_until_ready(run().relative)
        best, traj = min((_timed(run, 1) for _ in range(repeats)), key=lambda x: x[0])
        steps = int(traj.num_steps)
        print(f"N = {n}: {name:20s} {best * 1e3:9.1f} ms, {steps} steps, "
              f"{best / steps * 1e3:.3f} ms/step")


def bench_reconfigure():
    leader0 = fj.leader_from_elements(fj.EARTH.radius + 500.0, 1e-3, np.radians(50.0),
                                      0.3, 0.5, 0.1)
    period = 2 * np.pi / float(fj.leader_mean_motion(leader0))
    x1 = fj.mean_element_initial_conditions(leader0, fj.pco(1.0, 0.0))
    x2 = fj.mean_element_initial_conditions(leader0, fj.pco(2.0, np.pi / 2))
    for label in ("first call (compiles)", "second call"):
        t = time.perf_counter()
        res = fj.reconfigure(leader0, x1, x2, 3 * period, 60, n_steps=2000)
        jax.block_until_ready(res.thrust)
        wall = time.perf_counter() - t
        bound = float(fj.pco_delta_v_lower_bound(leader0, 1.0, 0.0, 2.0, np.pi / 2))
        print(f"reconfigure, {label}: {wall:.2f} s; delta-v {float(res.delta_v) * 1e3:.4f} "
              f"m/s, bound {bound * 1e3:.4f} m/s, terminal error "
              f"{float(res.terminal_error) * 1e6:.3g} mm")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="N = 1, 100 only")
    parser.add_argument("--breakdown", type=int, metavar="N",
                        help="only the cost of each model alone at N followers")
    args = parser.parse_args()
    print(f"jax {jax.__version__}, {platform.processor() or platform.machine()}, "
          f"{jax.devices()[0].platform}")
    if args.breakdown:
        breakdown(args.breakdown)
        return
    for n in (1, 100) if args.quick else (1, 100, 10_000):
        bench_propagate(n, repeats=5 if n < 10_000 else 3)
    bench_reconfigure()


if __name__ == "__main__":
    main()
