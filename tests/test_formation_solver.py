"""The fused formation solver: against diffrax's own Dopri8 and the ECI truth, over
chunks of followers and over devices (tests/conftest.py gives the CPU two devices)."""

import functools

import diffrax
import equinox as eqx
import jax
import jax.extend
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


@pytest.mark.parametrize("orbit", ["leo", "e07"])
def test_looped_and_written_out_stages_both_match_truth(orbit):
    # The two forms of the step (FormationDopri8.looped): a loop over the stages, the
    # default for small states, and the stages written out, the default for large ones.
    # Each against the ECI truth, on a near-circular LEO orbit and on e = 0.7 from
    # perigee, where the step sizes change along the orbit.
    a, e = (A, E) if orbit == "leo" else ((ref.RE + 500.0) / 0.3, 0.7)
    r_l, v_l = ref.kepler_to_eci(a, e, 1.2, 0.4, 0.3, 0.0)
    r_f, v_f = ref.bounded_followers(r_l, v_l, np.geomspace(0.3, 15.0, 4), 5)
    r_f, v_f = np.asarray(r_f), np.asarray(v_f)
    leader0, rel0 = fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f)
    ts = np.linspace(0.0, 2 * 2 * np.pi * np.sqrt(a**3 / ref.MU), 5)
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts)
    sep = np.linalg.norm(rel0[:, :3], axis=1)
    runs = {}
    for looped in (True, False):
        solver = fj.FormationDopri8(second_order=True, looped=looped)
        runs[looped] = fj.propagate(leader0, rel0, ts, rtol=1e-10, atol=1e-11, solver=solver)
        err = np.linalg.norm(np.asarray(runs[looped].relative)[..., :3] - truth[..., :3],
                             axis=-1)
        assert np.all(err.max(axis=0) < 1e-7 * sep), (looped, err.max(axis=0) / sep)
    # The same tableau and controller: the steps agree up to the order of operations.
    assert abs(int(runs[True].num_steps) - int(runs[False].num_steps)) <= 2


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


def test_nearby_follower_counts_share_one_program_and_each_follower_stays_its_own():
    # Eager solves are compiled for a rounded-up follower count (padded with copies of
    # the last follower, then cut back), so a second call with more followers compiles
    # nothing; each follower still matches its own ECI truth, so the padding moved
    # nothing.
    r_l, v_l, r_f, v_f = _formation(7, seed=3, sep=(0.5, 8.0))
    leader0, rel0 = fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f)
    assert _propagate.shape_bucket(5) == _propagate.shape_bucket(7)
    ts = np.linspace(0.0, 3 * PERIOD, 9)
    kw = dict(rtol=1e-10, atol=1e-11)
    program = _propagate._solve_nonlinear._cached
    few = fj.propagate(leader0, rel0[:5], ts, **kw)
    size = program._cache_size()
    traj = fj.propagate(leader0, rel0, ts, **kw)
    assert program._cache_size() == size
    assert few.relative.shape == (9, 5, 6) and few.surface_time.shape == (5,)
    assert traj.relative.shape == (9, 7, 6) and traj.surface_time.shape == (7,)
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts)
    err = np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1)
    sep = np.linalg.norm(rel0[:, :3], axis=1)
    assert np.all(err.max(axis=0) < 1e-7 * sep + 1e-9)


