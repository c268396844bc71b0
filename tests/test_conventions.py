"""Local orbital frames (RTN, CCSDS LVLH, TNW, NTW) against axes built in numpy from
the leader's ECI r, v, and against time derivatives along an ECI propagation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

FRAMES = ["lvlh", "rtn", "rsw", "ric", "hill", "qsw", "ccsds_lvlh", "tnw", "ntw"]


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _d_unit(x, dx):
    # d/dt (x / |x|)
    u = _unit(x)
    return (dx - np.sum(u * dx, -1, keepdims=True) * u) / np.linalg.norm(x, axis=-1, keepdims=True)


def numpy_axes(frame, r, v):
    """Rows: the frame's axes in ECI, and their time derivatives, from r, v, a(r)."""
    a = ref.j2_accel(r)
    h, dh = np.cross(r, v), np.cross(r, a)
    rh, drh = _unit(r), _d_unit(r, v)
    hh, dhh = _unit(h), _d_unit(h, dh)
    vh, dvh = _unit(v), _d_unit(v, a)
    if frame in ("lvlh", "rtn", "rsw", "ric", "hill", "qsw"):
        t = np.cross(hh, rh)
        dt = np.cross(dhh, rh) + np.cross(hh, drh)
        return np.stack([rh, t, hh]), np.stack([drh, dt, dhh])
    if frame == "ccsds_lvlh":
        z, dz = -rh, -drh
        y, dy = -hh, -dhh
        x, dx = np.cross(y, z), np.cross(dy, z) + np.cross(y, dz)
        return np.stack([x, y, z]), np.stack([dx, dy, dz])
    if frame == "tnw":
        n = np.cross(hh, vh)
        dn = np.cross(dhh, vh) + np.cross(hh, dvh)
        return np.stack([vh, n, hh]), np.stack([dvh, dn, dhh])
    if frame == "ntw":
        n = np.cross(vh, hh)
        dn = np.cross(dvh, hh) + np.cross(vh, dhh)
        return np.stack([n, vh, hh]), np.stack([dn, dvh, dhh])
    raise AssertionError(frame)


@pytest.fixture(scope="module")
def scene():
    # An eccentric, inclined leader so that TNW differs from RTN (flight-path angle ~5 deg).
    r_l, v_l = ref.kepler_to_eci(8000.0, 0.1, np.radians(51.6), 0.4, 1.1, 0.8)
    r_f, v_f = ref.bounded_followers(r_l, v_l, [0.3, 2.0, 15.0], seed=4)
    leader = np.asarray(fj.leader_from_eci(jnp.asarray(r_l), jnp.asarray(v_l)))
    rel = ref.relative_lvlh(r_l, v_l, r_f, v_f)
    return r_l, v_l, r_f, v_f, leader, rel


@pytest.mark.parametrize("frame", FRAMES)
def test_matches_numpy_axes_from_eci(scene, frame):
    r_l, v_l, r_f, v_f, leader, rel = scene
    axes, d_axes = numpy_axes(frame, r_l, v_l)
    dr, dv = r_f - r_l, v_f - v_l
    pos = dr @ axes.T
    vel_inertial = dv @ axes.T
    vel_rotating = vel_inertial + dr @ d_axes.T
    got = np.asarray(fj.relative_to_frame(leader, rel, frame))
    got_i = np.asarray(fj.relative_to_frame(leader, rel, frame, velocity="inertial"))
    np.testing.assert_allclose(got[:, :3], pos, rtol=0, atol=1e-11)
    np.testing.assert_allclose(got[:, 3:], vel_rotating, rtol=0, atol=1e-13)
    np.testing.assert_allclose(got_i[:, :3], pos, rtol=0, atol=1e-11)
    np.testing.assert_allclose(got_i[:, 3:], vel_inertial, rtol=0, atol=1e-13)
    m = np.asarray(fj.local_frame_rotation(leader, frame))
    np.testing.assert_allclose(m, axes @ ref.lvlh_basis(r_l, v_l).T, rtol=0, atol=1e-14)


