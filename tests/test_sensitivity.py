"""State-transition matrices and tensors, parameter sensitivities and checkpointed
gradients, checked against central finite differences of `propagate` and against each
other (forward vs reverse mode)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import formation_jax as fj
from formation_jax._sensitivity import (
    body_sensitivity,
    state_transition_tensors,
    stm,
    trajectory_value_and_grad,
)

MU = 398600.4418
PERIOD = 2 * np.pi * np.sqrt(7000.0**3 / MU)
LEADER0 = np.asarray(fj.leader_from_elements(7000.0, 0.01, 0.9, 0.3, 0.5, 0.2))
REL0 = np.array([[0.5, 1.0, 0.3, 1e-4, -2e-4, 3e-4], [-1.0, 0.2, 0.5, 0.0, 2e-4, -1e-4]])
TS = np.linspace(0.0, PERIOD, 4)
# Central-difference steps: small against the 7000 km nonlinearity scale, large against
# the solver's ~1e-11 relative noise.
REL_STEP = np.array([1e-2, 1e-2, 1e-2, 1e-5, 1e-5, 1e-5])
# The inclination and argument-of-latitude steps are 1e-5 rad: at 1e-6 the differences
# carry the adaptive solve's noise, which grows as 1/step (measured, fused solver, theta
# column of d rel / d leader: 8e-6 of the column at 5e-7, 3.4e-6 at 1e-6, 1.9e-7 at
# 3e-6, 3.4e-8 at 1e-5, 2.8e-8 at 1e-4; inclination 1.5e-6 at 1e-6, 4e-8 at 1e-5).
LEADER_STEP = np.array([1e-2, 1e-5, 1e-1, 1e-6, 1e-5, 1e-5])


def _body(**changes):
    # Array fields, so that a changed constant does not recompile propagate.
    fields = dict(mu=fj.EARTH.mu, radius=fj.EARTH.radius, j2=fj.EARTH.j2) | changes
    return fj.Body(**{k: jnp.asarray(v, jnp.float64) for k, v in fields.items()})


def _prop(leader0=LEADER0, rel0=REL0, body=None):
    # At the tolerances of stm / body_sensitivity / trajectory_value_and_grad (their
    # default rtol 1e-11), so that finite differences and values compare like with like.
    tr = fj.propagate(leader0, rel0, TS, body=_body() if body is None else body,
                      rtol=1e-11, atol=1e-12)
    return np.asarray(tr.leader), np.asarray(tr.relative)


def _central(f, x, steps):
    """Columns d f / d x_k by central differences; f returns an array."""
    cols = []
    for k, h in enumerate(steps):
        e = np.zeros_like(x)
        e[..., k] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def _assert_columns_close(actual, expected, rtol):
    """Each column within rtol of the largest entry of that column (over all times).

    Columns that vanish by symmetry (the node does not move an axisymmetric J2
    formation) are compared against a floor of 1e-8 of the largest entry overall."""
    scale = np.max(np.abs(expected), axis=tuple(range(expected.ndim - 1)), keepdims=True)
    scale = np.maximum(scale, 1e-8 * np.max(np.abs(expected)))
    err = np.abs(actual - expected) / scale
    assert np.max(err) < rtol, f"max column-relative error {np.max(err):.3g}"


@pytest.fixture(scope="module")
def transition():
    return stm(LEADER0, REL0, TS, body=_body())


def test_stm_matches_central_differences(transition):
    # The tangent seeding every follower at once must still give each follower its own
    # matrix: perturb ONE follower at a time in the differences.
    for j in range(REL0.shape[0]):
        def rel_j(x, j=j):
            rel0 = REL0.copy()
            rel0[j] = x
            return _prop(rel0=rel0)[1][:, j]

        fd = _central(rel_j, REL0[j].copy(), REL_STEP)
        _assert_columns_close(np.asarray(transition.rel_rel[:, j]), fd, 1e-6)
    fd_leader = _central(lambda x: _prop(leader0=x)[1], LEADER0.copy(), LEADER_STEP)
    _assert_columns_close(np.asarray(transition.rel_leader), fd_leader, 1e-6)
    fd_ll = _central(lambda x: _prop(leader0=x)[0], LEADER0.copy(), LEADER_STEP)
    _assert_columns_close(np.asarray(transition.leader_leader), fd_ll, 1e-6)
    # Identity at ts[0].
    np.testing.assert_allclose(transition.rel_rel[0], np.broadcast_to(np.eye(6), (2, 6, 6)),
                               atol=1e-14)


def test_stm_without_leader_matches_full(transition):
    partial = stm(LEADER0, REL0, TS, body=_body(), wrt_leader=False)
    assert partial.rel_leader is None and partial.leader_leader is None
    # Equal to rounding: batching 6 instead of 12 tangents reorders the arithmetic.
    np.testing.assert_allclose(partial.rel_rel, transition.rel_rel, rtol=1e-10, atol=1e-10)


def test_reverse_mode_matches_forward_stm(transition):
    # grad of c . rel(T) + d . leader(T) is c^T Phi + d^T Phi_leader: reverse mode through
    # the checkpointed solve against the forward-mode matrices.
    rng = np.random.default_rng(0)
    c = rng.normal(size=REL0.shape)
    d = rng.normal(size=6) * np.array([1, 1e3, 1e-4, 1e3, 1e3, 1e3])

    def cost(tr):
        return jnp.sum(c * tr.relative[-1]) + jnp.sum(d * tr.leader[-1])

    value, (g_leader, g_rel, g_body) = trajectory_value_and_grad(cost, LEADER0, REL0, TS,
                                                                 body=_body())
    expect_rel = np.einsum("ni,nij->nj", c, transition.rel_rel[-1])
    expect_leader = np.einsum("ni,nij->j", c, transition.rel_leader[-1]) + d @ np.asarray(
        transition.leader_leader[-1])
    np.testing.assert_allclose(g_rel, expect_rel, rtol=1e-10, atol=1e-10 * np.abs(expect_rel).max())
    np.testing.assert_allclose(g_leader, expect_leader, rtol=1e-10,
                               atol=1e-10 * np.abs(expect_leader).max())
    leader_T, rel_T = _prop()
    assert value == pytest.approx(np.sum(c * rel_T[-1]) + np.sum(d * leader_T[-1]), rel=1e-12)

    # The same gradient with respect to the body's constants, against central differences
    # of the cost (j2 and mu: the steps of test_body_sensitivity_matches_central_differences;
    # radius 1 km, whose truncation error is ~(1 km / 6378 km)^2 ~ 3e-8 relative).
    # Differences, not body_sensitivity's forward mode: one compiled solve fewer.
    def cost_of(field, v):
        leader_T, rel_T = _prop(body=_body(**{field: v}))
        return np.sum(c * rel_T[-1]) + np.sum(d * leader_T[-1])

    for field, h in (("j2", 1e-6), ("mu", 1e-2), ("radius", 1.0)):
        base = float(getattr(fj.EARTH, field))
        fd = (cost_of(field, base + h) - cost_of(field, base - h)) / (2 * h)
        assert float(getattr(g_body, field)) == pytest.approx(fd, rel=1e-6), field


@pytest.mark.slow
def test_checkpoint_count_does_not_change_gradient():
    def cost(tr):
        return jnp.sum(tr.relative[-1, :, :3] ** 2)

    _, g_default = trajectory_value_and_grad(cost, LEADER0, REL0, TS, body=_body())
    _, g_few = trajectory_value_and_grad(cost, LEADER0, REL0, TS, body=_body(), checkpoints=3)
    for a, b in zip(jax.tree.leaves(g_default), jax.tree.leaves(g_few), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_body_sensitivity_matches_central_differences():
    d_leader, d_rel = body_sensitivity(LEADER0, REL0, TS, body=_body())
    for field, h in (("j2", 1e-6), ("mu", 1e-2)):
        base = float(getattr(fj.EARTH, field))

        def rel_of(v, field=field):
            return _prop(body=_body(**{field: v[..., 0]}))[1]

        fd = _central(rel_of, np.array([base]), [h])[..., 0]
        got = np.asarray(getattr(d_rel, field))
        scale = np.max(np.abs(fd), axis=(0, 1), keepdims=True)
        assert np.max(np.abs(got - fd) / scale) < 1e-6, field
    # J2 matters: about 30 m of the 1 km formation's motion per orbit is due to it.
    assert np.max(np.abs(np.asarray(d_rel.j2)[-1, :, :3])) * fj.EARTH.j2 > 0.01


def test_second_order_tensor_matches_differences_of_stm(transition):
    tt = state_transition_tensors(LEADER0, REL0, TS, body=_body())
    np.testing.assert_allclose(tt.first, transition.rel_rel, rtol=1e-10, atol=1e-10)
    second = np.asarray(tt.second)
    np.testing.assert_allclose(second, np.swapaxes(second, -1, -2), rtol=1e-10,
                               atol=1e-12 * np.abs(second).max())
    for b in range(6):
        e = np.zeros(6)
        e[b] = REL_STEP[b]
        plus = stm(LEADER0, REL0 + e, TS, body=_body(), wrt_leader=False).rel_rel
        minus = stm(LEADER0, REL0 - e, TS, body=_body(), wrt_leader=False).rel_rel
        fd = (np.asarray(plus) - np.asarray(minus)) / (2 * REL_STEP[b])
        got = second[..., b]
        scale = np.max(np.abs(got[1:]))
        assert np.max(np.abs(got - fd)) < 1e-5 * scale, b
    # The tensor is not trivially zero: an along-track curvature appears within an orbit.
    assert np.abs(second[-1]).max() > 1e-6


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="inside the body"):
        stm(LEADER0, np.array([-7000.0, 0, 0, 0, 0, 0]), TS)
    with pytest.raises(ValueError, match="wrt"):
        state_transition_tensors(LEADER0, REL0, TS, wrt="mu")
    with pytest.raises(ValueError, match="checkpoints"):
        trajectory_value_and_grad(lambda tr: 0.0, LEADER0, REL0, TS, checkpoints=0)
    with pytest.raises(ValueError, match="strictly increasing"):
        stm(LEADER0, REL0, TS[::-1])
