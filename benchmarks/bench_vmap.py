"""`jax.vmap` of `propagate` against a Python loop of the same solve.

A user who studies K scenarios (here K leaders, each with the same small formation)
can `jax.vmap` one `propagate` over them or loop over them in Python. Compared, in one
process and on the same inputs (LEO and two other leaders, 3 followers, 1.5 orbits, 11
outputs, fixed rtol 1e-10; under vmap each lane keeps its own steps, so both solve the same
problems with the same step control):

- `jax.jit(jax.vmap(one))`: first call (trace and compile) and median warm call;
- a Python loop of `jax.jit(one)` over the K leaders: first call (compiles once) and
  median warm loop.

Printed: each time, and the loop's time over the vmap's. The vmapped solve must stay a
batch of fused steps: the field's kernel boundary is a `cond` that `jax.vmap` would turn
into a `select` of both branches (`_solver.kernel_cond`).

    python benchmarks/bench_vmap.py [--k 8] [--repeats 7]
"""

import argparse
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

A = 6378.137 + 700.0
PERIOD = 2 * np.pi * np.sqrt(A**3 / 398600.4418)
REL0 = jnp.array([[0.3, 1.0, 0.2, 1e-4, -2e-4, 1e-4],
                  [2.0, -3.0, 1.0, 2e-4, -1e-4, -3e-4],
                  [-10.0, 20.0, 5.0, -1e-3, 2e-2, 4e-3]])
TS = jnp.linspace(0.0, 1.5 * PERIOD, 11)


def leaders(k):
    """K leaders: eccentricities 0 to 0.05, inclinations 0.1 to 1.7 rad."""
    return jnp.stack([
        fj.leader_from_elements(A, e, inc, 0.1, 0.2, 0.3)
        for e, inc in zip(np.linspace(0.0, 0.05, k), np.linspace(0.1, 1.7, k), strict=True)
    ])


def one(leader0):
    return fj.propagate(leader0, REL0, TS, rtol=1e-10, atol=1e-11).relative


def timed(fn, repeats):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    warm = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        warm.append(time.perf_counter() - start)
    return first, statistics.median(warm), out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--k", type=int, default=8, help="scenarios (leaders)")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    ls = leaders(args.k)
    vmapped = jax.jit(jax.vmap(one))
    single = jax.jit(one)
    v_first, v_run, v_out = timed(lambda: vmapped(ls), args.repeats)
    l_first, l_run, l_out = timed(lambda: jnp.stack([single(x) for x in ls]), args.repeats)
    diff = float(jnp.max(jnp.abs(v_out - l_out)[..., :3]))
    print(f"K = {args.k} leaders x {REL0.shape[0]} followers, {TS.shape[0]} outputs over "
          f"1.5 orbits, rtol 1e-10")
    print(f"{'':24}{'first call s':>14}{'warm s':>12}")
    print(f"{'jax.vmap(propagate)':24}{v_first:14.2f}{v_run:12.4f}")
    print(f"{'loop of propagate':24}{l_first:14.2f}{l_run:12.4f}")
    print(f"loop / vmap: first call {l_first / v_first:.2f}x, warm {l_run / v_run:.2f}x; "
          f"largest position difference {diff * 1e6:.2e} mm")


if __name__ == "__main__":
    main()
