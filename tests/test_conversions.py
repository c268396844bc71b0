"""Conversions between orbital elements, ECI states, leader states and LVLH relative
states: property tests over random orbits against round trips and the plain-numpy
references in reference.py."""

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_jax as fj

SETTINGS = settings(max_examples=60, deadline=None)
RE = ref.RE


def _inclinations():
    # Near-equatorial prograde and retrograde orbits are where the node is undefined
    # and arccos-style formulas lose precision, so they get their own share of draws.
    return st.one_of(
        st.just(0.0),
        st.floats(0.0, 1e-6),
        st.floats(np.pi - 1e-6, np.pi),
        st.just(np.pi),
        st.floats(0.0, np.pi),
    )


@st.composite
def orbits(draw):
    """(a, e, i, raan, argp, nu) with the perigee above the Earth's surface."""
    e = draw(st.one_of(st.just(0.0), st.floats(0.0, 1e-6), st.floats(0.0, 0.9)))
    r_perigee = draw(st.floats(RE + 100.0, 45000.0))
    angle = st.floats(-np.pi, np.pi)
    return (r_perigee / (1 - e), e, draw(_inclinations()), draw(angle), draw(angle), draw(angle))


@st.composite
def offsets(draw):
    """A follower's ECI offset from its leader: 10 m to 50 km, velocity up to ~1 m/s per km."""
    sep = draw(st.floats(0.01, 50.0))
    u = np.array(draw(st.lists(st.floats(-1, 1), min_size=6, max_size=6)))
    dr, dv = u[:3], u[3:]
    dr = sep * (dr + [1e-3, 0, 0]) / np.linalg.norm(dr + [1e-3, 0, 0])
    dv = 1.2e-3 * sep * dv
    return dr, dv


def _close(actual, expected, rel, scale=None):
    actual, expected = np.asarray(actual), np.asarray(expected)
    scale = np.linalg.norm(expected, axis=-1) if scale is None else scale
    err = np.linalg.norm(actual - expected, axis=-1)
    assert np.all(err <= rel * scale), f"relative error {np.max(err / scale):.3g} > {rel}"


@SETTINGS
@given(orbits())
def test_elements_to_eci_matches_perifocal_reference(el):
    r, v = fj.elements_to_eci(*el)
    r_ref, v_ref = ref.kepler_to_eci(*el)
    _close(r, r_ref, 1e-13)
    _close(v, v_ref, 1e-13)


@SETTINGS
@given(orbits())
def test_elements_eci_leader_round_trip(el):
    r, v = ref.kepler_to_eci(*el)
    leader = fj.leader_from_eci(r, v)
    r2, v2 = fj.eci_from_leader(leader)
    _close(r2, r, 1e-12)
    _close(v2, v, 1e-12)
    # The leader state straight from the elements is the same state.
    from_el = np.asarray(fj.leader_from_elements(*el))
    leader = np.asarray(leader)
    speed = np.linalg.norm(v)
    assert from_el[0] == pytest.approx(leader[0], rel=1e-12)
    assert from_el[1] == pytest.approx(leader[1], abs=1e-12 * speed)
    assert from_el[2] == pytest.approx(leader[2], rel=1e-12)
    r3, v3 = fj.eci_from_leader(from_el)
    _close(r3, r, 1e-12)
    _close(v3, v, 1e-12)


@SETTINGS
@given(orbits())
def test_eci_elements_eci_round_trip(el):
    r, v = ref.kepler_to_eci(*el)
    el2 = fj.eci_to_elements(r, v)
    a2, e2 = float(el2[0]), float(el2[1])
    assert a2 == pytest.approx(el[0], rel=1e-11)
    assert e2 == pytest.approx(el[1], abs=1e-11)
    r2, v2 = fj.elements_to_eci(*el2)
    _close(r2, r, 1e-12)
    _close(v2, v, 1e-12)


@SETTINGS
@given(orbits())
def test_leader_state_matches_vector_formulas(el):
    r, v = ref.kepler_to_eci(*el)
    leader = np.asarray(fj.leader_from_eci(r, v))
    rn = np.linalg.norm(r)
    h = np.linalg.norm(np.cross(r, v))
    assert leader[0] == pytest.approx(rn, rel=1e-14)
    assert leader[1] == pytest.approx(r @ v / rn, abs=1e-12 * np.linalg.norm(v))
    assert leader[2] == pytest.approx(h, rel=1e-13)
    # Angles, where the textbook formulas are well conditioned (node and inclination
    # away from 0 and 180 deg), modulo 2 pi.
    if 1e-3 < el[2] < np.pi - 1e-3:
        expected = ref.leader_state(r, v)
        for got, want in zip(leader[3:], expected[3:], strict=True):
            assert abs(np.sin(got - want)) < 1e-10