def test_nearby_output_counts_share_one_program_and_the_padding_changes_nothing(monkeypatch):
    # Eager solves are also compiled for a rounded-up number of output times, padded
    # with copies of ts[0] in front and cut back: a second call with a few more outputs
    # compiles nothing, and its states and steps are those of the solve without padding
    # (time_bucket patched to compile each count as it is), which matches the ECI truth.
    r_l, v_l, r_f, v_f = _formation(3, seed=5, sep=(0.5, 8.0))
    leader0, rel0 = fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f)
    assert _propagate.time_bucket(9) == _propagate.time_bucket(13) == 16
    # Above 256 followers the rounding stays within 1/8 (the outputs' memory grows with N).
    assert [_propagate.time_bucket(t, 1000) for t in (9, 13, 33, 65)] == [9, 13, 36, 72]
    kw = dict(rtol=1e-10, atol=1e-11)
    program = _propagate._solve_nonlinear._cached
    fj.propagate(leader0, rel0, np.linspace(0.0, 2 * PERIOD, 9), **kw)
    size = program._cache_size()
    ts = np.linspace(0.0, 3 * PERIOD, 13)
    traj = fj.propagate(leader0, rel0, ts, **kw)
    assert program._cache_size() == size
    assert traj.relative.shape == (13, 3, 6) and traj.leader.shape == (13, 6)
    np.testing.assert_array_equal(np.asarray(traj.ts), ts)
    monkeypatch.setattr(_propagate, "time_bucket", lambda t, n=1: t)
    plain = fj.propagate(leader0, rel0, ts, **kw)
    assert program._cache_size() == size + 1
    assert int(traj.num_steps) == int(plain.num_steps)
    for field in ("relative", "leader", "surface_time"):
        np.testing.assert_array_equal(np.asarray(getattr(traj, field)),
                                      np.asarray(getattr(plain, field)), err_msg=field)
    truth = ref.relative_truth(r_l, v_l, r_f, v_f, ts)
    err = np.linalg.norm(np.asarray(traj.relative)[..., :3] - truth[..., :3], axis=-1)
    sep = np.linalg.norm(rel0[:, :3], axis=1)
    assert np.all(err.max(axis=0) < 1e-7 * sep + 1e-9)


def test_a_chunk_is_solved_on_its_own(monkeypatch):
    # Chunks of 4: the 7 followers are compiled as 8 (shape_bucket), chunk 1 holds
    # followers 4..6 and a copy of 6, as does the solve of those three alone (also
    # compiled as 4). It takes its own steps, so the states must be the same.
    monkeypatch.setattr(_solver, "CHUNK", 4)
    leader0, rel0 = _inputs(7)
    ts = jnp.linspace(0.0, 2 * PERIOD, 5)
    kw = dict(rtol=1e-9, atol=1e-10)
    whole = fj.propagate(leader0, rel0, ts, **kw)
    assert _solver.chunk_layout(_propagate.shape_bucket(7), 4) == (2, 4)
    alone = fj.propagate(leader0, rel0[4:7], ts, **kw)
    np.testing.assert_allclose(whole.relative[:, 4:7], alone.relative, rtol=0, atol=1e-12)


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
    # with that half alone. The halves are of the follower count the solve was compiled
    # for (the second is padded with copies of its last follower).
    half = _propagate.shape_bucket(n) // 2
    assert _solver.chunk_layout(2 * half, _solver.CHUNK, 2) == (1, half)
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
    # The stages and the step's backward pass written out, as for large formations:
    # small ones loop over them by default, and the other gradient tests run that form.
    kw = dict(rtol=1e-10, atol=1e-12, solver=fj.FormationDopri8(second_order=True, looped=False))

    def cost(rel):
        return jnp.sum(fj.propagate(leader0, rel, ts, **kw).relative[-1, :, :3] ** 2)

    monkeypatch.setattr(_solver, "CHUNK", 3)
    monkeypatch.setattr(_solver, "UNROLLED_ADJOINT_STATE", 0)
    grad = np.asarray(jax.grad(cost)(rel0))
    # Central differences of an adaptive solve are noisy at the 1e-4 level (a changed
    # input moves the steps), so they check the gradient to 1e-3. (The gradient of the
    # unchunked solve, which these chunks match to 1e-5, is checked against differences
    # in test_transforms.py; comparing the two here cost a second reverse-mode compile.)
    for j, k in ((0, 0), (4, 4), (3, 1), (1, 3), (2, 2)):  # both chunks, the last padded
        h = 1e-5 if k < 3 else 1e-8
        e = jnp.zeros_like(rel0).at[j, k].set(h)
        fd = (cost(rel0 + e) - cost(rel0 - e)) / (2 * h)
        assert abs(grad[j, k] - fd) < 1e-3 * abs(fd)


