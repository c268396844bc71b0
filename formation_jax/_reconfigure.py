"""Delta-v-optimal reconfiguration of one follower with piecewise-constant LVLH thrust.

The follower starts on one relative orbit and must, after a given time, be on another:
at the final time its state equals that of a follower that started on the target orbit
and coasted, both in the nonlinear J2 model. The total delta-v sum_k |u_k| dt_k is
minimized (a sum of norms, so the optimum is a few short burns).

Method. The thrust's effect on the terminal state is linear to first order: with the
zero-order-hold matrices of the controlled linear model (`discretize_control`),
x(t_f) = x_free(t_f) + M u, M_k = Phi(t_f, t_k+1) Gamma_k. On the affine set M u = b the
controls are u = u_p + N z (N a basis of the null space of M), and the smoothed total
delta-v sum_k dt_k sqrt(|u_k|^2 + eps^2) is minimized over z with optax (Adam). The
terminal condition is then made exact in the NONLINEAR J2 model by a few chord-Newton
corrections u <- u + M^+ (x_target - x(t_f; u)), each one nonlinear propagation with the
thrust; the correction is of the order of the linearization error, so the delta-v moves
by a fraction of that.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._control import discretize_control
from ._disturbance import FormationDisturbance, PiecewiseThrust
from ._elements import leader_mean_motion
from ._propagate import propagate
from ._solver import UNSET, SolverOptions, solver_options


class Reconfiguration(eqx.Module):
    """Result of `reconfigure`.

    **Fields:**

    - `times`: thrust grid, s, `(K + 1,)`.
    - `thrust`: LVLH acceleration on each interval, km/s^2, `(K, 3)`.
    - `delta_v`: total delta-v sum_k |thrust_k| dt_k, km/s.
    - `linear_delta_v`: the same for the optimum of the linear model, before the
      nonlinear correction, km/s.
    - `target_state`: the target orbit's state at `times[-1]` (nonlinear J2), `(6,)`.
    - `final_state`: the follower's state at `times[-1]` with the thrust (nonlinear J2).
    - `terminal_error`: |final - target| position, km.
    """

    times: Float[Array, " K1"]
    thrust: Float[Array, "K 3"]
    delta_v: Array
    linear_delta_v: Array
    target_state: Float[Array, "6"]
    final_state: Float[Array, "6"]
    terminal_error: Array

    def disturbance(self) -> FormationDisturbance:
        """The thrust as a follower disturbance for `propagate` (one follower)."""
        return FormationDisturbance(
            followers=PiecewiseThrust(self.times, self.thrust[None]), per_follower=("values",)
        )


def pco_delta_v_lower_bound(
    leader0: Float[ArrayLike, "6"], rho1, alpha1, rho2, alpha2, body: Body = EARTH
):
    """Impulsive lower bound (HCW, circular leader), km/s, on the delta-v that moves a
    follower from the PCO (rho1, alpha1) to the PCO (rho2, alpha2) (km, rad).

    With d = |rho2 e^(i alpha2) - rho1 e^(i alpha1)|, the in-plane amplitude vector (radial
    half-amplitude rho/2) must change by d/2 and the cross-track one by d. An impulse
    changes the former by at most 2 |dv_in-plane| / n and the latter by |dv_normal| / n,
    so by Minkowski's inequality sum |dv| >= n d sqrt(1/16 + 1). Continuous thrust is a
    limit of impulses and obeys the same bound; drift of the along-track centre and J2
    add to what is needed, so the bound is not reached exactly.
    """
    n = leader_mean_motion(jnp.asarray(leader0), body)
    d = jnp.abs(rho2 * jnp.exp(1j * alpha2) - rho1 * jnp.exp(1j * alpha1))
    return n * d * jnp.sqrt(17.0) / 4


def _terminal(leader0, rel0, grid, thrust, body, options):
    dist = FormationDisturbance(followers=PiecewiseThrust(grid, thrust[None]),
                                per_follower=("values",))
    traj = propagate(leader0, rel0, grid[jnp.array([0, -1])], body=body, disturbance=dist,
                     **options)
    return traj.relative[-1]


@eqx.filter_jit
def _optimize(m, b, dt, u_scale, n_steps, learning_rate, smoothing):
    """min sum_k dt_k sqrt(|u_k|^2 + eps^2) subject to M u = b (u scaled by u_scale)."""
    k = dt.shape[0]
    u_p = jnp.linalg.lstsq(m, b)[0]
    # Null space of M from its SVD: the right singular vectors beyond rank 6.
    _, _, vt = jnp.linalg.svd(m, full_matrices=True)
    null = vt[6:].T

    def cost(z):
        u = (u_p + null @ z).reshape(k, 3)
        return jnp.sum(dt * jnp.sqrt(jnp.sum(u**2, -1) + smoothing**2))

    schedule = optax.cosine_decay_schedule(learning_rate, n_steps, alpha=1e-3)
    opt = optax.adam(schedule)
    z0 = jnp.zeros(null.shape[1], m.dtype)

    def step(carry, _):
        z, state = carry
        g = jax.grad(cost)(z)
        updates, state = opt.update(g, state, z)
        return (optax.apply_updates(z, updates), state), None

    (z, _), _ = jax.lax.scan(step, (z0, opt.init(z0)), None, length=n_steps)
    return (u_p + null @ z).reshape(k, 3) * u_scale


def reconfigure(
    leader0: Float[ArrayLike, "6"],
    rel_start: Float[ArrayLike, "6"],
    rel_target: Float[ArrayLike, "6"],
    duration: float,
    n_segments: int,
    *,
    body: Body = EARTH,
    n_steps: int = 4000,
    learning_rate: float = 0.05,
    smoothing: float = 1e-3,
    newton_iterations: int = 4,
    tolerance: float = 1e-7,
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
) -> Reconfiguration:
    """Minimum-delta-v piecewise-constant LVLH thrust from one relative orbit to another.

    **Arguments:**

    - `leader0`: leader state at t = 0, `(6,)`.
    - `rel_start`: the follower's LVLH state at t = 0, `(6,)` (km, km/s).
    - `rel_target`: the state at t = 0 of a (virtual) follower on the target orbit, e.g.
      `mean_element_initial_conditions(leader0, pco(rho2, alpha2))`; the target at the
      end is its coasting state at t = `duration` in the nonlinear J2 model.
    - `duration`: s; `n_segments`: number K of equal thrust intervals.
    - `n_steps`, `learning_rate`, `smoothing`: Adam iterations (cosine-decayed step
      size) and the smoothing eps of each norm. The problem is solved in scaled units:
      positions by the size d of the terminal change, velocities by n d, accelerations
      by n d / duration, so `smoothing` and `learning_rate` are relative numbers.
    - `newton_iterations`, `tolerance`: nonlinear corrections, stopped once the terminal
      position error is below `tolerance` km.
    - `options`, `rtol`, `atol`: solver options as `propagate` (a `SolverOptions`,
      default `SolverOptions()`; each of these keywords that is given replaces that
      field of `options`). `options.rtol` is also the accuracy of the linear model's
      discretization (`discretize_control`), which has its own solver.

    **Returns:** a `Reconfiguration`.
    """
    leader0 = jnp.asarray(leader0)
    rel_start, rel_target = jnp.asarray(rel_start), jnp.asarray(rel_target)
    for name, x in (("rel_start", rel_start), ("rel_target", rel_target)):
        if x.shape != (6,):
            raise ValueError(f"{name} must have shape (6,), got shape {x.shape}")
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a finite time > 0 s, got {duration!r}")
    if int(n_segments) != n_segments or n_segments < 3:
        raise ValueError(f"n_segments must be an integer >= 3, got {n_segments!r}")
    n_segments = int(n_segments)
    options = dict(options=solver_options(options, rtol=rtol, atol=atol).fixed_tolerances())
    grid = jnp.linspace(0.0, float(duration), n_segments + 1, dtype=leader0.dtype)
    ends = grid[jnp.array([0, -1])]
    target = propagate(leader0, rel_target, ends, body=body, **options).relative[-1]
    free = propagate(leader0, rel_start, ends, body=body, **options).relative[-1]

    # Terminal sensitivity M (6, 3K) of the linear model: M_k = Phi(t_f, t_k+1) Gamma_k.
    dc = discretize_control(leader0, grid, body=body, rtol=options["options"].rtol)
    phis, gammas = np.asarray(dc.phi), np.asarray(dc.gamma)
    blocks, after = [], np.eye(6)
    for k in range(n_segments - 1, -1, -1):
        blocks.append(after @ gammas[k])
        after = after @ phis[k]
    m = np.concatenate(blocks[::-1], axis=1)

    # Scales: positions by the size of the change, velocities by n times it, and the
    # controls by the mean acceleration that change needs.
    n = float(leader_mean_motion(leader0, body))
    size = max(float(jnp.linalg.norm(target[:3] - free[:3])), 1e-6)
    row = np.array([size] * 3 + [n * size] * 3)
    u_scale = n * size / float(duration)
    m_scaled = jnp.asarray(m * u_scale / row[:, None])
    dt = jnp.diff(grid)
    b = np.asarray(target - free)
    thrust = _optimize(m_scaled, jnp.asarray(b / row), dt / float(duration), u_scale,
                       int(n_steps), float(learning_rate), float(smoothing))
    linear_dv = jnp.sum(jnp.linalg.norm(thrust, axis=-1) * dt)

    # Chord-Newton on the nonlinear terminal condition with the linear sensitivity.
    pinv = np.linalg.pinv(m)
    final = _terminal(leader0, rel_start, grid, thrust, body, options)
    for _ in range(int(newton_iterations)):
        if float(jnp.linalg.norm(final[:3] - target[:3])) < tolerance:
            break
        thrust = thrust + jnp.asarray(pinv @ np.asarray(target - final)).reshape(-1, 3)
        final = _terminal(leader0, rel_start, grid, thrust, body, options)
    dv = jnp.sum(jnp.linalg.norm(thrust, axis=-1) * dt)
    return Reconfiguration(grid, thrust, dv, linear_dv, target, final,
                           jnp.linalg.norm(final[:3] - target[:3]))