@SETTINGS
@given(orbits())
def test_lvlh_matrix_is_the_rotation_built_from_r_and_h(el):
    r, v = ref.kepler_to_eci(*el)
    leader = np.asarray(fj.leader_from_eci(r, v))
    c = np.asarray(fj.lvlh_to_eci_matrix(leader[3], leader[4], leader[5]))
    assert np.abs(c.T @ c - np.eye(3)).max() < 1e-14
    assert np.linalg.det(c) == pytest.approx(1.0, abs=1e-14)
    r_hat = r / np.linalg.norm(r)
    h = np.cross(r, v)
    h_hat = h / np.linalg.norm(h)
    y_hat = np.cross(h_hat, r_hat)
    for col, want in zip(c.T, (r_hat, y_hat, h_hat), strict=True):
        assert np.abs(col - want).max() < 1e-13
    # Same rotation from the reference's cross products.
    assert np.abs(c.T - ref.lvlh_basis(r, v)).max() < 1e-13


@SETTINGS
@given(orbits(), offsets())
def test_relative_from_eci_matches_reference(el, off):
    r_l, v_l = ref.kepler_to_eci(*el)
    r_f, v_f = r_l + off[0], v_l + off[1]
    rel = np.asarray(fj.relative_from_eci(r_l, v_l, r_f, v_f))
    want = ref.relative_lvlh(r_l, v_l, r_f, v_f)
    sep = np.linalg.norm(off[0])
    # Both are formed from the same float64 ECI differences, so they agree to round-off
    # of the separation; velocities to round-off of the ECI velocity difference.
    assert np.linalg.norm(rel[:3] - want[:3]) <= 1e-12 * sep + 1e-15 * np.linalg.norm(r_l)
    v_scale = np.linalg.norm(off[1]) + sep * np.linalg.norm(v_l) / np.linalg.norm(r_l)
    assert np.linalg.norm(rel[3:] - want[3:]) <= 1e-11 * v_scale + 1e-15 * np.linalg.norm(v_l)


@SETTINGS
@given(orbits(), offsets())
def test_eci_pair_relative_round_trip(el, off):
    r_l, v_l = ref.kepler_to_eci(*el)
    r_f, v_f = r_l + off[0], v_l + off[1]
    leader = fj.leader_from_eci(r_l, v_l)
    rel = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    r_f2, v_f2 = fj.eci_from_relative(leader, rel)
    _close(r_f2, r_f, 1e-12)
    _close(v_f2, v_f, 1e-12)
    # And back: relative -> ECI -> relative, in units of the separation.
    rel2 = fj.relative_from_eci(r_l, v_l, r_f2, v_f2)
    sep = np.linalg.norm(off[0])
    scale = np.linalg.norm(r_l) * 1e-15 + sep * 1e-12
    assert np.linalg.norm(np.asarray(rel2)[:3] - np.asarray(rel)[:3]) <= 10 * scale


def test_broadcasting_over_leading_axes():
    rng = np.random.default_rng(7)
    shape = (2, 3)
    e = rng.uniform(0, 0.5, shape)
    a = (RE + 300 + rng.uniform(0, 3000, shape)) / (1 - e)
    i, raan, nu = (rng.uniform(-np.pi, np.pi, shape) for _ in range(3))
    i = np.abs(i)
    # Scalars broadcast against arrays; batch axes lead, the vector axis is last.
    r, v = fj.elements_to_eci(a, e, i, raan, 0.3, nu)
    assert r.shape == v.shape == shape + (3,)
    for idx in np.ndindex(shape):
        r_ref, v_ref = ref.kepler_to_eci(a[idx], e[idx], i[idx], raan[idx], 0.3, nu[idx])
        _close(r[idx], r_ref, 1e-13)
        _close(v[idx], v_ref, 1e-13)
    leader = fj.leader_from_eci(r, v)
    assert leader.shape == shape + (6,)
    assert fj.leader_from_elements(a, e, i, raan, 0.3, nu).shape == shape + (6,)
    assert all(x.shape == shape for x in fj.eci_to_elements(r, v))
    assert all(x.shape == shape for x in fj.leader_elements(leader))
    c = fj.lvlh_to_eci_matrix(leader[..., 3], leader[..., 4], leader[..., 5])
    assert c.shape == shape + (3, 3)
    r2, v2 = fj.eci_from_leader(leader)
    _close(r2, r, 1e-12)

    # One leader (3,), several followers (N, 3); then (T, 1, .) leaders against (T, N, .).
    r_l, v_l = r[0, 0], v[0, 0]
    d = rng.normal(size=(4, 3))
    r_f, v_f = r_l + d, v_l + 1e-3 * d
    rel = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    assert rel.shape == (4, 6)
    for k in range(4):
        want = ref.relative_lvlh(
            np.asarray(r_l), np.asarray(v_l), np.asarray(r_f[k]), np.asarray(v_f[k])
        )
        assert np.abs(np.asarray(rel[k]) - want).max() < 1e-12
    l0 = fj.leader_from_eci(r_l, v_l)
    rf_back, vf_back = fj.eci_from_relative(l0, rel)
    assert rf_back.shape == (4, 3)
    _close(rf_back, r_f, 1e-12)
    leaders = jnp.stack([l0, leader[1, 2]])[:, None, :]  # (2, 1, 6)
    rels = jnp.stack([rel, rel])  # (2, 4, 6)
    rf2, vf2 = fj.eci_from_relative(leaders, rels)
    assert rf2.shape == vf2.shape == (2, 4, 3)
    for t in range(2):
        for k in range(4):
            one_r, one_v = fj.eci_from_relative(leaders[t, 0], rels[t, k])
            assert np.array_equal(np.asarray(one_r), np.asarray(rf2[t, k]))
            assert np.array_equal(np.asarray(one_v), np.asarray(vf2[t, k]))
    w_x, w_z = fj.lvlh_angular_velocity(leader)
    assert w_x.shape == w_z.shape == shape