@pytest.mark.slow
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


def _plain_dopri8_step(vf, t0, t1, y0, args, f0):
    """One Dopri8 step written plainly (no kernel boundaries): y1, error, stages."""
    tab = diffrax.Dopri8.tableau
    dt = t1 - t0
    ks = [f0]

    def combine(weights, y, *k):
        # Dopri8's rows of a are shorter than the stage list only by the stages to come.
        return y + dt * sum(float(w) * kj for w, kj in zip(weights, k, strict=True))

    for row, c in zip(tab.a_lower, tab.c, strict=True):
        y = jax.tree.map(functools.partial(combine, row), y0, *ks)
        ks.append(vf(t0 + float(c) * dt, y, args))
    err = jax.tree.map(lambda *k: combine(tab.b_error, 0.0, *k), *ks)
    return y, err, tuple(ks)


def _toy_field(t, y, args):
    """A nonlinear, time-dependent field on the solver's state with array parameters:
    cheap to compile, unlike the formation field written out 14 times."""
    from formation_jax._dynamics import FormationState

    p, q = args
    x = y.relative
    rel = tuple(q[k] * jnp.sin(x[(k + 1) % 6]) * x[k] + p[k % 3] * jnp.cos(t) * x[(k + 2) % 6]
                for k in range(6))
    return FormationState(-p[0] * y.leader + jnp.sin(q[1] * t) * y.leader ** 2, rel)


