"""Tracing and compiling the solve programs, with the package's `diffeqsolve` against
diffrax's own.

`formation_jax._diffeqsolve.diffeqsolve` traces diffrax's loop with its step-end
threshold (t1 moved 100 floating-point numbers down) read from one loop, instead of the
100 chained `prevbefore` calls (~2,400 scalar operations) diffrax writes into every
solve program. Compared against, in the same process, alternated: the same programs
traced with diffrax's own threshold (the package's `_Internal` replaced by
`equinox.internal` itself). Each round clears JAX's caches, then times the trace and
lowering (`jax.jit(...).lower`) and XLA's compile (`.compile()`) of:

- `propagate` at fixed tolerances (rtol 1e-9, atol 1e-10 km), LEO, 31 outputs over 3
  orbits, N followers (`--n`; 4 takes the looped stages, 4,096 the written-out ones);
- `stm` (the nonlinear model's state-transition matrices) of the first 2 of those
  followers over the same times (`--stm`).

Printed: the medians of each and the ratio package / diffrax. float64, all CPU devices
(`jax_num_cpu_devices`, as a user of the README gets them).

Run:  python benchmarks/bench_compile.py --n 4 4096 --stm --rounds 5
Needs only the core install.
"""

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)

import equinox.internal as eqxi  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402
import formation_jax._diffeqsolve as package_solve  # noqa: E402

PACKAGE = package_solve._Internal


def _diffrax_own():
    return eqxi


def _programs(n, with_stm):
    leader0 = fj.leader_from_elements(6878.0, 0.001, 0.9, 0.3, 0.2, 0.1)
    rng = np.random.default_rng(0)
    rel0 = jnp.asarray(np.hstack([rng.normal(0, 1, (n, 3)), rng.normal(0, 1e-3, (n, 3))]))
    period = 2 * np.pi * np.sqrt(6878.0**3 / 398600.4418)
    ts = jnp.linspace(0.0, 3 * period, 31)
    programs = {f"propagate N={n}": (
        lambda ts: fj.propagate(leader0, rel0, ts, rtol=1e-9, atol=1e-10).relative, ts)}
    if with_stm:
        programs["stm, 2 followers"] = (
            lambda ts: fj.stm(leader0, rel0[:2], ts, rtol=1e-9, atol=1e-10), ts)
    return programs


def _time(fn, arg, internal):
    package_solve._Internal = internal
    try:
        jax.clear_caches()
        t0 = time.perf_counter()
        lowered = jax.jit(lambda x: fn(x)).lower(arg)
        t1 = time.perf_counter()
        lowered.compile()
        return t1 - t0, time.perf_counter() - t1
    finally:
        package_solve._Internal = PACKAGE


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, nargs="+", default=[4])
    p.add_argument("--stm", action="store_true")
    p.add_argument("--rounds", type=int, default=5)
    a = p.parse_args()
    programs = {}
    for i, n in enumerate(a.n):
        programs.update(_programs(n, a.stm and i == 0))
    variants = {"package": PACKAGE, "diffrax": _diffrax_own}
    for name, (fn, arg) in programs.items():
        _time(fn, arg, PACKAGE)  # warm-up: imports, first traces of the helpers
        times = {v: [] for v in variants}
        for _ in range(a.rounds):
            for v, internal in variants.items():
                times[v].append(_time(fn, arg, internal))
        med = {v: np.median(np.asarray(t), axis=0) for v, t in times.items()}
        print(f"{name}: {a.rounds} rounds, {jax.device_count()} cpu device(s)")
        for v in variants:
            low, comp = med[v]
            print(f"  {v:8s} trace+lower {low:6.2f} s   XLA compile {comp:6.2f} s   "
                  f"total {low + comp:6.2f} s")
        (pl, pc), (dl, dc) = med["package"], med["diffrax"]
        print(f"  package / diffrax: trace+lower {pl / dl:.2f}x, compile {pc / dc:.2f}x, "
              f"total {(pl + pc) / (dl + dc):.2f}x")


if __name__ == "__main__":
    main()