def test_new_constants_and_times_reuse_the_compiled_conversions():
    # The conversions run as compiled programs; the body's constants and the time are
    # their arguments, so that a sweep over J2 (or over epochs) compiles nothing new,
    # and the constants still reach the arithmetic (w_x scales with J2).
    from formation_jax import _relative

    r_l, v_l = ref.kepler_to_eci(RE + 700.0, 0.01, 1.0, 0.3, 0.5, 0.1)
    r_f, v_f = r_l + np.array([1.0, -2.0, 0.5]), v_l + np.array([1e-3, 2e-3, -1e-3])
    programs = [_relative._relative_from_eci, _relative._eci_from_relative]
    fj.eci_from_relative(fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f))
    sizes = [p._cached._cache_size() for p in programs]
    for j2, t in ((0.0, 10.0), (3 * ref.J2, 250.0)):
        body = fj.Body(ref.MU, RE, j2)
        rel = np.asarray(fj.relative_from_eci(r_l, v_l, r_f, v_f, body, t=t))
        want = ref.relative_lvlh(r_l, v_l, r_f, v_f, j2=j2)
        # Round-off bounds as in test_relative_from_eci_matches_reference; going from 0 to
        # 3 J2 moves the velocities by 4.7e-6 km/s here, far above them.
        assert np.abs(rel[:3] - want[:3]).max() < 1e-12
        assert np.abs(rel[3:] - want[3:]).max() < 1e-11 * 1e-3 + 1e-15 * np.linalg.norm(v_l)
        r_back, v_back = fj.eci_from_relative(fj.leader_from_eci(r_l, v_l, body), rel, body, t=t)
        _close(r_back, r_f, 1e-12)
        _close(v_back, v_f, 1e-12)
    assert [p._cached._cache_size() for p in programs] == sizes


def test_new_constants_reuse_the_compiled_element_conversions():
    # As above for the element conversions: a new mu reaches the arithmetic (checked
    # against the perifocal-frame reference at that mu) and compiles nothing new.
    from formation_jax import _elements

    el = (RE + 900.0, 0.05, 1.2, 0.4, -0.7, 2.0)
    programs = [_elements._elements_to_eci, _elements._eci_to_elements,
                _elements._leader_from_elements, _elements._leader_elements,
                _elements._mean_motion]

    def convert(body):
        r, v = fj.elements_to_eci(*el, body)
        leader = fj.leader_from_elements(*el, body)
        return (r, v, fj.eci_to_elements(r, v, body), leader,
                fj.leader_elements(leader, body), fj.leader_mean_motion(leader, body))

    convert(fj.EARTH)
    sizes = [p._cache_size() for p in programs]
    for mu in (0.5 * ref.MU, 2.0 * ref.MU):
        r, v, back, leader, from_leader, n = convert(fj.Body(mu, RE, ref.J2))
        r_want, v_want = ref.kepler_to_eci(*el, mu=mu)
        _close(r, r_want, 1e-13)
        _close(v, v_want, 1e-13)
        h_want = np.linalg.norm(np.cross(r_want, v_want))
        assert abs(float(leader[2]) - h_want) <= 1e-13 * h_want
        for got in (back, from_leader):
            np.testing.assert_allclose(got[:2], el[:2], rtol=1e-12)
            np.testing.assert_allclose(np.asarray(got[2:]), el[2:], rtol=0, atol=1e-11)
        assert abs(float(n) - np.sqrt(mu / el[0] ** 3)) <= 1e-13 * float(n)
    assert [p._cache_size() for p in programs] == sizes
