"""`propagate(..., accuracy=)` against independent ECI truths (tests/reference.py).

The target is the worst follower relative-position error over the run, km. Each check
compares the library's relative positions at every output time with a Cartesian ECI J2
truth differenced into LVLH (extended-precision heyoka, or DOP853 on the followers'
offsets), so the quantity checked is the one the target names, not the calibration's
own estimate. Besides meeting the target, the chosen tolerance must not be needlessly
tight: measured over targets 1e-7 to 1e-3 km in LEO and at e = 0.74, the worst error
was 0.19 to 0.41 times the target (benchmarks/bench_accuracy.py), so an error below a
tenth of the target would mean the calibration lost most of its purpose.
"""

import warnings

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj
from formation_jax import _accuracy, _propagate, _validate
from formation_jax._solver import DEFAULT_MAX_STEPS

MM = 1e-6  # km
SEPS = (0.1, 1.0, 10.0, 50.0, 50.0, 50.0)
# LEO 700 km and perigee 6687 km at e = 0.74, as tests/test_accuracy.py.
ORBITS = {
    "leo": (6378.137 + 700.0, 1e-3, 51.6),
    "e0.74": (6687.0 / 0.26, 0.74, 63.0),
}


def _initial(a, e, inc, seps, seed):
    r_l, v_l = ref.kepler_to_eci(a, e, np.radians(inc), 0.7, 1.1, 0.2)
    r_f, v_f = ref.bounded_followers(r_l, v_l, seps, seed)
    return r_l, v_l, r_f, v_f


@pytest.fixture(scope="module", params=list(ORBITS))
def twenty_orbits(request):
    a, e, inc = ORBITS[request.param]
    r_l, v_l, r_f, v_f = _initial(a, e, inc, SEPS, seed=3)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    ts = np.linspace(0.0, 20 * period, 97)
    r, v = ref.propagate_eci_extended(np.vstack([r_l, r_f]), np.vstack([v_l, v_f]), ts)
    truth = np.asarray(ref.relative_lvlh(r[:, :1], v[:, :1], r[:, 1:], v[:, 1:]), float)
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    return request.param, leader0, rel0, ts, truth


def _worst_error(traj, truth):
    return np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1).max()


@pytest.mark.parametrize("accuracy", [1e-3, None, 1e-7], ids=["1m", "default-1mm", "0.1mm"])
def test_accuracy_target_met_over_20_orbits(twenty_orbits, accuracy):
    name, leader0, rel0, ts, truth = twenty_orbits
    kwargs = {} if accuracy is None else {"accuracy": accuracy}
    target = _accuracy.DEFAULT_ACCURACY if accuracy is None else accuracy
    traj = fj.propagate(leader0, rel0, ts, **kwargs)
    assert bool(traj.succeeded)
    err = _worst_error(traj, truth)
    rtol = float(traj.rtol)
    assert err <= target, f"{name}: worst error {err:.3g} km > target {target:g} (rtol {rtol:g})"
    assert err >= target / 10, (
        f"{name}: worst error {err:.3g} km, needlessly below target {target:g} (rtol {rtol:g})"
    )
    assert float(traj.atol) == pytest.approx(_accuracy.ATOL_PER_RTOL * rtol)
    # The reported tolerances are the ones used: passed back, they give the same solve.
    again = fj.propagate(leader0, rel0, ts, rtol=rtol, atol=float(traj.atol))
    assert int(again.num_steps) == int(traj.num_steps)
    np.testing.assert_allclose(again.relative, traj.relative, rtol=0, atol=1e-12)


def test_eccentric_orbit_gets_a_tighter_tolerance(twenty_orbits):
    """The point of calibrating: at e = 0.74 the same target needs a much smaller rtol
    than in LEO (no fixed formula in the separations and orbits would say so)."""
    name, leader0, rel0, ts, _ = twenty_orbits
    rtol = float(fj.propagate(leader0, rel0, ts).rtol)
    if name == "leo":
        assert 1e-10 < rtol < 1e-8
    else:
        assert 3e-12 < rtol < 3e-10


