"""Bad input raises a clear error naming the value; float32 warns; a failed solve is an
error or an explicit flag, never a silently truncated trajectory."""

import re
import time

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
        with pytest.warns(fj.LowPrecisionWarning, match=r"float32.*of the separation per orbit"):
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


# --- host checks come before any compilation ---------------------------------------------


class _Compilations:
    """Records every jaxpr trace and backend compilation (jax.monitoring, public API)
    while active, with the name of the function compiled."""

    def __init__(self):
        self.names = []

    def __call__(self, event, duration, **kwargs):
        del duration
        if event.endswith(("jaxpr_trace_duration", "backend_compile_duration")):
            self.names.append(str(kwargs.get("fun_name", "")))

    def __enter__(self):
        self.start = time.perf_counter()
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)
        self.seconds = time.perf_counter() - self.start
        return False

    def solves(self):
        return [n for n in self.names if "solve" in n or "chunk" in n]


def _raises_before_solving(match, fn, *args, **kwargs):
    """The error is a ValueError matching `match`, no solve was traced or compiled, and
    it came at once (a host check takes milliseconds; the bad solves took minutes)."""
    with _Compilations() as seen:
        msg = _raises(match, fn, *args, **kwargs)
    assert seen.solves() == [], seen.solves()
    assert seen.seconds < 2.0, seen.seconds
    return msg


@pytest.mark.parametrize("model", ["nonlinear", "linear"])
@pytest.mark.parametrize(
    "name,value,match",
    [
        ("rtol", 0.0, r"rtol must satisfy 0 < rtol < 1, got 0$"),
        ("rtol", np.nan, r"rtol must satisfy 0 < rtol < 1, got nan"),
        ("rtol", -1e-9, r"rtol must satisfy 0 < rtol < 1, got -1e-09"),
        ("rtol", 2.0, r"rtol must satisfy 0 < rtol < 1, got 2"),
        ("rtol", "tight", r"rtol must be a real number, got 'tight'"),
        ("atol", -1e-12, r"atol must be a finite number >= 0 km, got -1e-12"),
        ("atol", np.inf, r"atol must be a finite number >= 0 km, got inf"),
        ("dt0", 0.0, r"dt0 must be None or a finite number > 0 s, got 0"),
        ("dt0", -10.0, r"dt0 must be None or a finite number > 0 s, got -10"),
        ("dt0", np.nan, r"dt0 must be None or a finite number > 0 s, got nan"),
        ("max_steps", 0, r"max_steps must be a positive integer, got 0"),
        ("max_steps", -5, r"max_steps must be a positive integer, got -5"),
        ("max_steps", 10.5, r"max_steps must be a positive integer, got 10.5"),
        ("max_steps", True, r"max_steps must be a positive integer, got True"),
        ("max_steps", None, r"max_steps must be a positive integer, got None"),
    ],
)
def test_bad_solver_options(model, name, value, match):
    _raises_before_solving(match, fj.propagate, LEADER0, REL0, TS, model=model, **{name: value})


def test_rtol_and_atol_zero():
    _raises_before_solving(r"rtol must satisfy", fj.propagate, LEADER0, REL0, TS, rtol=0.0,
                           atol=0.0)


def test_zero_atol_needs_nonzero_separation():
    rel0 = REL0.copy()
    rel0[1, :3] = 0.0
    msg = _raises_before_solving(
        r"atol=0 needs every follower at a nonzero separation.*got 0 at index \(1,\)",
        fj.propagate, LEADER0, rel0, TS, atol=0.0,
    )
    assert "pass atol > 0" in msg
    # With every follower away from the leader, atol = 0 is a valid choice; the linear
    # model has no separation scale and ignores atol.
    assert bool(fj.propagate(LEADER0, REL0, TS, atol=0.0).succeeded)
    assert bool(fj.propagate(LEADER0, rel0, TS, atol=0.0, model="linear").succeeded)


