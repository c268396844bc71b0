"""Gradients at scale (issue 12, item 4): reverse mode, BacksolveAdjoint and the STM of N
followers, each against the forward solve of the same formation in the same run.

Task: a LEO leader (a = 7000 km, e = 0.01, i = 51.6 deg), N followers within ~5 km
(drift-free along-track velocities), 10 orbits, relative states once per orbit (T = 11),
rtol 1e-8 (the loosest tolerance that holds 1 mm on this task; issue 12), one CPU core
(the process is pinned to one core before JAX starts, unless --all-cores).

Compared against: `propagate(leader0, rel0, ts, rtol=1e-8).relative` (the forward), same
formation, same outputs. Measured, each as a ratio to the forward:

- reverse: `jax.grad` of the sum of squared relative positions over all outputs, with
  respect to (leader0, rel0), at `propagate`'s default adjoint;
- backsolve: the same gradient with `adjoint=diffrax.BacksolveAdjoint()`;
- stm6 / stm12: `stm(..., wrt_leader=False)` / `stm(...)` (with the leader columns);
- time: median wall clock of warm calls (compile excluded);
- memory: XLA's `compiled.memory_analysis()` of the jitted call, temporaries + outputs
  (the device memory the program allocates; arguments excluded, not process RSS).

    python benchmarks/bench_gradients.py            # N = 2000 and 10000 (several minutes)
    python benchmarks/bench_gradients.py --quick    # N = 200, one repeat (a smoke test)
    python benchmarks/bench_gradients.py --n 2000 --only reverse,stm6
    python benchmarks/bench_gradients.py --field-vjp --n 256 2000 10000

`--field-vjp` times the formation field's reverse-mode derivative alone, as the checkpointed
step's backward pass uses it: the library's written-out one (`_solver._split_field_vjp`)
against JAX's vjp of the same field, and the field itself, each as 200 evaluations in one
compiled loop (so that dispatch is not timed), best of 7.

Needs only the core install.
"""

import argparse
import os
import sys

if __name__ == "__main__" and "--all-cores" not in sys.argv and hasattr(os, "sched_setaffinity"):
    # One core, as in the figures; must happen before XLA starts its threads.
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

MU = 398600.4418
A = 7000.0
PERIOD = 2 * np.pi * np.sqrt(A**3 / MU)
RTOL = 1e-8
ATOL = RTOL * 0.1  # km; propagate's default atol/rtol ratio
LEADER0 = jnp.asarray(fj.leader_from_elements(A, 0.01, np.radians(51.6), 0.3, 0.5, 0.2))
ORBITS = 10
TS = jnp.linspace(0.0, ORBITS * PERIOD, ORBITS + 1)
KINDS = ("forward", "reverse", "backsolve", "stm6", "stm12")


def formation(n, seed=0):
    """N followers within ~5 km, along-track velocity -2 n x (no secular drift)."""
    rng = np.random.default_rng(seed)
    mean_motion = 2 * np.pi / PERIOD
    pos = rng.uniform(-5.0, 5.0, (n, 3))
    vel = mean_motion * rng.uniform(-2.0, 2.0, (n, 3))
    vel[:, 1] = -2 * mean_motion * pos[:, 0]
    return jnp.asarray(np.concatenate([pos, vel], axis=1))


def _cost(leader0, rel0, adjoint):
    tr = fj.propagate(leader0, rel0, TS, rtol=RTOL, atol=ATOL, adjoint=adjoint)
    return jnp.sum(tr.relative[..., :3] ** 2) / rel0.shape[0]


def programs():
    """name -> function of (leader0, rel0) returning arrays."""
    return {
        "forward": lambda lead, rel: fj.propagate(lead, rel, TS, rtol=RTOL, atol=ATOL).relative,
        "reverse": jax.grad(lambda lead, rel: _cost(lead, rel, "reverse"), argnums=(0, 1)),
        "backsolve": jax.grad(lambda lead, rel: _cost(lead, rel, diffrax.BacksolveAdjoint()),
                              argnums=(0, 1)),
        "stm6": lambda lead, rel: fj.stm(lead, rel, TS, rtol=RTOL, atol=ATOL,
                                         wrt_leader=False).rel_rel,
        "stm12": lambda lead, rel: (lambda s: (s.rel_rel, s.rel_leader, s.leader_leader))(
            fj.stm(lead, rel, TS, rtol=RTOL, atol=ATOL)),
    }


