"""Covariance propagation with the nonlinear state-transition matrices and tensors.

First order: P(t) = Phi P0 Phi^T. Second order, for a Gaussian initial deviation dz with
covariance P0 and the expansion rel(t) = f + Phi dz + 1/2 Psi[dz, dz]:

    mean = f + 1/2 Psi : P0
    cov  = Phi P0 Phi^T + 1/2 sum Psi_i,ab P0_bc Psi_j,cd P0_da

(the third moments of a Gaussian vanish, and Cov(dz^T A dz, dz^T B dz) = 2 tr(A P0 B P0)).
The covariance term is the complete fourth-order term only if the third-order tensor is
negligible; the mean is exact to second order.
"""

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._sensitivity import StateTransition, StateTransitionTensors, state_transition_tensors, stm
from ._solver import UNSET, SolverOptions, solver_options
from ._validate import check_covariance


class CovariancePrediction(eqx.Module):
    """Predicted mean and covariance of each follower's relative state.

    **Fields:** `ts` `(T,)` s; `nominal` `(T, N, 6)`, the propagated nominal; `mean`
    `(T, N, 6)` (equal to `nominal` at first order); `cov` `(T, N, 6, 6)`; `order`, 1 or
    2. Units km and km/s.
    """

    ts: Float[Array, " T"]
    nominal: Float[Array, "T *N 6"]
    mean: Float[Array, "T *N 6"]
    cov: Float[Array, "T *N 6 6"]
    order: int = eqx.field(static=True)


def _check_cov(cov, name, shapes):
    cov = jnp.asarray(cov)
    if cov.shape not in shapes:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, shapes))}, got {cov.shape}")
    return check_covariance(cov, name)


def _initial_cov(leader_cov, rel_cov, n, single, wrt):
    """Per-follower initial covariance of z for the ordering used by `wrt`."""
    shapes = [(6, 6)] if single else [(6, 6), (n, 6, 6)]
    blocks = []
    if wrt in ("leader", "both"):
        if leader_cov is None:
            raise ValueError(f"wrt={wrt!r} needs leader_cov")
        blocks.append(jnp.broadcast_to(_check_cov(leader_cov, "leader_cov", [(6, 6)]),
                                       (n, 6, 6)))
    if wrt in ("rel", "both"):
        if rel_cov is None:
            raise ValueError(f"wrt={wrt!r} needs rel_cov")
        blocks.append(jnp.broadcast_to(_check_cov(rel_cov, "rel_cov", shapes), (n, 6, 6)))
    if len(blocks) == 1:
        p0 = blocks[0]
    else:
        zero = jnp.zeros_like(blocks[0])
        p0 = jnp.concatenate([jnp.concatenate([blocks[0], zero], -1),
                              jnp.concatenate([zero, blocks[1]], -1)], -2)
    return p0[0] if single else p0


def linear_covariance(
    transition: StateTransition,
    *,
    leader_cov: Float[ArrayLike, "6 6"] | None = None,
    rel_cov: Float[ArrayLike, "*N 6 6"] | None = None,
) -> Float[Array, "T *N 6 6"]:
    """First-order covariance of each follower's relative state from its STMs.

    P_j(t) = Phi_rr P_rel,j Phi_rr^T + Phi_rl P_leader Phi_rl^T, with the leader and
    follower deviations independent (as `gaussian_sampler` draws them).

    **Arguments:** a `StateTransition` from `stm` (with `wrt_leader=True` when
    `leader_cov` is given); `leader_cov` `(6, 6)` in the leader state (r, vx, h, raan,
    inc, theta); `rel_cov` `(6, 6)` or `(N, 6, 6)` in LVLH, km and km/s.

    **Returns:** `(T, N, 6, 6)` (or `(T, 6, 6)` for a single follower).
    """
    if leader_cov is None and rel_cov is None:
        raise ValueError("give leader_cov and/or rel_cov")
    phi = transition.rel_rel
    cov = jnp.zeros(phi.shape, phi.dtype)
    if rel_cov is not None:
        shapes = [(6, 6)] + ([] if phi.ndim == 3 else [(phi.shape[1], 6, 6)])
        p = _check_cov(rel_cov, "rel_cov", shapes)
        cov = cov + jnp.einsum("...ia,...ab,...jb->...ij", phi, p, phi)
    if leader_cov is not None:
        if transition.rel_leader is None:
            raise ValueError("leader_cov needs a StateTransition computed with wrt_leader=True")
        p = _check_cov(leader_cov, "leader_cov", [(6, 6)])
        psi = transition.rel_leader
        cov = cov + jnp.einsum("...ia,ab,...jb->...ij", psi, p, psi)
    return cov