def test_options_checked_in_linear_stm_and_monte_carlo():
    _raises_before_solving(r"rtol must satisfy", fj.linear_stm, LEADER0, TS, rtol=0.0)
    _raises_before_solving(r"max_steps must be", fj.linear_stm, LEADER0, TS, max_steps=0)
    cov = np.diag([1e-6] * 3 + [1e-12] * 3)
    for kw in (dict(rtol=np.nan), dict(dt0=0.0), dict(atol=-1.0), dict(max_steps=-5)):
        _raises_before_solving(
            r"(rtol|dt0|atol|max_steps) must", fj.monte_carlo, LEADER0, REL0, TS,
            jax.random.key(0), 4, rel_cov=cov, progress=False, **kw,
        )


# --- the body ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("mu", 0.0, r"Body.mu must be finite and > 0 km\^3/s\^2, got 0"),
        ("mu", -398600.0, r"Body.mu must be finite and > 0 km\^3/s\^2, got -398600"),
        ("mu", np.nan, r"Body.mu must be finite and > 0 km\^3/s\^2, got nan"),
        ("radius", 0.0, r"Body.radius must be finite and > 0 km, got 0"),
        ("radius", -6378.0, r"Body.radius must be finite and > 0 km, got -6378"),
        ("j2", np.nan, r"Body.j2 must be finite, got nan"),
        ("j2", np.inf, r"Body.j2 must be finite, got inf"),
    ],
)
def test_bad_body(field, value, match):
    consts = dict(mu=ref.MU, radius=ref.RE, j2=ref.J2)
    consts[field] = value
    _raises_before_solving(match, fj.Body, **consts)
    with pytest.raises(ValueError, match=r"Body.mu must be finite and > 0"):
        fj.Body(mu=np.array([ref.MU, -1.0]), radius=ref.RE, j2=ref.J2)


def test_body_still_traces_and_differentiates():
    """The check of concrete constants must not get in the way of jit, vmap or grad
    over a Body, nor of a Body built from traced values."""
    k = jax.jit(lambda mu: fj.Body(mu=mu, radius=ref.RE, j2=ref.J2).k_j2)(ref.MU)
    assert np.isclose(float(k), 1.5 * ref.J2 * ref.MU * ref.RE**2)
    ks = jax.vmap(lambda mu: fj.Body(mu, ref.RE, ref.J2).k_j2)(jnp.array([1.0, 2.0]))
    assert np.allclose(ks, 1.5 * ref.J2 * np.array([1.0, 2.0]) * ref.RE**2)
    g = jax.grad(lambda b: b.k_j2)(fj.EARTH)  # a Body of gradients: d/dj2 = 1.5 mu Re^2
    assert np.isclose(float(g.j2), 1.5 * ref.MU * ref.RE**2)


def test_traced_bad_body_raises_at_run_time():
    run = eqx.filter_jit(
        lambda mu: fj.propagate(LEADER0, REL0, TS, body=fj.Body(mu, ref.RE, ref.J2)).relative
    )
    assert np.all(np.isfinite(np.asarray(run(jnp.asarray(ref.MU)))))
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"body.mu must be finite and > 0"):
        run(jnp.asarray(-1.0))


# --- followers and orbits that fall through the centre ----------------------------------


def test_follower_at_rest_in_eci():
    r_l, v_l = fj.eci_from_leader(LEADER0)
    r_f = np.asarray(r_l) + np.array([0.5, -0.3, 0.2])
    rel0 = np.stack([REL0[0], np.asarray(fj.relative_from_eci(r_l, v_l, r_f, np.zeros(3)))])
    msg = _raises_before_solving(
        r"rel0: the follower's ECI orbit is rectilinear .* got \S+ at index \(1,\)",
        fj.propagate, LEADER0, rel0, TS,
    )
    assert "|r_j x v_j| must be > 0" in msg
    # Radial ECI velocity: the same.
    v_radial = 3.0 * r_f / np.linalg.norm(r_f)
    rel_radial = np.asarray(fj.relative_from_eci(r_l, v_l, r_f, v_radial))
    _raises_before_solving(r"rectilinear", fj.propagate, LEADER0, rel_radial, TS)


@pytest.mark.parametrize("v", [np.zeros(3), np.array([2.0, 0.0, 0.0])], ids=["zero", "radial"])
def test_rectilinear_state_to_elements(v):
    r = np.array([7000.0, 0.0, 0.0])
    for fn in (fj.eci_to_elements, fj.leader_from_eci):
        msg = _raises_before_solving(r"^v: the orbit is rectilinear", fn, r, v)
        assert "got 0" in msg


