"""The central body: gravitational parameter, equatorial radius and J2."""

import equinox as eqx
from jaxtyping import ArrayLike


class Body(eqx.Module):
    """A central body with a J2 gravity field.

    All three constants are pytree leaves, so `jax.grad` with respect to a `Body` gives
    sensitivities to mu, the radius and J2.

    **Fields:**

    - `mu`: gravitational parameter, km^3/s^2.
    - `radius`: equatorial radius, km.
    - `j2`: second zonal harmonic (dimensionless).
    """

    mu: ArrayLike
    radius: ArrayLike
    j2: ArrayLike

    @property
    def k_j2(self):
        """k_J2 = 3 J2 mu Re^2 / 2, km^5/s^2."""
        return 1.5 * self.j2 * self.mu * self.radius**2


# Python floats are weakly typed, so EARTH adopts the dtype of the states it meets
# (float64 under x64, float32 otherwise) instead of forcing one at import time.
EARTH = Body(mu=398600.4418, radius=6378.137, j2=1.08262668e-3)
"""The Earth: mu = 398600.4418 km^3/s^2, equatorial radius 6378.137 km, J2 = 1.08262668e-3."""
