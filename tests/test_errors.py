"""Bad input raises a clear error naming the value; float32 warns; a failed solve is an
error or an explicit flag, never a silently truncated trajectory."""

import re

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

A = 7078.137
PERIOD = 2 * np.pi * np.sqrt(A**3 / ref.MU)
LEADER0 = np.asarray(fj.leader_from_elements(A, 0.01, 0.9, 0.1, 0.2, 0.3))
REL0 = np.array([[0.1, 1.0, 0.2, 1e-4, -2e-4, 1e-4], [1.0, -0.5, 0.3, 2e-4, -1e-4, -3e-4]])
TS = np.linspace(0.0, PERIOD, 5)


def _raises(match, fn, *args, **kwargs):
    with pytest.raises(ValueError, match=match) as info:
        fn(*args, **kwargs)
    return str(info.value)


# --- shapes ------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(5,), (7,), (2, 6), (1, 6), ()])
def test_leader0_wrong_shape(shape):
    bad = np.ones(shape) if shape else 1.0
    msg = _raises(r"leader0 must have shape \(6,\)", fj.propagate, bad, REL0, TS)
    assert str(tuple(shape)) in msg or str(np.shape(bad)) in msg


@pytest.mark.parametrize("shape", [(5,), (2, 5), (2, 7), (3, 2, 6), ()])
def test_rel0_wrong_shape(shape):
    bad = np.ones(shape) if shape else 1.0
    msg = _raises(r"rel0 must have", fj.propagate, LEADER0, bad, TS)
    assert str(np.shape(bad)) in msg


@pytest.mark.parametrize("ts", [np.zeros((2, 5)), np.array([0.0]), np.array(3.0)])
def test_ts_wrong_shape(ts):
    msg = _raises(r"ts must be a 1-d array", fj.propagate, LEADER0, REL0, ts)
    assert str(np.shape(ts)) in msg


@pytest.mark.parametrize(
    "fn,args,name",
    [
        (fj.leader_from_eci, (np.ones(4), np.ones(3)), "r"),
        (fj.eci_to_elements, (np.ones(3), np.ones((2, 2))), "v"),
        (fj.eci_from_leader, (np.ones(5),), "leader"),
        (fj.relative_from_eci, (np.ones(3), np.ones(3), np.ones(2), np.ones(3)), "r_follower"),
        (fj.eci_from_relative, (LEADER0, np.ones(3)), "rel"),
    ],
)
def test_conversions_wrong_last_axis(fn, args, name):
    _raises(rf"^{name} must have shape \(\.\.\., \d\)", fn, *args)


# --- orbits that are not orbits ---------------------------------------------------------

ELEMENT_FUNCTIONS = [fj.elements_to_eci, fj.leader_from_elements]


@pytest.mark.parametrize("fn", ELEMENT_FUNCTIONS)
@pytest.mark.parametrize("e", [1.0, 1.5, -0.1])
def test_bad_eccentricity(fn, e):
    msg = _raises(r"eccentricity e must satisfy 0 <= e < 1", fn, 8000.0, e, 0.5, 0.0, 0.0, 0.0)
    assert f"got {e:.10g}" in msg


@pytest.mark.parametrize("fn", ELEMENT_FUNCTIONS)
def test_perigee_inside_the_body(fn):
    # a (1 - e) = 6000 km < 6378.137 km; the message quotes the perigee radius and the
    # body's radius.
    msg = _raises(r"perigee radius", fn, 8000.0, 0.25, 0.5, 0.0, 0.0, 0.0)
    assert "got 6000" in msg and "6378.137" in msg
    # Another body's radius is the one that counts.
    small = fj.Body(mu=ref.MU, radius=5000.0, j2=ref.J2)
    assert np.all(np.isfinite(np.asarray(fn(8000.0, 0.25, 0.5, 0.0, 0.0, 0.0, small)[0])))


@pytest.mark.parametrize("fn", ELEMENT_FUNCTIONS)
def test_bad_elements_in_a_batch_are_located(fn):
    e = np.array([0.1, 0.2, 1.2, 0.3])
    msg = _raises(r"eccentricity", fn, 9000.0, e, 0.5, 0.0, 0.0, 0.0)
    assert "got 1.2" in msg and "index (2,)" in msg


@pytest.mark.parametrize("fn", ELEMENT_FUNCTIONS)
def test_nonpositive_semi_major_axis(fn):
    msg = _raises(r"semi-major axis", fn, -7000.0, 0.1, 0.5, 0.0, 0.0, 0.0)
    assert "-7000" in msg