@pytest.mark.parametrize("frame", ["ccsds_lvlh", "tnw", "ntw"])
def test_rotating_velocity_is_the_time_derivative_along_an_eci_propagation(scene, frame):
    # Fourth-order central differences of the target-frame coordinates along a scipy J2
    # propagation of leader and followers: the "rotating" velocity is what a user
    # differencing positions in that frame sees. (Truncation ~ dt^4 x^(5) / 30 ~ 1e-13.)
    r_l, v_l, r_f, v_f, leader, rel = scene
    dt = 0.5
    ts = dt * np.arange(5.0)
    rl, vl, rf, vf = ref.propagate_formation_eci(r_l, v_l, r_f, v_f, ts, rtol=1e-13)
    pos = [(rf[k] - rl[k]) @ numpy_axes(frame, rl[k], vl[k])[0].T for k in range(5)]
    fd = (-pos[4] + 8 * pos[3] - 8 * pos[1] + pos[0]) / (12 * dt)
    lead_mid = np.asarray(fj.leader_from_eci(jnp.asarray(rl[2]), jnp.asarray(vl[2])))
    rel_mid = ref.relative_lvlh(rl[2], vl[2], rf[2], vf[2])
    got = np.asarray(fj.relative_to_frame(lead_mid, rel_mid, frame))[:, 3:]
    np.testing.assert_allclose(got, fd, rtol=0, atol=1e-11)


@pytest.mark.parametrize("velocity", ["rotating", "inertial"])
@pytest.mark.parametrize("frame", FRAMES)
def test_round_trip(scene, frame, velocity):
    *_, leader, rel = scene
    there = fj.relative_to_frame(leader, rel, frame, velocity=velocity)
    back = fj.relative_from_frame(leader, there, frame, velocity=velocity)
    np.testing.assert_allclose(np.asarray(back), rel, rtol=0, atol=1e-14)


def test_ccsds_lvlh_axes_are_a_fixed_relabelling(scene):
    *_, leader, rel = scene
    got = np.asarray(fj.relative_to_frame(leader, rel, "ccsds_lvlh"))
    # x_ccsds = y (along), y_ccsds = -z (anti-normal), z_ccsds = -x (nadir).
    expect = np.stack([rel[:, 1], -rel[:, 2], -rel[:, 0], rel[:, 4], -rel[:, 5], -rel[:, 3]], -1)
    np.testing.assert_array_equal(got, expect)


def test_broadcasts_over_a_trajectory_and_jits():
    leader0 = fj.leader_from_elements(7078.137, 0.05, 0.8, 0.1, 0.2, 0.3)
    rel0 = jnp.array([[0.5, 0.0, 1.0, 0.0, -1e-3, 0.0], [0.0, 1.0, 0.0, 5e-4, 0.0, 1e-3]])
    traj = fj.propagate(leader0, rel0, jnp.linspace(0.0, 3000.0, 7))
    f = jax.jit(lambda lead, rel: fj.relative_to_frame(lead, rel, "tnw"))
    out = f(traj.leader[:, None], traj.relative)
    assert out.shape == (7, 2, 6)
    loop = np.stack(
        [fj.relative_to_frame(traj.leader[k], traj.relative[k], "tnw") for k in range(7)]
    )
    np.testing.assert_allclose(np.asarray(out), loop, rtol=0, atol=1e-15)
    back = fj.relative_from_frame(traj.leader[:, None], out, "TNW")
    np.testing.assert_allclose(np.asarray(back), np.asarray(traj.relative), rtol=0, atol=1e-14)


def test_bad_arguments_name_themselves():
    leader = fj.leader_from_elements(7078.137, 0.0, 0.8, 0.0, 0.0, 0.0)
    rel = jnp.zeros(6)
    with pytest.raises(ValueError, match="frame must be one of .*'vnc'"):
        fj.relative_to_frame(leader, rel, "vnc")
    with pytest.raises(ValueError, match="velocity must be one of .*'relative'"):
        fj.relative_from_frame(leader, rel, "rtn", velocity="relative")
    with pytest.raises(ValueError, match=r"rel must have shape \(\.\.\., 6\)"):
        fj.relative_to_frame(leader, jnp.zeros(3), "rtn")
    assert set(fj.LOCAL_FRAMES) == set(FRAMES)
