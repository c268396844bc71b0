"""Sensitivities of a propagated formation.

First- and second-order state-transition matrices and tensors by forward-mode AD through
the solver, derivatives with respect to the `Body` constants, and reverse-mode gradients
of scalar costs with checkpointing so that memory stays bounded as the horizon grows.

Followers are independent given the leader, so d rel_j(t) / d rel_i(0) = 0 for i != j.
A single tangent that moves *every* follower by the same offset therefore gives, for each
follower j, its own column d rel_j(t) / d rel_j(0) e_k: six tangents give all N
matrices, instead of the 6N of a full Jacobian.

`stm` integrates those tangents as variational equations alongside the formation, in
one solve whose steps are controlled on the formation alone (see `_variational_field`).
"""

import functools
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._diffeqsolve import diffeqsolve
from ._disturbance import check_disturbance
from ._dynamics import (
    FormationState,
    coriolis_acceleration,
    disturbed_formation_field,
    formation_field,
    leader_terms,
    position_jacobian,
)
from ._elements import leader_mean_motion
from ._frames import check_leader
from ._propagate import (
    Trajectory,
    _raise_if_below_surface,
    check_relative,
    propagate,
    surface_times,
)
from ._solver import (
    UNSET,
    FormationDopri8,
    SolverOptions,
    _FormationNorm,
    _position_scale,
    leader_error_scale,
    reverse_checkpoints,
    solver_options,
    step_controller,
)
from ._validate import check_times, floor_tolerances, require, warn_if_low_precision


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


def _propagate_kwargs(options, rtol, atol, solver, max_steps, dt0):
    """`propagate`'s keywords for the solves of a sensitivity: one `SolverOptions`."""
    options = solver_options(options, rtol=rtol, atol=atol, solver=solver,
                             max_steps=max_steps, dt0=dt0)
    return dict(options=options.fixed_tolerances())


def _forward(leader0, rel0, ts, body, options):
    # Forward mode whatever options.adjoint says: the keyword replaces the field.
    traj = propagate(leader0, rel0, ts, body=body, adjoint="forward", **options)
    return traj.leader, traj.relative


def _variational_field(field, undisturbed=False):
    """Vector field of (formation, follower columns, leader columns).

    The follower columns `(6, 6, N)` (column, component, follower) are tangents of the
    followers' states alone: the leader does not depend on them, so they move through
    the followers' equations with the leader held fixed. The leader columns, a
    `FormationState` of `(6, 6)` and `(6, 6, N)`, move the leader and, through it, every
    follower. Both obey the linearized equations, evaluated here with `jax.jvp` of the
    formation's own field. With `undisturbed` (`field` is `formation_field`) the follower
    columns' rate is written out instead (`_follower_columns_rate`): there the
    velocities enter the accelerations only through the frame's Coriolis term, and the
    positions through a 3 x 3 Jacobian per follower of closed form.

    Why not forward-mode AD through the solver (`jax.jacfwd` of `propagate`): the same
    columns cost 25x the forward solve at N = 2,000 against ~13x for this field then
    (~6x now), measured (benchmarks/bench_gradients.py); a single tangent alone cost
    10x, because XLA:CPU fuses the primal stages into each tangent kernel and recomputes
    them there, while this field is one primal evaluation per stage like the forward's.
    Since an explicit Runge-Kutta step of the variational system is the derivative of
    the same step of the formation, and the steps are the forward's (controlled on the
    formation alone, step sizes not differentiated, as in diffrax), the matrices are
    still the exact derivatives of the discrete solution, to rounding.
    """

    def vector_field(t, y, args):
        state, rel_cols, lead_cols = y

        def f(s):
            return field(t, s, args)

        def f_rel(rel):
            return f(FormationState(state.leader, rel)).relative

        if undisturbed:
            d_rel = _follower_columns_rate(state.relative, rel_cols,
                                           leader_terms(state.leader, args), args)
        else:
            d_rel = jax.vmap(lambda v: jax.jvp(f_rel, (state.relative,), (v,))[1])(rel_cols)
        d_lead = None
        if lead_cols is not None:
            d_lead = jax.vmap(lambda v: jax.jvp(f, (state,), (v,))[1])(lead_cols)
        return f(state), d_rel, d_lead

    return vector_field


