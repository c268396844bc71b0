"""The drift measure on synthetic signals whose drift is known exactly.

The turning ellipse is generated here from the secular J2 rates written out plainly
(physics.md, "Measuring along-track drift under J2"), applied to the leader's mean
elements: the in-plane motion runs at M_dot, the cross-track one at M_dot + argp_dot.
"""

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

DEG = np.pi / 180


def mean_rates(leader0):
    a, e, inc, raan, argp, nu = (float(x) for x in fj.leader_elements(leader0))
    m = float(fj.true_to_mean_anomaly(nu, e))
    am, em, im, *_ = (float(x) for x in fj.osculating_to_mean((a, e, inc, raan, argp, m)))
    n = np.sqrt(ref.MU / am**3)
    p = am * (1 - em**2)
    argp_dot = 0.75 * n * ref.J2 * (ref.RE / p) ** 2 * (5 * np.cos(im) ** 2 - 1)
    m_dot = n * (
        1 + 0.75 * ref.J2 * (ref.RE / p) ** 2 * np.sqrt(1 - em**2) * (3 * np.cos(im) ** 2 - 1)
    )
    return m_dot, argp_dot


def synthetic(inc_deg, e, rho, n_orbits, drift_km, per_orbit=30, cross_rate=0.0):
    leader0 = fj.leader_from_elements(ref.RE + 700.0, e, inc_deg * DEG, 0.3, 0.5, 0.2)
    m_dot, argp_dot = mean_rates(leader0)
    period = 2 * np.pi / m_dot
    ts = np.linspace(0.0, n_orbits * period, int(n_orbits * per_orbit) + 1)
    tau = ts / period
    phi = m_dot * ts + 0.4  # in-plane: the ellipse turns with the perigee
    psi = (m_dot + argp_dot) * ts + 0.4  # draconitic
    rel = np.zeros((ts.size, 6))
    rel[:, 0] = 0.5 * rho * np.sin(phi + 0.3) + 2e-3 * rho * np.cos(2 * psi)
    rel[:, 1] = 0.2 + drift_km * tau + rho * np.cos(phi + 0.3) + 1e-3 * rho * np.sin(2 * psi)
    rel[:, 2] = rho * np.sin(psi + 0.3) + cross_rate * tau * np.cos(psi)
    return leader0, ts, rel, argp_dot / (m_dot + argp_dot)


def old_basis_drift(ts, rel, leader0):
    # The previous measure: c + b u + harmonics 1..3 of u + (u - u_m) x first harmonic.
    m_dot, argp_dot = mean_rates(leader0)
    u = (m_dot + argp_dot) * ts
    u_m = 0.5 * u[-1]
    cols = [np.ones_like(u), u]
    for k in (1, 2, 3):
        cols += [np.cos(k * u), np.sin(k * u)]
    cols += [(u - u_m) * np.cos(u), (u - u_m) * np.sin(u)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, 1), rel[:, 1], rcond=None)
    return 2 * np.pi * coef[1]


@pytest.mark.parametrize(
    "inc_deg, e, rho, n_orbits",
    [
        (10.0, 0.02, 20.0, 15),
        (5.0, 0.02, 20.0, 100),
        (45.0, 0.0005, 1.0, 15),
        (97.4, 0.02, 20.0, 30),
    ],
)
def test_turning_ellipse_drift_recovered(inc_deg, e, rho, n_orbits):
    b = 3e-7  # km per orbit
    leader0, ts, rel, eps = synthetic(inc_deg, e, rho, n_orbits, b, cross_rate=2e-5)
    d = fj.drift(jnp.asarray(ts), jnp.asarray(rel), leader0)
    assert abs(float(d.along_track) - b) < 1e-7  # 1e-4 m/orbit
    assert abs(float(d.cross_track) - 2e-5) < 1e-7
    assert abs(float(d.shear_per_orbit) - 2 * np.pi * eps / (1 - eps)) < 1e-9
    g = d.geometry
    assert abs(float(g.y_amplitude) - rho) < 1e-6 * rho
    assert abs(float(g.z_amplitude) - rho) < 1e-6 * rho
    assert abs(float(g.x_amplitude) - rho / 2) < 1e-6 * rho
    assert abs(float(g.y_offset) - 0.2) < 1e-6


def test_old_basis_is_biased_by_the_turning_ellipse():
    # The regression the new measure exists for: at 20 km, e = 0.02, i = 10 deg the old
    # fit in harmonics of u alone misses the drift by ~0.5 m/orbit.
    leader0, ts, rel, eps = synthetic(10.0, 0.02, 20.0, 15, 3e-7)
    assert eps > 2e-3
    assert abs(old_basis_drift(ts, rel, leader0) - 3e-7) > 0.1e-3


def test_critical_inclination_and_batches():
    # Near 63.4 deg u and (1 - eps) u coincide: the fit must stay well posed.
    leader0, ts, rel, _ = synthetic(63.43, 0.01, 20.0, 15, -5e-7)
    batch = np.stack([rel, 0.5 * rel], axis=1)  # (T, 2, 6)
    d = fj.drift(jnp.asarray(ts), jnp.asarray(batch), leader0)
    np.testing.assert_allclose(np.asarray(d.along_track), [-5e-7, -2.5e-7], atol=1e-9)


def test_drift_argument_errors():
    leader0, ts, rel, _ = synthetic(45.0, 0.001, 1.0, 15, 0.0)
    with pytest.raises(ValueError, match="samples per orbit"):
        fj.drift(jnp.asarray(ts[::3]), jnp.asarray(rel[::3]), leader0)
    with pytest.raises(ValueError, match="same T"):
        fj.drift(jnp.asarray(ts), jnp.asarray(rel[:-1]), leader0)
    with pytest.raises(ValueError, match="leader0"):
        fj.drift(jnp.asarray(ts), jnp.asarray(rel), leader0[:5])
