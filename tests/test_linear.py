"""The linearized J2 model: its system matrix, its state-transition matrix and
`propagate(..., model="linear")`, against jacfwd of the nonlinear field, the
closed-form HCW solution, scipy integration of the linear ODE and the nonlinear model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import MU, RE
from scipy.integrate import solve_ivp

import formation_jax as fj
from formation_jax._linear import linear_stm, system_matrix

K_J2 = 1.5 * 1.08262668e-3 * MU * RE**2

ORBITS = {
    # name: (perigee radius km, e, inclination deg)
    "LEO": (7078.137, 0.001, 45.0),
    "e=0.3": (6878.137, 0.3, 45.0),
    "e=0.74": (6687.0, 0.74, 45.0),
    "i=1": (7078.137, 0.01, 1.0),
    "i=63.4": (7078.137, 0.01, 63.4),
    "i=98": (7078.137, 0.01, 98.0),
}


# One output length and follower count throughout, so the solves compile once.
T, N = 31, 4


def leader_at(rp, e, inc_deg, nu=0.2):
    return fj.leader_from_elements(rp / (1 - e), e, np.radians(inc_deg), 0.3, 0.7, nu)


def period(rp, e):
    return 2 * np.pi * np.sqrt((rp / (1 - e)) ** 3 / MU)


@pytest.mark.parametrize("name", list(ORBITS))
@pytest.mark.parametrize("nu", [0.2, 2.0, 4.0])
def test_system_matrix_is_jacobian_of_nonlinear_field(name, nu):
    leader = leader_at(*ORBITS[name], nu=nu)
    jac = jax.jacfwd(lambda rel: fj.follower_field(0.0, rel, (leader, fj.EARTH)))(jnp.zeros(6))
    a = system_matrix(leader, fj.EARTH)
    jac, a = np.asarray(jac), np.asarray(a)
    # Entrywise relative, with a floor far below the smallest J2 entry (~1e-3 n^2 * 1e-3)
    # so that a wrong sign in any J2 term would fail.
    floor = 1e-16 * np.abs(jac).max()
    assert np.all(np.abs(a - jac) <= 1e-10 * np.abs(jac) + floor), np.abs(a - jac).max()
    # The sanity rule of physics.md: the gravity-gradient part is symmetric up to the
    # frame-acceleration terms, which are antisymmetric.
    terms = fj.leader_terms(leader, fj.EARTH)
    a2 = a[3:, :3]
    anti = np.array([[0, terms.a_z, 0], [-terms.a_z, 0, terms.a_x], [0, -terms.a_x, 0]])
    rest = a2 - anti
    np.testing.assert_allclose(rest, rest.T, rtol=0, atol=1e-12 * np.abs(a2).max())


@pytest.mark.parametrize("name", list(ORBITS))
def test_position_jacobian_is_that_of_the_nonlinear_field(name):
    """`stm`'s closed-form d acceleration / d position, at followers from 10 m to
    500 km (where the nonlinear terms are large), against jacfwd of the field."""
    from formation_jax._dynamics import position_jacobian

    rng = np.random.default_rng(3)
    for nu in (0.2, 2.0, 4.0):
        leader = leader_at(*ORBITS[name], nu=nu)
        terms = fj.leader_terms(leader, fj.EARTH)
        for sep in (1e-2, 1.0, 50.0, 500.0):
            rel = np.concatenate([rng.normal(size=3), rng.normal(size=3) * 1e-3])
            rel[:3] *= sep / np.linalg.norm(rel[:3])
            jac = np.asarray(jax.jacfwd(
                fj.follower_field, argnums=1)(0.0, jnp.asarray(rel), (leader, fj.EARTH)))
            g = np.array(position_jacobian(*rel[:3], terms, fj.EARTH), dtype=float)
            expected = jac[3:, :3]
            # Entrywise, floor far below the smallest J2 entry (as above).
            floor = 1e-16 * np.abs(expected).max()
            assert np.all(np.abs(g - expected) <= 1e-11 * np.abs(expected) + floor), (
                sep, nu, np.abs(g - expected).max())
        # At the leader, the linear model's A2 (written in physics.md's scalar form).
        a2 = np.asarray(system_matrix(leader, fj.EARTH))[3:, :3]
        g0 = np.array(position_jacobian(0.0, 0.0, 0.0, terms, fj.EARTH), dtype=float)
        np.testing.assert_allclose(g0, a2, rtol=1e-12, atol=1e-16 * np.abs(a2).max())


def hcw_plain(rel0, n, t):
    """The Clohessy-Wiltshire solution, written out."""
    x0, y0, z0, u0, v0, w0 = rel0
    s, c = np.sin(n * t), np.cos(n * t)
    x = (4 - 3 * c) * x0 + s / n * u0 + 2 / n * (1 - c) * v0
    y = 6 * (s - n * t) * x0 + y0 - 2 / n * (1 - c) * u0 + (4 * s - 3 * n * t) / n * v0
    z = c * z0 + s / n * w0
    u = 3 * n * s * x0 + c * u0 + 2 * s * v0
    v = -6 * n * (1 - c) * x0 - 2 * s * u0 + (4 * c - 3) * v0
    w = -n * s * z0 + c * w0
    return np.stack([x, y, z, u, v, w], -1)


@pytest.fixture(scope="module")
def leo():
    rp, e, inc = ORBITS["LEO"]
    leader0 = leader_at(rp, e, inc)
    ts = jnp.linspace(0.0, 5 * period(rp, e), T)
    return leader0, ts


def some_followers(sep, n, count=N, seed=1):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 3))
    d = sep * d / np.linalg.norm(d, axis=1, keepdims=True)
    v = rng.normal(size=(count, 3))
    v = 0.5 * n * sep * v / np.linalg.norm(v, axis=1, keepdims=True)
    return np.concatenate([d, v], 1)


def test_linear_model_without_j2_is_hcw():
    body = fj.Body(mu=MU, radius=RE, j2=0.0)
    r = 7078.137
    leader0 = fj.leader_from_elements(r, 0.0, np.radians(45), 0.3, 0.7, 0.2, body)
    n = np.sqrt(MU / r**3)
    ts = np.linspace(0.0, 5 * 2 * np.pi / n, T)
    rel0 = some_followers(1.0, n)
    traj = fj.propagate(leader0, rel0, ts, model="linear", body=body)
    for j, r0 in enumerate(rel0):
        expect = hcw_plain(r0, n, ts)
        scale = np.abs(expect).max(axis=0)  # per component: km and km/s
        np.testing.assert_allclose(traj.relative[:, j], expect, rtol=0, atol=1e-9 * scale.max())
        err = np.abs(np.asarray(traj.relative[:, j]) - expect).max(axis=0)
        assert np.all(err[:3] <= 1e-9 * scale[:3].max())
        assert np.all(err[3:] <= 1e-9 * scale[3:].max())


@pytest.mark.parametrize("name", ["LEO", "e=0.3"])
def test_linear_error_scales_as_separation_squared(name):
    rp, e, inc = ORBITS[name]
    leader0 = leader_at(rp, e, inc)
    ts = jnp.linspace(0.0, 5 * period(rp, e), T)
    n = 2 * np.pi / period(rp, e)
    unit = some_followers(1.0, n, seed=3)
    errs = []
    for sep in (1.0, 0.1):
        rel0 = unit * sep
        lin = fj.propagate(leader0, rel0, ts, model="linear")
        non = fj.propagate(leader0, rel0, ts)
        diff = np.linalg.norm(np.asarray(lin.relative - non.relative)[..., :3], axis=-1)
        errs.append(diff.max(axis=0))
    ratio = errs[0] / errs[1]
    # The 1 km errors are metres, far above both solvers' errors (~1e-9 relative).
    assert np.all(errs[0] > 1e-4)
    np.testing.assert_allclose(ratio, 100.0, rtol=0.2)


def test_stm_composes(leo):
    leader0, ts = leo
    whole = linear_stm(leader0, ts)
    # Restart at t1 = ts[15] on a grid of the same shape that passes t2 = ts[30].
    mid = 15
    second = linear_stm(whole.leader[mid], ts + ts[mid] - ts[0])
    phi20, phi10, phi21 = whole.stm[2 * mid], whole.stm[mid], second.stm[mid]
    np.testing.assert_allclose(whole.stm[0], np.eye(6), atol=0)
    # Compare in units where velocities count as n km/s, so entries are all O(1)-O(100).
    n = float(leader0[2] / leader0[0] ** 2)
    d = np.array([1, 1, 1, n, n, n])
    scaled = lambda m: np.asarray(m) * d[None, :] / d[:, None]  # noqa: E731
    composed = scaled(phi21 @ phi10)
    np.testing.assert_allclose(composed, scaled(phi20), rtol=0, atol=1e-9 * np.abs(composed).max())


def _leader_rhs_plain(s):
    """physics.md's J2 leader equations, written out."""
    r, vx, h, _, inc, th = s
    si, ci, st = np.sin(inc), np.cos(inc), np.sin(th)
    return np.array([
        vx,
        h**2 / r**3 - MU / r**2 - K_J2 / r**4 * (1 - 3 * si**2 * st**2),
        -K_J2 * si**2 * np.sin(2 * th) / r**3,
        -2 * K_J2 * ci * st**2 / (h * r**3),
        -K_J2 * np.sin(2 * inc) * np.sin(2 * th) / (2 * h * r**3),
        h / r**2 + 2 * K_J2 * ci**2 * st**2 / (h * r**3),
    ])