def test_drifting_followers_are_calibrated_on():
    """Close followers with unmatched velocities drift apart by hundreds of km over 10
    LEO orbits; the widest at t0 are then not those with the largest errors. Eight
    followers, so the calibration picks four: checked against DOP853 on each follower's
    ECI offset (reference.relative_truth)."""
    a, e, inc = ORBITS["leo"]
    r_l, v_l, r_f, v_f = _initial(a, e, inc, (0.1, 1.0, 10.0, 50.0, 50.0), seed=5)
    rng = np.random.default_rng(7)
    n = np.sqrt(ref.MU / a**3)
    d = rng.normal(size=(3, 3))
    u = rng.normal(size=(3, 3))
    s = np.array([1.0, 2.0, 1.5])[:, None]
    r_f = np.vstack([r_f, r_l + s * d / np.linalg.norm(d, axis=1, keepdims=True)])
    v_f = np.vstack([v_f, v_l + 3 * n * s * u / np.linalg.norm(u, axis=1, keepdims=True)])
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    ts = np.linspace(0.0, 10 * period, 73)
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts, rtol=3e-14)
    sep = np.linalg.norm(truth[..., :3], axis=-1)
    assert sep[-1, 5:].min() > 1.5 * sep[-1, :5].max()  # the drifters end up the widest
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    chosen = np.asarray(_accuracy.calibration_followers(leader0, rel0, ts[0], ts[-1], fj.EARTH))
    assert len(set(chosen.tolist()) & {5, 6, 7}) >= 2, chosen
    traj = fj.propagate(leader0, rel0, ts)
    err = _worst_error(traj, truth)
    assert _accuracy.DEFAULT_ACCURACY / 10 <= err <= _accuracy.DEFAULT_ACCURACY, err


def _small_case(n_orbits=3, n_times=7):
    r_l, v_l, r_f, v_f = _initial(*ORBITS["leo"], (1.0, 20.0), seed=1)
    period = 2 * np.pi * np.sqrt(ORBITS["leo"][0] ** 3 / ref.MU)
    return (fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f),
            np.linspace(0.0, n_orbits * period, n_times))


def _calibration_programs():
    return (len(_accuracy._PROBES), _accuracy._probe_tolerances._cache_size(),
            _accuracy._fit._cache_size())


