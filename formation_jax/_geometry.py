"""Formation geometries: what a user asks for, as small pytrees.

Every bounded relative orbit of the Hill/CW kind is, to first order,

    x = A sin(u + alpha),   y = y_c + 2 A cos(u + alpha),   z = B sin(u + beta)

with u the leader's argument of latitude measured from the initial time. The named
geometries are special cases: a projected circular orbit (PCO) of radius rho has
A = rho/2, B = rho, beta = alpha; a general circular orbit (GCO, a circle in 3-D) has
B = (sqrt(3)/2) rho; an along-track (leader-follower) separation has A = B = 0; an
in-plane ellipse has B = 0. One class holds them all, so a formation of different
geometries is one pytree whose leaves have a leading follower axis and is designed in
one batched call.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._validate import require, require_finite


class RelativeOrbit(eqx.Module):
    """A bounded relative orbit, or a batch of them (leaves of shape `(N,)`).

    **Fields** (km and rad):

    - `radial_amplitude`: A, the radial half-amplitude; the along-track one is 2 A.
    - `phase`: alpha, phase of the in-plane motion at u = 0.
    - `cross_amplitude`: B, the cross-track amplitude.
    - `cross_phase`: beta, phase of the cross-track motion at u = 0.
    - `along_offset`: y_c, the along-track offset of the centre.
    """

    radial_amplitude: Array
    phase: Array
    cross_amplitude: Array
    cross_phase: Array
    along_offset: Array

    @property
    def size(self) -> int:
        """Number of followers described (1 for an unbatched spec)."""
        return int(np.prod(jnp.shape(self.radial_amplitude)))

    @property
    def batched(self) -> bool:
        return jnp.ndim(self.radial_amplitude) > 0

    def position(self, u: ArrayLike) -> Float[Array, "... 3"]:
        """Ideal (Hill/CW) positions (x, y, z), km, at leader angles `u` (rad).

        `u` of shape `(T,)` gives `(T, *N, 3)`."""
        u = jnp.asarray(u)[(...,) + (None,) * jnp.ndim(self.radial_amplitude)]
        a, b = self.radial_amplitude, self.cross_amplitude
        x = a * jnp.sin(u + self.phase)
        y = self.along_offset + 2 * a * jnp.cos(u + self.phase)
        z = b * jnp.sin(u + self.cross_phase)
        return jnp.stack([x, y, z], axis=-1)

    def hill_state(self, n: ArrayLike) -> Float[Array, "*N 6"]:
        """Relative state at u = 0 of this orbit in the Hill/CW model with mean motion
        `n` (rad/s): positions from `position(0)`, velocities n times the u-derivative
        (so y'0 = -2 n x0)."""
        a, b, al, be = self.radial_amplitude, self.cross_amplitude, self.phase, self.cross_phase
        sa, ca, sb, cb = jnp.sin(al), jnp.cos(al), jnp.sin(be), jnp.cos(be)
        return jnp.stack(
            [
                a * sa,
                self.along_offset + 2 * a * ca,
                b * sb,
                n * a * ca,
                -2 * n * a * sa,
                n * b * cb,
            ],
            axis=-1,
        )


def _positive(x, name):
    x = require_finite(jnp.asarray(x, dtype=float), name)
    return require(x, x <= 0, f"{name} must be > 0 km", shown=x)


def _angle(x, name):
    return require_finite(jnp.asarray(x, dtype=float), name)


def _spec(a, alpha, b, beta, yc) -> RelativeOrbit:
    a, alpha, b, beta, yc = jnp.broadcast_arrays(
        *(jnp.asarray(v, dtype=float) for v in (a, alpha, b, beta, yc))
    )
    return RelativeOrbit(a, alpha, b, beta, yc)


def pco(radius: ArrayLike, phase: ArrayLike = 0.0) -> RelativeOrbit:
    """Projected circular orbit: x = (rho/2) sin(u + alpha), y = rho cos(u + alpha),
    z = rho sin(u + alpha); the y-z projection is a circle of radius rho (km).

    `radius` and `phase` (rad) broadcast; arrays give a batch of followers. Raises
    `ValueError` for a radius <= 0 or non-finite values.
    """
    radius = _positive(radius, "PCO radius")
    phase = _angle(phase, "PCO phase")
    return _spec(radius / 2, phase, radius, phase, 0.0)


def gco(radius: ArrayLike, phase: ArrayLike = 0.0) -> RelativeOrbit:
    """General circular orbit: a circle of radius rho (km) in 3-D, with
    z = (sqrt(3)/2) rho sin(u + alpha) and the in-plane part of a PCO."""
    radius = _positive(radius, "GCO radius")
    phase = _angle(phase, "GCO phase")
    return _spec(radius / 2, phase, np.sqrt(3) / 2 * radius, phase, 0.0)


def along_track(separation: ArrayLike) -> RelativeOrbit:
    """Leader-follower string: the follower sits `separation` km along-track (positive
    ahead of the leader, negative behind)."""
    separation = require_finite(jnp.asarray(separation, dtype=float), "along-track separation")
    separation = require(
        separation, separation == 0, "along-track separation must be nonzero km", shown=separation
    )
    return _spec(0.0, 0.0, 0.0, 0.0, separation)


def in_plane_ellipse(
    radial_amplitude: ArrayLike, phase: ArrayLike = 0.0, along_offset: ArrayLike = 0.0
) -> RelativeOrbit:
    """2:1 in-plane ellipse: x = A sin(u + alpha), y = y_c + 2 A cos(u + alpha), z = 0."""
    radial_amplitude = _positive(radial_amplitude, "in-plane ellipse radial amplitude")
    phase = _angle(phase, "in-plane ellipse phase")
    along_offset = require_finite(jnp.asarray(along_offset, dtype=float), "along_offset")
    return _spec(radial_amplitude, phase, 0.0, 0.0, along_offset)


def evenly_phased_pco(radius: ArrayLike, n_followers: int, phase: ArrayLike = 0.0) -> RelativeOrbit:
    """`n_followers` on one PCO of radius `radius` (km), at phases
    phase + 2 pi j / n_followers; a batched `RelativeOrbit` with leaves `(n_followers,)`."""
    if int(n_followers) != n_followers or n_followers < 1:
        raise ValueError(f"n_followers must be a positive integer, got {n_followers!r}")
    phases = jnp.asarray(phase, dtype=float) + 2 * jnp.pi * jnp.arange(n_followers) / n_followers
    return pco(jnp.broadcast_to(jnp.asarray(radius, dtype=float), phases.shape), phases)


def formation(specs) -> RelativeOrbit:
    """Stack a list of `RelativeOrbit` specs (each unbatched or batched) into one
    batched spec with leaves `(N,)`."""
    specs = list(specs)
    if not specs or not all(isinstance(s, RelativeOrbit) for s in specs):
        raise ValueError("formation needs a non-empty list of RelativeOrbit specs")
    fields = ("radial_amplitude", "phase", "cross_amplitude", "cross_phase", "along_offset")
    return RelativeOrbit(
        *(jnp.concatenate([jnp.atleast_1d(getattr(s, f)) for s in specs]) for f in fields)
    )