@pytest.mark.parametrize("fn", ELEMENT_FUNCTIONS)
@pytest.mark.parametrize(
    "index,name", [(3, "right ascension of the node raan"), (4, "argument of perigee argp"),
                   (5, "true anomaly nu")]
)
def test_nan_angles_to_elements(fn, index, name):
    args = [8000.0, 0.1, 0.5, 0.2, 0.3, 0.4]
    args[index] = np.nan
    _raises_before_solving(rf"{name} must be finite, got nan", fn, *args)


def test_eci_from_relative_rejects_nan():
    rel = REL0.copy()
    rel[0, 4] = np.nan
    _raises(r"^rel must be finite, got nan at index \(0, 4\)", fj.eci_from_relative, LEADER0, rel)
    leader = LEADER0.copy()
    leader[3] = np.nan
    _raises(r"^leader must be finite, got nan at index \(3,\)", fj.eci_from_relative, leader,
            REL0)


def test_relative_from_eci_names_its_arguments():
    r, v = (np.asarray(x) for x in fj.eci_from_leader(LEADER0))
    nan_r = r.copy()
    nan_r[0] = np.nan
    _raises(r"^r_leader must be finite, got nan at index \(0,\)", fj.relative_from_eci,
            nan_r, v, r, v)
    _raises(r"^r_leader: position norm \|r_leader\| must be > 0 km, got 0", fj.relative_from_eci,
            np.zeros(3), v, r, v)
    _raises(r"^v_leader: the orbit is rectilinear", fj.relative_from_eci, r, 0 * v, r, v)
    _raises(r"^v_leader must be finite", fj.relative_from_eci, r, v * np.nan, r, v)


# --- covariances ------------------------------------------------------------------------


def _transition():
    # The covariance checks need a StateTransition, not a solve: well-conditioned random
    # matrices (T = 3, N = 2) in place of fj.stm's, which would compile a variational solve.
    rng = np.random.default_rng(4)
    phi = np.eye(6) + 0.3 * rng.normal(size=(3, 2, 6, 6))
    zeros = np.zeros((3, 2, 6))
    return fj.StateTransition(jnp.asarray(TS[:3]), jnp.zeros((3, 6)), jnp.asarray(zeros),
                              jnp.asarray(phi), jnp.asarray(phi), jnp.asarray(phi[:, 0]))


def test_linear_covariance_rejects_nan_and_non_psd():
    tr = _transition()
    good = np.diag([1e-6, 1e-6, 1e-6, 1e-12, 1e-12, 1e-12])
    assert np.all(np.linalg.eigvalsh(np.asarray(fj.linear_covariance(tr, rel_cov=good))) > 0)
    nan = good.copy()
    nan[2, 2] = np.nan
    _raises(r"rel_cov must be finite, got nan at index \(2, 2\)", fj.linear_covariance, tr,
            rel_cov=nan)
    non_psd = good.copy()
    non_psd[0, 1] = non_psd[1, 0] = 1e-5  # |C01| > sqrt(C00 C11): an eigenvalue < 0
    lam = np.linalg.eigvalsh(non_psd).min()
    msg = _raises(r"rel_cov must be positive semi-definite", fj.linear_covariance, tr,
                  rel_cov=non_psd)
    assert f"{lam:.6g}" in msg
    asym = good.copy()
    asym[0, 1] = 1e-7
    _raises(r"rel_cov must be symmetric", fj.linear_covariance, tr, rel_cov=asym)
    # predict_covariance checks before solving.
    _raises_before_solving(r"leader_cov must be positive semi-definite", fj.predict_covariance,
                           LEADER0, REL0, TS, leader_cov=-np.eye(6))


def test_traced_non_psd_covariance_raises_at_run_time():
    tr = _transition()
    f = eqx.filter_jit(lambda c: fj.linear_covariance(tr, rel_cov=c))
    with pytest.raises(eqx.EquinoxRuntimeError, match="rel_cov must be positive semi-definite"):
        f(jnp.asarray(-np.eye(6)))


# --- Monte Carlo samplers ---------------------------------------------------------------