def wall_time(f, args, repeats):
    jax.block_until_ready(f(*args))  # compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def memory(f, args):
    """XLA's temporaries + outputs of the jitted program, bytes."""
    m = jax.jit(f).lower(*args).compile().memory_analysis()
    if m is None:
        return float("nan")
    return float(m.temp_size_in_bytes + m.output_size_in_bytes)


def run(n, kinds, repeats):
    rel0 = formation(n)
    args = (LEADER0, rel0)
    steps = int(fj.propagate(LEADER0, rel0, TS, rtol=RTOL, atol=ATOL).num_steps)
    progs = programs()
    print(f"N = {n}, {ORBITS} orbits, T = {TS.shape[0]}, rtol {RTOL:g}, {steps} steps, "
          f"{repeats} repeats", flush=True)
    base_t = base_m = None
    for kind in ("forward", *[k for k in kinds if k != "forward"]):
        # Eager call (propagate jits inside, as a user calls it) for the time; jit of the
        # same function for XLA's memory analysis.
        f = progs[kind] if kind == "forward" else jax.jit(progs[kind])
        t = wall_time(f, args, repeats)
        m = memory(progs[kind], args)
        if kind == "forward":
            base_t, base_m = t, m
        print(f"  {kind:<10} {t * 1e3:9.1f} ms  {t / base_t:6.2f}x time   "
              f"{m / 2**20:9.2f} MiB  {m / base_m:6.2f}x memory", flush=True)


def field_vjp(n, evaluations=200):
    """Microseconds per evaluation: (field, JAX's vjp of it, the written-out vjp)."""
    import equinox as eqx

    from formation_jax import _solver
    from formation_jax._dynamics import FormationState

    rel = formation(n)
    y = FormationState(LEADER0, _solver.split(rel))
    rng = np.random.default_rng(1)
    cot = FormationState(jnp.ones(6), tuple(jnp.asarray(rng.normal(size=n)) for _ in range(6)))
    terms = diffrax.ODETerm(_solver.split_formation_field)
    diff, static = eqx.partition((terms, fj.EARTH), eqx.is_inexact_array)

    def field(y, diff):
        terms, body = eqx.combine(diff, static)
        return terms.vf(0.0, y, body)

    def jax_vjp(y, cot):
        return jax.vjp(field, y, diff)[1](cot)[0]

    def written_out(y, cot):
        return _solver._split_field_vjp(y, diff, static, cot)[0]

    def looped(step):
        # Each evaluation feeds the next, so XLA cannot hoist it out of the loop.
        def body(i, carry):
            return jax.tree.map(lambda a, b: a + 1e-9 * b, carry, step(carry))
        return jax.jit(lambda x: jax.lax.fori_loop(0, evaluations, body, x))

    programs = {
        "field": (looped(lambda y: field(y, diff)), y),
        "JAX vjp": (looped(lambda c: jax_vjp(y, c)), cot),
        "written out": (looped(lambda c: written_out(y, c)), cot),
    }
    out = {}
    for name, (f, x) in programs.items():
        jax.block_until_ready(f(x))
        times = []
        for _ in range(7):
            t = time.perf_counter()
            jax.block_until_ready(f(x))
            times.append((time.perf_counter() - t) / evaluations)
        out[name] = min(times) * 1e6
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="N = 200, one repeat")
    p.add_argument("--n", type=int, nargs="*", help="numbers of followers")
    p.add_argument("--only", default=",".join(KINDS), help="comma-separated subset of "
                   + ", ".join(KINDS))
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--all-cores", action="store_true", help="do not pin to one core")
    p.add_argument("--field-vjp", action="store_true",
                   help="time the field's derivative alone (see the module docstring)")
    args = p.parse_args()
    kinds = [k for k in args.only.split(",") if k]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        p.error(f"--only: unknown {bad}; choose from {KINDS}")
    ns = args.n or ([200] if args.quick else [2000, 10000])
    repeats = args.repeats or (1 if args.quick else 3)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"jax {jax.__version__}, diffrax {diffrax.__version__}, devices {jax.devices()}, "
          f"{cores} core(s)")
    for n in ns:
        if args.field_vjp:
            t = field_vjp(n)
            print(f"N = {n}: field {t['field']:.1f} us, JAX vjp {t['JAX vjp']:.1f} us "
                  f"({t['JAX vjp'] / t['field']:.2f}x the field), written out "
                  f"{t['written out']:.1f} us ({t['written out'] / t['field']:.2f}x the field, "
                  f"{t['JAX vjp'] / t['written out']:.2f}x faster than JAX's)", flush=True)
            continue
        run(n, kinds, repeats)


if __name__ == "__main__":
    main()
