"""Invariants of zonal J2 motion: the energy (with the J2 potential) and the polar
component of angular momentum H_Z of every satellite are constant. The library's
trajectory is converted back to ECI and the invariants are evaluated by plain numpy
(reference.energy, reference.polar_angular_momentum)."""

import numpy as np
import pytest
import reference as ref

import formation_jax as fj

SEPS = (0.1, 1.0, 10.0, 50.0, 50.0, 50.0)


@pytest.fixture(
    scope="module",
    params=[(6378.137 + 700.0, 1e-3, 51.6), (6687.0 / 0.26, 0.74, 63.0)],
    ids=["leo", "e0.74"],
)
def eci_trajectory(request):
    """ECI states (T, 1 + N, 3) of leader and followers over 20 orbits, as propagated by
    the library at rtol 1e-11 (the invariants are checked to 1e-12 relative, far below
    what the default 1 mm accuracy target needs)."""
    a, e, inc = request.param
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.4, 2.0, 0.3)
    r_f, v_f = ref.bounded_followers(r_l, v_l, SEPS, seed=5)
    ts = np.linspace(0.0, 20 * 2 * np.pi * np.sqrt(a**3 / ref.MU), 97)
    traj = fj.propagate(fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f), ts,
                        rtol=1e-11, atol=1e-12)
    rl, vl = fj.eci_from_leader(traj.leader)
    rf, vf = traj.follower_eci()
    r = np.concatenate([np.asarray(rl)[:, None], np.asarray(rf)], axis=1)
    v = np.concatenate([np.asarray(vl)[:, None], np.asarray(vf)], axis=1)
    return r, v


def test_energy_of_each_satellite_is_conserved(eci_trajectory):
    energy = ref.energy(*eci_trajectory)  # (T, 1 + N); column 0 is the leader
    drift = np.abs(energy / energy[0] - 1).max(axis=0)
    assert np.all(drift < 1e-10), f"relative energy drift per satellite {drift}"


def test_polar_angular_momentum_of_each_satellite_is_conserved(eci_trajectory):
    h_z = ref.polar_angular_momentum(*eci_trajectory)
    drift = np.abs(h_z / h_z[0] - 1).max(axis=0)
    assert np.all(drift < 1e-10), f"relative H_Z drift per satellite {drift}"


def test_follower_minus_leader_invariants_are_conserved(eci_trajectory):
    """A stricter form: the followers' invariants minus the leader's. Errors of the
    leader's own propagation cancel here, so this isolates the relative dynamics; 1e-12
    of the orbit's energy corresponds to a velocity error of about 4e-12 km/s, which would
    drift a follower by ~1 mm over 20 LEO orbits."""
    r, v = eci_trajectory
    energy = ref.energy(r, v)
    h_z = ref.polar_angular_momentum(r, v)
    d_energy = energy[:, 1:] - energy[:, :1]
    d_h_z = h_z[:, 1:] - h_z[:, :1]
    h = np.linalg.norm(np.cross(r[0, 0], v[0, 0]))
    assert np.abs(d_energy - d_energy[0]).max() < 1e-12 * abs(energy[0, 0])
    assert np.abs(d_h_z - d_h_z[0]).max() < 1e-12 * h
