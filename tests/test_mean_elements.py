"""Mean <-> osculating J2 map and secular rates, against the numpy/scipy ECI truth and
published values."""

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj
from formation_jax._mean_elements import (
    j2_secular_rates,
    mean_to_osculating,
    mean_to_true_anomaly,
    osculating_to_mean,
    true_to_mean_anomaly,
)

DEG = np.pi / 180
CASES = [
    # (mean a km, e, i deg): LEO circular, slightly eccentric, moderately eccentric, SSO
    (ref.RE + 700.0, 0.0, 45.0),
    (ref.RE + 700.0, 0.01, 45.0),
    (7500.0, 0.1, 30.0),
    (ref.RE + 514.0, 0.001, 97.44),
]


def osculating_elements_numpy(r, v, mu=ref.MU):
    """a, e, i of ECI states (T, 3), by the vis-viva and angular-momentum formulas."""
    rn = np.linalg.norm(r, axis=-1)
    v2 = np.sum(v * v, -1)
    a = 1 / (2 / rn - v2 / mu)
    h = np.cross(r, v)
    hn = np.linalg.norm(h, axis=-1)
    e_vec = np.cross(v, h) / mu - r / rn[:, None]
    return a, np.linalg.norm(e_vec, axis=-1), np.arccos(h[:, 2] / hn)


def numpy_true_anomaly(m, e):
    ecc = m.copy()
    for _ in range(50):
        ecc -= (ecc - e * np.sin(ecc) - m) / (1 - e * np.cos(ecc))
    return 2 * np.arctan2(np.sqrt(1 + e) * np.sin(ecc / 2), np.sqrt(1 - e) * np.cos(ecc / 2))


@pytest.mark.parametrize("a, e, inc", CASES)
def test_mean_elements_are_the_orbit_average_of_the_truth(a, e, inc):
    """Map mean elements to osculating ones, propagate those with the ECI truth, and
    average the osculating a and i over one orbit: the average is the mean value (the
    short-period terms average out), to second order in J2."""
    inc = inc * DEG
    mean = (a, e, inc, 0.3, 0.7, 1.1)
    osc = [float(x) for x in mean_to_osculating(tuple(jnp.asarray(x) for x in mean))]
    nu = numpy_true_anomaly(np.array(osc[5]), osc[1])
    r0, v0 = ref.kepler_to_eci(osc[0], osc[1], osc[2], osc[3], osc[4], float(nu))
    m_dot = float(j2_secular_rates(a, e, inc)[2])
    ts = np.linspace(0, 2 * np.pi / m_dot, 2001)
    r, v = ref.propagate_eci(r0[None], v0[None], ts)
    a_t, _, i_t = osculating_elements_numpy(r[:, 0], v[:, 0])
    a_avg = np.trapezoid(a_t, ts) / ts[-1]
    i_avg = np.trapezoid(i_t, ts) / ts[-1]
    # The short-period terms are kilometres in a and ~1e-4 rad in i ...
    assert abs(osc[0] - a) > 1.0
    # ... and the map accounts for all but a few metres (J2^2 a ~ 8 m) of them.
    assert abs(a_avg - a) < 0.02
    assert abs(a_avg - a) < 0.005 * abs(osc[0] - a)
    assert abs(i_avg - inc) < 0.01 * abs(osc[2] - inc) + 1e-6


@pytest.mark.parametrize("a, e, inc", CASES)
def test_osculating_to_mean_inverts_to_first_order(a, e, inc):
    mean = tuple(jnp.asarray(x) for x in (a, e, inc * DEG, 0.3, 0.7, 1.1))
    osc = mean_to_osculating(mean)
    back = osculating_to_mean(osc)
    size = abs(float(osc[0]) - a)
    # The residual is second order: a small fraction of the first-order terms.
    assert abs(float(back[0]) - a) < 0.01 * size
    assert abs(float(back[2]) - inc * DEG) < 0.01 * abs(float(osc[2]) - inc * DEG) + 1e-7


def test_sun_synchronous_node_rate():
    """Published: a 514 km circular orbit at i = 97.44 deg is sun-synchronous; its node
    turns once per tropical year (2 pi / 365.2422 d = 1.991e-7 rad/s)."""
    raan_dot, _, _ = j2_secular_rates(ref.RE + 514.0, 0.0, 97.44 * DEG)
    assert abs(float(raan_dot) / (2 * np.pi / (365.2422 * 86400)) - 1) < 0.005


def test_argument_of_latitude_rate_matches_truth():
    """The mean argument-of-latitude rate argp_dot + M_dot of the mapped elements equals
    the truth's long-run rate, to a small fraction of its J2 part."""
    a, e, inc = ref.RE + 700.0, 0.0, 45 * DEG
    mean = (a, e, inc, 0.0, 0.0, 0.0)
    osc = [float(x) for x in mean_to_osculating(tuple(jnp.asarray(x) for x in mean))]
    nu = numpy_true_anomaly(np.array(osc[5]), osc[1])
    r0, v0 = ref.kepler_to_eci(osc[0], osc[1], osc[2], osc[3], osc[4], float(nu))
    _, argp_dot, m_dot = (float(x) for x in j2_secular_rates(a, e, inc))
    period = 2 * np.pi / m_dot
    ts = np.linspace(0, 10 * period, 10 * 60 + 1)
    r, v = ref.propagate_eci(r0[None], v0[None], ts)
    u = ref.argument_of_latitude(r[:, 0], v[:, 0])
    # Slope of u(t) with the short-period harmonics (2u) fitted out.
    cols = np.stack([np.ones_like(ts), ts, np.cos(2 * u), np.sin(2 * u)], 1)
    slope = np.linalg.lstsq(cols, u, rcond=None)[0][1]
    j2_part = argp_dot + m_dot - np.sqrt(ref.MU / a**3)
    assert abs(slope - (argp_dot + m_dot)) < 0.02 * abs(j2_part)


def test_kepler_equation_round_trip():
    rng = np.random.default_rng(3)
    e = rng.uniform(0, 0.85, 200)
    m = rng.uniform(-np.pi, np.pi, 200)
    nu = np.asarray(mean_to_true_anomaly(jnp.asarray(m), jnp.asarray(e)))
    np.testing.assert_allclose(nu, numpy_true_anomaly(m, e), atol=1e-12)
    back = np.asarray(true_to_mean_anomaly(jnp.asarray(nu), jnp.asarray(e)))
    np.testing.assert_allclose(np.angle(np.exp(1j * (back - m))), 0.0, atol=1e-12)


@pytest.mark.parametrize("inc_deg", [0.05, 179.95, 180.0])
def test_near_equatorial_round_trip_keeps_the_plane(inc_deg):
    # Near 180 deg the prograde half-angle form put the node correction in quadrature
    # with sin(i/2) ~ 1 and clipped i to 180 deg (a 0.05 deg tilt was lost). Mean ->
    # osculating -> mean must return the inclination to second order in J2.
    el = (7078.137, 0.001, np.radians(inc_deg), 0.3, 0.5, 1.0)
    back = fj.osculating_to_mean(fj.mean_to_osculating(el))
    assert abs(float(back[2]) - el[2]) < 2e-6
    assert abs(float(back[0]) - el[0]) < 0.05  # J2^2 a: ~25 m in LEO