def _follower_columns_rate(rel, cols, terms, body):
    """d/dt of the follower columns `cols` (6, 6, N) (column, component, follower) of
    the undisturbed followers `rel` (6, N), whose velocities enter the accelerations only
    through the Coriolis term -2 w x v of the LVLH frame, whose rate w = (w_x, 0, w_z)
    is the leader's (`terms`).

    The columns' rate is J cols with J = [[0, I], [G, C]]: the position rows are the
    columns' velocity rows; G (3 x 3 per follower, d acceleration / d position) is
    written out (`position_jacobian`), where it took three jvps of the field; and
    C = -2 [w]x is the same for every follower."""
    g = position_jacobian(rel[0], rel[1], rel[2], terms, body)  # [accel m][axis k], (N,)
    pos, (dx, dy, dz) = cols[:, :3], (cols[:, 3 + k] for k in range(3))
    coriolis = coriolis_acceleration(terms, dx, dy, dz)
    # Written as elementwise sums: einsum's batched dot over N ran 2x slower on CPU.
    d_vel = jnp.stack([
        sum(g[m][k] * pos[:, k] for k in range(3)) + coriolis[m] for m in range(3)
    ], axis=1)
    return jnp.concatenate([cols[:, 3:], d_vel], axis=1)


# Followers per solve of `_stm`: each chunk of followers (with the leader) is solved on
# its own, one after another, so the solve's stage buffers (13 stages of 7 or 13 copies
# of the state) stay in cache. 2,000 followers in one solve cost 15x the forward; in
# chunks (one core, one process, medians of 7, 2026-12-24): 64: 10.3x, 128: 9.0x,
# 256: 7.9-8.0x, 512: 7.9-8.3x, 1,024: 8.2x, 2,048: 9.0x; at 10,000 followers (medians
# of 3) 128: 10.3x, 256: 8.8x, 512: 9.3x. With the leader's columns (13 copies of the
# state) the chunks are a quarter of this, 64 followers, the fastest of 32/64/128 on
# 2026-12-15. (These were measured with G from three jvps, before `position_jacobian`.)
# A chunk's steps are controlled on its own followers, so each still meets the tolerance.
_STM_CHUNK = 256


