"""The fused formation solver: against diffrax's own Dopri8 and the ECI truth, over
chunks of followers and over devices (tests/conftest.py gives the CPU two devices)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj
from formation_jax import _propagate, _solver

A, E, INC = ref.RE + 700.0, 0.01, 0.9
PERIOD = 2 * np.pi * np.sqrt(A**3 / ref.MU)


def _formation(n, seed=0, sep=(0.2, 20.0)):
    r_l, v_l = ref.kepler_to_eci(A, E, INC, 0.3, 0.5, 0.1)
    r_f, v_f = ref.bounded_followers(r_l, v_l, np.geomspace(*sep, n), seed)
    return r_l, v_l, np.asarray(r_f), np.asarray(v_f)


def _inputs(n, **kw):
    r_l, v_l, r_f, v_f = _formation(n, **kw)
    return fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f)


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 3 followers, so that a handful of followers spans several chunks."""
    monkeypatch.setattr(_solver, "CHUNK", 3)


def test_same_steps_and_states_as_diffrax_dopri8():
    leader0, rel0 = _inputs(6)
    ts = jnp.linspace(0.0, 3 * PERIOD, 7)
    kw = dict(rtol=1e-9, atol=1e-10)
    fused = fj.propagate(leader0, rel0, ts, **kw)
    generic = fj.propagate(leader0, rel0, ts, solver=diffrax.Dopri8(), **kw)
    # Same tableau, error estimate and controller: the step sequences agree up to the
    # order of floating-point operations.
    assert abs(int(fused.num_steps) - int(generic.num_steps)) <= 2
    sep = np.linalg.norm(rel0[:, :3], axis=1)
    diff = np.max(np.abs(fused.relative[..., :3] - generic.relative[..., :3]), axis=(0, 2))
    assert np.all(diff < 1e-7 * sep)


def test_dense_output_between_steps_matches_truth():
    # step_to_outputs=False takes Dopri8's dense output from the fused solver's stages.
    r_l, v_l, r_f, v_f = _formation(3)
    ts = np.linspace(0.0, 2 * PERIOD, 97)
    leader0, rel0 = fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f)
    traj = fj.propagate(leader0, rel0, ts, rtol=1e-10, atol=1e-11, step_to_outputs=False)
    assert int(traj.num_steps) < len(ts) - 1  # outputs really fall between steps
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts)
    err = np.max(np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1))
    assert err < 1e-5  # km


def test_chunks_against_truth(small_chunks):
    r_l, v_l, r_f, v_f = _formation(8)
    ts = np.linspace(0.0, 5 * PERIOD, 6)
    leader0, rel0 = fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f)
    assert _solver.chunk_layout(8, 3) == (3, 3)  # the last chunk is padded
    traj = fj.propagate(leader0, rel0, ts, rtol=1e-10, atol=1e-11)
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts)
    err = np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1)
    sep = np.linalg.norm(rel0[:, :3], axis=1)
    assert traj.relative.shape == (6, 8, 6)
    assert np.all(err.max(axis=0) < 1e-7 * sep + 1e-9)


def test_a_chunk_is_solved_on_its_own(small_chunks):
    leader0, rel0 = _inputs(7)
    ts = jnp.linspace(0.0, 2 * PERIOD, 5)
    kw = dict(rtol=1e-9, atol=1e-10)
    whole = fj.propagate(leader0, rel0, ts, **kw)
    # Chunk 1 (followers 3..5) takes its own steps: solving those three alone must give
    # the same states.
    alone = fj.propagate(leader0, rel0[3:6], ts, **kw)
    np.testing.assert_allclose(whole.relative[:, 3:6], alone.relative, rtol=0, atol=1e-12)


def test_split_over_devices_equals_one_device():
    if len(jax.local_devices()) < 2:
        pytest.skip("needs two local devices (tests/conftest.py asks for them)")
    n = 2 * _propagate.MIN_FOLLOWERS_PER_DEVICE + 37
    leader0, rel0 = _inputs(n, sep=(0.1, 10.0))
    ts = jnp.linspace(0.0, PERIOD, 3)
    kw = dict(rtol=1e-8, atol=1e-9)
    split = fj.propagate(leader0, rel0, ts, **kw)
    assert len(split.relative.sharding.device_set) == 2
    # Each device solves its half as one chunk with its own steps, as one device does
    # with that half alone (the second half is padded with a copy of its last follower).
    half = (n + 1) // 2
    assert _solver.chunk_layout(n, _solver.CHUNK, 2) == (1, half)
    for part in (slice(0, half), slice(half, n)):
        one = fj.propagate(leader0, rel0[part], ts, devices=jax.local_devices()[:1], **kw)
        assert len(one.relative.sharding.device_set) == 1
        np.testing.assert_allclose(np.asarray(split.relative[:, part]),
                                   np.asarray(one.relative), rtol=0, atol=1e-12)
    assert split.relative.shape == (3, n, 6)


@pytest.mark.parametrize("bad", [[], ["cpu"], "twice"])
def test_bad_devices(bad):
    leader0, rel0 = _inputs(2)
    if bad == "twice":
        bad = [jax.devices()[0]] * 2
    with pytest.raises(ValueError, match="devices"):
        fj.propagate(leader0, rel0, jnp.linspace(0.0, 10.0, 2), devices=bad)


