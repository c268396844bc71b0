"""Monte Carlo throughput against the same samples pushed through plain `propagate`.

Task (issue 12): a LEO leader and N = 4 followers, 5 orbits, 161 output times, default
tolerances, Gaussian dispersions of the followers' relative states (1 cm, 10 um/s).

Compared against, in the same process, on the same samples (drawn with the same
`jax.random.fold_in(key, i)` keys by the same sampler):

- rel-only dispersion: `monte_carlo(..., rel_cov=...)` against ONE batched `propagate`
  of all n * N followers about the nominal leader (what a user would write by hand;
  it keeps every trajectory, monte_carlo keeps only running statistics), and against
  `propagate` of the same chunks one after another (the propagation monte_carlo does,
  without its statistics).
- leader dispersion (`--leader`): every sample has its own leader, so the honest
  baseline is `jax.vmap(propagate)` over the samples' (leader, rel) pairs, in pieces of
  the chunk size (one piece of all samples would not fit in memory at 20,000), at the
  tolerances monte_carlo chose on the nominal formation (`MonteCarloResult.rtol`,
  `.atol`). Also timed: the same vmap at the default accuracy target, which calibrates
  each sample's tolerances inside the vmap (what a user gets by writing it plainly),
  so it measures the calibration more than the propagation.

Printed: samples/s of each, the ratios (monte_carlo's throughput over the baseline's;
aim >= 0.8), and the first chunk's compile time (first call of a one-chunk run minus a
warm call of the same run; aim < 10 s). Times are the best of `--repeats` interleaved
runs, float64, as wall clock and as this process's CPU time (user + system, all
threads), which a busy machine disturbs less. JAX gets one CPU device per core (`--devices`),
as in bench_propagate.py: `monte_carlo` then solves one shard of each chunk per device, and
`propagate` splits the batched formation between them.

Run:  python benchmarks/bench_montecarlo.py            (20,000 samples; ~1 min)
      python benchmarks/bench_montecarlo.py --quick    (2,048 samples, a smoke test)
      python benchmarks/bench_montecarlo.py --leader   (adds the leader-dispersion case)
      python benchmarks/bench_montecarlo.py --devices 1   (one CPU device, as before 2026-12-22)
Needs only the core install.
"""

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)


def _device_options():
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--devices", type=int, default=None,
                   help="CPU devices for JAX (jax_num_cpu_devices; default: os.cpu_count())")
    return p


# jax_num_cpu_devices must be set before JAX creates its CPU client, i.e. before the
# module-level arrays below, so --devices is read here (main's parser inherits it).
_devices = _device_options().parse_known_args()[0].devices
jax.config.update("jax_num_cpu_devices", _devices or os.cpu_count() or 1)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402
from formation_jax._montecarlo import gaussian_sampler  # noqa: E402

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
TS = jnp.linspace(0.0, 5 * PERIOD, 161)
REL_COV = np.diag([1e-2] * 3 + [1e-5] * 3) ** 2
LEADER_COV = np.diag([1e-3, 1e-6, 1e-3, 1e-7, 1e-7, 1e-7]) ** 2
KEY = jax.random.key(0)


def _samples(n, **cov):
    """The samples monte_carlo draws: sample i from fold_in(KEY, i)."""
    sampler = gaussian_sampler(LEADER0, REL0, **cov)
    keys = jax.vmap(lambda i: jax.random.fold_in(KEY, i))(jnp.arange(n))
    return jax.jit(jax.vmap(sampler))(keys, jnp.arange(n))


def _wall(f):
    """(wall s, CPU s of this process): on a busy machine the CPU time is the steadier."""
    t, c = time.perf_counter(), time.process_time()
    jax.block_until_ready(f())
    return time.perf_counter() - t, time.process_time() - c


def _compile_time(chunk, **cov):
    """First call of a one-chunk campaign (traces and compiles) minus a warm call."""
    run = lambda: fj.monte_carlo(LEADER0, REL0, TS, KEY, chunk, chunk_size=chunk,  # noqa: E731
                                 progress=False, **cov).mean
    first = np.array(_wall(run))
    return first - np.min([_wall(run) for _ in range(2)], axis=0)