@pytest.mark.parametrize("second_order, made_jump, all_outputs, unrolled", [
    (True, False, True, False), (False, True, True, True), (True, False, False, True),
    (False, True, False, False),
])
def test_step_backward_pass_matches_autodiff(second_order, made_jump, all_outputs, unrolled):
    # The checkpointed step's backward pass is the Runge-Kutta adjoint written out, in
    # both its forms (a loop over the stages, or unrolled). Reference: JAX's reverse
    # mode of a plain Dopri8 step written here. The field depends on time and on
    # parameters (args). With `all_outputs` every output (y1, the error estimate, all 14
    # stage derivatives) gets a random cotangent, as with dense output; otherwise only
    # y1 and the last stage (the next step's first), the others None, as in a solve
    # with outputs at step ends. The full solve's gradients are checked against finite
    # differences above.
    from formation_jax._dynamics import FormationState

    rng = np.random.default_rng(4)
    y0 = FormationState(jnp.asarray(rng.normal(size=6)),
                        tuple(jnp.asarray(rng.normal(size=5)) for _ in range(6)))
    terms = diffrax.ODETerm(_toy_field)
    args = (jnp.asarray([0.3, -0.2, 0.5]), jnp.asarray(rng.normal(size=6)))
    t0, t1 = jnp.asarray(0.2), jnp.asarray(0.5)
    # Not the field at t0: without a jump, stage 0's cotangent goes to the solver state.
    state = jax.tree.map(lambda x: 1.01 * x, terms.vf(t0, y0, args))
    inputs = (terms, t0, t1, y0, args, state)

    def plain(inputs):
        terms, t0, t1, y0, args, state = inputs

        def vf(t, y, args):
            f = terms.vf(t, y, args)
            if second_order:  # the solver's own velocities for the position rates
                return FormationState(f.leader, (*y.relative[3:], *f.relative[3:]))
            return f

        return _plain_dopri8_step(vf, t0, t1, y0, args, vf(t0, y0, args) if made_jump else state)

    jump = jnp.asarray(made_jump)
    shapes = eqx.filter_eval_shape(_solver._stages, inputs, jump, second_order)
    keys = iter(jax.random.split(jax.random.key(3), len(jax.tree.leaves(shapes))))
    g = jax.tree.map(lambda o: jax.random.normal(next(keys), o.shape, o.dtype), shapes)
    g_reference = g
    if not all_outputs:
        g_y1, g_err, g_ks = g
        g = (g_y1, None, (None,) * (len(g_ks) - 1) + (g_ks[-1],))
        g_reference = (g_y1, jax.tree.map(jnp.zeros_like, g_err),
                       tuple(jax.tree.map(jnp.zeros_like, k) for k in g_ks[:-1]) + (g_ks[-1],))

    @eqx.filter_jit
    def solver_step(inputs, g):
        out = _solver._stages(inputs, jump, second_order)
        return out, _solver._stages_adjoint(inputs, jump, second_order, out[2], g,
                                            unrolled)

    out, got = solver_step(inputs, g)
    # The reference runs op by op: XLA took ~7 minutes to compile it (JAX's transpose
    # of the written-out step; the hand-written adjoint compiles in seconds).
    want_out, vjp = eqx.filter_vjp(plain, inputs)
    (want,) = vjp(g_reference)
    (y1, err, ks), (want_y1, want_err, want_ks) = out, want_out
    for w_, o_ in zip(jax.tree.leaves((want_y1, want_ks)), jax.tree.leaves((y1, ks)),
                      strict=True):
        np.testing.assert_allclose(o_, w_, rtol=1e-13, atol=1e-13 * np.max(np.abs(w_)))
    # The error estimate is a difference of near-equal sums: rounding relative to dt |k|.
    for w_, o_, k_ in zip(jax.tree.leaves(want_err), jax.tree.leaves(err),
                          jax.tree.leaves(ks[-1]), strict=True):
        np.testing.assert_allclose(o_, w_, rtol=0, atol=1e-13 * float(t1 - t0) * np.max(np.abs(k_)))
    want_leaves, got_leaves = jax.tree.leaves(want), jax.tree.leaves(got)
    # The parameters, the times, y0 and the solver state.
    assert len(got_leaves) == len(want_leaves) == 2 + 2 + 7 + 7
    for w_, g_ in zip(want_leaves, got_leaves, strict=True):
        np.testing.assert_allclose(g_, w_, rtol=1e-10, atol=1e-12 * np.max(np.abs(w_)))
    state_bar = jax.tree.leaves(got[5])
    assert all(float(jnp.max(jnp.abs(x))) == 0 for x in state_bar) == made_jump