def test_gradient_through_chunks_matches_finite_differences(monkeypatch):
    leader0, rel0 = _inputs(5)
    ts = jnp.linspace(0.0, PERIOD, 3)
    kw = dict(rtol=1e-10, atol=1e-12)

    def cost(rel):
        return jnp.sum(fj.propagate(leader0, rel, ts, **kw).relative[-1, :, :3] ** 2)

    whole = np.asarray(jax.grad(cost)(rel0))
    monkeypatch.setattr(_solver, "CHUNK", 3)
    grad = np.asarray(jax.grad(cost)(rel0))
    # Chunks take other steps than the whole formation: the gradients agree to the
    # tolerance, not to rounding.
    np.testing.assert_allclose(grad, whole, rtol=1e-5, atol=1e-9)
    # Central differences of an adaptive solve are noisy at the 1e-4 level (a changed
    # input moves the steps), so they check the gradient to 1e-3.
    for j, k in ((0, 0), (4, 4), (3, 1)):  # followers in the first, last (padded) chunk
        h = 1e-5 if k < 3 else 1e-8
        e = jnp.zeros_like(rel0).at[j, k].set(h)
        fd = (cost(rel0 + e) - cost(rel0 - e)) / (2 * h)
        assert abs(grad[j, k] - fd) < 1e-3 * abs(fd)


def test_reverse_mode_with_few_checkpoints_matches_central_differences():
    # 3 checkpoints for ~37 steps: the backward pass recomputes most steps from
    # checkpoints. It gave gradients off by percents (one component 24.8 instead of
    # 41.1) while the same solve with a checkpoint per step was right.
    leader0, rel0 = _inputs(3)
    ts = jnp.linspace(0.0, 2 * PERIOD, 3)
    weights = jnp.array([[1.0, 2.0, 3.0], [-2.0, 1.0, 0.5], [0.3, -1.0, 2.0]])

    def cost(rel, checkpoints):
        traj = fj.propagate(leader0, rel, ts, rtol=1e-9, atol=1e-10,
                            adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints))
        return jnp.sum(weights * traj.relative[-1, :, :3])

    steps = int(fj.propagate(leader0, rel0, ts, rtol=1e-9, atol=1e-10).num_steps)
    assert steps > 10 * 3
    few = np.asarray(jax.grad(cost)(rel0, 3))
    every = np.asarray(jax.grad(cost)(rel0, steps + 10))
    np.testing.assert_allclose(few, every, rtol=1e-6, atol=1e-9)
    # Central differences of the adaptive solve are noisy at ~1e-4 (a changed input
    # moves the steps); the defect was 1e-2 and more.
    for j in range(3):
        for k in range(6):
            h = 1e-5 if k < 3 else 1e-8
            e = jnp.zeros_like(rel0).at[j, k].set(h)
            fd = float((cost(rel0 + e, 3) - cost(rel0 - e, 3)) / (2 * h))
            assert abs(few[j, k] - fd) < 1e-3 * np.max(np.abs(few[:, k])), (j, k, few[j, k], fd)


def test_per_follower_disturbance_over_chunks(small_chunks):
    leader0, rel0 = _inputs(5)
    ts = jnp.linspace(0.0, PERIOD, 3)
    # A different constant thrust on each follower: the chunks must carry their own.
    thrust = fj.ConstantThrust(jnp.linspace(1e-9, 5e-9, 5)[:, None] * jnp.array([0.0, 1.0, 0.0]))
    dist = fj.FormationDisturbance(followers=thrust, per_follower=True)
    kw = dict(rtol=1e-10, atol=1e-11, disturbance=dist)
    chunked = fj.propagate(leader0, rel0, ts, **kw)
    generic = fj.propagate(leader0, rel0, ts, solver=diffrax.Dopri8(), **kw)
    np.testing.assert_allclose(chunked.relative, generic.relative, rtol=0, atol=1e-8)
    # And the thrust acts: without it the states differ by far more than that.
    plain = fj.propagate(leader0, rel0, ts, rtol=1e-10, atol=1e-11)
    assert np.max(np.abs(plain.relative[-1, 4] - chunked.relative[-1, 4])) > 1e-6


def test_surface_time_of_a_follower_in_a_later_chunk(small_chunks):
    leader0 = fj.leader_from_eci(*ref.kepler_to_eci(ref.RE + 300.0, 0.0, INC, 0.0, 0.0, 0.0))
    rel0 = jnp.zeros((5, 6)).at[:, 1].set(1.0)
    # Follower 4 (the padded last chunk) is sent down with 0.5 km/s radially inward: its
    # radial swing, ~0.5 / n = 430 km, reaches the surface 300 km below.
    rel0 = rel0.at[4, 3].set(-0.5)
    ts = jnp.linspace(0.0, 1500.0, 4)
    traj = fj.propagate(leader0, rel0, ts, throw=False)
    hit = np.isfinite(np.asarray(traj.surface_time))
    assert hit.tolist() == [False, False, False, False, True]
