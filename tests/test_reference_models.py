"""Classical reference models (HCW, Schweighart-Sedwick, Yamanaka-Ankersen) against
published constants, scipy integration of their equations written out here, matrix
exponentials and spherical geometry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import MU, RE
from scipy.integrate import solve_ivp
from scipy.linalg import expm

import formation_jax as fj
from formation_jax import _reference_models as rm

J2 = 1.08262668e-3
A_700 = RE + 700.0
INC_45 = np.radians(45.0)


def test_schweighart_sedwick_constants_match_published_values():
    # Schweighart & Sedwick's 700 km, 45 deg example (their constants in metres).
    s, c, n, k = rm.schweighart_sedwick_constants(A_700, INC_45, fj.EARTH)
    assert f"{float(s):.6e}" == "3.296551e-04"
    assert f"{float(c):.9f}" == "1.000164814"
    assert f"{float(n):.9e}" == "1.060206448e-03"
    assert f"{float(k):.9e}" == "1.061080190e-03"


def _ss_in_plane_plain(n, c):
    def rhs(t, s):
        x, y, u, v = s
        return [u, v, 2 * n * c * v + (5 * c**2 - 2) * n**2 * x, -2 * n * c * u]

    return rhs


def test_schweighart_sedwick_no_drift_condition():
    _, c, n, _ = (float(v) for v in rm.schweighart_sedwick_constants(A_700, INC_45))
    # The in-plane oscillation has frequency w = n sqrt(2 - c^2); over whole periods of
    # it only the secular drift moves y.
    w = n * np.sqrt(2 - c**2)
    ts = np.arange(0, 11) * 2 * np.pi / w
    x0, u0 = 0.8, 3e-4
    drifts = {}
    for name, v0 in {"ss": -2 * n * c * x0, "hcw": -2 * n * x0}.items():
        sol = solve_ivp(_ss_in_plane_plain(n, c), (0, ts[-1]), [x0, 0.0, u0, v0],
                        method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-16)
        drifts[name] = np.abs(sol.y[1]).max()
        closed = rm.schweighart_sedwick_solution(jnp.array([x0, 0.0, 0.0, u0, v0, 0.0]), ts,
                                                 A_700, INC_45)
        np.testing.assert_allclose(closed[:, [0, 1, 3, 4]], sol.y.T, rtol=0, atol=1e-9)
    assert drifts["ss"] < 1e-8  # km after 10 periods
    # The HCW condition, by contrast, drifts by metres per orbit in the SS model.
    assert drifts["hcw"] > 1e-3


def test_schweighart_sedwick_stm_is_matrix_exponential():
    _, c, n, k = (float(v) for v in rm.schweighart_sedwick_constants(A_700, INC_45))
    a = np.zeros((6, 6))
    a[:3, 3:] = np.eye(3)
    a[3, 0], a[3, 4] = (5 * c**2 - 2) * n**2, 2 * n * c
    a[4, 3] = -2 * n * c
    a[5, 2] = -(k**2)
    ts = np.linspace(0, 3e4, 7)
    phi = rm.schweighart_sedwick_stm(ts, A_700, INC_45)
    for t, p in zip(ts, phi, strict=True):
        e = expm(a * t)
        np.testing.assert_allclose(p, e, rtol=0, atol=1e-10 * np.abs(e).max())


def _circular_orbit_cross_track(ts, a, i1, i2, d_node, rate_node, u_rate):
    """Cross-track distance (km) of a follower on a circular orbit (inclination i2,
    node offset d_node = Omega_2 - Omega_1 at t=0) from the plane of a reference
    orbit (i1), both planes regressing at the J2 rate, the reference's argument of
    latitude u = u_rate t."""
    def normal(node, inc):
        return np.array([np.sin(node) * np.sin(inc), -np.cos(node) * np.sin(inc), np.cos(inc)])

    out = []
    for t in ts:
        o1, o2 = -rate_node * np.cos(i1) * t, d_node - rate_node * np.cos(i2) * t
        h1, h2 = normal(o1, i1), normal(o2, i2)
        node = np.array([np.cos(o1), np.sin(o1), 0.0])
        u = u_rate * t
        pos = np.cos(u) * node + np.sin(u) * np.cross(h1, node)
        f = pos - pos.dot(h2) * h2  # follower: the nearest point of its own plane
        out.append(a * f.dot(h1) / np.linalg.norm(f))
    return np.array(out)


@pytest.mark.parametrize("z0, dz0", [(0.0, 1e-3), (1.0, 0.0), (1.0, 1e-3), (-0.7, -5e-4)])
def test_schweighart_sedwick_cross_track_follows_regressing_planes(z0, dz0):
    _, _, n, k = (float(v) for v in rm.schweighart_sedwick_constants(A_700, INC_45))
    ts = np.linspace(0, 10 * 2 * np.pi / n, 101)
    sol = rm.schweighart_sedwick_solution(jnp.array([0, 0, z0, 0, 0, dz0]), ts, A_700, INC_45)
    rate = 1.5 * n * J2 * (RE / A_700) ** 2
    truth = _circular_orbit_cross_track(ts, A_700, INC_45, INC_45 + dz0 / (k * A_700),
                                        -z0 / (A_700 * np.sin(INC_45)), rate, k)
    amp = np.abs(truth).max()
    err = np.abs(np.asarray(sol[:, 2]) - truth).max()
    # A plain harmonic cross-track motion misses the differential regression.
    harmonic = np.abs(z0 * np.cos(k * ts) + dz0 / k * np.sin(k * ts) - truth).max()
    assert err < 1e-3 * amp
    if dz0 != 0:
        assert harmonic > 10 * err


def test_schweighart_sedwick_field_integrates_to_solution():
    rel0 = jnp.array([0.5, 0.3, 0.6, 1e-4, -1.06e-3, 4e-4])
    params = rm.schweighart_sedwick_params(A_700, INC_45, rel0)
    ts = np.linspace(0, 5 * 2 * np.pi / float(params.n), 51)
    field = jax.jit(lambda t, y: rm.schweighart_sedwick_field(t, y, params))
    sol = solve_ivp(lambda t, y: np.asarray(field(t, y)), (0, ts[-1]), np.asarray(rel0),
                    method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-16)
    closed = rm.schweighart_sedwick_solution(rel0, ts, A_700, INC_45)
    np.testing.assert_allclose(closed, sol.y.T, rtol=0, atol=1e-9)
    # Batched over followers with vmap.
    batch = jax.vmap(rm.schweighart_sedwick_solution, in_axes=(0, None, None, None))(
        jnp.stack([rel0, -rel0]), ts, A_700, INC_45)
    np.testing.assert_allclose(batch[0], closed, rtol=1e-14, atol=1e-20)


def test_hcw_stm_matches_integrated_hcw_equations():
    n = np.sqrt(MU / A_700**3)
    ts = np.linspace(0, 4 * 2 * np.pi / n, 41)
    phi = rm.hcw_stm(ts, n)

    def rhs(t, s):
        x, y, z, u, v, w = s
        return [u, v, w, 3 * n**2 * x + 2 * n * v, -2 * n * u, -(n**2) * z]

    for j in range(6):
        s0 = np.eye(6)[j] * (1.0 if j < 3 else n)
        sol = solve_ivp(rhs, (0, ts[-1]), s0, method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-16)
        pred = np.asarray(phi) @ s0
        np.testing.assert_allclose(pred, sol.y.T, rtol=0, atol=1e-10 * np.abs(sol.y).max())
    np.testing.assert_allclose(rm.hcw_matrix(n), rm.hcw_field(0.0, jnp.eye(6), n), atol=0)


def _th_plain(mu, h):
    """Linearized Keplerian relative motion in time, with the reference's r and nu
    integrated alongside."""
    def rhs(t, s):
        r, dr, _, x, y, z, u, v, w = s
        nu_dot = h / r**2
        nu_ddot = -2 * h * dr / r**3
        g = mu / r**3
        return [dr, h**2 / r**3 - mu / r**2, nu_dot, u, v, w,
                2 * nu_dot * v + nu_ddot * y + nu_dot**2 * x + 2 * g * x,
                -2 * nu_dot * u - nu_ddot * x + nu_dot**2 * y - g * y,
                -g * z]

    return rhs


@pytest.mark.parametrize(
    "a, e, nu0", [(12000.0, 0.4, 0.7), (25719.0, 0.74, 3.5), (7078.0, 0.0, 0.0)]
)
def test_yamanaka_ankersen_stm_matches_integrated_tschauner_hempel(a, e, nu0):
    ref = rm.KeplerReference(jnp.asarray(a), jnp.asarray(e), jnp.asarray(nu0), jnp.asarray(MU))
    period = 2 * np.pi * np.sqrt(a**3 / MU)
    ts = np.linspace(0, 3 * period, 31)
    phi = np.asarray(rm.yamanaka_ankersen_stm(ts, ref))
    p = a * (1 - e**2)
    h = np.sqrt(MU * p)
    r0 = p / (1 + e * np.cos(nu0))
    dr0 = np.sqrt(MU / p) * e * np.sin(nu0)
    n = np.sqrt(MU / a**3)
    for j in range(6):
        s0 = np.eye(6)[j] * (1.0 if j < 3 else n)
        sol = solve_ivp(_th_plain(MU, h), (0, ts[-1]), np.concatenate([[r0, dr0, nu0], s0]),
                        method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-15)
        truth = sol.y[3:].T
        pred = phi @ s0
        pos_scale = np.abs(truth[:, :3]).max()
        vel_scale = max(np.abs(truth[:, 3:]).max(), n * pos_scale)
        np.testing.assert_allclose(pred[:, :3], truth[:, :3], rtol=0, atol=1e-9 * pos_scale)
        np.testing.assert_allclose(pred[:, 3:], truth[:, 3:], rtol=0, atol=1e-9 * vel_scale)
    if e == 0:
        np.testing.assert_allclose(phi, rm.hcw_stm(ts, n), rtol=0, atol=1e-9 * np.abs(phi).max())


def test_tschauner_hempel_field_is_derivative_of_stm():
    ref = rm.KeplerReference(jnp.asarray(12000.0), jnp.asarray(0.4), jnp.asarray(0.7),
                             jnp.asarray(MU))
    stm = jax.jit(lambda s: rm.yamanaka_ankersen_stm(s, ref))
    dstm = jax.jit(jax.jacfwd(lambda s: rm.yamanaka_ankersen_stm(s, ref)))
    field = jax.jit(jax.vmap(lambda t, col: rm.tschauner_hempel_field(t, col, ref),
                             in_axes=(None, 1), out_axes=1))
    for t in (0.0, 5000.0, 31000.0):
        t = jnp.asarray(t)
        dphi = dstm(t)
        np.testing.assert_allclose(dphi, field(t, stm(t)), rtol=0, atol=1e-10 * np.abs(dphi).max())


def test_yamanaka_ankersen_is_differentiable_in_eccentricity():
    def entry(e):
        ref = rm.KeplerReference(jnp.asarray(12000.0), e, jnp.asarray(0.7), jnp.asarray(MU))
        return rm.yamanaka_ankersen_stm(jnp.asarray(20000.0), ref)[1, 0]

    e, h = 0.4, 1e-6
    entry_jit = jax.jit(entry)
    fd = (entry_jit(e + h) - entry_jit(e - h)) / (2 * h)
    np.testing.assert_allclose(jax.jit(jax.grad(entry))(e), fd, rtol=1e-6)


def test_kepler_reference_of_a_leader():
    leader = fj.leader_from_elements(9000.0, 0.2, 0.5, 0.1, 0.3, 1.1)
    ref = rm.kepler_reference(leader)
    np.testing.assert_allclose([ref.a, ref.e, ref.nu0], [9000.0, 0.2, 1.1], rtol=1e-12)


def test_fidelity_study_bins_errors_by_orbit():
    from formation_jax._fidelity import fidelity_study

    leader0 = fj.leader_from_elements(A_700, 0.001, INC_45, 0.3, 0.7, 0.2)
    period = 2 * np.pi * np.sqrt(A_700**3 / MU)
    ts = np.linspace(0.0, 2.5 * period, 31)  # 2.5 orbits: the last bin is a half orbit
    rel0 = np.array([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.2, 0.0, 0.3, 0.0, -4e-4, 1e-4],
                     [0.0, 0.0, 0.5, 0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0.0, 0.0, 0.0]])
    study = fidelity_study(leader0, rel0, ts)
    assert set(study.models) == {"linear", "hcw", "ss", "ya"}
    nonlin = np.asarray(fj.propagate(leader0, rel0, ts).relative)
    orbit = np.minimum(np.floor(ts / period), 2).astype(int)
    for res in study.models.values():
        err = np.linalg.norm(np.asarray(res.relative)[..., :3] - nonlin[..., :3], axis=-1)
        np.testing.assert_allclose(res.error, err, rtol=1e-9, atol=1e-12)
        assert res.max_per_orbit.shape == res.rms_per_orbit.shape == (3, 4)
        for k in range(3):
            sel = err[orbit == k]
            np.testing.assert_allclose(res.max_per_orbit[k], sel.max(axis=0), rtol=1e-12)
            np.testing.assert_allclose(res.rms_per_orbit[k], np.sqrt((sel**2).mean(axis=0)),
                                       rtol=1e-12)
    # Every model starts from the same positions.
    for res in study.models.values():
        np.testing.assert_allclose(res.relative[0, :, :3], rel0[:, :3], atol=1e-12)
    lin = np.asarray(fj.propagate(leader0, rel0, ts, model="linear").relative)
    np.testing.assert_allclose(study.models["linear"].relative, lin, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="model"):
        fidelity_study(leader0, rel0, ts, models=("cw",))