@pytest.mark.parametrize("a, e, inc", [
    (ref.RE + 700.0, 0.01, 0.9), (ref.RE + 400.0, 0.0, 0.0), (26600.0, 0.74, 1.1),
    (ref.RE + 800.0, 0.05, 3.05),
])
@pytest.mark.parametrize("sep", [1e-3, 5.0, 500.0])
def test_written_out_field_vjp_matches_autodiff_and_central_differences(a, e, inc, sep):
    # The reverse mode's field derivative is written out (`_solver._split_field_vjp`).
    # References: JAX's reverse mode of the field, and central differences of the field
    # along random directions of the leader, the followers and the body's constants
    # (arrays, so that their cotangents are formed). Followers 1 m to 500 km away; orbits
    # equatorial, eccentric and retrograde.
    from formation_jax._dynamics import FormationState

    rng = np.random.default_rng(int(sep * 1e3) % 97)
    n = 6
    body = fj.Body(jnp.asarray(ref.MU), jnp.asarray(ref.RE), jnp.asarray(ref.J2))
    leader = jnp.asarray(fj.leader_from_elements(a, e, inc, 0.3, 0.5, 2.0))
    pos = rng.normal(size=(3, n))
    pos *= sep * rng.uniform(0.5, 1.0, n) / np.linalg.norm(pos, axis=0)
    vel = 1e-3 * sep * rng.normal(size=(3, n))
    y = FormationState(leader, tuple(jnp.asarray(c) for c in np.concatenate([pos, vel])))
    cot = FormationState(jnp.asarray(rng.normal(size=6)),
                         tuple(jnp.asarray(rng.normal(size=n)) for _ in range(6)))
    terms = diffrax.ODETerm(_solver.split_formation_field)
    diff, static = eqx.partition((terms, body), eqx.is_inexact_array)

    def field(y, diff):
        terms, body = eqx.combine(diff, static)
        return terms.vf(0.0, y, body)

    vjp = jax.jit(lambda y, d, c: _solver._split_field_vjp(y, d, static, c))
    # The followers' (N,) cotangents to 2e-12 of each one's largest entry (measured:
    # up to 2.3e-13). The leader's and the constants', entry by entry, to 1e-13 r / sep:
    # they sum g(rho_j) - g(rho_l) as two terms, so they lose ~log10(r / sep) digits
    # (measured: 1e-7 at 1 m, 4e-13 at 5 and 500 km). The leader's own derivative,
    # differentiated by JAX, is left out by a zero cotangent here and checked with the
    # followers' below.
    tol_followers, tol_leader = 2e-12, 1e-13 * max(1.0, a / sep)

    def check(got, want, entrywise):
        # By position in the tree (y's cotangent, then the constants'), not by size:
        # the followers' leaves are (n,) = (6,), as large as the leader's.
        (y_got, d_got), (y_want, d_want) = got, want
        for w_, g_ in zip(y_want.relative, y_got.relative, strict=True):
            error = np.abs(np.asarray(g_) - np.asarray(w_))
            assert np.all(error <= tol_followers * np.max(np.abs(w_))), error.max()
        leader = [(y_want.leader, y_got.leader)] + list(zip(
            jax.tree.leaves(d_want), jax.tree.leaves(d_got), strict=True))
        for w_, g_ in leader:
            error = np.abs(np.asarray(g_) - np.asarray(w_))
            scale = np.abs(w_) if entrywise else np.max(np.abs(w_))
            assert np.all(error <= tol_leader * scale), (error, scale)

    only_followers = FormationState(jnp.zeros(6), cot.relative)
    got = vjp(y, diff, only_followers)
    check(got, jax.vjp(field, y, diff)[1](only_followers), entrywise=True)
    assert len(jax.tree.leaves(got[1])) == 3  # mu, radius, j2
    got = vjp(y, diff, cot)
    check(got, jax.vjp(field, y, diff)[1](cot), entrywise=False)

    # Central differences, one direction per input group, each scaled to its input.
    def pairing(y, diff):
        f = field(y, diff)
        return sum(jnp.sum(u * v) for u, v in zip(jax.tree.leaves(f), jax.tree.leaves(cot),
                                                   strict=True))

    def direction(tree):
        return jax.tree.map(lambda x: jnp.asarray(rng.normal(size=np.shape(x))) * (
            jnp.abs(x) + 1e-3 * jnp.max(jnp.abs(x))), tree)

    zero_y = jax.tree.map(jnp.zeros_like, y)
    zero_d = jax.tree.map(jnp.zeros_like, diff)
    leader_dir = FormationState(direction(y.leader), zero_y.relative)
    rel_dir = FormationState(zero_y.leader, direction(y.relative))
    h = 1e-6

    def moved(tree, step, along):
        return jax.tree.map(lambda u, v: u + step * v, tree, along)

    for dy, dd in ((leader_dir, zero_d), (rel_dir, zero_d), (zero_y, direction(diff))):
        plus = pairing(moved(y, h, dy), moved(diff, h, dd))
        minus = pairing(moved(y, -h, dy), moved(diff, -h, dd))
        numeric = float(plus - minus) / (2 * h)
        analytic = float(sum(jnp.sum(u * v) for u, v in zip(
            jax.tree.leaves((got[0], got[1])), jax.tree.leaves((dy, dd)), strict=True)))
        assert abs(analytic - numeric) <= 1e-6 * abs(analytic) + 1e-15, (analytic, numeric)


