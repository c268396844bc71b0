"""Secular drift and geometry of a relative orbit, from a least-squares fit over the
leader's argument of latitude.

Each relative coordinate q in (x, y, z) is fitted over the horizon with

    q(u) = c + b u + sum_{k=1..3} (a_k cos ku + s_k sin ku) + (u - u_m) (A cos u + B sin u)

where u is the leader's argument of latitude measured from the first sample and u_m
its mid-horizon value. The slope b is the secular drift (2 pi b per orbit); the
u-modulated first harmonic absorbs the slow turning of the relative ellipse (under J2
the in-plane motion runs at the anomalistic rate, ~1e-3 slower than u at 45 deg),
which would otherwise leak into the slope. Its size, 2 pi sqrt(A^2 + B^2), is the drift
of the oscillation itself: for z this is the cross-track drift that an inclination
difference causes and that no choice of initial conditions removes.
"""

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._validate import check_last_axis, require_finite

_N_HARMONICS = 3


class FittedGeometry(NamedTuple):
    """First-harmonic geometry of a relative orbit at mid-horizon, in the convention

        x = x_amplitude sin(u + x_phase),  y = y_offset + y_amplitude cos(u + y_phase),
        z = z_amplitude sin(u + z_phase)

    (km and rad; a projected circular orbit of radius rho and phase alpha has
    x_amplitude = rho/2, y_amplitude = z_amplitude = rho and all phases alpha).
    Each field has the batch shape of the fitted followers.
    """

    x_amplitude: Array
    x_phase: Array
    y_amplitude: Array
    y_phase: Array
    y_offset: Array
    z_amplitude: Array
    z_phase: Array


class Drift(NamedTuple):
    """Secular drift of followers and their fitted geometry.

    **Fields:**

    - `along_track`: along-track drift, km per orbit (signed; 2 pi b of the y fit).
    - `cross_track`: drift of the cross-track oscillation, km per orbit (>= 0; the rate
      at which the z first-harmonic phasor moves, 2 pi sqrt(A^2 + B^2)).
    - `radial`: secular radial drift, km per orbit (2 pi b of the x fit).
    - `geometry`: a `FittedGeometry`.
    - `rms_residual`: RMS misfit of (x, y, z), km, `(*N, 3)`; small when the model fits.
    """

    along_track: Array
    cross_track: Array
    radial: Array
    geometry: FittedGeometry
    rms_residual: Array


def drift_basis(u: Float[ArrayLike, " T"]) -> Float[Array, "T 10"]:
    """Design matrix of the drift fit at angles `u` (rad, measured from the start).

    Columns: 1, u, cos ku and sin ku for k = 1..3, (u - u_m) cos u, (u - u_m) sin u,
    with u_m the mid-horizon angle.
    """
    u = jnp.asarray(u)
    u_m = 0.5 * (u[0] + u[-1])
    cols = [jnp.ones_like(u), u]
    for k in range(1, _N_HARMONICS + 1):
        cols += [jnp.cos(k * u), jnp.sin(k * u)]
    cols += [(u - u_m) * jnp.cos(u), (u - u_m) * jnp.sin(u)]
    return jnp.stack(cols, axis=-1)


def drift_projector(u: Float[ArrayLike, " T"]) -> Float[Array, "10 T"]:
    """Least-squares projector P with coefficients = P @ q for samples q(u).

    It depends only on the leader's angles, so a design loop that keeps the leader fixed
    computes it once. Columns are scaled before the pseudo-inverse for conditioning.
    """
    u = jnp.asarray(u)
    basis = drift_basis(u)
    span = jnp.maximum(u[-1] - u[0], 1.0)
    scale = jnp.ones(basis.shape[-1]).at[1].set(span).at[-2:].set(0.5 * span)
    return jnp.linalg.pinv(basis / scale) / scale[:, None]


def _first_harmonic_phase_sin(cos_c, sin_c):
    # A sin(u + p) = A sin p cos u + A cos p sin u
    return jnp.hypot(cos_c, sin_c), jnp.arctan2(cos_c, sin_c)


def drift_from_projector(
    projector: Float[ArrayLike, "10 T"],
    basis: Float[ArrayLike, "T 10"],
    rel: Float[ArrayLike, "T *N 6"],
) -> Drift:
    """`drift` with the projector and basis of `drift_projector`/`drift_basis` given,
    for loops that reuse them. `rel` is `(T, *N, 6)`; only positions are used."""
    rel = jnp.asarray(rel)
    pos = jnp.moveaxis(rel[..., :3], 0, -1)  # (*N, 3, T)
    coef = jnp.einsum("pt,...t->...p", projector, pos)  # (*N, 3, P)
    fitted = jnp.einsum("tp,...p->...t", basis, coef)
    rms = jnp.sqrt(jnp.mean((fitted - pos) ** 2, axis=-1))
    two_pi = 2 * jnp.pi
    cx, cy, cz = coef[..., 0, :], coef[..., 1, :], coef[..., 2, :]
    x_amp, x_phase = _first_harmonic_phase_sin(cx[..., 2], cx[..., 3])
    z_amp, z_phase = _first_harmonic_phase_sin(cz[..., 2], cz[..., 3])
    # B cos(u + p) = B cos p cos u - B sin p sin u
    y_amp, y_phase = jnp.hypot(cy[..., 2], cy[..., 3]), jnp.arctan2(-cy[..., 3], cy[..., 2])
    geometry = FittedGeometry(x_amp, x_phase, y_amp, y_phase, cy[..., 0], z_amp, z_phase)
    return Drift(
        along_track=two_pi * cy[..., 1],
        cross_track=two_pi * jnp.hypot(cz[..., -2], cz[..., -1]),
        radial=two_pi * cx[..., 1],
        geometry=geometry,
        rms_residual=rms,
    )


def drift(u: Float[ArrayLike, " T"], rel: Float[ArrayLike, "T *N 6"]) -> Drift:
    """Secular drift and first-harmonic geometry of followers over a horizon.

    **Arguments:**

    - `u`: the leader's argument of latitude at the samples, rad, `(T,)`, unwrapped
      (e.g. `traj.leader[:, 5] - traj.leader[0, 5]`). At least ~2 orbits of samples,
      10 or more per orbit, are needed for the fit to separate drift from harmonics.
    - `rel`: LVLH relative states at the same samples, `(T, *N, 6)`.

    **Returns:** a `Drift` whose fields have shape `(*N)` (drifts in km per orbit of u).
    """
    u = require_finite(jnp.asarray(u), "u")
    rel = jnp.asarray(rel)
    check_last_axis(rel, 6, "rel")
    if u.ndim != 1 or rel.shape[0] != u.shape[0]:
        raise ValueError(
            f"u must be (T,) and rel (T, ..., 6) with the same T, got {u.shape} and {rel.shape}"
        )
    if u.shape[0] < 2 * drift_basis(u[:2]).shape[-1]:
        raise ValueError(f"drift needs at least 20 samples, got {u.shape[0]}")
    u = u - u[0]
    return drift_from_projector(drift_projector(u), drift_basis(u), rel)


def trajectory_drift(traj) -> Drift:
    """`drift` of a `Trajectory`, with u from its leader's argument of latitude."""
    return drift(traj.leader[:, 5] - traj.leader[0, 5], traj.relative)