def test_new_targets_and_tolerances_do_not_recompile():
    leader0, rel0, ts = _small_case()
    fj.propagate(leader0, rel0, ts, accuracy=1e-4)
    sizes = (_calibration_programs(), _propagate._solve_nonlinear._cached._cache_size())
    rtols = {float(fj.propagate(leader0, rel0, ts, accuracy=a).rtol)
             for a in (1e-3, 1e-5, 1e-6, 3e-7)}
    assert len(rtols) == 4
    # Another formation size, beyond the rounded-up count the first was compiled for
    # (propagate's shape_bucket): the calibration is still the same programs.
    copies = -(-33 // rel0.shape[0])
    bigger = jnp.concatenate([rel0 * (1.0 - 0.02 * k) for k in range(copies)])
    assert _propagate.shape_bucket(bigger.shape[0]) > _propagate.shape_bucket(rel0.shape[0])
    fj.propagate(leader0, bigger, ts, accuracy=1e-5)
    assert _calibration_programs() == sizes[0]
    assert _propagate._solve_nonlinear._cached._cache_size() == sizes[1] + 1


def test_probes_run_side_by_side_choose_what_one_program_does():
    """Concrete inputs: the three probe solves are separate calls, the tightest in a
    worker thread. Their choice must be that of the calibration as one program (the
    path of traced inputs), whose probes run in order within it: a probe put in the
    wrong place, or a race between the threads, would move the fit far off."""
    leader0, rel0, ts = _small_case()
    args = (_propagate._solve_nonlinear, *(jnp.asarray(x) for x in (leader0, rel0, ts)),
            fj.EARTH, None, DEFAULT_MAX_STEPS, None, None)
    body = jax.tree.map(lambda x: jnp.asarray(x, args[2].dtype), fj.EARTH)
    for accuracy in (1e-4, 1e-6):
        threaded = [_accuracy.choose_tolerances(*args, accuracy) for _ in range(3)]
        _, rel_cal, ts_cal = _accuracy._calibration_inputs(*args[1:5])
        with _validate.in_graph_checks_off(True):
            single = _accuracy._calibrate(
                args[0], args[1], rel_cal, ts_cal, body, diffrax.Dopri8(), DEFAULT_MAX_STEPS,
                None, None, jnp.asarray(accuracy))
        for t in threaded:
            assert float(t.rtol) == float(single.rtol)
            # The two programs round differently; loose-tolerance solves amplify that
            # to ~1e-3 of the predicted error, far below what a misplaced probe gives
            # (a decade apart, a factor of ~8).
            np.testing.assert_allclose(float(t.predicted_error), float(single.predicted_error),
                                       rtol=1e-2)
        assert len({float(t.predicted_error) for t in threaded}) == 1


def test_calibration_of_inputs_on_another_device():
    """The probes' executables are per device: inputs committed to the second CPU
    device after a call on the first must not reach the first's executable."""
    leader0, rel0, ts = _small_case()
    first = fj.propagate(leader0, rel0, ts)
    second_device = jax.devices()[1]
    moved = fj.propagate(*(jax.device_put(jnp.asarray(x), second_device)
                           for x in (leader0, rel0, ts)))
    assert moved.relative.sharding.device_set == {second_device}
    assert float(moved.rtol) == float(first.rtol)
    np.testing.assert_allclose(moved.relative, first.relative, rtol=0, atol=1e-12)


def test_main_solve_compiled_beside_the_calibration_is_the_one_called():
    """The main solve is compiled in a thread while the calibration runs; the call that
    follows must use that executable, not compile its own."""
    leader0, rel0, ts = _small_case(n_times=23)  # 23 outputs: a shape no other test uses
    compiles = []

    def listener(event, duration, **kwargs):
        del duration
        if (event.endswith("backend_compile_duration")
                and "_solve_nonlinear" in str(kwargs.get("fun_name", ""))):
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        first = fj.propagate(leader0, rel0[:3], ts)
        assert len(compiles) == 1
        again = fj.propagate(leader0, rel0[:3], ts)
        assert len(compiles) == 1
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    np.testing.assert_array_equal(np.asarray(first.relative), np.asarray(again.relative))
    # The same solve at the chosen tolerances, passed back, reuses that program too.
    fixed = fj.propagate(leader0, rel0[:3], ts, rtol=float(first.rtol), atol=float(first.atol))
    np.testing.assert_array_equal(np.asarray(first.relative), np.asarray(fixed.relative))


def test_explicit_tolerances_are_kept_and_reported():
    leader0, rel0, ts = _small_case()
    traj = fj.propagate(leader0, rel0, ts, rtol=1e-9, atol=1e-10)
    assert float(traj.rtol) == 1e-9 and float(traj.atol) == 1e-10
    assert float(fj.propagate(leader0, rel0, ts, rtol=1e-9).atol) == _propagate.DEFAULT_ATOL
    assert float(fj.propagate(leader0, rel0, ts, atol=1e-10).rtol) == _propagate.DEFAULT_RTOL
    assert float(fj.propagate(leader0, rel0, ts, model="linear").rtol) == 1e-11


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(accuracy=1e-6, rtol=1e-9), r"accuracy=1e-06 and rtol=1e-09"),
        (dict(accuracy=1e-6, atol=1e-9), r"accuracy=1e-06 and atol=1e-09"),
        (dict(accuracy=0.0), r"accuracy must be a finite number > 0 km, got 0"),
        (dict(accuracy=-1e-3), r"accuracy must be a finite number > 0 km, got -0.001"),
        (dict(accuracy=float("nan")), r"accuracy must be a finite number > 0 km, got nan"),
        (dict(accuracy=np.inf), r"accuracy must be a finite number > 0 km, got inf"),
        (dict(accuracy="1mm"), r"accuracy"),
        (dict(accuracy=1e-6, model="linear"), r"accuracy=1e-06 is for model='nonlinear'"),
    ],
)
def test_bad_accuracy_arguments(kwargs, match):
    leader0, rel0, ts = _small_case()
    with pytest.raises(ValueError, match=match):
        fj.propagate(leader0, rel0, ts, **kwargs)


@pytest.mark.slow
def test_under_jit_vmap_and_grad():
    """Traced inputs: the calibration is traced with them (no host values needed), its
    choice equals the eager one, and gradients see the chosen tolerance as fixed."""
    leader0, rel0, ts = _small_case()
    eager = fj.propagate(leader0, rel0, ts)
    jitted = jax.jit(lambda lead, r: fj.propagate(lead, r, ts))(leader0, rel0)
    assert float(jitted.rtol) == float(eager.rtol)
    np.testing.assert_allclose(jitted.relative, eager.relative, rtol=0, atol=1e-12)
    # A second, three times wider formation, batched with the first: each calibrates on
    # its own followers and meets the target against its own truth.
    r_l, v_l, r_f, v_f = _initial(*ORBITS["leo"], (3.0, 60.0), seed=1)
    wide = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    batched = jax.vmap(lambda r: fj.propagate(leader0, r, ts))(jnp.stack([rel0, wide]))
    assert batched.rtol.shape == (2,)
    # Batched, the calibration's solves agree with the eager ones to their integration
    # error, not to round-off (as any vmapped solve at loose tolerances), which can move
    # the choice by one step of the rounding grid (10^(1/8)).
    ratio = float(batched.rtol[0]) / float(eager.rtol)
    assert 10 ** (-1 / 8) * (1 - 1e-9) <= ratio <= 10 ** (1 / 8) * (1 + 1e-9)
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts)
    err = np.linalg.norm(np.asarray(batched.relative[1])[..., :3] - truth[..., :3], axis=-1).max()
    assert err <= _accuracy.DEFAULT_ACCURACY, err
    rtol, atol = float(eager.rtol), float(eager.atol)

    def cost(r, **kw):
        return fj.propagate(leader0, r, ts, **kw).relative[-1, :, 1].sum()

    np.testing.assert_array_equal(jax.grad(cost)(rel0), jax.grad(cost)(rel0, rtol=rtol, atol=atol))