@eqx.filter_jit
def _stm(leader0, rel0, ts, body, options, wrt_leader):
    n, size = rel0.shape[0], max(1, _STM_CHUNK // 4) if wrt_leader else _STM_CHUNK
    if n <= size or options.get("disturbance") is not None:
        # (Per-follower disturbance parameters would need chunking alongside.)
        return _stm_solve(leader0, rel0, ts, body, options, wrt_leader)
    chunks = -(-n // size)
    # Padded with copies of the last follower, which leave the others' steps unchanged
    # (a chunk's steps follow its worst follower).
    pad = jnp.broadcast_to(rel0[-1], (chunks * size - n, 6))
    parts = jnp.concatenate([rel0, pad]).reshape(chunks, size, 6)
    out = jax.lax.map(lambda r: _stm_solve(leader0, r, ts, body, options, wrt_leader), parts)
    leader, relative, rr, rl, ll, (t_f, t_l), num_steps, result = out

    def followers(x):  # (chunks, T, chunk, ...) -> (T, n, ...)
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape(x.shape[0], -1, *x.shape[3:])[:, :n]

    rl = None if rl is None else followers(rl)
    ll = None if ll is None else ll[0]
    # Every chunk carries the same leader; its steps differ, so take the first's.
    return (leader[0], followers(relative), followers(rr), rl, ll,
            (t_f.reshape(-1)[:n], jnp.min(t_l)), jnp.max(num_steps),
            jax.tree.map(lambda x: x[0], result))


def _stm_solve(leader0, rel0, ts, body, options, wrt_leader):
    """The formation and its state-transition columns in one solve. Followers (6, N)
    inside, as in `propagate`."""
    rtol, atol, disturbance = options["rtol"], options["atol"], options.get("disturbance")
    # The formation solver, as propagate: the matrices are then the derivatives of
    # propagate's own solution.
    solver = options["solver"] or FormationDopri8()
    sep0 = jnp.linalg.norm(rel0[:, :3], axis=-1)
    # The same error control as propagate's, on the formation alone (the norm takes the
    # first entry of a tuple state): the same steps as the forward solve.
    norm = jax.lax.stop_gradient(_FormationNorm(
        leader_error_scale(leader0, rtol), _position_scale(sep0, rtol, atol), rtol, atol,
        leader_mean_motion(leader0, body), sep0,
    ))
    field, args, jumps = functools.partial(formation_field, follower_axis=1), body, None
    if disturbance is not None:
        field = functools.partial(disturbed_formation_field, follower_axis=1)
        args = (body, disturbance)
        jumps = disturbance.jump_times()
        jumps = None if jumps is None else jax.lax.stop_gradient(jumps.astype(ts.dtype))
    controller = step_controller(norm, ts, True, jumps, jax.lax.stop_gradient(body.radius))
    n, dtype = rel0.shape[0], rel0.dtype
    eye = jnp.eye(6, dtype=dtype)
    rel_cols = jnp.broadcast_to(eye[:, :, None], (6, 6, n))
    lead_cols = FormationState(eye, jnp.zeros((6, 6, n), dtype)) if wrt_leader else None
    sol = diffeqsolve(
        diffrax.ODETerm(_variational_field(field, undisturbed=disturbance is None)),
        solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=options["dt0"],
        y0=(FormationState(leader0, rel0.T), rel_cols, lead_cols),
        args=args,
        saveat=diffrax.SaveAt(ts=ts, controller_state=True),
        stepsize_controller=controller,
        max_steps=options["max_steps"],
    )
    state, rel_cols, lead_cols = sol.ys
    relative = jnp.swapaxes(state.relative, -1, -2)
    # (T, column, component, N) -> (T, N, component, column)
    rel_rel = jnp.transpose(rel_cols, (0, 3, 2, 1))
    t_f, t_l = surface_times(sol.ts, state.leader, relative, body.radius)
    cstate = sol.controller_state
    _, t_f_step, t_l_step = getattr(cstate, "inner_state", cstate)
    surface = jnp.minimum(t_f, t_f_step), jnp.minimum(t_l, t_l_step)
    rel_leader = leader_leader = None
    if wrt_leader:
        rel_leader = jnp.transpose(lead_cols.relative, (0, 3, 2, 1))
        leader_leader = jnp.swapaxes(lead_cols.leader, -1, -2)
    return (state.leader, relative, rel_rel, rel_leader, leader_leader, surface,
            sol.stats["num_accepted_steps"], sol.result)


def stm(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    body: Body = EARTH,
    wrt_leader: bool = True,
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
    disturbance=None,
) -> StateTransition:
    """State-transition matrices of the nonlinear J2 formation, for every follower at once.

    The variational equations are integrated with the formation, in one solve taking
    the forward's steps (`propagate`'s error control, on the formation alone): the
    matrices are the exact derivatives of the discrete solution, so they agree with
    reverse mode to rounding and with finite differences to the solver's tolerance.
    One solve carries 6 tangent columns (12 with `wrt_leader`), whatever the number of
    followers. Followers are solved in chunks of 256 (64 with `wrt_leader`), one after
    another, each with its own steps (controlled on its followers), which keeps the
    solve in cache: ~6x the forward solve's time at N = 2,000 and ~6.6x at 10,000
    without the leader's columns, ~25x with them (benchmarks/bench_gradients.py, one
    core). `leader` is the first chunk's.

    **Arguments:** as `propagate`: `leader0` `(6,)`, `rel0` `(N, 6)` or `(6,)`, `ts`
    `(T,)` s, `body`, `disturbance`, and the solver options. `wrt_leader=False` skips
    the derivatives with respect to the leader (half the cost).

    **Solver options:** `options`, a `SolverOptions` (default `SolverOptions()`); each
    of the keywords `rtol`, `atol`, `solver`, `max_steps`, `dt0` that is given replaces
    that field of `options`. The solves run in forward mode whatever
    `options.adjoint` says.

    **Returns:** a `StateTransition` with `rel_rel` `(T, N, 6, 6)`, `rel_leader`
    `(T, N, 6, 6)` and `leader_leader` `(T, 6, 6)`.
    """
    opts = solver_options(options, rtol=rtol, atol=atol, solver=solver,
                          max_steps=max_steps, dt0=dt0).fixed_tolerances()
    warn_if_low_precision(jnp.asarray(leader0), "leader0")
    warn_if_low_precision(jnp.asarray(rel0), "rel0")
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    rtol_, atol_ = floor_tolerances(leader0.dtype, opts.rtol, opts.atol)
    kwargs = dict(rtol=float(rtol_), atol=float(atol_), solver=opts.solver,
                  max_steps=opts.max_steps, dt0=opts.dt0)
    if disturbance is not None:
        traced = isinstance(ts, jax.core.Tracer)
        span = None if traced else (float(ts[0]), float(ts[-1]))
        kwargs["disturbance"] = check_disturbance(disturbance, rel.shape[0], span)
    leader, relative, rr, rl, ll, (t_f, t_l), num_steps, result = _stm(
        leader0, rel, ts, body, kwargs, bool(wrt_leader)
    )
    # Surface crossings raise as in propagate (the solve itself raises on failure).
    _raise_if_below_surface(Trajectory(ts, leader, relative, num_steps, result, t_f, t_l), body)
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
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
) -> StateTransitionTensors:
    """First- and second-order state-transition tensors d rel(t)/dz and d^2 rel(t)/dz^2.

    `z` is the follower's initial relative state (`wrt="rel"`), the initial leader state
    (`"leader"`) or both, stacked (leader, rel) (`"both"`). Computed by nested
    forward-mode AD (`jacfwd` of `jacfwd`) through the solver: about (m + 1)^2 tangent
    propagations for m = 6 or 12, shared by all followers.

    **Returns:** `StateTransitionTensors` with `first` `(T, N, 6, m)` and `second`
    `(T, N, 6, m, m)`; see there for the expansion they define.

    **Solver options:** `options`, a `SolverOptions` (default `SolverOptions()`); each
    of the keywords `rtol`, `atol`, `solver`, `max_steps`, `dt0` that is given replaces
    that field of `options`. The solves run in forward mode whatever
    `options.adjoint` says.
    """
    if wrt not in ("rel", "leader", "both"):
        raise ValueError(f"wrt must be 'rel', 'leader' or 'both', got {wrt!r}")
    kwargs = _propagate_kwargs(options, rtol, atol, solver, max_steps, dt0)
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    leader, relative, first, second = _stt(leader0, rel, ts, body, kwargs, wrt)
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
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
) -> tuple[Body, Body]:
    """Derivatives of the trajectory with respect to every field of `body`.

    Forward mode through the solver, one tangent per `Body` field (mu, radius, j2).

    **Returns:** `(d_leader, d_rel)`, each a `Body` whose fields hold the derivative of
    the leader states `(T, 6)` and of the relative states `(T, N, 6)` (or `(T, 6)` for a
    single follower) with respect to that field: e.g. `d_rel.j2` is d rel(t) / d J2 in
    km and km/s per unit J2, `d_rel.mu` per km^3/s^2.

    **Solver options:** `options`, a `SolverOptions` (default `SolverOptions()`); each
    of the keywords `rtol`, `atol`, `solver`, `max_steps`, `dt0` that is given replaces
    that field of `options`. The solves run in forward mode whatever
    `options.adjoint` says.
    """
    kwargs = _propagate_kwargs(options, rtol, atol, solver, max_steps, dt0)
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    d_leader, d_rel = _body_jac(leader0, rel, ts, body, kwargs)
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
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
) -> tuple[Array, tuple[Array, Array, Body]]:
    """A scalar cost of a trajectory and its gradient, by reverse-mode AD.

    `cost(trajectory) -> scalar` receives the `Trajectory` of `propagate` and must be a
    JAX-traceable function (the same function object is reused without retracing).

    Memory is bounded by checkpointing (`diffrax.RecursiveCheckpointAdjoint`): the
    backward pass stores `checkpoints` solver states and recomputes the steps between
    them, so memory does not grow with the horizon. `checkpoints=None` stores
    `16 + T // 3` states, fewer for short solves (as `propagate`'s default reverse
    mode; at 2,000 followers ~6x the forward's memory, benchmarks/README.md); more
    states recompute less and cost more memory.

    **Returns:** `(value, (d_leader0 (6,), d_rel0 (N, 6) or (6,), d_body))`, where
    `d_body` is a `Body` of derivatives with respect to mu, radius and J2.

    **Solver options:** `options`, a `SolverOptions` (default `SolverOptions()`); each
    of the keywords `rtol`, `atol`, `solver`, `max_steps`, `dt0` that is given replaces
    that field of `options`. Reverse mode: `options.adjoint`
    `"reverse"` (default) means `diffrax.RecursiveCheckpointAdjoint(checkpoints)`; a
    `diffrax.AbstractAdjoint` there is used as it is (then `checkpoints` must be
    `None`); `"forward"` is a `ValueError`.
    """
    kwargs = _propagate_kwargs(options, rtol, atol, solver, max_steps, dt0)
    leader0, rel, ts, body, single = _prepare(leader0, rel0, ts, body)
    if checkpoints is not None:
        require(checkpoints, checkpoints < 1, "checkpoints must be a positive integer",
                shown=checkpoints)
    adjoint = kwargs["options"].adjoint
    if adjoint == "forward":
        raise ValueError(
            "trajectory_value_and_grad is reverse mode: options.adjoint must be 'reverse' "
            "or a diffrax.AbstractAdjoint, got 'forward'"
        )
    if isinstance(adjoint, diffrax.AbstractAdjoint):
        if checkpoints is not None:
            raise ValueError(
                f"give checkpoints or an adjoint in options, not both: checkpoints="
                f"{checkpoints!r}, options.adjoint={adjoint!r}"
            )
    else:
        if checkpoints is None:
            checkpoints = reverse_checkpoints(ts, leader0, kwargs["options"].rtol, body)
        adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=int(checkpoints))
    value, (g_leader, g_rel, g_body) = _value_and_grad(
        cost, leader0, rel, ts, body, kwargs, adjoint, single
    )
    if single:
        g_rel = g_rel[0]
    return value, (g_leader, g_rel, g_body)
