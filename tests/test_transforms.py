"""JAX transformations: jit equals eager, vmap equals a Python loop, repeated calls do
not recompile, and derivatives (reverse and forward mode) through `propagate` agree
with central finite differences."""

import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

A_LEO = 6378.137 + 700.0
PERIOD = 2 * np.pi * np.sqrt(A_LEO**3 / ref.MU)


def _leader(e=0.05, inc=0.9, raan=0.1, argp=0.2, nu=0.3, a=A_LEO):
    return fj.leader_from_elements(a, e, inc, raan, argp, nu)


REL0 = jnp.array(
    [
        [0.3, 1.0, 0.2, 1e-4, -2e-4, 1e-4],
        [2.0, -3.0, 1.0, 2e-4, -1e-4, -3e-4],
        [-10.0, 20.0, 5.0, -1e-3, 2e-2, 4e-3],
    ]
)
TS = jnp.linspace(0.0, 1.5 * PERIOD, 11)


def _assert_close(actual, expected, rtol=1e-13):
    for a, b in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape
        scale = np.max(np.abs(b))
        assert np.max(np.abs(a - b)) <= rtol * scale, np.max(np.abs(a - b)) / scale


# --- jit equals eager ------------------------------------------------------------------


def test_vector_fields_jit_equals_eager():
    leader = _leader(e=0.3, a=9500.0)
    body = fj.EARTH
    terms_eager = fj.leader_terms(leader, body)
    _assert_close(jax.jit(fj.leader_terms)(leader, body), terms_eager)
    _assert_close(jax.jit(fj.leader_field)(0.0, leader, body), fj.leader_field(0.0, leader, body))
    for rel in REL0:
        _assert_close(
            jax.jit(fj.follower_field)(0.0, rel, (leader, body)),
            fj.follower_field(0.0, rel, (leader, body)),
        )
    state = fj.FormationState(leader, REL0)
    eager = fj.formation_field(0.0, state, body)
    _assert_close(jax.jit(fj.formation_field)(0.0, state, body), eager)
    # The formation field is the leader field plus the follower field of each follower.
    _assert_close(eager.leader, fj.leader_field(0.0, leader, body), rtol=0)
    for k, rel in enumerate(REL0):
        _assert_close(eager.relative[k], fj.follower_field(0.0, rel, (leader, body)), rtol=1e-15)


def test_conversions_jit_equals_eager():
    rng = np.random.default_rng(3)
    e = rng.uniform(0, 0.7, 5)
    a = (6500.0 + rng.uniform(0, 20000, 5)) / (1 - e)
    inc, raan, argp, nu = rng.uniform(0, np.pi, 5), *rng.uniform(-np.pi, np.pi, (3, 5))
    args = (a, e, inc, raan, argp, nu)
    _assert_close(jax.jit(fj.elements_to_eci)(*args), fj.elements_to_eci(*args))
    _assert_close(jax.jit(fj.leader_from_elements)(*args), fj.leader_from_elements(*args))
    r, v = fj.elements_to_eci(*args)
    _assert_close(jax.jit(fj.eci_to_elements)(r, v), fj.eci_to_elements(r, v))
    leader = fj.leader_from_eci(r, v)
    _assert_close(jax.jit(fj.leader_from_eci)(r, v), leader)
    _assert_close(jax.jit(fj.eci_from_leader)(leader), fj.eci_from_leader(leader))
    _assert_close(jax.jit(fj.leader_elements)(leader), fj.leader_elements(leader))
    _assert_close(
        jax.jit(fj.lvlh_to_eci_matrix)(raan, inc, argp), fj.lvlh_to_eci_matrix(raan, inc, argp)
    )
    r_f, v_f = r + rng.normal(size=(5, 3)), v + 1e-3 * rng.normal(size=(5, 3))
    rel = fj.relative_from_eci(r, v, r_f, v_f)
    _assert_close(jax.jit(fj.relative_from_eci)(r, v, r_f, v_f), rel)
    _assert_close(jax.jit(fj.eci_from_relative)(leader, rel), fj.eci_from_relative(leader, rel))