@pytest.mark.parametrize("name", ["LEO", "e=0.74"])
def test_stm_propagation_equals_integrating_each_linear_ode(name):
    rp, e, inc = ORBITS[name]
    leader0 = leader_at(rp, e, inc)
    ts = np.linspace(0.0, 3 * period(rp, e), T)
    n = 2 * np.pi / period(rp, e)
    rel0 = some_followers(2.0, n)
    traj = fj.propagate(leader0, rel0, ts, model="linear")
    # A is the library's, checked against jacfwd of the nonlinear field above.
    a_of = jax.jit(lambda leader: system_matrix(leader, fj.EARTH))
    for j, r0 in enumerate(rel0):
        def rhs(t, s):
            leader, rel = s[:6], s[6:]
            return np.concatenate([_leader_rhs_plain(leader), np.asarray(a_of(leader)) @ rel])

        sol = solve_ivp(rhs, (ts[0], ts[-1]), np.concatenate([np.asarray(leader0), r0]),
                        method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-15)
        assert sol.success
        expect = sol.y[6:].T
        sep = np.abs(expect[:, :3]).max()
        np.testing.assert_allclose(traj.relative[:, j, :3], expect[:, :3], rtol=0, atol=1e-9 * sep)
        np.testing.assert_allclose(traj.relative[:, j, 3:], expect[:, 3:], rtol=0,
                                   atol=1e-9 * np.abs(expect[:, 3:]).max())
        v_scale = float(leader0[2] / leader0[0])
        np.testing.assert_allclose(traj.leader[:, 0], sol.y[0], rtol=1e-10)
        np.testing.assert_allclose(traj.leader[:, 1], sol.y[1], rtol=0, atol=1e-10 * v_scale)


