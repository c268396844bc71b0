"""Accuracy targets (issue 12): target -> chosen rtol, achieved error, time.

For each target `accuracy` (km), `propagate(..., accuracy=)` chooses rtol by calibrating
on a few followers; the table gives the chosen rtol, the calibration's predicted error,
the worst follower position error over the run actually achieved against an
extended-precision Cartesian ECI J2 truth (heyoka, 80-bit long double;
tests/reference.py), and the time of the call with calibration against the same solve
with the chosen rtol/atol passed explicitly (no calibration) and with the old fixed
default (rtol 1e-11, atol 1e-12), all in this process. Six followers at 0.1 to 50 km
(energy-matched, tests/test_accuracy.py's set-up), 20 orbits, 97 outputs; LEO 700 km
(e = 0.001) and perigee 6687 km (e = 0.74). A last block times N = 1 and N = 2,000.

    python benchmarks/bench_accuracy.py            # full table
    python benchmarks/bench_accuracy.py --quick    # one target per orbit, smoke test

Needs the `bench` extra (scipy, heyoka): pip install -e ".[bench]"
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _requirements import require_extra  # noqa: E402

require_extra("bench", "benchmarks/bench_accuracy.py")

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import reference as ref  # noqa: E402

import formation_jax as fj  # noqa: E402

CASES = {
    "LEO 700 km, e=0.001": (6378.137 + 700.0, 1e-3, 51.6),
    "rp 6687 km, e=0.74": (6687.0 / 0.26, 0.74, 63.0),
}
SEPS = (0.1, 1.0, 10.0, 50.0, 50.0, 50.0)


def scenario(a, e, inc, orbits=20, n_times=97, seed=3):
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.7, 1.1, 0.2)
    r_f, v_f = ref.bounded_followers(r_l, v_l, SEPS, seed)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    ts = np.linspace(0.0, orbits * period, n_times)
    r, v = ref.propagate_eci_extended(np.vstack([r_l, r_f]), np.vstack([v_l, v_f]), ts)
    truth = np.asarray(ref.relative_lvlh(r[:, :1], v[:, :1], r[:, 1:], v[:, 1:]), float)
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    return leader0, rel0, ts, truth


def best_of(repeats, *args, **kwargs):
    """Fastest of `repeats` calls of `propagate(*args, **kwargs)`, and its output."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = fj.propagate(*args, **kwargs)
        jax.block_until_ready(out.relative)
        best = min(best, time.perf_counter() - start)
    return out, best


def worst_error(traj, truth):
    return np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1).max()


def accuracy_table(targets, repeats):
    print(f"{'case':<21} {'target km':>9} {'rtol':>8} {'steps':>6} {'err/target':>10} "
          f"{'err mm':>9} {'t accuracy s':>12} {'t chosen s':>10} {'t 1e-11 s':>9} "
          f"{'1e-11/acc':>9}")
    for name, (a, e, inc) in CASES.items():
        leader0, rel0, ts, truth = scenario(a, e, inc)
        old, t_old = best_of(repeats + 1, leader0, rel0, ts, rtol=1e-11, atol=1e-12)
        for target in targets:
            traj, t_acc = best_of(repeats + 1, leader0, rel0, ts, accuracy=target)
            rtol, atol = float(traj.rtol), float(traj.atol)
            _, t_chosen = best_of(repeats + 1, leader0, rel0, ts, rtol=rtol, atol=atol)
            err = worst_error(traj, truth)
            print(f"{name:<21} {target:9.0e} {rtol:8.2e} {int(traj.num_steps):6d} "
                  f"{err / target:10.3f} {err * 1e6:9.4f} {t_acc:12.3f} {t_chosen:10.3f} "
                  f"{t_old:9.3f} {t_old / t_acc:9.2f}")
        print(f"{name:<21} {'(old default)':>9} {1e-11:8.2e} {int(old.num_steps):6d} "
              f"{'':>10} {worst_error(old, truth) * 1e6:9.4f}")


def cost_vs_n(ns, repeats):
    """Calibration overhead: default accuracy vs the chosen tolerances passed back."""
    a, e, inc = CASES["LEO 700 km, e=0.001"]
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.7, 1.1, 0.2)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    ts = np.linspace(0.0, 10 * period, 11)
    leader0 = fj.leader_from_eci(r_l, v_l)
    print(f"\n{'N':>6} {'rtol':>8} {'first call s':>12} {'t accuracy s':>12} "
          f"{'t chosen s':>10} {'t 1e-11 s':>9} {'1e-11/acc':>9}")
    for n in ns:
        rng = np.random.default_rng(n)
        seps = rng.uniform(0.1, 50.0, n)
        r_f, v_f = ref.bounded_followers(r_l, v_l, seps, seed=n)
        rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
        start = time.perf_counter()
        jax.block_until_ready(fj.propagate(leader0, rel0, ts).relative)
        first = time.perf_counter() - start
        traj, t_acc = best_of(repeats, leader0, rel0, ts)
        rtol, atol = float(traj.rtol), float(traj.atol)
        _, t_chosen = best_of(repeats + 1, leader0, rel0, ts, rtol=rtol, atol=atol)
        _, t_old = best_of(repeats + 1, leader0, rel0, ts, rtol=1e-11, atol=1e-12)
        print(f"{n:6d} {rtol:8.2e} {first:12.2f} {t_acc:12.3f} {t_chosen:10.3f} {t_old:9.3f} "
              f"{t_old / t_acc:9.2f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one target, N = 1 only")
    args = parser.parse_args()
    if args.quick:
        accuracy_table([1e-3], repeats=1)
        cost_vs_n([1], repeats=1)
    else:
        accuracy_table([1e-2, 1e-3, 1e-4, 1e-5, 1e-6], repeats=3)
        cost_vs_n([1, 100, 2000], repeats=3)


if __name__ == "__main__":
    main()
