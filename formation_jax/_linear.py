"""The linearized J2 relative dynamics and its state-transition matrix.

The linear model is the exact Jacobian of the nonlinear follower field at rho = 0
(physics.md, "Linearized model"). Its system matrix depends only on the leader, so one
state-transition matrix Phi(t, t0), integrated once along the leader, carries every
follower: rel(t) = Phi(t, t0) rel(t0).
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._body import EARTH, Body, check_body
from ._diffeqsolve import diffeqsolve
from ._dynamics import leader_derivative, leader_terms
from ._elements import leader_mean_motion
from ._frames import check_leader0
from ._solver import (
    UNSET,
    SolverOptions,
    leader_error_scale,
    solver_options,
    step_controller,
)
from ._validate import check_times, floor_tolerances


def system_matrix(leader: Float[ArrayLike, "6"], body: Body = EARTH) -> Float[Array, "6 6"]:
    """System matrix A = [[0, I], [A2, A1]] of the linearized J2 relative dynamics.

    **Arguments:** `leader`, one leader state (r, vx, h, raan, inc, theta), `(6,)`; km,
    km/s, km^2/s, rad. `body`, the central body.

    **Returns:** `(6, 6)`, acting on the LVLH relative state (x, y, z, x', y', z'):
    d/dt rel = A rel, units 1/s (upper right) and 1/s^2 (lower left). Vmap over leaders
    for a batch.
    """
    leader = jnp.asarray(leader)
    terms = leader_terms(leader, body)
    r, si, ci, st, ct = terms.r, terms.sin_i, terms.cos_i, terms.sin_theta, terms.cos_theta
    w_x, w_z, a_x, a_z = terms.w_x, terms.w_z, terms.a_x, terms.a_z
    k = body.k_j2
    inv_r5 = r**-5
    eta2 = body.mu / r**3 + k * inv_r5 - 5 * k * si**2 * st**2 * inv_r5
    s2t = 2 * st * ct
    s2i = 2 * si * ci
    # physics.md's scalar form; the deck's matrix form has the signs of [1,1], [2,1]
    # and [2,2] wrong.
    a2 = jnp.stack([
        jnp.stack([
            2 * eta2 + w_z**2 + 2 * k * inv_r5 * (1 - si**2 * st**2),
            a_z + 4 * k * si**2 * s2t * inv_r5,
            -5 * w_x * w_z,
        ]),
        jnp.stack([
            4 * k * si**2 * s2t * inv_r5 - a_z,
            -(eta2 + 2 * k * si**2 * ct**2 * inv_r5 - w_z**2 - w_x**2),
            a_x - k * s2i * ct * inv_r5,
        ]),
        jnp.stack([
            -5 * w_x * w_z,
            -(a_x + k * s2i * ct * inv_r5),
            -(eta2 - w_x**2 + 2 * k * ci**2 * inv_r5),
        ]),
    ])
    zero = jnp.zeros_like(w_z)
    a1 = jnp.stack([
        jnp.stack([zero, 2 * w_z, zero]),
        jnp.stack([-2 * w_z, zero, 2 * w_x]),
        jnp.stack([zero, -2 * w_x, zero]),
    ])
    top = jnp.concatenate([jnp.zeros((3, 3), a2.dtype), jnp.eye(3, dtype=a2.dtype)], axis=1)
    return jnp.concatenate([top, jnp.concatenate([a2, a1], axis=1)], axis=0)


def linear_field(
    t, rel: Float[Array, "6"], args: tuple[Float[Array, "6"], Body]
) -> Float[Array, "6"]:
    """diffrax vector field of one follower in the linear model about a FROZEN leader
    state; `args = (leader, body)`. The linear counterpart of `follower_field`."""
    del t
    leader, body = args
    return system_matrix(leader, body) @ rel


class LinearSTM(eqx.Module):
    """The state-transition matrix of the linear J2 model along a leader trajectory.

    **Fields:**

    - `ts`: output times, s, `(T,)`.
    - `leader`: leader states (r, vx, h, raan, inc, theta) at `ts`, `(T, 6)`.
    - `stm`: Phi(ts[i], ts[0]), `(T, 6, 6)`; `stm[0]` is the identity.
    - `num_steps`: accepted solver steps (scalar int).
    - `result`: a `diffrax.RESULTS` value.
    """

    ts: Float[Array, " T"]
    leader: Float[Array, "T 6"]
    stm: Float[Array, "T 6 6"]
    num_steps: Int[Array, ""]
    result: diffrax.RESULTS

    def apply(self, rel0: Float[ArrayLike, "*N 6"]) -> Float[Array, "T *N 6"]:
        """Relative states at `ts` of followers starting at `rel0` (km, km/s) at
        `ts[0]`: one matrix product for any number of followers."""
        rel0 = jnp.asarray(rel0)
        out = _apply_stm(self.stm, rel0.reshape(-1, 6))
        return out.reshape(self.stm.shape[:1] + rel0.shape)


@jax.jit
def _apply_stm(stm: Float[Array, "T 6 6"], rel: Float[Array, "N 6"]) -> Float[Array, "T N 6"]:
    # A fused elementwise sum writes the (T, N, 6) result in one pass; XLA's dot for this
    # shape (a contraction of 6 with the output transposed) is ~3x slower on CPU.
    return sum(stm[:, None, :, j] * rel[None, :, None, j] for j in range(6))


class _STMState(eqx.Module):
    leader: Array
    stm: Array


def _stm_field(t, y: _STMState, args: Body) -> _STMState:
    del t
    body = args
    return _STMState(leader_derivative(y.leader, body), system_matrix(y.leader, body) @ y.stm)


class _STMNorm(eqx.Module):
    """Error norm for the step-size controller of the STM solve.

    Phi's entries have mixed units (km/km, km/(km/s), (km/s)/km, ...). The error is
    measured as that of Phi applied to a separation of unit size in each component, with
    velocities in units of n km/s (n the mean motion): E = D^-1 err(Phi) D with
    D = diag(1, 1, 1, n, n, n), then the RMS over each column and the worst column. So
    `rtol` bounds every follower's per-step error relative to the size of its own initial
    state, as in the nonlinear model, and since the model is linear no separation scale
    enters. The step is sized for the worst column, i.e. the worst possible follower
    (one that drifts included), so this solve can take more steps than a nonlinear solve
    of a bounded formation (about twice as many at e = 0.3 in notebook 02).
    """

    leader_scale: Array
    mean_motion: Array
    rtol: float

    def __call__(self, err: _STMState):
        leader = jnp.sqrt(jnp.mean((err.leader / self.leader_scale) ** 2))
        one = jnp.ones((), err.stm.dtype)
        d = jnp.stack([one, one, one, self.mean_motion, self.mean_motion, self.mean_motion])
        scaled = err.stm * d[None, :] / d[:, None]
        cols = jnp.sqrt(jnp.mean(scaled**2, axis=0))
        return jnp.maximum(leader, jnp.max(cols) / self.rtol)


@eqx.filter_jit
def _solve_stm(leader0, ts, body, rtol, solver, max_steps, adjoint, throw, progress_meter,
               dt0, step_to_outputs):
    norm = _STMNorm(leader_error_scale(leader0, rtol), leader_mean_motion(leader0, body), rtol)
    controller = step_controller(norm, ts, step_to_outputs)
    eye = jnp.eye(6, dtype=leader0.dtype)
    sol = diffeqsolve(
        diffrax.ODETerm(_stm_field),
        solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=dt0,
        y0=_STMState(leader0, eye),
        args=body,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
        progress_meter=progress_meter,
    )
    return sol.ts, sol.ys.leader, sol.ys.stm, sol.stats["num_accepted_steps"], sol.result


def linear_stm(
    leader0: Float[ArrayLike, "6"],
    ts: Float[ArrayLike, " T"],
    *,
    body: Body = EARTH,
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    adjoint=UNSET,
    throw: bool = True,
    progress_meter: diffrax.AbstractProgressMeter | None = UNSET,
    dt0: float | None = UNSET,
    step_to_outputs: bool = UNSET,
) -> LinearSTM:
    """State-transition matrix Phi(t, ts[0]) of the linear J2 model, integrated once
    along the leader (leader state and Phi solved together).

    **Arguments:**

    - `leader0`: leader state (r, vx, h, raan, inc, theta) at `ts[0]`, `(6,)`.
    - `ts`: output times, s, strictly increasing, `(T,)`.
    - `body`: central body; differentiable.
    - `options`: a `SolverOptions` holding the solver options (`rtol`, `solver`,
      `max_steps`, `adjoint`, `progress_meter`, `dt0`, `step_to_outputs`; its `atol` is
      not used, see `propagate(model="linear")`); default `SolverOptions()`. Each of
      these keywords that is given replaces that field of `options`.
    - `rtol`: per-step accuracy of the leader (relative to r, v, h and 1 rad) and of
      Phi applied to any follower, relative to that follower's separation (see the
      error norm: velocities count in units of the mean motion times the separation).
    - `solver`, `max_steps`, `adjoint`, `throw`, `progress_meter`, `dt0`,
      `step_to_outputs`: as for `propagate`.

    **Returns:** a `LinearSTM` with `stm` of shape `(T, 6, 6)`.
    """
    options = solver_options(
        options, rtol=rtol, solver=solver, max_steps=max_steps, adjoint=adjoint,
        progress_meter=progress_meter, dt0=dt0, step_to_outputs=step_to_outputs,
    )
    options = options.fixed_tolerances()
    rtol, max_steps, dt0 = options.rtol, options.max_steps, options.dt0
    adjoint, progress_meter = options.diffrax_adjoint(), options.progress_meter
    body = check_body(body)
    leader0 = check_leader0(leader0, body)
    ts = check_times(ts)
    dtype = jnp.result_type(leader0, ts)
    rtol, _ = floor_tolerances(dtype, rtol, 0.0)
    leader0, ts = leader0.astype(dtype), ts.astype(dtype)
    ts_out, leader, stm, num_steps, result = _solve_stm(
        leader0, ts, body, rtol, options.diffrax_solver(), max_steps, adjoint, throw,
        progress_meter or diffrax.NoProgressMeter(), dt0, options.step_to_outputs,
    )
    return LinearSTM(ts_out, leader, stm, num_steps, result)