def _mc(sampler):
    return fj.monte_carlo(LEADER0, REL0, TS, jax.random.key(0), 4, sampler=sampler,
                          progress=False)


def test_sampler_with_wrong_shape():
    def one_follower_too_many(key, index):
        return jnp.asarray(LEADER0), jnp.zeros((3, 6)) + jnp.asarray(REL0[0])

    msg = _raises_before_solving(r"sampler\(key, index\) must return \(leader \(6,\), rel "
                                 r"\(2, 6\)\)", _mc, one_follower_too_many)
    assert "(6,) and (3, 6)" in msg

    def no_pair(key, index):
        return jnp.asarray(LEADER0)

    _raises_before_solving(r"must return a pair", _mc, no_pair)


def test_sampler_not_traceable():
    def uses_python_int(key, index):
        shift = 1e-3 * int(index)  # concretizes a tracer
        return jnp.asarray(LEADER0), jnp.asarray(REL0) + shift

    msg = _raises_before_solving(r"sampler must be JAX-traceable", _mc, uses_python_int)
    assert "jax.numpy and jax.random" in msg


# --- below the surface during the run ---------------------------------------------------


def test_follower_below_the_surface_during_the_run():
    """(-100, 0, 0, -2, 0, 0) km, km/s starts above the surface and dives 1000 km below
    it. The time is checked against the ECI truth: the follower's radius from a plain
    scipy J2 propagation crosses the Earth's radius at the same time."""
    rel0 = np.stack([REL0[0], np.array([-100.0, 0.0, 0.0, -2.0, 0.0, 0.0])])
    ts = np.linspace(0.0, 0.5 * PERIOD, 301)
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"follower 1 at t = \d+.*s went below"):
        fj.propagate(LEADER0, rel0, ts)
    traj = fj.propagate(LEADER0, rel0, ts, throw=False)
    assert bool(traj.succeeded)
    assert np.asarray(traj.below_surface).tolist() == [False, True]
    assert float(traj.surface_time[0]) == np.inf and float(traj.leader_surface_time) == np.inf
    r_l, v_l = (np.asarray(x) for x in fj.eci_from_leader(LEADER0))
    r_f, v_f = ref.eci_from_lvlh(r_l, v_l, rel0[1])
    fine = np.linspace(0.0, ts[-1], 20001)
    r, _ = ref.propagate_eci(r_f, v_f, fine)
    radius = np.linalg.norm(r[:, 0], axis=-1)
    assert radius.min() < ref.RE - 900  # it really goes deep
    t_cross = fine[np.argmax(radius <= ref.RE)]
    # Linear interpolation between outputs 0.5 * PERIOD / 300 ~ 10 s apart.
    assert abs(float(traj.surface_time[1]) - t_cross) < 2.0
    # A single follower gives a scalar time; the linear model flags it too.
    one = fj.propagate(LEADER0, rel0[1], ts, throw=False)
    assert one.surface_time.shape == () and bool(one.below_surface)
    lin = fj.propagate(LEADER0, rel0, ts, throw=False, model="linear")
    assert np.asarray(lin.below_surface).tolist() == [False, True]
    # A formation that stays above: nothing flagged, throw=True returns normally.
    ok = fj.propagate(LEADER0, REL0, ts)
    assert not np.any(np.asarray(ok.below_surface))
    # Only the start and one period as outputs: both are above the surface, the pass
    # below is seen at the solver's step ends (the time is a step end, within one step).
    sparse = np.array([0.0, PERIOD])
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"follower 1 at t = \d+.*s went below"):
        fj.propagate(LEADER0, rel0, sparse)
    coarse = fj.propagate(LEADER0, rel0, sparse, throw=False)
    assert np.asarray(coarse.below_surface).tolist() == [False, True]
    assert t_cross <= float(coarse.surface_time[1]) < t_cross + 0.1 * PERIOD


def test_below_surface_under_jit_raises_at_run_time():
    rel0 = np.array([[-100.0, 0.0, 0.0, -2.0, 0.0, 0.0]])
    ts = np.linspace(0.0, 0.5 * PERIOD, 101)
    run = eqx.filter_jit(lambda r: fj.propagate(LEADER0, r, ts).relative)
    with pytest.raises(eqx.EquinoxRuntimeError, match="went below the body's surface"):
        run(rel0)


