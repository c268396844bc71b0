"""Differentiability with respect to disturbance parameters, stm / monte_carlo with a
disturbance, and the discrete-time controlled linear model against the ECI truth."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

MM = 1e-6  # km


def _leo(alt=450.0, e=1e-3, inc=51.6, seps=(1.0,), seed=5):
    a = ref.RE + alt
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.4, 0.3, 1.0)
    r_f, v_f = ref.bounded_followers(r_l, v_l, seps, seed)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    leader0 = fj.leader_from_eci(r_l, v_l)
    return r_l, v_l, r_f, v_f, leader0, period


def _final_position(leader0, rel0, ts, disturbance, adjoint="reverse"):
    traj = fj.propagate(leader0, rel0, ts, disturbance=disturbance, adjoint=adjoint)
    return traj.relative[-1, 0, :3]


def _check_grad(f, p0, step, rtol, jac=jax.jacrev):
    """Jacobian by AD vs central finite differences of f in p (scalar)."""
    jac = np.asarray(jac(f)(p0))
    fd = (np.asarray(f(p0 + step)) - np.asarray(f(p0 - step))) / (2 * step)
    np.testing.assert_allclose(jac, fd, rtol=rtol, atol=rtol * np.abs(fd).max())
    assert np.abs(fd).max() > 0


@pytest.mark.slow
def test_gradient_wrt_ballistic_coefficient_and_j3():
    # Forward mode, one solve for both parameters (reverse mode is checked with the thrust
    # below and compiles about three times longer).
    r_l, v_l, r_f, v_f, leader0, period = _leo(e=0.01)
    ts = jnp.array([0.0, 2 * period])

    def f(p):
        b, j3 = p[0] * 1e-2, p[1] * 1e-6  # scaled so that one step size suits both
        zonal = fj.ZonalHarmonics(j3=j3, j4=0.0, j5=0.0, j6=0.0)
        d = fj.FormationDisturbance(
            leader=fj.Drag(0.01) + zonal, followers=fj.Drag(b[None]) + zonal,
            per_follower=("ballistic",))
        # The conversion's w_x uses the same J3 (and drag) as the propagation.
        rel = fj.relative_from_eci(r_l, v_l, r_f, v_f, disturbance=d)
        # Tight tolerances: J3 moves the follower by micrometres here, and finite
        # differences at the default ones would be mostly solver noise.
        traj = fj.propagate(leader0, rel, ts, disturbance=d, adjoint="forward", rtol=1e-13,
                            atol=1e-14)
        return traj.relative[-1, 0, :3]

    p0 = jnp.array([3.0, -2.5])
    jac = np.asarray(jax.jacfwd(f)(p0))
    for k, step in enumerate((1e-2, 1e-1)):
        dp = jnp.zeros(2).at[k].set(step)
        fd = (np.asarray(f(p0 + dp)) - np.asarray(f(p0 - dp))) / (2 * step)
        assert np.abs(fd).max() > 0
        np.testing.assert_allclose(jac[:, k], fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_gradient_wrt_thrust_values():
    r_l, v_l, r_f, v_f, leader0, period = _leo()
    grid = jnp.linspace(0.0, period, 4)
    ts = jnp.array([0.0, period])
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    base = jnp.full((1, 3, 3), 1e-8)

    def f(v):
        values = base.at[0, 1, 1].set(v)
        d = fj.FormationDisturbance(followers=fj.PiecewiseThrust(grid, values),
                                    per_follower=("values",))
        return _final_position(leader0, rel0, ts, d)

    # Reverse mode on one projection of the final position, not jax.jacrev of all three
    # components, which vmaps the backward pass and compiles longer (this test, idle
    # machine: 105 s against 132 s).
    w = jnp.array([0.3, -1.1, 0.7])
    _check_grad(lambda v: w @ f(v), jnp.asarray(2e-8), 1e-9, 1e-6, jac=jax.grad)


def test_stm_takes_a_disturbance():
    r_l, v_l, r_f, v_f, leader0, period = _leo()
    ts = jnp.linspace(0.0, period, 3)
    d = fj.Drag(0.02) + fj.ZonalHarmonics()
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f, disturbance=d)
    st = fj.stm(leader0, rel0, ts, disturbance=d, wrt_leader=False)
    # Column j of Phi against finite differences of the disturbed propagation.
    eps = 1e-4
    for j in (0, 4):
        dz = jnp.zeros_like(rel0).at[0, j].set(eps * (1e-2 if j >= 3 else 1.0))
        # stm's own default tolerances: finite differences at the same step control.
        plus = fj.propagate(leader0, rel0 + dz, ts, disturbance=d, rtol=1e-11, atol=1e-12).relative
        minus = fj.propagate(leader0, rel0 - dz, ts, disturbance=d, rtol=1e-11, atol=1e-12).relative
        fd = (plus - minus)[-1, 0] / (2 * dz[0, j])
        np.testing.assert_allclose(np.asarray(st.rel_rel[-1, 0, :, j]), np.asarray(fd),
                                   rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    # The nominal the matrices are taken along is the disturbed solution (the program the
    # differences compiled). Drag and J3-J6 move it 3e-4 km from the J2-only one in this
    # orbit (measured), so an stm that dropped the disturbance fails this by far.
    nominal = fj.propagate(leader0, rel0, ts, disturbance=d, rtol=1e-11, atol=1e-12).relative
    assert np.abs(np.asarray(st.relative)[-1] - np.asarray(nominal)[-1]).max() < 1e-9


@pytest.mark.slow
def test_monte_carlo_takes_a_disturbance():
    r_l, v_l, r_f, v_f, leader0, period = _leo()
    ts = jnp.linspace(0.0, period, 3)
    d = fj.Drag(0.02) + fj.ZonalHarmonics()
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f, disturbance=d)
    res = fj.monte_carlo(leader0, rel0, ts, jax.random.key(0), 4,
                         rel_cov=jnp.diag(jnp.array([1e-6] * 3 + [1e-12] * 3)),
                         disturbance=d, progress=False)
    assert res.n_ok == 4
    # The mean of four near-nominal samples sits by the disturbed nominal.
    nominal = fj.propagate(leader0, rel0, ts, disturbance=d).relative
    assert np.abs(np.asarray(res.mean)[-1, 0, :3] - np.asarray(nominal)[-1, 0, :3]).max() < 5e-3


# ------------------------------------------------------------------ control matrices


def test_controlled_system_is_a_and_b():
    _, _, _, _, leader0, _ = _leo()
    a, b = fj.controlled_system(leader0)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(fj.system_matrix(leader0)))
    np.testing.assert_array_equal(np.asarray(b), np.vstack([np.zeros((3, 3)), np.eye(3)]))


def test_discrete_phi_gamma_against_eci_truth_with_thrust():
    # A follower that starts on the leader and is moved by thrust alone: the truth's
    # offset is then Gamma's doing, up to a linearization error ~ (offset)^2 / r.
    r_l, v_l, _, _, leader0, period = _leo()
    grid = np.linspace(0.0, period, 9)
    dc = fj.discretize_control(leader0, grid)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(8, 3)) * 1e-10  # km/s^2: metres of motion over the orbit
    lin = np.asarray(dc.simulate(jnp.zeros(6), u))

    def fa(t, r, v, rl, vl):
        i = min(np.searchsorted(grid, t, side="right") - 1, 7)
        return ref.lvlh_to_eci_vector(rl, vl, u[i])

    truth = ref.perturbed_relative_truth(r_l, v_l, r_l[None], v_l[None], grid, None, [fa],
                                         breaks=grid)[:, 0]
    err = np.linalg.norm(lin[:, :3] - truth[:, :3], axis=-1)
    moved = np.linalg.norm(truth[:, :3], axis=-1)
    assert moved.max() > 1e-3  # more than a metre
    assert err.max() < 1e-3 * MM
    assert np.abs(lin[:, 3:] - truth[:, 3:]).max() < 1e-12
    # Phi composes to the STM of the linear model.
    stm = fj.linear_stm(leader0, grid).stm
    chain = np.eye(6)
    for k in range(8):
        chain = np.asarray(dc.phi[k]) @ chain
    np.testing.assert_allclose(chain, np.asarray(stm[-1]), rtol=1e-8, atol=1e-10)
