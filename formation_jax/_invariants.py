"""Conserved quantities of a satellite in an axially symmetric J2 field."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body


def orbital_energy(
    r: Float[ArrayLike, "*batch 3"], v: Float[ArrayLike, "*batch 3"], body: Body = EARTH
) -> Float[Array, "*batch"]:
    """Specific energy |v|^2/2 + U(r) with the J2 potential, km^2/s^2, from ECI r, v."""
    r, v = jnp.asarray(r), jnp.asarray(v)
    rn = jnp.linalg.norm(r, axis=-1)
    k = body.k_j2
    potential = -body.mu / rn - k / (3 * rn**3) + k * r[..., 2] ** 2 / rn**5
    return 0.5 * jnp.sum(v * v, axis=-1) + potential


def polar_angular_momentum(
    r: Float[ArrayLike, "*batch 3"], v: Float[ArrayLike, "*batch 3"]
) -> Float[Array, "*batch"]:
    """ECI Z component of the specific angular momentum, km^2/s."""
    r, v = jnp.asarray(r), jnp.asarray(v)
    return r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0]
