"""Sensitivities of a propagated formation.

First- and second-order state-transition matrices and tensors by forward-mode AD through
the solver, derivatives with respect to the `Body` constants, and reverse-mode gradients
of scalar costs with checkpointing so that memory stays bounded as the horizon grows.

Followers are independent given the leader, so d rel_j(t) / d rel_i(0) = 0 for i != j.
A single tangent that moves *every* follower by the same offset therefore gives, for each
follower j, its own column d rel_j(t) / d rel_j(0) e_k: six tangents give all N
matrices, instead of the 6N of a full Jacobian.
"""

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._frames import check_leader
from ._propagate import (
    DEFAULT_ATOL,
    DEFAULT_MAX_STEPS,
    DEFAULT_RTOL,
    Trajectory,
    check_relative,
    check_times,
    propagate,
    reverse_checkpoints,
)
from ._validate import require


class StateTransition(eqx.Module):
    """First-order state-transition matrices of a formation about its nominal motion.

    **Fields** (`N` followers; the `N` axis is absent for a single follower given as `(6,)`):

    - `ts`: output times, s, `(T,)`.
    - `leader`: nominal leader states, `(T, 6)`.
    - `relative`: nominal LVLH relative states, `(T, N, 6)`.
    - `rel_rel`: d rel_j(t) / d rel_j(ts[0]), `(T, N, 6, 6)`; row = output component,
      column = initial component, in the units of the states (km, km/s).
    - `rel_leader`: d rel_j(t) / d leader(ts[0]), `(T, N, 6, 6)`, or `None` when not
      requested. Columns are (r, vx, h, raan, inc, theta) of the initial leader.
    - `leader_leader`: d leader(t) / d leader(ts[0]), `(T, 6, 6)`, or `None`.
    """

    ts: Float[Array, " T"]
    leader: Float[Array, "T 6"]
    relative: Float[Array, "T *N 6"]
    rel_rel: Float[Array, "T *N 6 6"]
    rel_leader: Float[Array, "T *N 6 6"] | None
    leader_leader: Float[Array, "T 6 6"] | None


class StateTransitionTensors(eqx.Module):
    """First- and second-order sensitivities of each follower's relative state to an
    initial deviation `z` of dimension `m`.

    `z` is the follower's own initial relative state (`wrt="rel"`, m = 6), the initial
    leader state (`wrt="leader"`, m = 6), or both stacked as (leader, rel) (`wrt="both"`,
    m = 12). A deviation `dz` moves follower j to

        rel_j(t) ~ relative_j(t) + first_j(t) dz + 1/2 second_j(t)[dz, dz].

    **Fields:** `ts` `(T,)`, `leader` `(T, 6)`, `relative` `(T, N, 6)` (nominal),
    `first` `(T, N, 6, m)`, `second` `(T, N, 6, m, m)` (symmetric in its last two axes),
    and `wrt`. The `N` axis is absent for a single follower given as `(6,)`.
    """

    ts: Float[Array, " T"]
    leader: Float[Array, "T 6"]
    relative: Float[Array, "T *N 6"]
    first: Float[Array, "T *N 6 m"]
    second: Float[Array, "T *N 6 m m"]
    wrt: str = eqx.field(static=True)


def _prepare(leader0, rel0, ts, body):
    """Concrete validation (so errors quote numbers) and a common float dtype."""
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    leader0 = check_leader(leader0, body, "leader0")
    rel0 = check_relative(jnp.asarray(rel0), leader0, body)
    ts = check_times(ts)
    single = rel0.ndim == 1
    rel = rel0[None] if single else rel0
    dtype = jnp.result_type(leader0, rel, ts, float)
    body = jax.tree.map(lambda x: jnp.asarray(x, dtype), body)
    return leader0.astype(dtype), rel.astype(dtype), ts.astype(dtype), body, single


def _solver_options(rtol, atol, solver, max_steps, dt0):
    return dict(rtol=float(rtol), atol=float(atol), solver=solver, max_steps=max_steps, dt0=dt0)