def test_linear_trajectory_shapes_and_leader(leo):
    leader0, ts = leo
    rel0 = jnp.array([0.1, -0.2, 0.05, 1e-5, 2e-5, -1e-5])
    one = fj.propagate(leader0, rel0, ts, model="linear")
    many = fj.propagate(leader0, rel0 * jnp.arange(1.0, N + 1)[:, None], ts, model="linear")
    assert one.relative.shape == (T, 6)
    assert many.relative.shape == (T, N, 6)
    np.testing.assert_allclose(many.relative[:, 1], 2 * one.relative, rtol=1e-14, atol=1e-20)
    # The leader is the same J2 leader that the nonlinear model propagates.
    non = fj.propagate(leader0, some_followers(0.1, 1e-3), ts, rtol=1e-11)  # the linear rtol
    np.testing.assert_allclose(one.leader[:, 0], non.leader[:, 0], rtol=1e-10)
    np.testing.assert_allclose(one.leader[:, 2:], non.leader[:, 2:], rtol=1e-10)
    assert bool(one.succeeded)


def test_linear_gradient_in_j2_matches_finite_difference(leo):
    leader0, ts = leo
    rel0 = jnp.array([0.5, 0.2, 0.3, 1e-4, -1.06e-3, 2e-4])

    def final_x(j2):
        body = fj.Body(mu=jnp.asarray(MU), radius=jnp.asarray(RE), j2=j2)
        traj = fj.propagate(leader0, rel0, ts, model="linear", body=body, adjoint="forward")
        return traj.relative[-1, 2]

    j2 = jnp.asarray(1.08262668e-3)
    grad = jax.jacfwd(final_x)(j2)
    h = 1e-6
    fd = (final_x(j2 + h) - final_x(j2 - h)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


def test_bad_model_and_rtol_raise(leo):
    leader0, ts = leo
    with pytest.raises(ValueError, match="model"):
        fj.propagate(leader0, jnp.zeros(6), ts, model="hcw")
    with pytest.raises(ValueError, match="rtol"):
        linear_stm(leader0, ts, rtol=0.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        linear_stm(leader0, ts[::-1])
