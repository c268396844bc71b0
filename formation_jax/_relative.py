"""Follower ECI state <-> LVLH relative state (x, y, z, x', y', z').

The relative velocity is the derivative seen in the rotating LVLH frame:
C^T (v_f - v_l) = rho' + w x rho, with w = (w_x, 0, w_z) the frame's angular velocity,
whose w_x comes from J2 (the out-of-plane acceleration of the leader).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._disturbance import as_formation_disturbance
from ._dynamics import _leader_kinematics
from ._frames import _eci_from_leader, _leader_from_eci, check_eci_state, lvlh_to_eci_matrix
from ._validate import check_last_axis, require_finite


def lvlh_angular_velocity(
    leader: Float[ArrayLike, "*batch 6"], body: Body = EARTH, *, t=0.0, disturbance=None
):
    """Angular velocity (w_x, w_z), rad/s, of the LVLH frame of a J2 leader state.

    With `disturbance` (a model or `FormationDisturbance`; its leader part counts) at
    time `t` (s, broadcast against `*batch`), w_x includes the leader's out-of-plane
    disturbance: w_x = r (a_dz - dU/dz) / h.

    Returns two arrays of shape `(*batch)`; the y component is identically zero.
    """
    leader = jnp.asarray(leader)
    r, _, h, _, inc, theta = jnp.moveaxis(leader, -1, 0)
    w_x = -body.k_j2 * jnp.sin(2 * inc) * jnp.sin(theta) / (h * r**3)
    if disturbance is not None:
        w_x = _disturbed_w_x(leader, body, t, disturbance, w_x)
    return w_x, h / r**2


def _disturbed_w_x(leader, body, t, disturbance, w_x):
    model = as_formation_disturbance(disturbance).leader
    if model is None:
        return w_x
    batch = leader.shape[:-1]
    times = jnp.broadcast_to(jnp.asarray(t, leader.dtype), batch).reshape(-1)
    one = jax.vmap(lambda tt, lead: _leader_kinematics(tt, lead, body, model).w_x)
    return one(times, leader.reshape(-1, 6)).reshape(batch)


def _omega_cross(w_x, w_z, rho):
    # (w_x, 0, w_z) x (x, y, z)
    x, y, z = rho[..., 0], rho[..., 1], rho[..., 2]
    return jnp.stack([-w_z * y, w_z * x - w_x * z, w_x * y], axis=-1)


def relative_from_eci(
    r_leader: Float[ArrayLike, "*batch 3"],
    v_leader: Float[ArrayLike, "*batch 3"],
    r_follower: Float[ArrayLike, "*batch 3"],
    v_follower: Float[ArrayLike, "*batch 3"],
    body: Body = EARTH,
    *,
    t=0.0,
    disturbance=None,
) -> Float[Array, "*batch 6"]:
    """LVLH relative state of a follower from the ECI states of leader and follower.

    **Arguments:** positions (km) and velocities (km/s), `(..., 3)`; leading axes
    broadcast (pass the leader as `(3,)` and followers as `(N, 3)` for one leader).

    **Returns:** `(*batch, 6)`: (x, y, z) km and (x', y', z') km/s, the rotating-frame
    derivative.

    With `disturbance` (the model given to `propagate`) at time `t` (s), the frame's
    w_x includes the leader's disturbance, as in the propagation.
    """
    r_f, v_f = jnp.asarray(r_follower), jnp.asarray(v_follower)
    check_last_axis(r_f, 3, "r_follower")
    check_last_axis(v_f, 3, "v_follower")
    r_f = require_finite(r_f, "r_follower")
    v_f = require_finite(v_f, "v_follower")
    # Checked here so that the messages name these arguments, not leader_from_eci's.
    r_l, v_l = check_eci_state(r_leader, v_leader, "r_leader", "v_leader")
    return _relative_from_eci(r_l, v_l, r_f, v_f, _numeric(body), jnp.asarray(t), disturbance)


def _numeric(body: Body) -> Body:
    """`body` with its constants as arrays, so that the compiled conversions take them
    as arguments: as Python floats they would be static, and each new value a new
    compilation."""
    return jax.tree.map(jnp.asarray, body)


@eqx.filter_jit  # one program (see _frames._leader_from_eci); the disturbance is a pytree
def _relative_from_eci(r_l, v_l, r_f, v_f, body, t, disturbance):
    leader = _leader_from_eci(r_l, v_l)
    c = lvlh_to_eci_matrix(leader[..., 3], leader[..., 4], leader[..., 5])
    w_x, w_z = lvlh_angular_velocity(leader, body, t=t, disturbance=disturbance)
    rho = jnp.einsum("...ji,...j->...i", c, r_f - r_l)
    drho = jnp.einsum("...ji,...j->...i", c, v_f - v_l) - _omega_cross(w_x, w_z, rho)
    return jnp.concatenate([rho, drho], axis=-1)


def eci_from_relative(
    leader: Float[ArrayLike, "*batch 6"],
    rel: Float[ArrayLike, "*batch 6"],
    body: Body = EARTH,
    *,
    t=0.0,
    disturbance=None,
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3"]]:
    """ECI position (km) and velocity (km/s) of a follower from the leader state
    (r, vx, h, raan, inc, theta) and the follower's LVLH relative state.

    Leading axes of `leader` and `rel` broadcast. `t`, `disturbance`: as for
    `relative_from_eci`. **Returns:** `(r, v)`, each `(*batch, 3)`.
    """
    leader, rel = jnp.asarray(leader), jnp.asarray(rel)
    check_last_axis(leader, 6, "leader")
    check_last_axis(rel, 6, "rel")
    leader = require_finite(leader, "leader")
    rel = require_finite(rel, "rel")
    return _eci_from_relative(leader, rel, _numeric(body), jnp.asarray(t), disturbance)


@eqx.filter_jit
def _eci_from_relative(leader, rel, body, t, disturbance):
    r_l, v_l = _eci_from_leader(leader)
    c = lvlh_to_eci_matrix(leader[..., 3], leader[..., 4], leader[..., 5])
    w_x, w_z = lvlh_angular_velocity(leader, body, t=t, disturbance=disturbance)
    rho, drho = rel[..., :3], rel[..., 3:]
    v_rel = drho + _omega_cross(w_x, w_z, rho)
    # `c` may have fewer leading axes than `rel`; einsum broadcasts them.
    return (
        r_l + jnp.einsum("...ij,...j->...i", c, rho),
        v_l + jnp.einsum("...ij,...j->...i", c, v_rel),
    )