def test_float32_uses_the_floors_without_calibrating():
    leader0, rel0, ts = _small_case()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fj.LowPrecisionWarning)
        traj = fj.propagate(jnp.asarray(leader0, jnp.float32), jnp.asarray(rel0, jnp.float32),
                            jnp.asarray(ts, jnp.float32))
    assert float(traj.rtol) == pytest.approx(1e-5) and float(traj.atol) == pytest.approx(1e-8)


def test_unreachable_target_warns():
    leader0, rel0, ts = _small_case()
    with pytest.warns(UserWarning, match="float64 round-off"):
        traj = fj.propagate(leader0, rel0, ts, accuracy=1e-13)
    assert float(traj.rtol) == pytest.approx(_accuracy.RTOL_MIN)


def test_fit_interpolates_a_power_law():
    """fit_rtol on errors that follow C rtol^p exactly (reference error included) returns
    the grid value at or below the rtol for accuracy / SAFETY."""
    rtols = jnp.array([1e-8, 1e-9, 1e-10])
    c, p = 3e4, 0.9
    true = c * rtols**p
    measured = jnp.abs(true[:2] - true[2])  # errors of one sign: the worst case
    rtol, predicted = _accuracy.fit_rtol(rtols, measured, 1e-6)
    exact = (1e-6 / _accuracy.SAFETY / c) ** (1 / p)
    assert exact / 10 ** (1 / 8) <= float(rtol) <= exact * (1 + 1e-9)
    assert float(predicted) <= 1e-6 / _accuracy.SAFETY * (1 + 1e-6)
    assert float(predicted) == pytest.approx(c * float(rtol) ** p, rel=0.02)
    # Errors at the noise floor (no decrease): the fit falls back to p = 1, no NaN.
    rtol, _ = _accuracy.fit_rtol(rtols, jnp.array([1e-9, 1e-9]), 1e-6)
    assert np.isfinite(float(rtol))
    # Zero error (every follower at the leader): the loosest allowed.
    rtol, _ = _accuracy.fit_rtol(rtols, jnp.array([0.0, 0.0]), 1e-6)
    assert float(rtol) == pytest.approx(_accuracy.RTOL_MAX)


def test_monte_carlo_accepts_accuracy():
    leader0, rel0, ts = _small_case(n_orbits=1, n_times=3)
    cov = np.diag([1e-3] * 3 + [1e-6] * 3) ** 2
    key = jax.random.key(0)
    res = fj.monte_carlo(leader0, rel0, ts, key, 8, rel_cov=cov, progress=False, accuracy=1e-5)
    nominal = fj.propagate(leader0, rel0, ts, accuracy=1e-5)
    fixed = fj.monte_carlo(leader0, rel0, ts, key, 8, rel_cov=cov, progress=False,
                           rtol=float(nominal.rtol), atol=float(nominal.atol))
    np.testing.assert_array_equal(res.mean, fixed.mean)
    # The result reports the tolerances its samples were solved at: those the nominal
    # calibration chose (the same statistics, bit for bit, as with them given), and
    # the given ones.
    assert (res.rtol, res.atol) == (float(nominal.rtol), float(nominal.atol))
    assert (fixed.rtol, fixed.atol) == (res.rtol, res.atol)
    tight = fj.monte_carlo(leader0, rel0, ts, key, 8, rel_cov=cov, progress=False,
                           rtol=1e-11, atol=1e-12)
    assert (tight.rtol, tight.atol) == (1e-11, 1e-12)
    with pytest.raises(ValueError, match="accuracy=1e-05 and rtol=1e-09"):
        fj.monte_carlo(leader0, rel0, ts, key, 8, rel_cov=cov, accuracy=1e-5, rtol=1e-9)
