"""What diffrax's integration loop costs beside the fused formation step.

Compared, in one process and on the same inputs: one chunk of followers (N = 2,000 by
default, LEO, 10 orbits, outputs once per orbit, rtol 1e-8, one device) solved

- by `diffrax.diffeqsolve` with `FormationDopri8`, the step controller and
  `SaveAt(ts=...)` as `propagate` builds them (the library's `_solve_block`);
- by a bare `lax.while_loop` calling the same `FormationDopri8.step` and the same
  controller's `adapt_step_size`, writing each output when a step ends on it.

Both take the same steps (printed); the ratio is diffrax's loop over the bare loop.

    python benchmarks/bench_solver_loop.py [--n 2000] [--repeats 5]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import _baselines as bl  # noqa: E402
import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402
from formation_jax import _propagate, _solver  # noqa: E402
from formation_jax._dynamics import FormationState  # noqa: E402

RTOL, ATOL = 1e-8, 1e-9


def diffrax_loop(leader0, rel0, ts, body):
    rel = _solver.split(rel0)
    out = _propagate._solve_block(
        leader0, rel, ts, body, RTOL, ATOL, _solver.FormationDopri8(), 100_000,
        diffrax.RecursiveCheckpointAdjoint(), False, diffrax.NoProgressMeter(), None, True,
        None,
    )
    return out[2], out[3]


def bare_loop(leader0, rel0, ts, body):
    rel = _solver.split(rel0)
    sep0 = jnp.sqrt(rel[0] ** 2 + rel[1] ** 2 + rel[2] ** 2)
    norm = _solver._FormationNorm(
        _solver.leader_error_scale(leader0, RTOL), _solver._position_scale(sep0, RTOL, ATOL),
        RTOL, ATOL, fj.leader_mean_motion(leader0, body), sep0,
    )
    controller = _solver.step_controller(norm, ts, True).wrap(1)
    term = diffrax.ODETerm(_solver.split_formation_field)
    solver = _solver.FormationDopri8()
    y0 = FormationState(leader0, rel)
    order = solver.error_order(term)
    t1, cstate = controller.init(term, ts[0], ts[-1], y0, None, body, solver.func, order)
    f0 = solver.init(term, ts[0], t1, y0, body)
    outputs = jax.tree.map(lambda x: jnp.zeros((ts.shape[0], *x.shape), x.dtype), y0)
    outputs = jax.tree.map(lambda o, x: o.at[0].set(x), outputs, y0)
    state = (ts[0], t1, y0, f0, cstate, jnp.asarray(1), outputs, jnp.asarray(False),
             jnp.asarray(0))

    def cond(state):
        return state[0] < ts[-1]

    def body_fn(state):
        t0, t1, y, f, cstate, idx, outputs, jump, steps = state
        y1, err, _, f1, _ = solver.step(term, t0, t1, y, body, f, jump)
        keep, nt0, nt1, jump, cstate, _ = controller.adapt_step_size(
            t0, t1, y, y1, body, err, order, cstate)
        y = jax.tree.map(lambda a, b: jnp.where(keep, a, b), y1, y)
        f = jax.tree.map(lambda a, b: jnp.where(keep, a, b), f1, f)
        hit = keep & (t1 == ts[jnp.minimum(idx, ts.shape[0] - 1)])
        outputs = jax.tree.map(
            lambda o, x: jnp.where(hit, o.at[idx].set(x), o), outputs, y)
        return (nt0, nt1, y, f, cstate, idx + hit, outputs, jump, steps + keep)

    state = jax.lax.while_loop(cond, body_fn, state)
    return state[6].relative, state[8]


def timed(fn, repeats):
    jax.block_until_ready(fn())
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        walls.append(time.perf_counter() - start)
    return float(np.median(walls))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    form = bl.leo_formation(args.n)
    leader0 = fj.leader_from_eci(form.r_l, form.v_l)
    rel0 = fj.relative_from_eci(form.r_l, form.v_l, form.r_f, form.v_f)
    ts = jnp.asarray(form.ts)
    body = fj.EARTH
    a = jax.jit(diffrax_loop)
    b = jax.jit(bare_loop)
    rel_a, steps_a = a(leader0, rel0, ts, body)
    rel_b, steps_b = b(leader0, rel0, ts, body)
    diff = max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(rel_a, rel_b, strict=True))
    t_a = timed(lambda: a(leader0, rel0, ts, body), args.repeats)
    t_b = timed(lambda: b(leader0, rel0, ts, body), args.repeats)
    print(f"N = {args.n}, 10 orbits, rtol {RTOL:g}: steps diffrax {int(steps_a)}, bare "
          f"{int(steps_b)}; largest state difference {diff:.2e} km")
    print(f"diffrax loop {t_a * 1e3:8.1f} ms   bare loop {t_b * 1e3:8.1f} ms   "
          f"ratio {t_a / t_b:.2f}")


if __name__ == "__main__":
    main()
