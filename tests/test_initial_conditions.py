"""Analytical initial conditions: the published formulas and constants."""

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj
from formation_jax._geometry import evenly_phased_pco, gco, pco
from formation_jax._initial_conditions import (
    hcw_initial_conditions,
    initial_conditions,
    j2_invariant_conditions,
    j2_invariant_delta_a_circular,
    mean_element_initial_conditions,
    ss_initial_conditions,
)

DEG = np.pi / 180
A = ref.RE + 700.0
INC = 45 * DEG


def rates_numpy(a, e, inc):
    """Secular J2 rates (raan_dot, argp_dot + M_dot), written out here independently."""
    n = np.sqrt(ref.MU / a**3)
    eta = np.sqrt(1 - e**2)
    k = ref.J2 * (ref.RE / (a * eta**2)) ** 2 * n
    c = np.cos(inc)
    raan_dot = -1.5 * k * c
    lat_dot = n + 0.75 * k * (5 * c**2 - 1) + 0.75 * k * eta * (3 * c**2 - 1)
    return raan_dot, lat_dot


@pytest.fixture(scope="module")
def leader0():
    return fj.leader_from_elements(A, 0.0, INC, 0.2, 0.0, 0.0)


def test_hcw_velocity_condition(leader0):
    geom = pco(1.0, 0.6)
    rel = np.asarray(hcw_initial_conditions(leader0, geom))
    n = np.sqrt(ref.MU / A**3)
    x0 = 0.5 * np.sin(0.6)
    np.testing.assert_allclose(rel[:3], [x0, np.cos(0.6), np.sin(0.6)], rtol=1e-12)
    np.testing.assert_allclose(rel[4], -2 * n * x0, rtol=1e-12)
    np.testing.assert_allclose(rel[[3, 5]], [0.5 * n * np.cos(0.6), n * np.cos(0.6)], rtol=1e-12)


def test_ss_velocity_condition_and_constants(leader0):
    geom = pco(1.0, 0.6)
    rel = np.asarray(ss_initial_conditions(leader0, geom))
    # Schweighart & Sedwick (2002): s = 3 J2 Re^2 (1 + 3 cos 2i) / (8 r^2), c = sqrt(1 + s).
    s = 3 * ref.J2 * ref.RE**2 * (1 + 3 * np.cos(2 * INC)) / (8 * A**2)
    c = np.sqrt(1 + s)
    n = np.sqrt(ref.MU / A**3)
    x0 = 0.5 * np.sin(0.6)
    np.testing.assert_allclose(rel[4], -2 * n * c * x0, rtol=1e-12)
    np.testing.assert_allclose(rel[3], 0.5 * n * np.sqrt(1 - s) * np.cos(0.6), rtol=1e-12)
    # At 45 deg, 1 + 3 cos 2i = 1, so s = 3 J2 (Re/a)^2 / 8, about 3.3e-4 at 700 km.
    assert abs(s - 3.2966e-4) < 1e-7


def test_minus_seven_j2_relation():
    """Schaub & Alfriend: equal mean along-track rates (theta_dot + cos i Omega_dot) of a
    near-circular pair need delta_a = -7 J2 (Re^2/a) sin i cos i delta_i."""
    di = 1.0 / A
    da = float(j2_invariant_delta_a_circular(A, INC, di))
    assert np.isclose(da / (ref.J2 * ref.RE**2 / A * np.sin(INC) * np.cos(INC) * di), -7.0)

    # Independently: solve the rate condition numerically with the rates written above.
    def along(a, inc):
        raan_dot, lat_dot = rates_numpy(a, 0.0, inc)
        return lat_dot + np.cos(INC) * raan_dot

    target = along(A, INC)
    h = 1e-4
    slope = (along(A + h, INC + di) - along(A - h, INC + di)) / (2 * h)
    da_num = -(along(A, INC + di) - target) / slope
    # The closed form drops O(J2^2) terms: agreement to a fraction of a percent.
    assert abs(da / da_num - 1) < 5e-3


def test_general_eccentricity_conditions():
    """Schaub & Alfriend: to leading order delta_eta = -(eta/4) tan i delta_i, and the
    pair then has equal node and argument-of-latitude rates to first order."""
    a, e, inc, di = 7500.0, 0.1, 50 * DEG, 1e-4
    da, deta = (float(x) for x in j2_invariant_conditions(a, e, inc, di))
    eta = np.sqrt(1 - e**2)
    assert abs(deta / (-(eta / 4) * np.tan(inc) * di) - 1) < 1e-2
    e_f = np.sqrt(1 - (eta + deta) ** 2)
    r0, l0 = rates_numpy(a, e, inc)
    r1, l1 = rates_numpy(a + da, e_f, inc + di)
    # Without the corrections, delta_i alone would change the node rate by this much:
    r_i, l_i = rates_numpy(a, e, inc + di)
    assert abs(r1 - r0) < 1e-3 * abs(r_i - r0)
    assert abs(l1 - l0) < 1e-3 * abs(l_i - l0)


def test_batched_guesses_equal_single_ones(leader0):
    geom = evenly_phased_pco(1.0, 3, 0.3)
    for method in ("hcw", "mean"):
        batch = np.asarray(initial_conditions(leader0, geom, method))
        assert batch.shape == (3, 6)
        for j in range(3):
            one = np.asarray(initial_conditions(leader0, pco(1.0, float(geom.phase[j])), method))
            np.testing.assert_allclose(batch[j], one, rtol=1e-10, atol=1e-15)


def test_mean_element_guess_keeps_geometry(leader0):
    """The mean-element conditions differ from the Hill ones by J2-sized corrections
    (metres at 1 km), not by a different geometry."""
    for geom in (pco(1.0, 1.0), gco(2.0, -0.5)):
        hill = np.asarray(hcw_initial_conditions(leader0, geom))
        mean = np.asarray(mean_element_initial_conditions(leader0, geom))
        assert np.all(np.abs(mean[:3] - hill[:3]) < 0.01 * 2.0)


def test_bad_method_and_geometry(leader0):
    with pytest.raises(ValueError, match="method"):
        initial_conditions(leader0, pco(1.0), "cw")
    with pytest.raises(ValueError, match="RelativeOrbit"):
        hcw_initial_conditions(leader0, jnp.ones(6))