def _tolerances(**cov):
    """(rtol, atol) that monte_carlo solves its samples at (one small campaign)."""
    res = fj.monte_carlo(LEADER0, REL0, TS, KEY, 1, progress=False, **cov)
    return res.rtol, res.atol


def case(name, n, chunk, repeats, baselines, **cov):
    compile_s = _compile_time(chunk, **cov)
    mc = lambda: fj.monte_carlo(LEADER0, REL0, TS, KEY, n, chunk_size=chunk,  # noqa: E731
                                progress=False, **cov).mean
    runs = {"monte_carlo": mc} | baselines
    for f in baselines.values():
        _wall(f)  # compile
    times = {k: [] for k in runs}
    for _ in range(repeats):  # interleaved: the machine's load hits all alike
        for k, f in runs.items():
            times[k].append(_wall(f))
    best = {k: np.min(v, axis=0) for k, v in times.items()}  # wall and CPU separately
    print(f"{name}: n={n}, chunk={chunk}, N={REL0.shape[0]}, T={TS.shape[0]}, 5 orbits, "
          f"{len(jax.devices())} {jax.devices()[0].platform} device(s)")
    for k, (wall, cpu) in best.items():
        print(f"  {k:<72} wall {wall:7.2f} s {n / wall:7.0f} samples/s | CPU {cpu:7.2f} s")
    for k in baselines:
        wall, cpu = best[k] / best["monte_carlo"]
        print(f"  samples/s of monte_carlo / of {k}: wall {wall:.2f}x, CPU {cpu:.2f}x")
    print(f"  first chunk compile: wall {compile_s[0]:.1f} s, CPU {compile_s[1]:.1f} s")


def main():
    p = argparse.ArgumentParser(parents=[_device_options()])
    p.add_argument("--quick", action="store_true", help="2,048 samples, 1 repeat")
    p.add_argument("--leader", action="store_true", help="also the leader-dispersion case")
    p.add_argument("--chunk", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=None)
    args = p.parse_args()
    n = 2048 if args.quick else 20_000
    repeats = args.repeats or (1 if args.quick else 3)
    print(f"jax {jax.__version__}, devices {jax.devices()}")

    _, rel = _samples(n, rel_cov=REL_COV)
    flat = rel.reshape(-1, 6)
    pieces = [flat[i * REL0.shape[0]:(i + args.chunk) * REL0.shape[0]]
              for i in range(0, n, args.chunk)]
    case("rel-only dispersion", n, args.chunk, repeats, {
        "one batched propagate, n * N followers": lambda: fj.propagate(LEADER0, flat,
                                                                       TS).relative,
        # The same chunking without statistics: what the statistics themselves cost.
        "propagate per chunk, chunk * N followers": lambda: [
            fj.propagate(LEADER0, p, TS).relative for p in pieces],
    }, rel_cov=REL_COV)

    if args.leader:
        n_l = n // 4
        leaders, rels = _samples(n_l, rel_cov=REL_COV, leader_cov=LEADER_COV)
        cov = dict(rel_cov=REL_COV, leader_cov=LEADER_COV)
        rtol, atol = _tolerances(**cov)
        print(f"monte_carlo's tolerances (nominal calibration): rtol {rtol:.3g}, "
              f"atol {atol:.3g} km")

        def vmapped(**tol):
            one = jax.jit(jax.vmap(lambda lead, r: fj.propagate(
                lead, r, TS, throw=False, adjoint="forward", **tol).relative))
            return lambda: [one(leaders[i:i + args.chunk], rels[i:i + args.chunk])
                            for i in range(0, n_l, args.chunk)]

        case("leader dispersion", n_l, args.chunk, repeats, {
            "jax.vmap(propagate) per chunk, same rtol/atol": vmapped(rtol=rtol, atol=atol),
            "jax.vmap(propagate) per chunk, default accuracy (calibrates per sample)":
                vmapped(),
        }, **cov)


if __name__ == "__main__":
    main()
