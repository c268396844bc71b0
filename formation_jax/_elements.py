"""Osculating classical orbital elements <-> ECI state, and the leader state from elements."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._frames import _orbit_angles, _traced, check_eci_state, lvlh_to_eci_matrix
from ._validate import array_namespace, check_last_axis, host_values, require, require_finite


def _wrap(angle):
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _check_elements(a, e, inc, body):
    a = require_finite(a, "semi-major axis a")
    e = require_finite(e, "eccentricity e")
    inc = require_finite(inc, "inclination")
    # Concrete values are compared on the host: as jax operations, each comparison was
    # dispatched, and compiled at its first use, on its own. Traced ones go on through
    # each check's output, so that the checks still fire in this order.
    host = array_namespace(a, e, body.radius) is np
    e_ = host_values(e) if host else e
    e = require(e, (e_ < 0) | (e_ >= 1), "eccentricity e must satisfy 0 <= e < 1", shown=e_)
    e_ = e_ if host else e
    a_ = host_values(a) if host else a
    a = require(a, a_ <= 0, "semi-major axis a must be > 0 km", shown=a_)
    rp = a_ * (1 - e_) if host else a * (1 - e)
    radius_txt = "" if _traced(body.radius) else f" {float(body.radius)} km"
    a = require(
        a,
        rp <= body.radius,
        f"perigee radius a (1 - e) must exceed the body's radius{radius_txt}",
        shown=rp,
    )
    return a, e, inc


def _check_angles(raan, argp, nu):
    return (
        require_finite(raan, "right ascension of the node raan"),
        require_finite(argp, "argument of perigee argp"),
        require_finite(nu, "true anomaly nu"),
    )


def _elements_to_plane(a, e, nu, mu):
    """Radius and LVLH velocity components of a Keplerian orbit at true anomaly nu."""
    p = a * (1 - e**2)
    cn, sn = jnp.cos(nu), jnp.sin(nu)
    r = p / (1 + e * cn)
    sqrt_mu_p = jnp.sqrt(mu / p)
    return r, sqrt_mu_p * e * sn, sqrt_mu_p * (1 + e * cn)


def elements_to_eci(
    a: ArrayLike,
    e: ArrayLike,
    i: ArrayLike,
    raan: ArrayLike,
    argp: ArrayLike,
    nu: ArrayLike,
    body: Body = EARTH,
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3"]]:
    """ECI position and velocity from osculating classical elements.

    **Arguments:** semi-major axis `a` (km), eccentricity `e` (0 <= e < 1), inclination
    `i`, right ascension of the ascending node `raan`, argument of perigee `argp` and
    true anomaly `nu` (rad). All broadcast together to `(*batch)`.

    **Returns:** `(r, v)`, km and km/s, each `(*batch, 3)`.

    Raises `ValueError` for e outside [0, 1), a <= 0, a perigee inside the body, or
    non-finite values of any argument.
    """
    a, e, i, raan, argp, nu = jnp.broadcast_arrays(
        *(jnp.asarray(x) for x in (a, e, i, raan, argp, nu))
    )
    a, e, i = _check_elements(a, e, i, body)
    raan, argp, nu = _check_angles(raan, argp, nu)
    return _elements_to_eci(a, e, i, raan, argp, nu, body)


# As for the frame conversions (see _frames._leader_from_eci): the arithmetic after the
# checks as one compiled program; `body` is an argument (its constants traced, so a new
# value compiles nothing). Plain `jax.jit`, which traces every leaf, Python floats
# included: these take no disturbance, whose non-array leaves need the frame
# conversions' `eqx.filter_jit` (and there `_relative._numeric` for the body).
@jax.jit
def _elements_to_eci(a, e, i, raan, argp, nu, body):
    r, v_r, v_t = _elements_to_plane(a, e, nu, body.mu)
    c = lvlh_to_eci_matrix(raan, i, argp + nu)
    # Radial and along-track unit vectors are the first two LVLH columns.
    x_hat, y_hat = c[..., :, 0], c[..., :, 1]
    return r[..., None] * x_hat, v_r[..., None] * x_hat + v_t[..., None] * y_hat


def eci_to_elements(
    r: Float[ArrayLike, "*batch 3"], v: Float[ArrayLike, "*batch 3"], body: Body = EARTH
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Osculating classical elements from an ECI state.

    **Arguments:** `r` (km), `v` (km/s), shape `(*batch, 3)`.

    **Returns:** `(a, e, i, raan, argp, nu)`, each `(*batch)`; km and rad. For
    equatorial orbits the node, and for circular orbits the perigee, are undefined:
    some direction is returned such that `elements_to_eci` reproduces the state.

    Raises `ValueError` for a rectilinear state (v = 0 or parallel to r), which has no
    orbit plane.
    """
    r, v = check_eci_state(r, v)
    return _eci_to_elements(r, v, body)