def test_propagate_under_user_jit_equals_eager_call():
    leader0 = _leader()
    eager = fj.propagate(leader0, REL0, TS)
    jitted = jax.jit(lambda l0, r0, ts: fj.propagate(l0, r0, ts).relative)(leader0, REL0, TS)
    _assert_close(jitted, eager.relative, rtol=1e-12)


# --- vmap equals a loop -----------------------------------------------------------------


def test_vmap_over_followers_equals_loop():
    leader0 = _leader()

    # Fixed tight tolerances: at looser ones (e.g. those the default accuracy target
    # chooses) vmap and loop agree to the integration error, not to round-off.
    def one(rel):
        return fj.propagate(leader0, rel, TS, rtol=1e-11, atol=1e-12).relative  # (T, 6)

    vmapped = jax.vmap(one)(REL0)
    looped = jnp.stack([one(rel) for rel in REL0])
    # Each follower keeps its own step sizes under vmap, so this is round-off only.
    for k in range(len(REL0)):
        sep = float(jnp.linalg.norm(REL0[k, :3]))
        assert np.abs(np.asarray(vmapped[k] - looped[k])[:, :3]).max() < 1e-12 * sep
    # One batched call shares its steps between followers, so it differs from the loop by
    # the integration error only (far below the 1 mm budget).
    batched = fj.propagate(leader0, REL0, TS, rtol=1e-11, atol=1e-12).relative  # (T, N, 6)
    # At the default accuracy target each vmapped follower chooses the rtol it would alone.
    rtols = jax.vmap(lambda rel: fj.propagate(leader0, rel, TS).rtol)(REL0)
    assert [float(r) for r in rtols] == [float(fj.propagate(leader0, r, TS).rtol) for r in REL0]
    assert np.abs(np.asarray(batched - jnp.moveaxis(looped, 0, 1))[..., :3]).max() < 1e-9


@pytest.mark.slow
def test_vmap_over_scenarios_equals_loop():
    leaders = jnp.stack([_leader(), _leader(e=0.04, inc=1.7, nu=2.0), _leader(e=0.0, inc=0.02)])

    def one(leader0):  # fixed tolerances: see test_vmap_over_followers_equals_loop
        return fj.propagate(leader0, REL0, TS, rtol=1e-11, atol=1e-12).relative

    vmapped = jax.vmap(one)(leaders)
    for k in range(len(leaders)):
        _assert_close(vmapped[k], one(leaders[k]), rtol=1e-12)


# --- compilation ------------------------------------------------------------------------


class _CompileCounter:
    """Counts traces and backend compilations of the library's jitted solve, through
    jax.monitoring (public API)."""

    def __init__(self):
        self.events = []

    def __call__(self, event, duration, **kwargs):
        del duration
        if "_solve_nonlinear" in str(kwargs.get("fun_name", "")):
            self.events.append(event)

    def traces(self):
        return sum(e.endswith("jaxpr_trace_duration") for e in self.events)

    def compiles(self):
        return sum(e.endswith("backend_compile_duration") for e in self.events)


FIXED = dict(rtol=1e-10, atol=1e-11)