def _forward(leader0, rel0, ts, body, options):
    traj = propagate(leader0, rel0, ts, body=body, adjoint="forward", **options)
    return traj.leader, traj.relative


@eqx.filter_jit
def _stm(leader0, rel0, ts, body, options, wrt_leader):
    def f(z):
        d_leader = z[:6] if wrt_leader else 0.0
        # One offset for every follower: see the module docstring.
        out = _forward(leader0 + d_leader, rel0 + z[-6:], ts, body, options)
        return out, out

    m = 12 if wrt_leader else 6
    (jac_leader, jac_rel), (leader, rel) = jax.jacfwd(f, has_aux=True)(
        jnp.zeros(m, leader0.dtype)
    )
    if wrt_leader:
        return leader, rel, jac_rel[..., 6:], jac_rel[..., :6], jac_leader[..., :6]
    return leader, rel, jac_rel, None, None


def stm(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    body: Body = EARTH,
    wrt_leader: bool = True,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    solver: diffrax.AbstractSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    dt0: float | None = None,
    disturbance=None,
) -> StateTransition:
    """State-transition matrices of the nonlinear J2 formation, for every follower at once.

    Forward-mode AD through the solver (`propagate(..., adjoint="forward")`): the
    matrices are the exact derivatives of the discrete solution, so they agree with
    reverse mode to rounding and with finite differences to the solver's tolerance.
    One solve carries 6 tangents (12 with `wrt_leader`), whatever the number of
    followers.

    **Arguments:** as `propagate`: `leader0` `(6,)`, `rel0` `(N, 6)` or `(6,)`, `ts`
    `(T,)` s, `body`, `disturbance`, and the solver options. `wrt_leader=False` skips
    the derivatives with respect to the leader (half the cost).

    **Returns:** a `StateTransition` with `rel_rel` `(T, N, 6, 6)`, `rel_leader`
    `(T, N, 6, 6)` and `leader_leader` `(T, 6, 6)`.
    """
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    options = _solver_options(rtol, atol, solver, max_steps, dt0)
    if disturbance is not None:
        from ._disturbance import check_disturbance

        span = (float(ts[0]), float(ts[-1]))
        options["disturbance"] = check_disturbance(disturbance, rel.shape[0], span)
    leader, relative, rr, rl, ll = _stm(leader0, rel, ts, body, options, bool(wrt_leader))
    if single:
        relative, rr = relative[:, 0], rr[:, 0]
        rl = None if rl is None else rl[:, 0]
    return StateTransition(ts, leader, relative, rr, rl, ll)


@eqx.filter_jit
def _stt(leader0, rel0, ts, body, options, wrt):
    m = 12 if wrt == "both" else 6

    def rel_of(z):
        d_leader = z[:6] if wrt in ("leader", "both") else 0.0
        d_rel = z[-6:] if wrt in ("rel", "both") else 0.0
        _, rel = _forward(leader0 + d_leader, rel0 + d_rel, ts, body, options)
        return rel, rel

    def first(z):
        jac, rel = jax.jacfwd(rel_of, has_aux=True)(z)
        return jac, (jac, rel)

    second, (jac, rel) = jax.jacfwd(first, has_aux=True)(jnp.zeros(m, leader0.dtype))
    # The leader is not differentiated here; propagate it once for the nominal output.
    leader, _ = _forward(leader0, rel0, ts, body, options)
    return leader, rel, jac, second


def state_transition_tensors(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    wrt: str = "rel",
    body: Body = EARTH,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    solver: diffrax.AbstractSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    dt0: float | None = None,
) -> StateTransitionTensors:
    """First- and second-order state-transition tensors d rel(t)/dz and d^2 rel(t)/dz^2.

    `z` is the follower's initial relative state (`wrt="rel"`), the initial leader state
    (`"leader"`) or both, stacked (leader, rel) (`"both"`). Computed by nested
    forward-mode AD (`jacfwd` of `jacfwd`) through the solver: about (m + 1)^2 tangent
    propagations for m = 6 or 12, shared by all followers.

    **Returns:** `StateTransitionTensors` with `first` `(T, N, 6, m)` and `second`
    `(T, N, 6, m, m)`; see there for the expansion they define.
    """
    if wrt not in ("rel", "leader", "both"):
        raise ValueError(f"wrt must be 'rel', 'leader' or 'both', got {wrt!r}")
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    options = _solver_options(rtol, atol, solver, max_steps, dt0)
    leader, relative, first, second = _stt(leader0, rel, ts, body, options, wrt)
    if single:
        relative, first, second = relative[:, 0], first[:, 0], second[:, 0]
    return StateTransitionTensors(ts, leader, relative, first, second, wrt)