def test_propagate_rejects_hyperbolic_leader():
    r, v = ref.kepler_to_eci(8000.0, 0.1, 0.5, 0.0, 0.0, 0.0)
    v_escape = np.sqrt(2 * ref.MU / np.linalg.norm(r))
    leader0 = np.asarray(fj.leader_from_eci(r, 1.2 * v_escape * v / np.linalg.norm(v)))
    msg = _raises(
        r"leader0: orbit must be elliptic, eccentricity e < 1", fj.propagate, leader0, REL0, TS
    )
    e_expected = 1.2**2 * 2 - 1  # at perigee, e = r v^2 / mu - 1
    assert f"got {e_expected:.4g}"[:8] in msg


def test_propagate_rejects_leader_perigee_inside_the_body():
    leader0 = LEADER0.copy()
    leader0[2] *= 0.9  # less angular momentum: perigee drops below the surface
    msg = _raises(
        r"leader0: perigee radius must exceed the body's radius 6378.137 km",
        fj.propagate,
        leader0,
        REL0,
        TS,
    )
    assert re.search(r"got \d+\.\d+", msg)


@pytest.mark.parametrize(
    "index,value,what",
    [(0, 0.0, "radius r"), (0, -7000.0, "radius r"), (2, -1.0, "angular momentum h")],
)
def test_propagate_rejects_nonpositive_radius_or_h(index, value, what):
    leader0 = LEADER0.copy()
    leader0[index] = value
    msg = _raises(rf"leader0: {what} must be > 0", fj.propagate, leader0, REL0, TS)
    assert f"got {value:.10g}" in msg


@pytest.mark.parametrize("fn", [fj.leader_from_eci, fj.eci_to_elements])
def test_zero_position_vector(fn):
    _raises(r"position norm \|r\| must be > 0 km, got 0", fn, np.zeros(3), np.ones(3))


# --- non-finite values ------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_inputs_to_propagate(bad):
    leader0 = LEADER0.copy()
    leader0[4] = bad
    _raises(
        r"leader0 must be finite, got (nan|inf|-inf) at index \(4,\)",
        fj.propagate,
        leader0,
        REL0,
        TS,
    )
    rel0 = REL0.copy()
    rel0[1, 3] = bad
    _raises(
        r"rel0 must be finite, got (nan|inf|-inf) at index \(1, 3\)",
        fj.propagate,
        LEADER0,
        rel0,
        TS,
    )
    ts = TS.copy()
    ts[2] = bad
    _raises(
        r"ts must be finite, got (nan|inf|-inf) at index \(2,\)", fj.propagate, LEADER0, REL0, ts
    )


def test_non_finite_inputs_to_conversions():
    _raises(r"eccentricity e must be finite", fj.elements_to_eci, 8000.0, np.nan, 0.5, 0, 0, 0)
    _raises(r"semi-major axis a must be finite", fj.leader_from_elements, np.inf, 0.1, 0.5, 0, 0, 0)
    _raises(r"inclination must be finite", fj.elements_to_eci, 8000.0, 0.1, np.nan, 0, 0, 0)
    r, v = ref.kepler_to_eci(8000.0, 0.1, 0.5, 0.0, 0.0, 0.0)
    nan_r, inf_v = r.copy(), v.copy()
    nan_r[1], inf_v[2] = np.nan, np.inf
    _raises(r"^r must be finite, got nan at index \(1,\)", fj.leader_from_eci, nan_r, v)
    _raises(r"^v must be finite, got inf at index \(2,\)", fj.eci_to_elements, r, inf_v)
    _raises(r"r_follower must be finite", fj.relative_from_eci, r, v, nan_r, v)
    _raises(r"v_follower must be finite", fj.relative_from_eci, r, v, r, inf_v)


# --- times and followers ----------------------------------------------------------------


@pytest.mark.parametrize("ts", [[0.0, 10.0, 10.0, 20.0], [0.0, 10.0, 5.0, 20.0], [10.0, 0.0]])
def test_times_must_increase(ts):
    msg = _raises(r"ts must be strictly increasing", fj.propagate, LEADER0, REL0, np.array(ts))
    steps = np.diff(ts)
    bad = int(np.argmax(steps <= 0))
    assert f"got {steps[bad]:.10g}" in msg and f"index ({bad},)" in msg