def _eqn_names(jaxpr):
    """Names of all primitives in `jaxpr`, its sub-jaxprs included."""
    names = [eqn.primitive.name for eqn in jaxpr.eqns]
    for sub in jax.extend.core.subjaxprs(jaxpr):
        names.extend(_eqn_names(sub))
    return names


def test_kernel_cond_under_vmap_is_a_cond_with_the_per_lane_results():
    # The field's kernel boundary: under vmap, with a predicate that differs between lanes,
    # it must still give each lane its own branch (as lax.cond does), and must stay a cond
    # in the program rather than become a select of both branches, inlined.
    # The branches close over `scale` (unbatched) and `w` (batched below), as the solver's
    # close over the field's arguments.
    scale = jnp.array([1.5, -0.5])

    def branches(w):
        # The false branch as the solver's: NaN whatever its operands.
        return (lambda t, y: jnp.sin(y) * t * w + scale,
                lambda t, y: jnp.full_like(y, jnp.nan))

    def plain(pred, t, y, w):
        return jax.lax.cond(pred, *branches(w), t, y)

    def ours(pred, t, y, w):
        return _solver.kernel_cond(pred, *branches(w), t, y)

    t, y, w = jnp.array([1.0, 2.0, 3.0]), jnp.arange(6.0).reshape(3, 2), jnp.array([2.0, 3.0, 5.0])
    for pred in ([True, False, True], [True] * 3, [False] * 3):
        pred = jnp.array(pred)
        expected = jnp.stack([plain(p, a, b, c) for p, a, b, c in zip(pred, t, y, w, strict=True)])
        got = jax.vmap(ours)(pred, t, y, w)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
        np.testing.assert_allclose(got[~jnp.isnan(got)], expected[~jnp.isnan(expected)],
                                   rtol=1e-15)
    # Predicate unbatched, operands batched; and operands unbatched, predicate batched.
    np.testing.assert_allclose(jax.vmap(ours, in_axes=(None, 0, 0, 0))(True, t, y, w),
                               jax.vmap(plain, in_axes=(None, 0, 0, 0))(True, t, y, w))
    pred = jnp.array([True, False])
    got = jax.vmap(ours, in_axes=(0, None, None, None))(pred, t[0], y[0], w[0])
    np.testing.assert_allclose(got[0], plain(True, t[0], y[0], w[0]))
    assert np.all(np.isnan(got[1]))
    # Derivatives: those of the plain cond, with vmap outside and inside.
    pred = jnp.array([True, True, True])

    def loss(fn):
        return lambda y, w: jnp.sum(jax.vmap(fn)(pred, t, y, w) ** 2)

    for a, b in zip(jax.grad(loss(ours), (0, 1))(y, w), jax.grad(loss(plain), (0, 1))(y, w),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14)
    tangent = jnp.ones_like(y)
    np.testing.assert_allclose(
        jax.vmap(lambda p, a, b, c, d: jax.jvp(lambda b: ours(p, a, b, c), (b,), (d,))[1])(
            pred, t, y, w, tangent),
        jax.vmap(lambda p, a, b, c, d: jax.jvp(lambda b: plain(p, a, b, c), (b,), (d,))[1])(
            pred, t, y, w, tangent), rtol=1e-14)
    # In the program: the plain cond, batched, holds no cond at all; ours does.
    batched = jnp.array([True, False, True])
    assert "cond" not in _eqn_names(jax.make_jaxpr(jax.vmap(plain))(batched, t, y, w).jaxpr)
    assert "cond" in _eqn_names(jax.make_jaxpr(jax.vmap(ours))(batched, t, y, w).jaxpr)