def test_repeated_calls_do_not_recompile():
    counter = _CompileCounter()
    jax.monitoring.register_event_duration_secs_listener(counter)
    try:
        # Fixed tolerances: the default accuracy target also compiles its calibration
        # solve, once per process, which another test may already have done
        # (tests/test_accuracy_target.py checks that path).
        # Shapes used nowhere else, so the first call must compile once and only once
        # (which also shows that the counter sees the library's compilations).
        ts = jnp.linspace(0.0, 0.5 * PERIOD, 7)
        rel0 = REL0[:2] * 0.5
        body = fj.Body(mu=jnp.asarray(ref.MU), radius=jnp.asarray(ref.RE), j2=jnp.asarray(ref.J2))
        fj.propagate(_leader(), rel0, ts, body=body, **FIXED)
        assert (counter.traces(), counter.compiles()) == (1, 1)
        # New values of every array input, including the body's constants: no recompile.
        fj.propagate(_leader(e=0.02, inc=2.0), rel0 * 3, ts * 2, body=body, **FIXED)
        fj.propagate(
            _leader(),
            -rel0,
            ts + 100.0,
            body=fj.Body(mu=body.mu * 1.001, radius=body.radius, j2=body.j2 * 2),
            **FIXED,
        )
        fj.propagate(np.asarray(_leader()), np.asarray(rel0), np.asarray(ts), body=body, **FIXED)
        assert (counter.traces(), counter.compiles()) == (1, 1)
    finally:
        jax.monitoring.unregister_event_duration_listener(counter)


# --- derivatives against finite differences --------------------------------------------

GRAD_TS = jnp.linspace(0.0, 1.5 * PERIOD, 4)
# Scales of the 21 inputs: leader (r, vx, h, raan, inc, theta), two followers'
# (x, y, z, x', y', z'), then mu, Re, J2. Finite-difference steps are 1e-5 of these.
_SCALES = np.array(
    [A_LEO, 1e-3, np.sqrt(ref.MU * A_LEO), 1, 1, 1]
    + [1, 1, 1, 1e-3, 1e-3, 1e-3] * 2
    + [ref.MU, ref.RE, ref.J2]
)
_RAAN = 3


def _flat_problem(adjoint):
    """Final relative states (12,) of two followers as a function of all 21 inputs.
    rtol = 1e-13 so that the integration error is far below what the finite differences
    resolve."""

    def f(x):
        body = fj.Body(mu=x[18], radius=x[19], j2=x[20])
        traj = fj.propagate(
            x[:6], x[6:18].reshape(2, 6), GRAD_TS, body=body, rtol=1e-13, adjoint=adjoint
        )
        return traj.relative[-1].ravel()

    return f


@pytest.fixture(scope="module")
def grad_problem():
    x0 = jnp.concatenate([_leader(), REL0[:2].ravel(), jnp.array([ref.MU, ref.RE, ref.J2])])
    f = jax.jit(_flat_problem("reverse"))
    cols = []
    for i in range(x0.size):
        h = 1e-5 * _SCALES[i]
        step = jnp.zeros_like(x0).at[i].set(h)
        cols.append((np.asarray(f(x0 + step)) - np.asarray(f(x0 - step))) / (2 * h))
    return x0, np.stack(cols, axis=1)  # (12, 21)


def _check_against_fd(jac, jac_fd):
    norms = np.linalg.norm(jac_fd, axis=0)
    # The orbit's node does not enter the relative motion (J2 is axisymmetric).
    assert np.abs(jac[:, _RAAN]).max() < 1e-12 * norms.max()
    others = np.arange(jac.shape[1]) != _RAAN
    err = np.linalg.norm(jac - jac_fd, axis=0)[others] / norms[others]
    assert err.max() < 1e-5, f"relative error per input {err}"


@pytest.mark.slow
def test_jacfwd_matches_finite_differences(grad_problem):
    x0, jac_fd = grad_problem
    jac = np.asarray(jax.jacfwd(_flat_problem("forward"))(x0))
    _check_against_fd(jac, jac_fd)


def test_grad_matches_finite_differences(grad_problem):
    x0, jac_fd = grad_problem
    f = _flat_problem("reverse")
    grad = jax.jit(jax.grad(lambda x, w: f(x) @ w))
    # Reverse mode, one output at a time: the full Jacobian, row by row.
    jac = np.stack([np.asarray(grad(x0, w)) for w in jnp.eye(12)])
    _check_against_fd(jac, jac_fd)