@eqx.filter_jit
def _body_jac(leader0, rel0, ts, body, options):
    def f(b):
        return _forward(leader0, rel0, ts, b, options)

    return jax.jacfwd(f)(body)


def body_sensitivity(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    body: Body = EARTH,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    solver: diffrax.AbstractSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    dt0: float | None = None,
) -> tuple[Body, Body]:
    """Derivatives of the trajectory with respect to every field of `body`.

    Forward mode through the solver, one tangent per `Body` field (mu, radius, j2).

    **Returns:** `(d_leader, d_rel)`, each a `Body` whose fields hold the derivative of
    the leader states `(T, 6)` and of the relative states `(T, N, 6)` (or `(T, 6)` for a
    single follower) with respect to that field: e.g. `d_rel.j2` is d rel(t) / d J2 in
    km and km/s per unit J2, `d_rel.mu` per km^3/s^2.
    """
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    options = _solver_options(rtol, atol, solver, max_steps, dt0)
    d_leader, d_rel = _body_jac(leader0, rel, ts, body, options)
    if single:
        d_rel = jax.tree.map(lambda x: x[:, 0], d_rel)
    return d_leader, d_rel


@eqx.filter_jit
def _value_and_grad(cost, leader0, rel0, ts, body, options, adjoint, single):
    def f(leader0, rel0, body):
        traj = propagate(leader0, rel0[0] if single else rel0, ts, body=body,
                         adjoint=adjoint, **options)
        return cost(traj)

    value, grads = jax.value_and_grad(f, argnums=(0, 1, 2))(leader0, rel0, body)
    return value, grads


def trajectory_value_and_grad(
    cost: Callable[[Trajectory], ArrayLike],
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    body: Body = EARTH,
    checkpoints: int | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    solver: diffrax.AbstractSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    dt0: float | None = None,
) -> tuple[Array, tuple[Array, Array, Body]]:
    """A scalar cost of a trajectory and its gradient, by reverse-mode AD.

    `cost(trajectory) -> scalar` receives the `Trajectory` of `propagate` and must be a
    JAX-traceable function (the same function object is reused without retracing).

    Memory is bounded by checkpointing (`diffrax.RecursiveCheckpointAdjoint`): the
    backward pass stores `checkpoints` solver states and recomputes the steps between
    them, so memory does not grow with the horizon. `checkpoints=None` stores
    `propagate`'s default count, `16 + T // 3` states or the steps expected for short
    solves (`reverse_checkpoints`): memory within ~3x the forward solve's at any number
    of followers (benchmarks/bench_gradients.py). More states recompute less; diffrax's
    own count, sqrt(2 max_steps) = 1414, stores ~100x the forward's memory.

    **Returns:** `(value, (d_leader0 (6,), d_rel0 (N, 6) or (6,), d_body))`, where
    `d_body` is a `Body` of derivatives with respect to mu, radius and J2.
    """
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    if checkpoints is not None:
        require(checkpoints, checkpoints < 1, "checkpoints must be a positive integer",
                shown=checkpoints)
    options = _solver_options(rtol, atol, solver, max_steps, dt0)
    if checkpoints is None:
        checkpoints = reverse_checkpoints(ts, leader0, rtol, body)
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=int(checkpoints))
    value, (g_leader, g_rel, g_body) = _value_and_grad(
        cost, leader0, rel, ts, body, options, adjoint, single
    )
    if single:
        g_rel = g_rel[0]
    return value, (g_leader, g_rel, g_body)
