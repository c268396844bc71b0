"""Gradients at scale (issue 12, item 4): BacksolveAdjoint and the default reverse
mode's checkpoint count, against central finite differences of `propagate` and against
the default adjoint; the variational `stm` against forward-mode AD through the solver."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj

MU = 398600.4418
PERIOD = 2 * np.pi * np.sqrt(7000.0**3 / MU)
LEADER0 = np.asarray(fj.leader_from_elements(7000.0, 0.01, 0.9, 0.3, 0.5, 0.2))
REL0 = np.array([
    [0.5, 1.0, 0.3, 1e-4, -2e-4, 3e-4],
    [-1.0, 0.2, 0.5, 0.0, 2e-4, -1e-4],
    [2.0, -3.0, -0.4, 2e-4, -4e-3, 0.0],
])
TS = np.linspace(0.0, PERIOD, 4)
# Central-difference steps: small against the 7000 km nonlinearity scale, large against
# the solver's ~1e-11 relative noise (as in test_sensitivity.py).
REL_STEP = np.array([1e-2, 1e-2, 1e-2, 1e-5, 1e-5, 1e-5])
LEADER_STEP = np.array([1e-2, 1e-5, 1e-1, 1e-6, 1e-6, 1e-6])
J2_STEP = 1e-6


def _body(j2=None):
    # Array fields, so that a changed constant does not recompile propagate.
    fields = dict(mu=fj.EARTH.mu, radius=fj.EARTH.radius, j2=fj.EARTH.j2 if j2 is None else j2)
    return fj.Body(**{k: jnp.asarray(v, jnp.float64) for k, v in fields.items()})


def _cost(leader0, rel0, body, adjoint="reverse"):
    """Smooth cost of every output: squared separations plus a leader term."""
    # At stm's fixed default tolerances (the bounds below were set there).
    tr = fj.propagate(leader0, rel0, TS, body=body, adjoint=adjoint, rtol=1e-11, atol=1e-12)
    return jnp.sum(tr.relative[..., :3] ** 2) + 1e-3 * jnp.sum(tr.leader[:, 0])


def _fd(f, x, steps):
    """Central differences of the scalar f at x (any shape; steps broadcast to x)."""
    steps = np.broadcast_to(steps, x.shape)
    grad = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = steps[idx]
        grad[idx] = (float(f(x + e)) - float(f(x - e))) / (2 * steps[idx])
    return grad


@pytest.fixture(scope="module")
def backsolve_grad():
    return jax.grad(_cost, argnums=(0, 1, 2))(LEADER0, REL0, _body(), diffrax.BacksolveAdjoint())


def test_backsolve_matches_central_differences(backsolve_grad):
    g_leader, g_rel, g_body = backsolve_grad
    fd_rel = _fd(lambda r: _cost(LEADER0, r, _body()), REL0.copy(), REL_STEP)
    fd_leader = _fd(lambda lead: _cost(lead, REL0, _body()), LEADER0.copy(), LEADER_STEP)
    fd_j2 = _fd(lambda j: _cost(LEADER0, REL0, _body(j[0])), np.array([fj.EARTH.j2]), J2_STEP)
    # Per column (state component) relative to its largest entry over the followers.
    scale = np.max(np.abs(fd_rel), axis=0)
    assert np.max(np.abs(np.asarray(g_rel) - fd_rel) / scale) < 1e-6
    np.testing.assert_allclose(g_leader, fd_leader, rtol=1e-6, atol=1e-6 * np.abs(fd_leader).max())
    assert float(g_body.j2) == pytest.approx(fd_j2[0], rel=1e-6)


@pytest.mark.slow
def test_backsolve_matches_default_adjoint(backsolve_grad):
    # Backsolve re-solves the formation backwards and integrates the continuous adjoint,
    # the default differentiates the discrete solve: equal to the solver's tolerance.
    default = jax.grad(_cost, argnums=(0, 1, 2))(LEADER0, REL0, _body())
    for a, b in zip(jax.tree.leaves(backsolve_grad), jax.tree.leaves(default), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8 * np.abs(b).max())


def test_checkpoint_count_follows_outputs_and_span():
    # (That the count does not change the gradient: test_sensitivity.py, slow.)
    from formation_jax._propagate import reverse_checkpoints

    long = np.linspace(0.0, 10 * PERIOD, 11)
    assert reverse_checkpoints(long, LEADER0, 1e-8) == 16 + 11 // 3
    assert reverse_checkpoints(np.linspace(0.0, 100 * PERIOD, 301), LEADER0, 1e-8) == 116
    # A tenth of an orbit at rtol 1e-8 takes ~2 steps: no unused states.
    short = np.linspace(0.0, 0.1 * PERIOD, 3)
    assert reverse_checkpoints(short, LEADER0, 1e-8) <= 6
    # A traced leader counts orbits at the surface period: never fewer states.
    traced = jax.jit(lambda lead: jnp.asarray(reverse_checkpoints(short, lead, 1e-8)))(LEADER0)
    assert reverse_checkpoints(short, LEADER0, 1e-8) <= int(traced) <= 16 + 3 // 3


# Slow (52 s): a cross-check of the library against itself; the STM is checked against
# central differences in test_sensitivity.py, jacfwd through propagate in
# test_errors.py::test_jacfwd_at_the_default_adjoint_says_what_to_do.
@pytest.mark.slow
def test_stm_equals_forward_mode_through_the_solver():
    # The variational solve takes the forward's steps, so its matrices are the derivative
    # of the same discrete solution that jacfwd through propagate(adjoint="forward")
    # differentiates: equal to rounding, not merely to the tolerance.
    wrt_leader = True
    def f(z):
        d_leader = z[:6] if wrt_leader else 0.0
        tr = fj.propagate(LEADER0 + d_leader, REL0 + z[-6:], TS, body=_body(), adjoint="forward",
                          rtol=1e-11, atol=1e-12)
        return tr.leader, tr.relative

    m = 12 if wrt_leader else 6
    jac_leader, jac_rel = jax.jacfwd(f)(jnp.zeros(m))
    st = fj.stm(LEADER0, REL0, TS, body=_body(), wrt_leader=wrt_leader)

    def close(a, b):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11 * np.abs(b).max())

    close(st.rel_rel, jac_rel[..., -6:])
    if wrt_leader:
        close(st.rel_leader, jac_rel[..., :6])
        # Per column: the leader's columns span 1e-4 (h) to 1e4 (angles) in scale.
        for k in range(6):
            close(st.leader_leader[..., k], jac_leader[..., k])


@pytest.mark.parametrize("wrt_leader", [False, True])
def test_stm_in_chunks_of_followers(monkeypatch, wrt_leader):
    # Chunks of two (one with the leader's columns) for three followers: each chunk is
    # solved with its own steps, the last padded. Same matrices to the tolerance, each
    # follower's own, and the nominal states of propagate.
    import formation_jax._sensitivity as sens

    whole = fj.stm(LEADER0, REL0, TS, body=_body(), wrt_leader=wrt_leader)
    monkeypatch.setattr(sens, "_STM_CHUNK", 2)
    chunked = fj.stm(LEADER0, REL0, TS, body=_body(), wrt_leader=wrt_leader)
    fields = ("relative", "rel_rel") + (("rel_leader", "leader_leader") if wrt_leader else ())
    for name in fields:
        a, b = np.asarray(getattr(chunked, name)), np.asarray(getattr(whole, name))
        assert a.shape == b.shape, name
        scale = np.max(np.abs(b), axis=tuple(range(b.ndim - 1)), keepdims=True)
        assert np.max(np.abs(a - b) / np.maximum(scale, 1e-300)) < 1e-8, name
    nominal = fj.propagate(LEADER0, REL0, TS, body=_body(), rtol=1e-11, atol=1e-12).relative
    np.testing.assert_allclose(chunked.relative, nominal, rtol=0, atol=1e-9)