# --- highly eccentric orbits ------------------------------------------------------------


@pytest.mark.parametrize("nu", [0.0, np.pi], ids=["perigee", "apogee"])
def test_very_eccentric_orbit_from_perigee_or_apogee(nu):
    """e = 0.999 (perigee 6687 km) over one orbit: with error scales fixed at t0 this
    took over 8e5 steps from either end; scaled on the current state, a few 1e3. The
    result is checked against the ECI truth (scipy DOP853 of the follower's offset)."""
    a, e = 6687.0 / 0.001, 0.999
    r_l, v_l = ref.kepler_to_eci(a, e, 0.9, 0.3, 0.5, nu)
    r_f, v_f = ref.bounded_followers(r_l, v_l, (1.0,), seed=5)
    leader0 = fj.leader_from_eci(r_l, v_l)
    rel0 = fj.relative_from_eci(r_l, v_l, r_f, v_f)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    ts = np.linspace(0.0, period, 9)
    # Fixed tolerances: this checks the step control's scales. (At the default accuracy
    # target the calibration at e = 0.999 asks for rtol 1e-13, beyond 20,000 steps.)
    traj = fj.propagate(leader0, rel0, ts, max_steps=20_000, rtol=1e-11, atol=1e-12)
    assert int(traj.num_steps) < 5_000
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts, rtol=3e-14)
    sep = np.linalg.norm(truth[..., :3], axis=-1)
    err = np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1)
    # From apogee, the truth itself is uncertain at ~3e-7 of the final separation after
    # the perigee pass (it moves by 1.1e-6 km of 3.3 km between its rtol 1e-13 and
    # 3e-14, while the library's result moves by less from rtol 1e-11 to 1e-13): the
    # bound is 1e-5 of the separation, orders of magnitude below any step-control defect.
    assert np.all(err < 1e-5 * sep), (err / sep).max()


# --- autodiff and precision -------------------------------------------------------------


def test_jacfwd_at_the_default_adjoint_says_what_to_do():
    f = lambda r0: fj.propagate(LEADER0, r0, TS[:2]).relative[-1]  # noqa: E731
    with pytest.raises(TypeError, match=r"pass adjoint='forward'"):
        jax.jacfwd(f)(jnp.asarray(REL0))
    g = lambda r0: fj.propagate(LEADER0, r0, TS[:2], adjoint="forward").relative[-1]  # noqa: E731
    jac = np.asarray(jax.jacfwd(g)(jnp.asarray(REL0)))
    # Against central finite differences of the same solve.
    eps = 1e-6
    d = np.zeros_like(REL0)
    d[0, 1] = eps
    fd = (np.asarray(f(REL0 + d)) - np.asarray(f(REL0 - d))) / (2 * eps)
    assert np.allclose(jac[:, :, 0, 1], fd, rtol=1e-5, atol=1e-9)


def test_float32_default_tolerances_do_not_grind():
    """float32 with the default (float64) tolerances took 161k steps for one orbit; the
    tolerances are now floored at float32's resolution, and the warning says how large
    the error is (measured in the warning's docstring: ~2 % of the separation)."""
    with jax.enable_x64(False):
        leader0 = jnp.asarray(LEADER0, dtype=jnp.float32)
        rel0 = jnp.asarray(REL0, dtype=jnp.float32)
        ts = jnp.asarray(np.linspace(0.0, PERIOD, 5), dtype=jnp.float32)
        with pytest.warns(fj.LowPrecisionWarning, match=r"tolerances are raised to rtol >= 1e-05"):
            traj = fj.propagate(leader0, rel0, ts)
        assert traj.relative.dtype == jnp.float32
        assert bool(traj.succeeded) and int(traj.num_steps) < 1_000
    truth = np.asarray(fj.propagate(LEADER0, REL0, np.linspace(0.0, PERIOD, 5)).relative)
    sep = np.linalg.norm(REL0[:, :3], axis=-1)
    err = np.linalg.norm(np.asarray(traj.relative, float)[..., :3] - truth[..., :3], axis=-1)
    # The warning's figure: up to ~20 % of the separation per orbit (follower 1 drifts).
    assert np.all(err < 0.3 * sep), err / sep
