"""The formation solver: Dopri8 written out as one fused step for a leader and N followers.

Why not `diffrax.Dopri8` on the formation state: its generic Runge-Kutta step keeps the
stage derivatives in one stacked buffer and forms every stage from it, and XLA:CPU then
fuses the follower field into the consumers of its result. Written out here, each stage
is one linear combination followed by one field evaluation, and the field is kept in
kernels of its own by evaluating it inside a `lax.cond` on a predicate XLA cannot fold
(`optimization_barrier` does not survive XLA:CPU's fusion passes). The followers are six
separate `(N,)` arrays (x, y, z, x', y', z'): every kernel is then elementwise over
contiguous arrays and vectorizes; with the stacked `(6, N)` layout XLA:CPU emitted
scalar loops. Same tableau, error estimate and controller as `diffrax.Dopri8`, so step
counts and accuracy are those of the generic solver.

The follower axis is cut into chunks of about `CHUNK` followers solved one after another
(`lax.map`), each with its own step sizes: a chunk's stage buffers stay in the core's
cache. Over several devices the chunks are split between them with `jax.shard_map`, an
independent solve per device.
"""

import math
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from ._dynamics import (
    FormationState,
    disturbed_follower_derivative,
    disturbed_leader_terms,
    follower_derivative,
    leader_derivative,
    leader_terms,
)

# Followers per chunk. A chunk's working set is ~14 stage derivatives and a few states
# of 6 doubles per follower, ~1 MiB at 2048: inside a 2 MiB L2. Measured at N = 10,000
# (LEO, rtol 1e-8): 1000 and 2000 equally fast, 2500 and above 2x slower.
CHUNK = 2048


def split(relative):
    """`(N, 6)` relative states as the solver's six `(N,)` arrays."""
    return tuple(relative[..., k] for k in range(6))


def unsplit(parts, axis=-1):
    """The solver's six arrays back into one array with the state on `axis`."""
    return jnp.stack(parts, axis=axis)


def split_formation_field(t, y: FormationState, args) -> FormationState:
    """`formation_field` with `y.relative` as six `(N,)` arrays; `args` is the `Body`."""
    del t
    body = args
    terms = leader_terms(y.leader, body)

    # The kernel is written for one follower's (6,) state; batched over the six arrays,
    # each component is one batched scalar.
    def one(*rel):
        d = follower_derivative(jnp.stack(rel), terms, body)
        return tuple(d[k] for k in range(6))

    return FormationState(leader_derivative(y.leader, body), jax.vmap(one)(*y.relative))


def split_disturbed_formation_field(t, y: FormationState, args) -> FormationState:
    """`disturbed_formation_field` with `y.relative` as six `(N,)` arrays;
    `args = (body, disturbance)`."""
    body, dist = args
    terms, kin = disturbed_leader_terms(t, y.leader, body, dist.leader)

    def one(x, yy, z, dx, dy, dz, model):
        d = disturbed_follower_derivative(
            t, jnp.stack([x, yy, z, dx, dy, dz]), terms, kin, body, model
        )
        return tuple(d[k] for k in range(6))

    axes = (0,) * 6 + (dist.follower_axes(),)
    rel = eqx.filter_vmap(one, in_axes=axes)(*y.relative, dist.followers)
    return FormationState(kin.derivative, rel)


def _combine(y0, dt, coeffs, ks):
    """y0 + dt * sum_j coeffs[j] ks[j], leaf by leaf, skipping the zero coefficients."""
    used = [(float(c), k) for c, k in zip(coeffs, ks) if c != 0]

    def leaf(y, *k):
        acc = used[0][0] * k[0]
        for (c, _), kj in zip(used[1:], k[1:]):
            acc = acc + c * kj
        return y + dt * acc

    return jax.tree.map(leaf, y0, *(k for _, k in used))


