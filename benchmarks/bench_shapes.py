"""Eager `propagate` calls of nearby follower counts, against a checkout that compiled
each count.

Eager solves of up to 256 followers are compiled for a rounded-up follower count
(`_propagate.shape_bucket`: 1, 2, 4, 8, 16, 32, then multiples of 16), so a session that
tries a few formations compiles fewer programs. This runs two checkouts in the same run,
each in fresh processes: this one and `--baseline` (a git worktree of the earlier code).

- sweep: one fresh process per checkout calls `propagate` at its default (1 mm) for the
  follower counts of `SWEEP` in turn (11 outputs), as a notebook session trying
  formations might; wall time of the whole sweep and the number of main-solve programs
  compiled;
- warm: this checkout only, median of `--repeats` warm calls per number of
  followers (10 orbits, 11 outputs, rtol 1e-9), padded and unpadded interleaved: what
  the padded followers cost.

    git worktree add /tmp/prev <rev>
    python benchmarks/bench_shapes.py --baseline /tmp/prev
"""

import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _checkouts import checkouts, last_json  # noqa: E402

SWEEP = (2, 3, 4, 6, 7, 8, 20, 30)  # follower counts
WARM_N = (1, 3, 5, 17, 40, 100, 200)
ORBITS = 10


def _inputs(n, n_times):
    leader0 = fj.leader_from_elements(float(fj.EARTH.radius) + 700.0, 1e-3, 0.9, 0.3, 0.5, 0.1)
    period = 2 * np.pi / float(fj.leader_mean_motion(leader0))
    rng = np.random.default_rng(n)
    rel = rng.normal(size=(n, 6)) * np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3])
    return leader0, rel, np.linspace(0.0, ORBITS * period, n_times)


def timed(thunk):
    t = time.perf_counter()
    jax.block_until_ready(thunk())
    return time.perf_counter() - t


def sweep():
    """(seconds for the whole sweep, main-solve programs compiled) in this process."""
    from formation_jax import _propagate

    cases = [_inputs(n, 11) for n in SWEEP]
    seconds = sum(timed(lambda c=c: fj.propagate(*c).relative) for c in cases)
    return seconds, _propagate._solve_nonlinear._cached._cache_size()


def warm(repeats):
    """{followers: (padded, unpadded) median seconds of a warm call at rtol 1e-9}, the
    two interleaved in this process (unpadded: `shape_bucket` replaced by the identity,
    as before it existed). Separate processes on this VM differed by up to 1.8x on the
    same code, so the padding's cost is measured here, in one process."""
    from formation_jax import _propagate

    bucket, out = _propagate.shape_bucket, {}
    for n in WARM_N:
        case = _inputs(n, 11)
        times = {True: [], False: []}
        for padded in (True, False) * (repeats + 1):
            _propagate.shape_bucket = bucket if padded else (lambda k: k)
            t = timed(lambda c=case: fj.propagate(*c, rtol=1e-9, atol=1e-10).relative)
            times[padded].append(t)
        _propagate.shape_bucket = bucket
        out[n] = [float(np.median(times[p][1:])) for p in (True, False)]
    return out


def main():
    args, trees = checkouts(__doc__, 15)
    print(f"LEO, {ORBITS} orbits, float64, {jax.device_count()} CPU device(s) in this "
          f"process; baseline {trees['baseline']}")
    swept = {k: last_json(t, "import json, bench_shapes as b; print(json.dumps(b.sweep()))")
             for k, t in trees.items()}
    print(f"sweep of {SWEEP} followers, 11 outputs, fresh process, default accuracy:")
    for k in trees:
        print(f"  {k:9s} {swept[k][0]:7.1f} s, {swept[k][1]} main-solve programs")
    print(f"  ratio     {swept['baseline'][0] / swept['this'][0]:7.2f}x")
    warmed = last_json(trees["this"], f"import json, bench_shapes as b; "
                                      f"print(json.dumps(b.warm({args.repeats})))")
    print(f"warm calls of this checkout, rtol 1e-9, 11 outputs, padded and unpadded "
          f"interleaved in one process, median of {args.repeats}:")
    print(f"  {'N':>5s} {'compiled for':>12s} {'padded':>9s} {'unpadded':>9s} {'cost':>6s}")
    from formation_jax._propagate import shape_bucket
    for n in WARM_N:
        pad, raw = warmed[str(n)]
        print(f"  {n:5d} {shape_bucket(n):12d} {pad * 1e3:6.1f} ms {raw * 1e3:6.1f} ms"
              f" {pad / raw:5.2f}x")


if __name__ == "__main__":
    main()