@jax.jit
def _eci_to_elements(r, v, body):
    mu = body.mu
    rn = jnp.linalg.norm(r, axis=-1)
    raan, inc, u, h = _orbit_angles(r, v)
    rv = jnp.sum(r * v, -1)
    e_cos = h**2 / (mu * rn) - 1
    e_sin = rv * h / (mu * rn)
    e = jnp.hypot(e_cos, e_sin)
    nu = jnp.arctan2(e_sin, e_cos)
    a = h**2 / (mu * (1 - e**2))
    return a, e, inc, raan, _wrap(u - nu), nu


def leader_from_elements(
    a: ArrayLike,
    e: ArrayLike,
    i: ArrayLike,
    raan: ArrayLike,
    argp: ArrayLike,
    nu: ArrayLike,
    body: Body = EARTH,
) -> Float[Array, "*batch 6"]:
    """Leader state (r, vx, h, raan, inc, theta) from osculating classical elements.

    Same arguments as `elements_to_eci`; returns `(*batch, 6)` with theta = argp + nu
    (not wrapped).
    """
    a, e, i, raan, argp, nu = jnp.broadcast_arrays(
        *(jnp.asarray(x) for x in (a, e, i, raan, argp, nu))
    )
    a, e, i = _check_elements(a, e, i, body)
    raan, argp, nu = _check_angles(raan, argp, nu)
    return _leader_from_elements(a, e, i, raan, argp, nu, body)


@jax.jit
def _leader_from_elements(a, e, i, raan, argp, nu, body):
    r, v_r, v_t = _elements_to_plane(a, e, nu, body.mu)
    return jnp.stack([r, v_r, r * v_t, raan, i, argp + nu], axis=-1)


def leader_mean_motion(leader: Float[ArrayLike, "*batch 6"], body: Body = EARTH):
    """Mean motion sqrt(mu / a^3), rad/s, of the osculating orbit of a leader state."""
    leader = jnp.asarray(leader)
    check_last_axis(leader, 6, "leader")
    return _mean_motion(leader, body)


@jax.jit
def _mean_motion(leader, body):
    a = _leader_elements(leader, body)[0]
    return jnp.sqrt(body.mu / a**3)


def leader_elements(leader: Float[ArrayLike, "*batch 6"], body: Body = EARTH):
    """Osculating (a, e, i, raan, argp, nu) of a leader state, each `(*batch)`."""
    leader = jnp.asarray(leader)
    check_last_axis(leader, 6, "leader")
    return _leader_elements(leader, body)


@jax.jit
def _leader_elements(leader, body):
    r, vx, h, raan, inc, theta = jnp.moveaxis(leader, -1, 0)
    e_cos, e_sin, a = orbit_shape(r, vx, h, body.mu)
    e = jnp.hypot(e_cos, e_sin)
    nu = jnp.arctan2(e_sin, e_cos)
    return a, e, inc, raan, _wrap(theta - nu), nu


def orbit_shape(r, vx, h, mu):
    """(e cos nu, e sin nu, a (km)) of the osculating orbit from r (km), vx (km/s), h
    (km^2/s); plain arithmetic, so numpy floats give numpy floats (no dispatch)."""
    e_cos = h**2 / (mu * r) - 1
    e_sin = vx * h / mu
    return e_cos, e_sin, h**2 / (mu * (1 - (e_cos**2 + e_sin**2)))