class FormationDopri8(diffrax.AbstractAdaptiveSolver):
    """Dormand-Prince 8(7) (the tableau of `diffrax.Dopri8`) with every stage written
    out and the vector field kept in kernels of its own; for the formation solve.

    `dense=True` keeps all stages for Dopri8's 7th-order dense output (outputs between
    step ends); otherwise outputs are taken at step ends (`step_to_outputs`), and the
    interpolant is linear.
    """

    dense: bool = eqx.field(static=True, default=False)
    term_structure: ClassVar = diffrax.AbstractTerm

    @property
    def interpolation_cls(self):
        if self.dense:
            return diffrax.Dopri8.interpolation_cls
        return diffrax.LocalLinearInterpolation

    def order(self, terms):
        del terms
        return 8

    def init(self, terms, t0, t1, y0, args):
        del t1
        return terms.vf(t0, y0, args)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tableau = diffrax.Dopri8.tableau
        f0 = jax.lax.cond(
            made_jump, lambda: terms.vf(t0, y0, args), lambda: solver_state
        )
        dt = t1 - t0

        def field(t, y):
            # The predicate is always true for a finite step; XLA cannot prove it, so
            # the field stays a computation of its own (see the module docstring).
            return jax.lax.cond(
                jnp.isfinite(t),
                lambda: terms.vf(t, y, args),
                lambda: jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), y),
            )

        ks = [f0]
        for a, c in zip(tableau.a_lower, tableau.c):
            y_stage = _combine(y0, dt, a, ks)
            ks.append(field(t0 + float(c) * dt, y_stage))
        # First same as last: the last stage is taken at t1 on the solution itself.
        y1 = y_stage
        y_error = jax.tree.map(
            lambda *k: dt * sum(float(b) * kj for b, kj in zip(tableau.b_error, k) if b != 0),
            *ks,
        )
        if self.dense:
            dense_info = dict(y0=y0, y1=y1, k=jax.tree.map(lambda *k: jnp.stack(k), *ks))
        else:
            dense_info = dict(y0=y0, y1=y1)
        return y1, y_error, dense_info, ks[-1], diffrax.RESULTS.successful


def chunk_layout(n: int, chunk: int = CHUNK, parts: int = 1) -> tuple[int, int]:
    """(chunks per part, followers per chunk) for n followers split over `parts` devices:
    balanced chunks of at most `chunk`, so padding is under one follower per chunk."""
    per_part = math.ceil(n / parts)
    k = max(1, math.ceil(per_part / chunk))
    return k, math.ceil(per_part / k)


def _pad(rel, total):
    """Pad the (N,) arrays to `total` with copies of the last follower: a copy has the
    same dynamics and so does not change its chunk's step sizes."""
    n = rel[0].shape[0]
    if total == n:
        return rel
    return tuple(jnp.concatenate([r, jnp.broadcast_to(r[-1:], (total - n,))]) for r in rel)


def _worst_result(results):
    # diffrax.RESULTS items are pytrees over an integer code; 0 is success. Keep the
    # first failure of any chunk.
    codes = jax.tree.leaves(results)[0]
    idx = jnp.argmax(codes != 0)
    return jax.tree.map(lambda c: c[idx], results)


def solve_chunked(solve_block, leader0, blocks, n_chunks):
    """Run `solve_block(leader0, block)` over the `n_chunks` leading entries of `blocks`
    (a pytree whose leaves are batched over chunks) one after another. `solve_block`
    returns (ts, leader (T, 6), relative six (T, chunk), steps, result, t_f (chunk,),
    t_l); the chunks' results are joined along the follower axis."""
    if n_chunks == 1:
        return solve_block(leader0, jax.tree.map(lambda x: x[0], blocks))
    ts, leader, relative, steps, result, t_f, t_l = jax.lax.map(
        lambda b: solve_block(leader0, b), blocks
    )
    # Every chunk integrates the leader with its own steps; they agree to the tolerance.
    relative = tuple(jnp.moveaxis(r, 0, 1).reshape(r.shape[1], -1) for r in relative)
    return (ts[0], leader[0], relative, jnp.max(steps), _worst_result(result),
            t_f.reshape(-1), jnp.min(t_l))
