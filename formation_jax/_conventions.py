"""Relative states in the local orbital frames other tools use.

This library's LVLH frame is x = r/|r| (radial, outward), z = h/|h| (orbit normal),
y = z x x (along-track, in the orbit plane). That is the frame called RTN, RSW, RIC,
Hill or QSW (Orekit) elsewhere. The other frames met in practice differ from it by a
rotation M (rows: the target frame's axes written in this LVLH frame):

- `"ccsds_lvlh"`: CCSDS "LVLH" (Orekit `LVLH_CCSDS`): z = -r/|r| (nadir),
  y = -h/|h|, x = y x z (along-track). M is constant.
- `"tnw"`: T = v/|v| (along the leader's inertial velocity), W = h/|h|, N = W x T
  (in-plane, pointing inward). M turns with the flight-path angle.
- `"ntw"` (Vallado): N = T x W (in-plane, outward), T, W as in TNW.

Velocities come in two kinds, chosen by `velocity=`:

- `"rotating"` (default, this library's convention): the time derivative of the
  target-frame coordinates, as a propagator in that frame sees it. For a frame that
  turns relative to this LVLH (TNW, NTW) it includes M' rho.
- `"inertial"`: the inertial velocity difference v_f - v_l resolved on the target
  frame's axes, M (rho' + w x rho), with w the LVLH angular velocity (J2 included).
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._dynamics import leader_derivative
from ._relative import _omega_cross, lvlh_angular_velocity
from ._validate import check_last_axis

# Frames whose axes coincide with this library's LVLH.
_SAME_AS_LVLH = ("lvlh", "rtn", "rsw", "ric", "hill", "qsw")
LOCAL_FRAMES = (*_SAME_AS_LVLH, "ccsds_lvlh", "tnw", "ntw")
"""Names accepted by `relative_to_frame`, `relative_from_frame` and `local_frame_rotation`."""
_VELOCITIES = ("rotating", "inertial")


def _check_frame(frame, name="frame"):
    if not isinstance(frame, str) or frame.lower() not in LOCAL_FRAMES:
        raise ValueError(f"{name} must be one of {LOCAL_FRAMES}, got {frame!r}")
    return frame.lower()


def _check_velocity(velocity):
    if velocity not in _VELOCITIES:
        raise ValueError(f"velocity must be one of {_VELOCITIES}, got {velocity!r}")
    return velocity


def _flight_path(leader, body):
    # sin and cos of the flight-path angle g (from the local horizontal towards r),
    # and its rate, from v_r = vx, v_t = h / r and the exact J2 leader derivative.
    r, vx, h = leader[..., 0], leader[..., 1], leader[..., 2]
    vt = h / r
    v2 = vx**2 + vt**2
    v = jnp.sqrt(v2)
    d = jnp.vectorize(lambda lead: leader_derivative(lead, body), signature="(6)->(6)")(leader)
    d_vx = d[..., 1]
    d_vt = d[..., 2] / r - h * vx / r**2
    g_dot = (vt * d_vx - vx * d_vt) / v2
    return vx / v, vt / v, g_dot


def _rotation_and_rate(frame, leader, body):
    """M (target <- LVLH) and dM/dt, each (*batch, 3, 3)."""
    batch = leader.shape[:-1]
    zero = jnp.zeros(batch, leader.dtype)
    one = jnp.ones(batch, leader.dtype)

    def mat(rows):
        return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)

    if frame in _SAME_AS_LVLH:
        m = mat([[one, zero, zero], [zero, one, zero], [zero, zero, one]])
        return m, jnp.zeros_like(m)
    if frame == "ccsds_lvlh":
        m = mat([[zero, one, zero], [zero, zero, -one], [-one, zero, zero]])
        return m, jnp.zeros_like(m)
    s, c, g_dot = _flight_path(leader, body)
    # T = (s, c, 0) in LVLH; in-plane normal N_tnw = W x T = (-c, s, 0).
    t_row, dt_row = [s, c, zero], [c * g_dot, -s * g_dot, zero]
    n_row, dn_row = [-c, s, zero], [s * g_dot, c * g_dot, zero]
    w_row, dw_row = [zero, zero, one], [zero, zero, zero]
    if frame == "tnw":
        return mat([t_row, n_row, w_row]), mat([dt_row, dn_row, dw_row])
    # NTW: N = T x W = -N_tnw.
    neg = [-e for e in n_row]
    dneg = [-e for e in dn_row]
    return mat([neg, t_row, w_row]), mat([dneg, dt_row, dw_row])


def local_frame_rotation(
    leader: Float[ArrayLike, "*batch 6"], frame: str
) -> Float[Array, "*batch 3 3"]:
    """The rotation M from this library's LVLH frame to another local orbital frame.

    **Arguments:**

    - `leader`: leader state (r km, vx km/s, h km^2/s, raan, inc, theta rad), `(*batch, 6)`.
    - `frame`: one of `"lvlh"`, `"rtn"`, `"rsw"`, `"ric"`, `"hill"`, `"qsw"` (all the
      same axes: M = I), `"ccsds_lvlh"`, `"tnw"`, `"ntw"` (case-insensitive).

    **Returns:** `(*batch, 3, 3)`; its rows are the target frame's axes in LVLH
    components, so `M @ rho_lvlh` gives target-frame coordinates.
    """
    frame = _check_frame(frame)
    leader = jnp.asarray(leader)
    check_last_axis(leader, 6, "leader")
    return _rotation_and_rate(frame, leader, EARTH)[0]  # M itself needs no body


def relative_to_frame(
    leader: Float[ArrayLike, "*batch 6"],
    rel: Float[ArrayLike, "*batch 6"],
    frame: str,
    *,
    velocity: str = "rotating",
    body: Body = EARTH,
) -> Float[Array, "*batch 6"]:
    """A follower's LVLH relative state expressed in another local orbital frame.

    **Arguments:**

    - `leader`: leader state (r, vx, h, raan, inc, theta), `(*batch, 6)`.
    - `rel`: this library's LVLH relative state (x, y, z km; x', y', z' km/s, the
      rotating-frame derivative), `(*batch, 6)`; leading axes broadcast with `leader`
      (pass a trajectory's leader as `traj.leader[:, None]` against `(T, N, 6)`).
    - `frame`: target frame, see `local_frame_rotation`.
    - `velocity`: `"rotating"` (time derivative of the target-frame coordinates) or
      `"inertial"` (v_follower - v_leader resolved on the target axes).
    - `body`: central body; its J2 enters the frame rates.

    **Returns:** `(*batch, 6)`: position km and velocity km/s in the target frame.
    """
    frame = _check_frame(frame)
    velocity = _check_velocity(velocity)
    leader, rel = jnp.asarray(leader), jnp.asarray(rel)
    check_last_axis(leader, 6, "leader")
    check_last_axis(rel, 6, "rel")
    m, m_dot = _rotation_and_rate(frame, leader, body)
    rho, drho = rel[..., :3], rel[..., 3:]
    pos = jnp.einsum("...ij,...j->...i", m, rho)
    if velocity == "rotating":
        vel = jnp.einsum("...ij,...j->...i", m, drho) + jnp.einsum("...ij,...j->...i", m_dot, rho)
    else:
        w_x, w_z = lvlh_angular_velocity(leader, body)
        vel = jnp.einsum("...ij,...j->...i", m, drho + _omega_cross(w_x, w_z, rho))
    return jnp.concatenate([pos, vel], axis=-1)


def relative_from_frame(
    leader: Float[ArrayLike, "*batch 6"],
    state: Float[ArrayLike, "*batch 6"],
    frame: str,
    *,
    velocity: str = "rotating",
    body: Body = EARTH,
) -> Float[Array, "*batch 6"]:
    """This library's LVLH relative state from a state given in another local frame.

    The inverse of `relative_to_frame`, with the same arguments; `state` is the
    position (km) and velocity (km/s) in `frame`, `(*batch, 6)`.

    **Returns:** `(*batch, 6)`: (x, y, z) km and the rotating-frame derivative
    (x', y', z') km/s in this library's LVLH frame.
    """
    frame = _check_frame(frame)
    velocity = _check_velocity(velocity)
    leader, state = jnp.asarray(leader), jnp.asarray(state)
    check_last_axis(leader, 6, "leader")
    check_last_axis(state, 6, "state")
    m, m_dot = _rotation_and_rate(frame, leader, body)
    pos, vel = state[..., :3], state[..., 3:]
    # M is orthogonal: M^-1 = M^T.
    rho = jnp.einsum("...ji,...j->...i", m, pos)
    if velocity == "rotating":
        drho = jnp.einsum("...ji,...j->...i", m, vel - jnp.einsum("...ij,...j->...i", m_dot, rho))
    else:
        w_x, w_z = lvlh_angular_velocity(leader, body)
        drho = jnp.einsum("...ji,...j->...i", m, vel) - _omega_cross(w_x, w_z, rho)
    return jnp.concatenate([rho, drho], axis=-1)