def second_order_moments(
    tensors: StateTransitionTensors,
    *,
    leader_cov: Float[ArrayLike, "6 6"] | None = None,
    rel_cov: Float[ArrayLike, "*N 6 6"] | None = None,
) -> tuple[Float[Array, "T *N 6"], Float[Array, "T *N 6 6"]]:
    """Second-order mean and covariance of each follower's relative state.

    **Arguments:** `StateTransitionTensors` from `state_transition_tensors`; the
    covariances its `wrt` needs (`leader_cov` for "leader", `rel_cov` for "rel", both
    for "both"), shapes as in `linear_covariance`. Deviations are Gaussian, zero-mean,
    leader independent of followers.

    **Returns:** `(mean (T, N, 6), cov (T, N, 6, 6))`; see the module docstring.
    """
    first, second = tensors.first, tensors.second
    single = first.ndim == 3
    n = 1 if single else first.shape[1]
    p0 = _initial_cov(leader_cov, rel_cov, n, single, tensors.wrt)
    mean = tensors.relative + 0.5 * jnp.einsum("...iab,...ab->...i", second, p0)
    lin = jnp.einsum("...ia,...ab,...jb->...ij", first, p0, first)
    quad = 0.5 * jnp.einsum("...iab,...bc,...jcd,...da->...ij", second, p0, second, p0)
    return mean, lin + quad


def predict_covariance(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    leader_cov: Float[ArrayLike, "6 6"] | None = None,
    rel_cov: Float[ArrayLike, "*N 6 6"] | None = None,
    order: int = 1,
    body: Body = EARTH,
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
) -> CovariancePrediction:
    """Mean and covariance of each follower's relative state under Gaussian initial
    dispersions, to first (`order=1`, P = Phi P0 Phi^T) or second order (`order=2`,
    from the state-transition tensors).

    Arguments as `stm` and `linear_covariance`. The second order costs about
    (m + 1)^2 tangent propagations (m = 6 for one of the covariances, 12 for both);
    the first order 1 + m.

    **Solver options:** `options`, a `SolverOptions` (default `SolverOptions()`); each
    of the keywords `rtol`, `atol`, `solver`, `max_steps`, `dt0` that is given replaces
    that field of `options`. The solves run in forward mode whatever
    `options.adjoint` says.
    """
    if leader_cov is None and rel_cov is None:
        raise ValueError("give leader_cov and/or rel_cov")
    options = solver_options(options, rtol=rtol, atol=atol, solver=solver,
                             max_steps=max_steps, dt0=dt0).fixed_tolerances()
    # Values first, so that a bad covariance costs no solve.
    for cov, name in ((leader_cov, "leader_cov"), (rel_cov, "rel_cov")):
        if cov is not None:
            check_covariance(jnp.asarray(cov), name)
    opts = dict(body=body, options=options)
    if order == 1:
        tr = stm(leader0, rel0, ts, wrt_leader=leader_cov is not None, **opts)
        cov = linear_covariance(tr, leader_cov=leader_cov, rel_cov=rel_cov)
        return CovariancePrediction(tr.ts, tr.relative, tr.relative, cov, 1)
    if order == 2:
        wrt = "both" if (leader_cov is not None and rel_cov is not None) else (
            "leader" if leader_cov is not None else "rel")
        tt = state_transition_tensors(leader0, rel0, ts, wrt=wrt, **opts)
        mean, cov = second_order_moments(tt, leader_cov=leader_cov, rel_cov=rel_cov)
        return CovariancePrediction(tt.ts, tt.relative, mean, cov, 2)
    raise ValueError(f"order must be 1 or 2, got {order!r}")
