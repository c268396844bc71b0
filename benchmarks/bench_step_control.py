"""Issue 10: step counts and cost of `propagate` with error scales taken from the current
state of each step (this checkout) against scales fixed at t0 (commit 0cf7b1f).

The comparison needs two checkouts, so the script is run once on each with the same
inputs (one process each, back to back on the same machine):

    PYTHONPATH=. python benchmarks/bench_step_control.py
    git worktree add /tmp/base 0cf7b1f
    PYTHONPATH=/tmp/base python benchmarks/bench_step_control.py

Part 1: accepted steps for one orbit (41 outputs) of one follower (0.1, 1, 0.2 km;
1e-4, -2e-4, 1e-4 km/s), started at perigee or apogee, in LEO and at e = 0.74 and 0.999
(perigee 6687 km). Part 2: the benchmark shape of bench_propagate (LEO 700 km, 10 orbits,
outputs once per orbit, N followers on a 5 km PCO from Hill/CW), best of 7 calls. Part 3:
the per-call overhead of `propagate` (2 outputs 1 s apart, one follower), best of 200.
"""

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

MU = 398600.4418


def steps_table(max_steps=1_000_000):
    rel0 = np.array([[0.1, 1.0, 0.2, 1e-4, -2e-4, 1e-4]])
    cases = [
        ("LEO e=0.001, perigee", 6378.137 + 700.0, 1e-3, 0.0),
        ("e=0.74, perigee", 6687.0 / 0.26, 0.74, 0.0),
        ("e=0.74, apogee", 6687.0 / 0.26, 0.74, np.pi),
        ("e=0.999, apogee", 6687.0 / 0.001, 0.999, np.pi),
        ("e=0.999, perigee", 6687.0 / 0.001, 0.999, 0.0),
    ]
    for name, a, e, nu in cases:
        leader0 = fj.leader_from_elements(a, e, 0.9, 0.3, 0.5, nu)
        ts = np.linspace(0, 2 * np.pi * np.sqrt(a**3 / MU), 41)
        start = time.perf_counter()
        traj = fj.propagate(leader0, rel0, ts, throw=False, max_steps=max_steps)
        traj.relative.block_until_ready()
        print(f"{name:22s} steps {int(traj.num_steps):8d}  succeeded {bool(traj.succeeded)}  "
              f"{time.perf_counter() - start:6.1f} s (first call includes compilation)",
              flush=True)


def cost_table(ns=(1, 100, 1000)):
    a = 6378.137 + 700.0
    leader0 = fj.leader_from_elements(a, 1e-3, np.radians(51.6), 0.3, 0.5, 0.0)
    ts = np.linspace(0, 10 * 2 * np.pi * np.sqrt(a**3 / MU), 11)
    for n in ns:
        rel0 = np.asarray(fj.hcw_initial_conditions(leader0, fj.evenly_phased_pco(5.0, n)))
        fj.propagate(leader0, rel0, ts).relative.block_until_ready()
        best = np.inf
        for _ in range(7):
            start = time.perf_counter()
            traj = fj.propagate(leader0, rel0, ts)
            traj.relative.block_until_ready()
            best = min(best, time.perf_counter() - start)
        print(f"N = {n:5d}: steps {int(traj.num_steps):4d}, best {best * 1e3:8.2f} ms", flush=True)


def overhead():
    leader0 = np.asarray(fj.leader_from_elements(7078.137, 1e-3, 0.9, 0.3, 0.5, 0.0))
    rel0 = np.array([[0.1, 1.0, 0.2, 1e-4, -2e-4, 1e-4]])
    ts = np.array([0.0, 1.0])
    fj.propagate(leader0, rel0, ts).relative.block_until_ready()
    best = np.inf
    for _ in range(200):
        start = time.perf_counter()
        fj.propagate(leader0, rel0, ts).relative.block_until_ready()
        best = min(best, time.perf_counter() - start)
    print(f"per-call overhead: best {best * 1e3:.2f} ms")


if __name__ == "__main__":
    print(fj.__file__)
    steps_table(int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000)
    cost_table()
    overhead()
