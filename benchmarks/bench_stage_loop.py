"""The fused step's two forms, in one process: its stages looped over (`lax.fori_loop`,
one field evaluation in the program) against written out (13 field evaluations).

`FormationDopri8(looped=None)`, the default, loops for states under
`_solver.LOOPED_STAGES_STATE` floats. This measures what each form costs where that
choice is made, for `propagate` (10 LEO orbits, 11 outputs, rtol 1e-9) and `stm`
(3 orbits, 7 outputs, rtol 1e-9, with the leader's columns):

- first: wall time of the first call, which traces and compiles the form's program
  (the order of the two forms alternates from one follower count to the next, so
  neither always finds the other's shared programs compiled);
- warm: median of `--repeats` warm calls, the two forms interleaved;
- the largest difference between the two forms' relative positions (km).

    python benchmarks/bench_stage_loop.py [--repeats 15]
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402
from formation_jax import _propagate, _solver  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import reference as ref  # noqa: E402

PROPAGATE_N = (2, 6, 30, 100, 160, 300, 1000)
STM_N = (2, 12, 30)
A, E, INC = ref.RE + 700.0, 0.01, 0.9
PERIOD = 2 * np.pi * np.sqrt(A**3 / ref.MU)


def formation(n):
    r_l, v_l = ref.kepler_to_eci(A, E, INC, 0.3, 0.5, 0.1)
    r_f, v_f = ref.bounded_followers(r_l, v_l, np.geomspace(0.2, 20.0, n), 0)
    return fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, np.asarray(r_f),
                                                               np.asarray(v_f))


def timed(fn):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t, out


def compare(name, n, call, repeats, first_looped):
    forms = (True, False) if first_looped else (False, True)
    first, out, warm = {}, {}, {True: [], False: []}
    for looped in forms:
        first[looped], out[looped] = timed(lambda looped=looped: call(looped))
    for _ in range(repeats):
        for looped in forms:
            warm[looped].append(timed(lambda looped=looped: call(looped))[0])
    lo, un = (np.median(warm[k]) * 1e3 for k in (True, False))
    diff = float(jnp.max(jnp.abs(out[True].relative[..., :3] - out[False].relative[..., :3])))
    size = "below" if _default_looped(name, n) else "at or above"
    print(f"{name:9s} N={n:5d} first: looped {first[True]:5.1f} s, written out "
          f"{first[False]:5.1f} s | warm: looped {lo:7.1f} ms, written out {un:7.1f} ms, "
          f"ratio {lo / un:4.2f} | max diff {diff:.1e} km | state {size} the threshold",
          flush=True)


def _default_looped(name, n):
    # The state sizes the solve's step sees: followers (eager propagate pads them to
    # `shape_bucket(n)`) and leader, and for `stm` also the followers' six columns and
    # the leader's, (6, 6) and (6, 6, N).
    if name == "propagate":
        floats = 6 * _propagate.shape_bucket(n) + 6
    else:
        floats = 6 * n + 6 + 36 * n + 36 + 36 * n
    return floats < _solver.LOOPED_STAGES_STATE


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args()
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, LOOPED_STAGES_STATE = "
          f"{_solver.LOOPED_STAGES_STATE} floats")
    ts = jnp.linspace(0.0, 10 * PERIOD, 11)
    for i, n in enumerate(PROPAGATE_N):
        leader0, rel0 = formation(n)

        def call(looped, leader0=leader0, rel0=rel0):
            solver = fj.FormationDopri8(second_order=True, looped=looped)
            return fj.propagate(leader0, rel0, ts, rtol=1e-9, atol=1e-10, solver=solver)

        compare("propagate", n, call, args.repeats, i % 2 == 0)
    ts = jnp.linspace(0.0, 3 * PERIOD, 7)
    for i, n in enumerate(STM_N):
        leader0, rel0 = formation(n)

        def call(looped, leader0=leader0, rel0=rel0):
            return fj.stm(leader0, rel0, ts, rtol=1e-9, atol=1e-10,
                          solver=fj.FormationDopri8(looped=looped))

        compare("stm", n, call, max(3, args.repeats // 3), i % 2 == 0)


if __name__ == "__main__":
    main()
