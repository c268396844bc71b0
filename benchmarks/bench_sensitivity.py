"""Cost of sensitivities and Monte Carlo throughput, each against a plain forward solve.

Compared against: `propagate` of the same formation, same tolerances, same outputs.

- STM cost / forward cost (aim <= 3): `stm(..., wrt_leader=False)` (6 tangents, all
  followers at once) and `stm(...)` (12 tangents, with d/d leader0).
- reverse-mode gradient cost / forward cost (aim <= 5): `trajectory_value_and_grad`
  of a scalar cost of the final states, default checkpointing.
- peak memory of the gradient / forward at 10 and 100 orbits (aim <= 2): XLA's
  `compiled.memory_analysis()` of the jitted call (arguments + outputs + temporaries,
  the preallocated device memory of that computation; not process RSS, and not
  including compile-time memory).
- Monte Carlo throughput, samples/s, at 1e4 and 1e5 samples (compile excluded: a warm-up
  run of one chunk comes first).

Run:  python benchmarks/bench_sensitivity.py            (add --quick for 1e3/1e4 samples)
Needs only the core install (no extra).
Times are medians of repeated warm calls, wall clock, float64, on whatever
`jax.devices()` offers (CPU here unless a GPU build of jax is installed).
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

monte_carlo, stm, trajectory_value_and_grad = fj.monte_carlo, fj.stm, fj.trajectory_value_and_grad

MU = 398600.4418
A = 7000.0
PERIOD = 2 * np.pi * np.sqrt(A**3 / MU)
LEADER0 = fj.leader_from_elements(A, 0.01, np.radians(51.6), 0.3, 0.5, 0.2)
REL0 = jnp.array([
    [0.5, 1.0, 0.3, 1e-4, -2e-4, 3e-4],
    [-1.0, 0.2, 0.5, 0.0, 2e-4, -1e-4],
    [0.0, -2.0, -0.4, 2e-4, 0.0, 0.0],
    [0.3, 3.0, 0.0, -1e-4, -1e-4, 2e-4],
])


def _cost(tr):
    return jnp.sum(tr.relative[-1, :, :3] ** 2)


def _timeit(f, repeats):
    jax.block_until_ready(f())  # compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _bytes(f, *args):
    m = jax.jit(f).lower(*args).compile().memory_analysis()
    if m is None:
        return float("nan")
    return (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
            - m.alias_size_in_bytes)


def costs(orbits, n_out, repeats):
    ts = jnp.linspace(0.0, orbits * PERIOD, n_out)
    fwd = _timeit(lambda: fj.propagate(LEADER0, REL0, ts).relative, repeats)
    s6 = _timeit(lambda: stm(LEADER0, REL0, ts, wrt_leader=False).rel_rel, repeats)
    s12 = _timeit(lambda: stm(LEADER0, REL0, ts).rel_rel, repeats)
    grad = _timeit(lambda: trajectory_value_and_grad(_cost, LEADER0, REL0, ts)[1], repeats)
    steps = int(fj.propagate(LEADER0, REL0, ts).num_steps)
    print(f"{orbits:>4} orbits, {steps} steps, N={REL0.shape[0]}, T={n_out}: "
          f"forward {fwd*1e3:.1f} ms"
          f" | STM(6 tangents) {s6*1e3:.1f} ms = {s6/fwd:.2f}x"
          f" | STM+leader(12) {s12*1e3:.1f} ms = {s12/fwd:.2f}x"
          f" | reverse grad {grad*1e3:.1f} ms = {grad/fwd:.2f}x")


def memory(orbits, n_out):
    ts = jnp.linspace(0.0, orbits * PERIOD, n_out)
    fwd = _bytes(lambda lead, r: fj.propagate(lead, r, ts).relative, LEADER0, REL0)
    line = (f"{orbits:>4} orbits, T={n_out}: peak memory (XLA memory_analysis) forward "
            f"{fwd/2**20:.3f} MiB")
    for ck in (None, 16, 4):
        grad = _bytes(lambda lead, r, ck=ck: trajectory_value_and_grad(_cost, lead, r, ts,
                                                                     checkpoints=ck)[1],
                      LEADER0, REL0)
        line += f" | grad checkpoints={ck}: {grad/2**20:.3f} MiB = {grad/fwd:.1f}x"
    print(line)


def checkpoint_cost(orbits, n_out, repeats):
    ts = jnp.linspace(0.0, orbits * PERIOD, n_out)
    fwd = _timeit(lambda: fj.propagate(LEADER0, REL0, ts).relative, repeats)
    line = f"{orbits:>4} orbits: forward {fwd*1e3:.1f} ms"
    for ck in (16, 4):
        g = _timeit(lambda ck=ck: trajectory_value_and_grad(_cost, LEADER0, REL0, ts,
                                                            checkpoints=ck)[1], repeats)
        line += f" | grad checkpoints={ck} {g*1e3:.1f} ms = {g/fwd:.2f}x"
    print(line)


def throughput(n_samples, chunk):
    ts = jnp.linspace(0.0, PERIOD, 20)
    cov = np.diag([1e-2] * 3 + [1e-5] * 3) ** 2
    kw = dict(rel_cov=cov, chunk_size=chunk, progress=False)
    monte_carlo(LEADER0, REL0, ts, jax.random.key(1), min(n_samples, chunk), **kw)  # compile
    t = time.perf_counter()
    res = monte_carlo(LEADER0, REL0, ts, jax.random.key(0), n_samples, **kw)
    dt = time.perf_counter() - t
    print(f"Monte Carlo {n_samples:.0e} samples (N={REL0.shape[0]}, 1 orbit, T=20, chunk "
          f"{chunk}, {len(jax.devices())} {jax.devices()[0].platform} device(s)): {dt:.1f} s,"
          f" {n_samples/dt:.0f} samples/s, n_ok={res.n_ok}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--chunk", type=int, default=2048)
    args = p.parse_args()
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    for orbits in (1, 10):
        costs(orbits, 100, 3 if orbits > 1 else 7)
    for orbits in (10, 100):
        memory(orbits, 100)
    checkpoint_cost(10, 100, 3)
    for n in ((1_000, 10_000) if args.quick else (10_000, 100_000)):
        throughput(n, args.chunk)


if __name__ == "__main__":
    main()
