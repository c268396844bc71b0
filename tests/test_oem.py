"""CCSDS OEM export and import of a Trajectory (needs the `oem` extra)."""

import sys

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

oem = pytest.importorskip("oem")
atime = pytest.importorskip("astropy.time")

EPOCH = "2026-03-20T12:00:00"


@pytest.fixture(scope="module")
def scene():
    # The formation is built from ECI states so that the files can be checked against
    # them and against a scipy ECI propagation, not against the library's own output.
    r_l, v_l = ref.kepler_to_eci(7078.137, 0.01, np.radians(45.0), 0.3, 0.5, 0.2)
    r_f, v_f = ref.bounded_followers(r_l, v_l, [0.2, 1.5, 8.0], seed=11)
    leader0 = fj.leader_from_eci(jnp.asarray(r_l), jnp.asarray(v_l))
    rel0 = jnp.asarray(ref.relative_lvlh(r_l, v_l, r_f, v_f))
    period = 2 * np.pi * np.sqrt(7078.137**3 / ref.MU)
    ts = np.linspace(0.0, 2 * period, 41)
    traj = fj.propagate(leader0, rel0, jnp.asarray(ts))
    return r_l, v_l, r_f, v_f, ts, traj


@pytest.mark.parametrize("file_format", ["kvn", "xml"])
def test_round_trip_through_the_files(scene, tmp_path, file_format):
    *_, ts, traj = scene
    paths = fj.write_oem(traj, tmp_path, EPOCH, frame="GCRF", file_format=file_format)
    assert [p.name for p in paths] == ["leader.oem"] + [f"follower_{k}.oem" for k in (1, 2, 3)]
    back = fj.trajectory_from_oem(paths[0], paths[1:], EPOCH)
    assert back.relative.shape == traj.relative.shape
    # Epochs are written to the microsecond.
    np.testing.assert_allclose(np.asarray(back.ts), ts, rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(back.relative[..., :3]), np.asarray(traj.relative[..., :3]), rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(back.relative[..., 3:]), np.asarray(traj.relative[..., 3:]), rtol=0, atol=1e-12
    )
    # Leader: r, vx, h, raan, inc, theta (theta unwrapped over the two orbits).
    # Per component: km, km/s, km^2/s, rad.
    err = np.abs(np.asarray(back.leader) - np.asarray(traj.leader)).max(axis=0)
    assert np.all(err < np.array([1e-9, 1e-12, 1e-8, 1e-12, 1e-12, 1e-12])), err


def test_files_read_by_the_oem_package_hold_the_eci_trajectory(scene, tmp_path):
    r_l, v_l, r_f, v_f, ts, traj = scene
    paths = fj.write_oem(traj, tmp_path, EPOCH, frame="EME2000", names=["CHIEF", "D1", "D2", "D3"])
    t0 = atime.Time(EPOCH, scale="utc")
    rl, vl, rf, vf = ref.propagate_formation_eci(r_l, v_l, r_f, v_f, ts)
    truths = [(rl, vl)] + [(rf[:, k], vf[:, k]) for k in range(3)]
    names = ["CHIEF", "D1", "D2", "D3"]
    for path, name, (r_true, v_true) in zip(paths, names, truths, strict=True):
        message = oem.OrbitEphemerisMessage.open(path)
        (segment,) = list(message.segments)
        meta = segment.metadata
        assert (meta["OBJECT_NAME"], meta["REF_FRAME"], meta["CENTER_NAME"]) == (
            name,
            "EME2000",
            "EARTH",
        )
        assert meta["TIME_SYSTEM"] == "UTC"
        assert message.header["CCSDS_OEM_VERS"] == "2.0"
        states = list(segment.states)
        assert len(states) == ts.size
        dt = np.array([(s.epoch - t0).sec for s in states])
        np.testing.assert_allclose(dt, ts, rtol=0, atol=1e-6)
        pos = np.stack([s.position for s in states])
        vel = np.stack([s.velocity for s in states])
        # First state: the ECI state the formation was built from.
        np.testing.assert_allclose(pos[0], r_true[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(vel[0], v_true[0], rtol=0, atol=1e-12)
        # Later states: the scipy ECI J2 propagation, to the propagation accuracy (1 mm).
        np.testing.assert_allclose(pos, r_true, rtol=0, atol=1e-6)
        np.testing.assert_allclose(vel, v_true, rtol=0, atol=1e-9)


def test_epoch_is_the_date_of_t_zero(scene, tmp_path):
    *_, traj = scene
    shifted = fj.propagate(traj.leader[0], traj.relative[0], jnp.array([60.0, 120.0, 180.5]))
    (path, *_) = fj.write_oem(shifted, tmp_path, EPOCH)
    eph = fj.read_oem(path)
    assert eph.epoch == "2026-03-20T12:01:00.000000"
    np.testing.assert_allclose(eph.ts, [0.0, 60.0, 120.5], rtol=0, atol=1e-9)
    eph = fj.read_oem(path, epoch=EPOCH)
    np.testing.assert_allclose(eph.ts, [60.0, 120.0, 180.5], rtol=0, atol=1e-9)
    assert eph.position.shape == (3, 3) and eph.velocity.shape == (3, 3)


def test_bad_arguments(scene, tmp_path):
    *_, traj = scene
    with pytest.raises(ValueError, match="time_system must be one of .*'GPS'"):
        fj.write_oem(traj, tmp_path, EPOCH, time_system="GPS")
    with pytest.raises(ValueError, match="epoch is not a valid date: 'yesterday'"):
        fj.write_oem(traj, tmp_path, "yesterday")
    with pytest.raises(ValueError, match="names must hold 4 distinct names"):
        fj.write_oem(traj, tmp_path, EPOCH, names=["A", "B"])
    with pytest.raises(ValueError, match="file_format must be"):
        fj.write_oem(traj, tmp_path, EPOCH, file_format="json")
    paths = fj.write_oem(traj, tmp_path, EPOCH)
    with pytest.raises(ValueError, match="follower_paths must be a list"):
        fj.trajectory_from_oem(paths[0], paths[1])


def test_missing_extra_says_what_to_install(scene, tmp_path, monkeypatch):
    *_, traj = scene
    monkeypatch.setitem(sys.modules, "oem", None)
    with pytest.raises(ImportError, match=r"formation-jax\[oem\]"):
        fj.write_oem(traj, tmp_path, EPOCH)
