"""The nonlinear model against an independent Cartesian ECI J2 truth.

Leader and followers are set up in ECI, propagated by plain scipy/heyoka code in
reference.py, and differenced into the leader's LVLH frame there; the library only
sees the initial states. Its relative positions must stay within 1 mm of the truth, at
the default tolerances, at every output time.
"""

import numpy as np
import pytest
import reference as ref

import formation_jax as fj

MM = 1e-6  # km


def _setup(a, e, inc, n_orbits, seps, seed, n_times, drifting=()):
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.7, 1.1, 0.2)
    r_f, v_f = ref.bounded_followers(r_l, v_l, seps, seed)
    if drifting:
        # Followers with unmatched velocities: they drift along-track, so separations
        # grow over the run.
        rng = np.random.default_rng(seed + 100)
        n = np.sqrt(ref.MU / a**3)
        d = rng.normal(size=(len(drifting), 3))
        u = rng.normal(size=(len(drifting), 3))
        s = np.asarray(drifting)[:, None]
        r_f = np.vstack([r_f, r_l + s * d / np.linalg.norm(d, axis=1, keepdims=True)])
        v_f = np.vstack([v_f, v_l + n * s * u / np.linalg.norm(u, axis=1, keepdims=True)])
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    # The grid is not commensurate with the period: outputs fall at all anomalies,
    # perigee passes included.
    ts = np.linspace(0.0, n_orbits * period, n_times)
    return r_l, v_l, r_f, v_f, ts


def _library(r_l, v_l, r_f, v_f, ts, **kwargs):
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    traj = fj.propagate(leader0, rel0, ts, **kwargs)
    assert bool(traj.succeeded)
    return np.asarray(traj.relative)


def _position_errors(rel, truth):
    return np.linalg.norm(rel[..., :3] - truth[..., :3], axis=-1)


# (name, a km, e, inclination deg): LEO at 700 km altitude, the deck's eccentric
# close-approach orbit (perigee 6687 km) and its high orbit (perigee 20000.1 km).
CASES = [
    ("leo_i45", 6378.137 + 700.0, 1e-3, 45.0),
    ("leo_i98", 6378.137 + 700.0, 1e-3, 98.0),
    ("leo_i1", 6378.137 + 700.0, 1e-3, 1.0),
    ("ecc_e0.2", 6687.0 / 0.8, 0.2, 63.0),
    ("high_e0.2", 20000.1 / 0.8, 0.2, 30.0),
]
SEPS = (0.1, 1.0, 10.0, 50.0)


@pytest.mark.parametrize("name,a,e,inc", CASES, ids=[c[0] for c in CASES])
def test_nonlinear_matches_eci_truth_10_orbits(name, a, e, inc):
    r_l, v_l, r_f, v_f, ts = _setup(
        a, e, inc, 10, SEPS, seed=len(name), n_times=73, drifting=(1.0,)
    )
    rel = _library(r_l, v_l, r_f, v_f, ts)
    # DOP853 on the leader and each follower's ECI offset (reference.relative_truth); at
    # rtol 3e-14 this is converged far below 1 mm (absolute states at 1e-13 are not, at
    # high e).
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts, rtol=3e-14)
    err = _position_errors(rel, truth)
    assert err.max() < 1 * MM, f"{name}: max error per follower (mm) {err.max(0) / MM}"
    # The comparison is meaningful: the followers really are at these separations.
    sep0 = np.linalg.norm(truth[0, :, :3], axis=-1)
    assert np.allclose(sep0, SEPS + (1.0,))


@pytest.mark.parametrize(
    "a,e,inc",
    [(6687.0 / 0.26, 0.74, 63.0), (6378.137 + 700.0, 1e-3, 51.6)],
    ids=["e0.74", "leo"],
)
def test_default_tolerances_1mm_over_20_orbits(a, e, inc):
    """The documented default-accuracy claim: 1 mm over 20 orbits for separations up to
    50 km, in LEO and at e = 0.74, against an extended-precision truth."""
    seps = (0.1, 1.0, 10.0, 50.0, 50.0, 50.0)
    r_l, v_l, r_f, v_f, ts = _setup(a, e, inc, 20, seps, seed=3, n_times=97)
    rel = _library(r_l, v_l, r_f, v_f, ts)
    r, v = ref.propagate_eci_extended(np.vstack([r_l, r_f]), np.vstack([v_l, v_f]), ts)
    # Differenced in long double, then rounded.
    truth = np.asarray(ref.relative_lvlh(r[:, :1], v[:, :1], r[:, 1:], v[:, 1:]), float)
    err = _position_errors(rel, truth)
    assert err.max() < 1 * MM, f"max error per follower (mm) {err.max(0) / MM}"


def test_zero_j2_reproduces_two_body_relative_motion():
    """With J2 = 0 the model must be exact two-body relative motion: compare with
    Kepler's equation solved in closed form for leader and followers."""
    a, e = 9500.0, 0.3
    r_l, v_l, r_f, v_f, ts = _setup(a, e, 60.0, 10, SEPS, seed=11, n_times=73, drifting=(1.0,))
    two_body = fj.Body(mu=ref.MU, radius=ref.RE, j2=0.0)
    leader0 = fj.leader_from_eci(r_l, v_l, two_body)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f, two_body)
    traj = fj.propagate(leader0, rel0, ts, body=two_body)
    r, v = ref.kepler_propagate(np.vstack([r_l, r_f]), np.vstack([v_l, v_f]), ts)
    truth = ref.relative_lvlh(r[:, :1], v[:, :1], r[:, 1:], v[:, 1:], j2=0.0)
    err = _position_errors(np.asarray(traj.relative), truth)
    assert err.max() < 1 * MM, f"max error per follower (mm) {err.max(0) / MM}"
    # Without J2 the leader's orbit plane is fixed and h is constant.
    leader = np.asarray(traj.leader)
    assert np.abs(leader[:, 2] / leader[0, 2] - 1).max() < 1e-12
    assert np.abs(leader[:, 3:5] - leader[0, 3:5]).max() < 1e-12
    # J2 moves these followers by far more than 1 mm, so the check can tell the models apart.
    with_j2 = fj.propagate(leader0, rel0, ts)
    assert _position_errors(np.asarray(with_j2.relative), truth).max() > 1000 * MM
