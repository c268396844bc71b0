"""The linear J2 relative model with control, and its discrete-time form.

    x' = A(t) x + B u,   B = [0; I],

with x the LVLH relative state, A the system matrix of the linearized J2 model along the
leader (`system_matrix`) and u an LVLH acceleration (km/s^2) acting on the follower
alone. Over a step [t_k, t_k+1] with u held constant (zero-order hold):

    x_k+1 = Phi_k x_k + Gamma_k u_k,
    Phi_k = Phi(t_k+1, t_k),   Gamma_k = integral over [t_k, t_k+1] of Phi(t_k+1, s) B ds.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._diffeqsolve import diffeqsolve
from ._dynamics import leader_derivative
from ._elements import leader_mean_motion
from ._frames import check_leader0
from ._linear import system_matrix
from ._solver import leader_error_scale
from ._validate import check_rtol, check_times


def control_matrix(dtype=float) -> Float[Array, "6 3"]:
    """B = [0; I], `(6, 3)`: an LVLH acceleration enters the relative velocity rates."""
    return jnp.concatenate([jnp.zeros((3, 3), dtype), jnp.eye(3, dtype=dtype)])


def controlled_system(
    leader: Float[ArrayLike, "6"], body: Body = EARTH
) -> tuple[Float[Array, "6 6"], Float[Array, "6 3"]]:
    """`(A, B)` of the linear J2 model with control at one leader state: d/dt rel =
    A rel + B u, u in km/s^2 (LVLH). A is `system_matrix`, B is `control_matrix`."""
    a = system_matrix(leader, body)
    return a, control_matrix(a.dtype)


class DiscreteControl(eqx.Module):
    """Zero-order-hold discretization of the controlled linear J2 model on a grid.

    **Fields:**

    - `ts`: grid times, s, `(K + 1,)`.
    - `leader`: leader states at `ts`, `(K + 1, 6)`.
    - `phi`: Phi(ts[k + 1], ts[k]), `(K, 6, 6)`.
    - `gamma`: Gamma_k, `(K, 6, 3)`, km/(km/s^2) and (km/s)/(km/s^2).
    """

    ts: Float[Array, " K1"]
    leader: Float[Array, "K1 6"]
    phi: Float[Array, "K 6 6"]
    gamma: Float[Array, "K 6 3"]

    def simulate(self, rel0: Float[ArrayLike, "6"], u: Float[ArrayLike, "K 3"]):
        """Relative states at `ts`, `(K + 1, 6)`, from `rel0` with controls `u` (km/s^2)."""

        def step(x, pgu):
            phi, gamma, uk = pgu
            x = phi @ x + gamma @ uk
            return x, x

        rel0 = jnp.asarray(rel0)
        _, xs = jax.lax.scan(step, rel0, (self.phi, self.gamma, jnp.asarray(u)))
        return jnp.concatenate([rel0[None], xs])


class _State(eqx.Module):
    leader: Array
    phi: Array
    gamma: Array


def _field(t, y: _State, args):
    del t
    body, b = args
    a = system_matrix(y.leader, body)
    return _State(leader_derivative(y.leader, body), a @ y.phi, a @ y.gamma + b)


class _LeaderNorm(eqx.Module):
    leader_scale: Array

    def __call__(self, err):
        return jnp.sqrt(jnp.mean((err / self.leader_scale) ** 2))


class _Norm(eqx.Module):
    leader_scale: Array
    mean_motion: Array
    rtol: float

    def __call__(self, err: _State):
        # As linear_stm's norm: Phi and Gamma scaled to unit separation and, for Gamma,
        # a unit (n^2 km) acceleration, so rtol is relative to the follower's own size.
        leader = jnp.sqrt(jnp.mean((err.leader / self.leader_scale) ** 2))
        n = self.mean_motion
        one = jnp.ones((), err.phi.dtype)
        d = jnp.stack([one, one, one, n, n, n])
        phi = err.phi * d[None, :] / d[:, None]
        gamma = err.gamma * n**2 / d[:, None]
        worst = jnp.maximum(jnp.max(jnp.abs(phi)), jnp.max(jnp.abs(gamma)))
        return jnp.maximum(leader, worst / self.rtol)


@eqx.filter_jit
def _discretize(leader0, ts, body, rtol, max_steps):
    solver = diffrax.Dopri8()
    norm = _Norm(leader_error_scale(leader0, rtol), leader_mean_motion(leader0, body), rtol)
    controller = diffrax.PIDController(rtol=0.0, atol=1.0, norm=norm)
    eye = jnp.eye(6, dtype=leader0.dtype)
    b = control_matrix(leader0.dtype)
    # The leader along the whole grid first; then one (Phi, Gamma) solve per interval,
    # all vmapped into one batched solve.
    leader_sol = diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: leader_derivative(y, args)), solver, ts[0], ts[-1],
        None, leader0, args=body, saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.ClipStepSizeController(
            diffrax.PIDController(rtol=0.0, atol=1.0, norm=_LeaderNorm(norm.leader_scale)),
            step_ts=ts),
        max_steps=max_steps)
    leaders = leader_sol.ys

    def interval(l0, t0, t1):
        sol = diffeqsolve(
            diffrax.ODETerm(_field), solver, t0, t1, None,
            _State(l0, eye, jnp.zeros((6, 3), leader0.dtype)), args=(body, b),
            stepsize_controller=controller, max_steps=max_steps)
        return sol.ys.phi[-1], sol.ys.gamma[-1]

    phi, gamma = jax.vmap(interval)(leaders[:-1], ts[:-1], ts[1:])
    return leaders, phi, gamma


def discretize_control(
    leader0: Float[ArrayLike, "6"],
    ts: Float[ArrayLike, " K1"],
    *,
    body: Body = EARTH,
    rtol: float = 1e-11,
    max_steps: int = 100_000,
) -> DiscreteControl:
    """Discrete-time (Phi_k, Gamma_k) of the controlled linear J2 model on the grid `ts`.

    **Arguments:** `leader0`, the leader state at `ts[0]` `(6,)`; `ts`, strictly
    increasing grid times, s, `(K + 1,)`; `body`; `rtol`, the per-step accuracy of the
    leader and of Phi, Gamma relative to a follower's own size.

    **Returns:** a `DiscreteControl`: x_k+1 = phi[k] x_k + gamma[k] u_k for an LVLH
    acceleration u_k (km/s^2) held constant on [ts[k], ts[k+1]].
    """
    leader0 = check_leader0(leader0, body)
    ts = check_times(ts)
    rtol = check_rtol(rtol)
    dtype = jnp.result_type(leader0, ts)
    leader0, ts = leader0.astype(dtype), ts.astype(dtype)
    leaders, phi, gamma = _discretize(leader0, ts, body, rtol, int(max_steps))
    return DiscreteControl(ts, leaders, phi, gamma)
