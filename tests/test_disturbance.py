"""General perturbations (drag, J3..J6, thrust) against an independent Cartesian ECI
propagation with the same forces (reference.py), finite differences and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj
from formation_jax import _propagate
from formation_jax._dynamics import disturbed_leader_terms

MM = 1e-6  # km


def _leo(alt=700.0, e=1e-3, inc=45.0, n_orbits=10, n_times=81, seps=(1.0, 5.0), seed=3):
    a = ref.RE + alt
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.7, 1.1, 0.2)
    r_f, v_f = ref.bounded_followers(r_l, v_l, seps, seed)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    return r_l, v_l, r_f, v_f, np.linspace(0.0, n_orbits * period, n_times), period


def _library(r_l, v_l, r_f, v_f, ts, disturbance, **kwargs):
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f, t=ts[0], disturbance=disturbance)
    traj = fj.propagate(leader0, rel0, ts, disturbance=disturbance, **kwargs)
    assert bool(traj.succeeded)
    return np.asarray(traj.relative)


def _pos_err(rel, truth):
    return np.linalg.norm(rel[..., :3] - truth[..., :3], axis=-1)


# ------------------------------------------------------------------- zero disturbance


def test_no_disturbance_is_the_j2_model_bit_for_bit():
    r_l, v_l, r_f, v_f, ts, _ = _leo(n_orbits=1, n_times=5)
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    plain = fj.propagate(leader0, rel0, ts)
    for d in (None, fj.FormationDisturbance()):
        other = fj.propagate(leader0, rel0, ts, disturbance=d)
        np.testing.assert_array_equal(np.asarray(other.relative), np.asarray(plain.relative))
        np.testing.assert_array_equal(np.asarray(other.leader), np.asarray(plain.leader))
    # The conversions too.
    np.testing.assert_array_equal(
        np.asarray(fj.relative_from_eci(r_l, v_l, r_f, v_f, disturbance=None)),
        np.asarray(rel0))


# Slow (24 s): the disturbed path against the J2 path, i.e. the library against itself;
# the truth cases below check the disturbed path to 1 mm.
@pytest.mark.slow
def test_zero_thrust_takes_the_disturbed_path_and_matches_j2():
    r_l, v_l, r_f, v_f, ts, _ = _leo(n_orbits=2, n_times=9)
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    plain = np.asarray(fj.propagate(leader0, rel0, ts).relative)
    zero = np.asarray(fj.propagate(leader0, rel0, ts,
                                   disturbance=fj.ConstantThrust(jnp.zeros(3))).relative)
    # Same equations written differently (general-perturbation form): rounding only.
    assert _pos_err(zero, plain).max() < 1e-9


# ------------------------------------------------------------- truth: ECI propagation

U_LEADER = np.array([2e-8, -3e-8, 4e-8])  # km/s^2 (2e-5 m/s^2 scale)
U_FOLLOWERS = np.array([[-1e-8, 3e-8, 2e-8], [3e-8, 1e-8, -4e-8]])


def _thrust_ref(u):
    return lambda t, r, v, rl, vl: ref.lvlh_to_eci_vector(rl, vl, u)


def _case(name):
    """(library disturbance, truth leader accel, truth follower accels, setup kwargs)."""
    if name == "thrust_leader_only":
        d = fj.FormationDisturbance(leader=fj.ConstantThrust(U_LEADER))
        return d, lambda t, r, v: ref.lvlh_to_eci_vector(r, v, U_LEADER), [None, None], {}
    if name == "thrust_followers_only":
        d = fj.FormationDisturbance(followers=fj.ConstantThrust(U_FOLLOWERS),
                                    per_follower=("u",))
        return d, None, [_thrust_ref(u) for u in U_FOLLOWERS], {}
    if name == "thrust_leader_and_followers":
        # Each thrust on its own is a slow case; together they take one compiled solve.
        d = fj.FormationDisturbance(leader=fj.ConstantThrust(U_LEADER),
                                    followers=fj.ConstantThrust(U_FOLLOWERS),
                                    per_follower=("u",))
        return (d, lambda t, r, v: ref.lvlh_to_eci_vector(r, v, U_LEADER),
                [_thrust_ref(u) for u in U_FOLLOWERS], {})
    if name == "zonal_j3_j6_eccentric":
        d = fj.ZonalHarmonics()
        fa = lambda t, r, v, rl, vl: ref.zonal_accel(r)  # noqa: E731
        return d, lambda t, r, v: ref.zonal_accel(r), [fa, fa], dict(e=0.05, inc=63.0)
    if name == "drag_table_400km":
        b_f = np.array([0.005, 0.03])
        d = fj.FormationDisturbance(
            leader=fj.Drag(0.01), followers=fj.Drag(jnp.asarray(b_f)),
            per_follower=("ballistic",))

        def drag(b):
            return lambda t, r, v, rl, vl: ref.drag_accel(r, v, b, ref.vallado_density)

        return (d, lambda t, r, v: ref.drag_accel(r, v, 0.01, ref.vallado_density),
                [drag(b) for b in b_f], dict(alt=400.0, n_orbits=5))
    if name == "drag_exponential_still_air":
        dens = fj.ExponentialDensity(rho0=2.4e-11, h0=300.0, scale_height=53.6)
        d = fj.Drag(0.02, density=dens, rotation_rate=0.0)

        def rho(h):
            return ref.exponential_density(h, 2.4e-11, 300.0, 53.6)

        la = lambda t, r, v: ref.drag_accel(r, v, 0.02, rho, omega=0.0)  # noqa: E731
        fa = lambda t, r, v, rl, vl: ref.drag_accel(r, v, 0.02, rho, omega=0.0)  # noqa: E731
        return d, la, [fa, fa], dict(alt=400.0, n_orbits=5, seps=(0.5, 3.0))
    raise KeyError(name)


CASES = ["thrust_leader_and_followers", "zonal_j3_j6_eccentric", "drag_table_400km",
         pytest.param("thrust_leader_only", marks=pytest.mark.slow),
         pytest.param("thrust_followers_only", marks=pytest.mark.slow),
         pytest.param("drag_exponential_still_air", marks=pytest.mark.slow)]


@pytest.mark.parametrize("name", CASES)
def test_against_eci_truth_with_the_same_forces(name):
    d, la, fas, setup = _case(name)
    r_l, v_l, r_f, v_f, ts, _ = _leo(**setup)
    truth = ref.perturbed_relative_truth(r_l, v_l, r_f, v_f, ts, la, fas)
    rel = _library(r_l, v_l, r_f, v_f, ts, d)
    err = _pos_err(rel, truth)
    assert err.max() < 1 * MM, f"{name}: max position error {err.max() * 1e6:.3g} mm"
    # The disturbance is not negligible: without it the error would be far above 1 mm.
    plain = _library(r_l, v_l, r_f, v_f, ts, None)
    assert _pos_err(plain, truth).max() > 100 * MM


def test_piecewise_thrust_per_follower_against_truth():
    # Three followers, each with its own thrust profile: the eager solve is compiled for
    # four (shape_bucket), the fourth a copy of the third with its values, so this also
    # checks that the padding keeps each follower's own parameters.
    r_l, v_l, r_f, v_f, ts, period = _leo(n_orbits=10, n_times=81, seps=(1.0, 3.0, 5.0))
    assert _propagate.shape_bucket(3) == 4
    rng = np.random.default_rng(0)
    grid = np.linspace(0.0, ts[-1] + 1.0, 21)  # grid times fall between outputs
    values = rng.normal(size=(3, 20, 3)) * 2e-8
    d = fj.FormationDisturbance(followers=fj.PiecewiseThrust(grid, values),
                                per_follower=("values",))

    def profile(vals):
        def fa(t, r, v, rl, vl):
            i = min(max(np.searchsorted(grid, t, side="right") - 1, 0), len(vals) - 1)
            return ref.lvlh_to_eci_vector(rl, vl, vals[i])
        return fa

    truth = ref.perturbed_relative_truth(r_l, v_l, r_f, v_f, ts, None,
                                         [profile(v) for v in values], breaks=grid)
    err = _pos_err(_library(r_l, v_l, r_f, v_f, ts, d), truth)
    assert err.max() < 1 * MM, f"max position error {err.max() * 1e6:.3g} mm"


def test_feedback_law_with_a_disturbed_leader_against_truth():
    # The law reads the relative state, which depends on the leader's disturbed w_x:
    # this checks the conversions inside the field as well.
    r_l, v_l, r_f, v_f, ts, period = _leo(n_orbits=10, n_times=81)
    n = 2 * np.pi / period
    gain = 1e-3 * n**2  # weak damping: the formation stays a formation

    def law(t, leader, rel):
        return -gain * rel[:3] - 2e-2 * n * rel[3:]

    d = fj.FormationDisturbance(leader=fj.ZonalHarmonics(), followers=fj.FeedbackThrust(law))

    def fa(t, r, v, rl, vl):
        rel = ref.relative_lvlh_disturbed(rl, vl, ref.zonal_accel(rl), r, v)
        return ref.lvlh_to_eci_vector(rl, vl, -gain * rel[:3] - 2e-2 * n * rel[3:])

    truth = ref.perturbed_relative_truth(r_l, v_l, r_f, v_f, ts,
                                         lambda t, r, v: ref.zonal_accel(r), [fa, fa])
    err = _pos_err(_library(r_l, v_l, r_f, v_f, ts, d), truth)
    assert err.max() < 1 * MM, f"max position error {err.max() * 1e6:.3g} mm"


def test_follower_eci_uses_the_disturbed_frame():
    r_l, v_l, r_f, v_f, ts, _ = _leo(n_orbits=1, n_times=3)
    d = fj.FormationDisturbance(leader=fj.ConstantThrust(U_LEADER))
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f, disturbance=d)
    traj = fj.propagate(leader0, rel0, ts, disturbance=d)
    r, v = traj.follower_eci(disturbance=d)
    np.testing.assert_allclose(np.asarray(r[0]), r_f, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(v[0]), v_f, rtol=0, atol=1e-13)
    # The J2 frame rate would be off by r a_z / h x rho ~ 1e-8 km/s here.
    _, v_j2 = traj.follower_eci()
    assert np.abs(np.asarray(v_j2[0]) - v_f).max() > 1e-9


# ------------------------------------------------------------------------ a_x by jvp


def test_a_x_from_jvp_equals_finite_differences_of_w_x():
    # An explicitly time-dependent out-of-plane thrust exercises the t tangent of the jvp.
    def law(t, leader, rel):
        return jnp.array([0.0, 0.0, 1e-7 * jnp.sin(2 * jnp.pi * t / 600.0)])

    dist = fj.Drag(0.05) + fj.ZonalHarmonics() + fj.FeedbackThrust(law)
    r_l, v_l, _, _, _, period = _leo(alt=450.0, e=0.02)
    leader0 = fj.leader_from_eci(r_l, v_l)
    h = 2.0
    centres = np.linspace(0.0, period, 7)[1:]
    ts = np.concatenate([[0.0], (centres[:, None] + h * np.arange(-2, 3)).ravel()])
    traj = fj.propagate(leader0, jnp.zeros(6), ts, disturbance=dist)
    w_x, _ = fj.lvlh_angular_velocity(traj.leader, t=traj.ts, disturbance=dist)
    w = np.asarray(w_x[1:]).reshape(-1, 5)
    fd = (w[:, 0] - 8 * w[:, 1] + 8 * w[:, 3] - w[:, 4]) / (12 * h)
    mid = np.asarray(traj.leader[1:]).reshape(-1, 5, 6)[:, 2]
    a_x = np.asarray(jax.jit(jax.vmap(
        lambda t, s: disturbed_leader_terms(t, s, fj.EARTH, dist)[0].a_x))(centres, mid))
    j2_only = np.asarray(jax.vmap(lambda s: fj.leader_terms(s, fj.EARTH).a_x)(mid))
    np.testing.assert_allclose(a_x, fd, rtol=1e-6, atol=1e-16)
    # The disturbance's part of a_x is far above the tolerance.
    assert np.max(np.abs(a_x - j2_only)) > 1e3 * 1e-6 * np.max(np.abs(a_x))


# ------------------------------------------------------------------------ the models


def test_zonal_acceleration_is_the_gradient_of_the_potential():
    rng = np.random.default_rng(1)
    model = fj.ZonalHarmonics()
    for _ in range(5):
        d = rng.normal(size=3)
        r = d / np.linalg.norm(d) * rng.uniform(6700, 9000)
        a = np.asarray(model(0.0, jnp.asarray(r), jnp.zeros(3), None))
        eps = 1e-2  # km; central differences of the reference potential, error ~eps^2
        fd = np.array([(ref.zonal_potential(r + eps * e) - ref.zonal_potential(r - eps * e))
                       / (2 * eps) for e in np.eye(3)])
        np.testing.assert_allclose(a, fd, rtol=1e-6, atol=1e-9 * np.abs(a).max())
        np.testing.assert_allclose(a, ref.zonal_accel(r), rtol=1e-12, atol=1e-22)
        auto = np.asarray(jax.grad(model.potential)(jnp.asarray(r)))
        np.testing.assert_allclose(a, auto, rtol=1e-12, atol=1e-22)
        np.testing.assert_allclose(float(model.potential(jnp.asarray(r))),
                                   ref.zonal_potential(r), rtol=1e-13)


def test_each_zonal_term_is_a_leaf():
    r = jnp.array([5000.0, 3000.0, 4000.0])
    base = fj.ZonalHarmonics(j3=0.0, j4=0.0, j5=0.0, j6=0.0)
    for n in (3, 4, 5, 6):
        only = {f"j{k}": (1e-6 if k == n else 0.0) for k in (3, 4, 5, 6)}
        a = np.asarray(fj.ZonalHarmonics(**only)(0.0, r, None, None))
        np.testing.assert_allclose(a, ref.zonal_accel(np.asarray(r), {n: 1e-6}), rtol=1e-12)
    assert np.all(np.asarray(base(0.0, r, None, None)) == 0)


def test_piecewise_density_is_smooth_and_matches_the_table():
    dens = jax.jit(jax.vmap(fj.PiecewiseExponentialDensity()))
    hs = ref.VALLADO_H
    # At the base altitudes: the table, to the rounding of the corners (<= 1.3 %).
    np.testing.assert_allclose(np.asarray(dens(jnp.asarray(hs))), ref.VALLADO_RHO, rtol=1.3e-2)
    # Mid-band, outside the rounding windows: exactly the log-linear interpolant.
    mid = (hs[1:] + hs[:-1]) / 2
    loglin = np.exp(np.interp(mid, hs, np.log(ref.VALLADO_RHO)))
    np.testing.assert_allclose(np.asarray(dens(jnp.asarray(mid))), loglin, rtol=1e-12)
    # Continuous with a continuous derivative across every base altitude.
    eps = 1e-6
    lo, hi = dens(jnp.asarray(hs[1:] - eps)), dens(jnp.asarray(hs[1:] + eps))
    np.testing.assert_allclose(np.asarray(lo), np.asarray(hi), rtol=1e-6)
    d = jax.jit(jax.vmap(jax.grad(lambda h: jnp.log(fj.PiecewiseExponentialDensity()(h)))))
    np.testing.assert_allclose(np.asarray(d(jnp.asarray(hs[1:] - eps))),
                               np.asarray(d(jnp.asarray(hs[1:] + eps))), rtol=1e-5)
    for h in (123.4, 398.0, 417.0, 777.7, 1003.0, 1500.0):
        np.testing.assert_allclose(float(dens(jnp.asarray([h]))[0]), ref.vallado_density(h),
                                   rtol=1e-12)


def test_drag_acceleration_matches_the_formula():
    r = np.array([6778.0, 100.0, -50.0])
    v = np.array([0.1, 6.0, 4.5])
    a = np.asarray(fj.Drag(0.022)(0.0, jnp.asarray(r), jnp.asarray(v), None))
    np.testing.assert_allclose(a, ref.drag_accel(r, v, 0.022, ref.vallado_density),
                               rtol=1e-12)
    # Order of magnitude at 400 km: ~1e-9 km/s^2 for B = 0.022 m^2/kg.
    assert 1e-10 < np.linalg.norm(a) < 1e-8


# --------------------------------------------------------------------- bad parameters


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: fj.Drag(-0.01), "ballistic"),
        (lambda: fj.Drag(jnp.array([0.01, -1.0])), "ballistic"),
        (lambda: fj.ExponentialDensity(rho0=0.0), "rho0"),
        (lambda: fj.ExponentialDensity(scale_height=-5.0), "scale_height"),
        (lambda: fj.ExponentialDensity(scale_height=0.0), "scale_height"),
        (lambda: fj.PiecewiseExponentialDensity(densities=np.r_[ref.VALLADO_RHO[:-1], 0.0]),
         "densities"),
        (lambda: fj.PiecewiseExponentialDensity(top_scale_height=0.0), "top_scale_height"),
        (lambda: fj.ConstantThrust(jnp.array([np.nan, 0.0, 0.0])), "u"),
        (lambda: fj.ConstantThrust(jnp.array([0.0, 0.0])), "u"),
        (lambda: fj.PiecewiseThrust(jnp.array([0.0, 1.0]), jnp.array([[np.inf, 0, 0]])),
         "values"),
        (lambda: fj.PiecewiseThrust(jnp.array([0.0, 1.0, 0.5]), jnp.zeros((2, 3))), "times"),
        (lambda: fj.PiecewiseThrust(jnp.array([0.0, 1.0]), jnp.zeros((2, 3))), "values"),
        (lambda: fj.ZonalHarmonics(j3=np.nan), "j3"),
    ],
)
def test_bad_parameters_raise_naming_the_argument(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_disturbance_use_raises_before_compiling():
    r_l, v_l, r_f, v_f, ts, _ = _leo(n_orbits=1, n_times=5)
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    short = fj.PiecewiseThrust(jnp.array([0.0, ts[-1] / 2]), jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="thrust times must cover"):
        fj.propagate(leader0, rel0, ts, disturbance=short)
    late = fj.PiecewiseThrust(jnp.array([10.0, ts[-1]]), jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="thrust times must cover"):
        fj.propagate(leader0, rel0, ts, disturbance=late)
    wrong_n = fj.FormationDisturbance(followers=fj.Drag(jnp.array([0.01, 0.02, 0.03])),
                                      per_follower=("ballistic",))
    with pytest.raises(ValueError, match="disturbance.followers.*length N = 2"):
        fj.propagate(leader0, rel0, ts, disturbance=wrong_n)
    # True batches every array leaf, the density table's included.
    everything = fj.FormationDisturbance(followers=fj.Drag(jnp.array([0.01, 0.02])),
                                         per_follower=True)
    with pytest.raises(ValueError, match="altitudes"):
        fj.propagate(leader0, rel0, ts, disturbance=everything)
    with pytest.raises(ValueError, match="names no array leaf"):
        fj.propagate(leader0, rel0, ts, disturbance=fj.FormationDisturbance(
            followers=fj.Drag(jnp.array([0.01, 0.02])), per_follower=("balistic",)))
    with pytest.raises(ValueError, match="disturbance must be"):
        fj.propagate(leader0, rel0, ts, disturbance=lambda t, r, v, f: r)
    with pytest.raises(ValueError, match="model='nonlinear' only"):
        fj.propagate(leader0, rel0, ts, model="linear", disturbance=fj.Drag(0.01))