def test_follower_inside_the_body():
    rel0 = REL0.copy()
    rel0[1, 0] = -LEADER0[0]  # at the centre of the Earth
    msg = _raises(r"rel0: follower is inside the body", fj.propagate, LEADER0, rel0, TS)
    assert "index (1,)" in msg
    rel0[1, 0] = -800.0  # 6278 km from the centre: below the surface
    msg = _raises(r"rel0: follower is inside the body", fj.propagate, LEADER0, rel0, TS)
    r_j = np.linalg.norm([LEADER0[0] - 800.0, rel0[1, 1], rel0[1, 2]])
    assert f"got {r_j:.10g}" in msg


def test_bad_model_and_adjoint():
    _raises(r"model must be .*, got 'exact'", fj.propagate, LEADER0, REL0, TS, model="exact")
    _raises(r"adjoint must be", fj.propagate, LEADER0, REL0, TS, adjoint="backward")


# --- precision --------------------------------------------------------------------------


def test_float32_input_warns():
    """Under float32 (x64 off, as a user gets by default) the relative state loses
    centimetres: propagate warns."""
    with jax.enable_x64(False):
        leader0 = jnp.asarray(LEADER0, dtype=jnp.float32)
        rel0 = jnp.asarray(REL0, dtype=jnp.float32)
        ts = jnp.asarray(TS[:2] / 50, dtype=jnp.float32)
        assert leader0.dtype == jnp.float32
        with pytest.warns(fj.LowPrecisionWarning, match=r"float32.*centimetres"):
            traj = fj.propagate(leader0, rel0, ts, rtol=1e-5, atol=1e-6)
        assert traj.relative.dtype == jnp.float32
    # A float32 follower alone is enough to warn, even with x64 on.
    # (The solve then runs in the promoted dtype, float64.)
    with pytest.warns(fj.LowPrecisionWarning, match="rel0 is float32"):
        traj = fj.propagate(LEADER0, jnp.asarray(REL0, jnp.float32), TS, throw=False)
    assert bool(traj.succeeded) and traj.relative.dtype == jnp.float64


# --- solver failure ---------------------------------------------------------------------


def test_solver_failure_raises():
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"max_steps|maximum number of"):
        fj.propagate(LEADER0, REL0, TS, max_steps=4)


def test_solver_failure_flagged_with_throw_false():
    traj = fj.propagate(LEADER0, REL0, TS, max_steps=4, throw=False)
    assert not bool(traj.succeeded)
    assert traj.result == diffrax.RESULTS.max_steps_reached
    # Nothing after the failure is presented as a state.
    assert not np.all(np.isfinite(np.asarray(traj.relative[-1])))
    ok = fj.propagate(LEADER0, REL0, TS, throw=False)
    assert bool(ok.succeeded)
    assert ok.result == diffrax.RESULTS.successful


# --- inside a user's jit ----------------------------------------------------------------


def test_value_errors_raise_under_user_jit():
    """Traced values cannot be quoted, but must still stop the computation, with the same
    description. Under eqx.filter_jit that is an EquinoxRuntimeError; under jax.jit, JAX
    wraps it in its own runtime error (a RuntimeError or, from the CPU callback, a
    ValueError), whose text carries the description."""
    jax_errors = (RuntimeError, ValueError)
    for jit, error in ((jax.jit, jax_errors), (eqx.filter_jit, eqx.EquinoxRuntimeError)):
        run = jit(lambda l0, r0, ts: fj.propagate(l0, r0, ts).relative)
        assert np.all(np.isfinite(np.asarray(run(LEADER0, REL0, TS))))
        leader0 = LEADER0.copy()
        leader0[2] *= 0.9
        with pytest.raises(error, match="leader0: perigee radius must exceed"):
            run(leader0, REL0, TS)
        rel0 = REL0.copy()
        rel0[0, 2] = np.nan
        with pytest.raises(error, match="rel0 must be finite"):
            run(LEADER0, rel0, TS)
        with pytest.raises(error, match="ts must be strictly increasing"):
            run(LEADER0, REL0, TS[::-1])
    to_eci = eqx.filter_jit(fj.elements_to_eci)
    with pytest.raises(eqx.EquinoxRuntimeError, match="eccentricity e must satisfy"):
        to_eci(8000.0, 1.5, 0.5, 0.0, 0.0, 0.0)
    with pytest.raises(eqx.EquinoxRuntimeError, match="perigee radius"):
        to_eci(8000.0, 0.25, 0.5, 0.0, 0.0, 0.0)
    # Shape errors are structural: they are raised while tracing, as ValueError.
    with pytest.raises(ValueError, match=r"leader0 must have shape \(6,\)"):
        run(LEADER0[:5], REL0, TS)
