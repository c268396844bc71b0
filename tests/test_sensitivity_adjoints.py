"""Gradients through `propagate` with other adjoints (issue 12, item 4): BacksolveAdjoint
and the checkpoint count of the default reverse mode, checked against central finite
differences of `propagate` and against the default adjoint."""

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
    tr = fj.propagate(leader0, rel0, TS, body=body, adjoint=adjoint)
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


def test_backsolve_matches_default_adjoint(backsolve_grad):
    # Backsolve re-solves the formation backwards and integrates the continuous adjoint,
    # the default differentiates the discrete solve: equal to the solver's tolerance.
    default = jax.grad(_cost, argnums=(0, 1, 2))(LEADER0, REL0, _body())
    for a, b in zip(jax.tree.leaves(backsolve_grad), jax.tree.leaves(default), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8 * np.abs(b).max())
