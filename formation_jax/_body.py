"""The central body: gravitational parameter, equatorial radius and J2."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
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

    def __check_init__(self):
        # Concrete constants are checked here, once; traced ones (a Body built inside a
        # user's jit, vmap or grad) by `check_body` where they are used.
        check_body(self, "Body", concrete_only=True)

    @property
    def k_j2(self):
        """k_J2 = 3 J2 mu Re^2 / 2, km^5/s^2."""
        return 1.5 * self.j2 * self.mu * self.radius**2


_RULES = (
    ("mu", "finite and > 0 km^3/s^2", lambda x, xp: xp.isfinite(x) & (x > 0)),
    ("radius", "finite and > 0 km", lambda x, xp: xp.isfinite(x) & (x > 0)),
    ("j2", "finite", lambda x, xp: xp.isfinite(x)),
)


def check_body(body: Body, name: str = "body", *, concrete_only: bool = False) -> Body:
    """Check the constants of `body`; returns it, with `eqx.error_if` on traced ones."""
    out = body
    for field, valid, ok in _RULES:
        x = getattr(body, field)
        if isinstance(x, jax.core.Tracer):
            if not concrete_only:
                out = eqx.tree_at(
                    lambda b, f=field: getattr(b, f),
                    out,
                    eqx.error_if(x, ~ok(x, jnp), f"{name}.{field} must be {valid}"),
                )
            continue
        try:
            v = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{name}.{field} must be a real number, got {x!r}") from None
        good = ok(v, np)
        if not np.all(good):
            shown = v[~good][0] if v.ndim else v
            raise ValueError(f"{name}.{field} must be {valid}, got {shown:.10g}")
    return out


# Python floats are weakly typed, so EARTH adopts the dtype of the states it meets
# (float64 under x64, float32 otherwise) instead of forcing one at import time.
EARTH = Body(mu=398600.4418, radius=6378.137, j2=1.08262668e-3)
"""The Earth: mu = 398600.4418 km^3/s^2, equatorial radius 6378.137 km, J2 = 1.08262668e-3."""
