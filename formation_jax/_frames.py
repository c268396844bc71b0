"""Rotations between ECI and the leader's LVLH frame, and the leader state <-> ECI."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._validate import (
    array_namespace,
    check_last_axis,
    host_values,
    require,
    require_finite,
    warn_if_low_precision,
)


def lvlh_to_eci_matrix(
    raan: ArrayLike, inc: ArrayLike, theta: ArrayLike
) -> Float[Array, "*batch 3 3"]:
    """The ECI <- LVLH rotation C = R3(raan) R1(inc) R3(theta).

    **Arguments:** right ascension of the ascending node, inclination and argument of
    latitude, rad, each of shape `(*batch)` (broadcast together).

    **Returns:** `(*batch, 3, 3)`; columns are the LVLH x (radial), y (along-track) and
    z (orbit normal) axes in ECI.
    """
    cO, sO = jnp.cos(raan), jnp.sin(raan)
    cI, sI = jnp.cos(inc), jnp.sin(inc)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cO, sO, cI, sI, ct, st = jnp.broadcast_arrays(cO, sO, cI, sI, ct, st)
    row0 = jnp.stack([cO * ct - cI * sO * st, -cO * st - cI * sO * ct, sI * sO], axis=-1)
    row1 = jnp.stack([sO * ct + cI * cO * st, cI * cO * ct - sO * st, -cO * sI], axis=-1)
    row2 = jnp.stack([sI * st, sI * ct, cI], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2)


def _orbit_angles(r, v):
    """(raan, inc, u) of the orbit plane through r, v, using atan2 throughout so that
    inclinations near 0 and 180 deg keep full precision. For an equatorial orbit the
    node is undefined; atan2 then picks some direction and u is measured from it, which
    is all a round trip needs."""
    hvec = jnp.cross(r, v)
    hx, hy, hz = hvec[..., 0], hvec[..., 1], hvec[..., 2]
    h_xy = jnp.hypot(hx, hy)
    h = jnp.linalg.norm(hvec, axis=-1)
    inc = jnp.arctan2(h_xy, hz)
    raan = jnp.arctan2(hx, -hy)
    node = jnp.stack([jnp.cos(raan), jnp.sin(raan), jnp.zeros_like(raan)], axis=-1)
    # In-plane direction 90 deg ahead of the node: h_hat x node.
    ahead = jnp.cross(hvec, node) / h[..., None]
    u = jnp.arctan2(jnp.sum(r * ahead, -1), jnp.sum(r * node, -1))
    return raan, inc, u, h


def leader_from_eci(
    r: Float[ArrayLike, "*batch 3"], v: Float[ArrayLike, "*batch 3"], body: Body = EARTH
) -> Float[Array, "*batch 6"]:
    """Leader state (r, vx, h, raan, inc, theta) from an ECI position and velocity.

    **Arguments:** `r` (km) and `v` (km/s), shape `(*batch, 3)`. `body` is unused by the
    geometry but kept for a uniform signature.

    **Returns:** `(*batch, 6)`: radius km, radial velocity km/s, specific angular
    momentum km^2/s, raan rad, inclination rad, argument of latitude rad in (-pi, pi].

    Raises `ValueError` for a non-finite or zero `r`, or a rectilinear state (v = 0 or
    parallel to r).
    """
    del body
    r, v = check_eci_state(r, v)
    return _leader_from_eci(r, v)


# The conversions' arithmetic runs as one compiled program each, after the checks. Run
# op by op, each operation compiled on its own at its first use: `relative_from_eci` of
# 8 followers took 13.5-18.4 ms a warm call (90-120 ms with J3-J6, whose frame rate is
# a vmap) and ~2.5 s a first call (5.3-5.9 s); as one program 1.4-2.2 ms and 0.54-0.82 s
# (1.1-1.3 s) (two runs of benchmarks/bench_conversions.py, 2026-12-24).
@jax.jit
def _leader_from_eci(r, v):
    rn = jnp.linalg.norm(r, axis=-1)
    raan, inc, theta, h = _orbit_angles(r, v)
    vx = jnp.sum(r * v, -1) / rn
    return jnp.stack([rn, vx, h, raan, inc, theta], axis=-1)


def check_eci_state(r, v, r_name: str = "r", v_name: str = "v"):
    """An ECI position and velocity `(..., 3)` each, named as the caller's arguments:
    finite, |r| > 0, and not rectilinear. Returns them as arrays."""
    r, v = jnp.asarray(r), jnp.asarray(v)
    check_last_axis(r, 3, r_name)
    check_last_axis(v, 3, v_name)
    r = require_finite(r, r_name)
    v = require_finite(v, v_name)
    rn = array_namespace(r).linalg.norm(host_values(r), axis=-1)
    r = require(r, rn <= 0, f"{r_name}: position norm |{r_name}| must be > 0 km", shown=rn)
    return r, check_not_rectilinear(r, v, v_name)


def check_not_rectilinear(r, v, name: str = "v"):
    """Reject a velocity that is zero or (within 1e-9 rad) parallel to the position: such
    a state has no orbit plane, and its orbit falls through the centre."""
    xp = array_namespace(r, v)
    r_, v_ = (host_values(r), host_values(v)) if xp is np else (r, v)
    h = xp.linalg.norm(xp.cross(r_, v_), axis=-1)
    rv = xp.linalg.norm(r_, axis=-1) * xp.linalg.norm(v_, axis=-1)
    return require(
        v,
        h <= 1e-9 * rv,
        f"{name}: the orbit is rectilinear (velocity zero or along the position), "
        "angular momentum |r x v| must be > 0 km^2/s",
        shown=h,
    )


def check_leader0(leader0, body: Body, name: str = "leader0"):
    """An entry point's single leader state: shape (6,), a float32 warning, the value
    checks of `check_leader`; returns it as an array."""
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"{name} must have shape (6,), got shape {leader0.shape}")
    warn_if_low_precision(leader0, name)
    return check_leader(leader0, body, name)


def check_leader(leader, body: Body, name: str = "leader"):
    """Structural and value checks on a leader state; returns it."""
    leader = jnp.asarray(leader)
    check_last_axis(leader, 6, name)
    xp = array_namespace(leader, body.mu, body.radius)
    vals = host_values(leader) if xp is np else leader
    vals = require_finite(vals, name)
    r, vx, h = vals[..., 0], vals[..., 1], vals[..., 2]
    vals = require(vals, r <= 0, f"{name}: radius r must be > 0 km", shown=r)
    vals = require(vals, h <= 0, f"{name}: angular momentum h must be > 0 km^2/s", shown=h)
    p = h**2 / body.mu
    ecc = xp.hypot(p / r - 1.0, vx * h / body.mu)
    vals = require(
        vals, ecc >= 1, f"{name}: orbit must be elliptic, eccentricity e < 1", shown=ecc
    )
    r_perigee = p / (1.0 + ecc)
    vals = require(
        vals,
        r_perigee <= body.radius,
        f"{name}: perigee radius must exceed the body's radius {float(body.radius)} km"
        if not _traced(body.radius)
        else f"{name}: perigee radius must exceed the body's radius",
        shown=r_perigee,
    )
    # Concrete values were checked on the host; traced ones carry the checks with them.
    return leader if xp is np else vals


def _traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def eci_from_leader(
    leader: Float[ArrayLike, "*batch 6"], body: Body = EARTH
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3"]]:
    """ECI position (km) and velocity (km/s) of a leader state (r, vx, h, raan, inc, theta).

    **Returns:** `(r, v)`, each `(*batch, 3)`.
    """
    del body
    leader = jnp.asarray(leader)
    check_last_axis(leader, 6, "leader")
    return _eci_from_leader(leader)


@jax.jit
def _eci_from_leader(leader):
    r, vx, h, raan, inc, theta = jnp.moveaxis(leader, -1, 0)
    c = lvlh_to_eci_matrix(raan, inc, theta)
    zero = jnp.zeros_like(r)
    r_lvlh = jnp.stack([r, zero, zero], -1)
    v_lvlh = jnp.stack([vx, h / r, zero], -1)
    return jnp.einsum("...ij,...j->...i", c, r_lvlh), jnp.einsum("...ij,...j->...i", c, v_lvlh)
