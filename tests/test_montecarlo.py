"""Monte Carlo statistics against linear and second-order covariance propagation,
failure reporting, reproducibility, chunk-size independence and sharding."""

import os
import subprocess
import sys
import textwrap

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import Array

import formation_jax as fj
from formation_jax import _montecarlo as mc
from formation_jax._covariance import linear_covariance, predict_covariance
from formation_jax._montecarlo import (
    FAIL_INPUT,
    FAIL_SOLVER,
    FAIL_SURFACE,
    gaussian_sampler,
    monte_carlo,
)
from formation_jax._sensitivity import stm

MU = 398600.4418
PERIOD = 2 * np.pi * np.sqrt(7000.0**3 / MU)
LEADER0 = np.asarray(fj.leader_from_elements(7000.0, 0.01, 0.9, 0.3, 0.5, 0.2))
REL0 = np.array([[0.5, 1.0, 0.3, 1e-4, -2e-4, 3e-4], [-1.0, 0.2, 0.5, 0.0, 2e-4, -1e-4]])
TS = np.linspace(0.0, PERIOD, 4)
TINY_COV = np.diag([1e-3] * 3 + [1e-6] * 3) ** 2  # 1 m, 1 mm/s
N_TINY = 2048


@pytest.fixture(scope="module")
def tiny():
    return monte_carlo(LEADER0, REL0, TS, jax.random.key(0), N_TINY, rel_cov=TINY_COV,
                       chunk_size=512, progress=False)


@pytest.fixture(scope="module")
def transition():
    return stm(LEADER0, REL0, TS)


def _whiten(p):
    """Inverse Cholesky factors of (..., 6, 6) covariances."""
    return np.linalg.inv(np.linalg.cholesky(p))


def test_tiny_dispersions_match_linear_covariance(tiny, transition):
    assert tiny.n_ok == N_TINY and tiny.n_failed == 0
    phi = np.asarray(transition.rel_rel)
    predicted = np.asarray(linear_covariance(transition, rel_cov=TINY_COV))
    # Sampling error: with W = L^-1 S L^-T for P = L L^T, (n - 1) W is Wishart(I, n - 1),
    # so W_ii has std sqrt(2 / (n - 1)) and W_ij std sqrt(1 / (n - 1)). z = 5 over the
    # 21 x T x N entries keeps a false alarm below 1e-4.
    li = _whiten(predicted)
    w = li @ tiny.cov @ np.swapaxes(li, -1, -2)
    sigma = np.sqrt((1 + np.eye(6)) / (N_TINY - 1))
    assert np.max(np.abs(w - np.eye(6)) / sigma) < 5.0
    m = np.einsum("tnij,tnj->tni", li, tiny.mean - np.asarray(transition.relative))
    assert np.max(np.abs(m) * np.sqrt(N_TINY)) < 5.0
    # Without the sampling error: the samples' own initial covariance S0 = cov[0],
    # carried by Phi, must give the sampled covariance at every time (the map is linear
    # to ~1e-6 at these dispersions).
    carried = phi @ tiny.cov[0] @ np.swapaxes(phi, -1, -2)
    scale = np.sqrt(np.einsum("...ii->...i", carried))
    rel_err = (tiny.cov - carried) / (scale[..., :, None] * scale[..., None, :])
    assert np.max(np.abs(rel_err)) < 1e-4


def test_separation_statistics_are_consistent(tiny):
    # Percentiles are ordered and bracketed by the exact extremes.
    p = tiny.separation_percentiles
    assert np.all(np.diff(p, axis=0) >= 0)
    assert np.all(p[0] >= tiny.separation_min) and np.all(p[-1] <= tiny.separation_max)
    # The median separation is the distance of the mean position to first order.
    median = p[list(tiny.percentiles).index(50.0)]
    np.testing.assert_allclose(median, np.linalg.norm(tiny.mean[..., :3], axis=-1), rtol=1e-3)
    # Minimum distance to the leader over the run: never above the separation at ts[0].
    assert np.all(tiny.min_leader_distance <= np.linalg.norm(REL0[:, :3], axis=-1) + 0.01)
    assert tiny.collision_probability(1e-3) == 0.0
    assert tiny.collision_probability(1e4) == 1.0


def test_reproducible_with_key():
    kw = dict(rel_cov=TINY_COV, chunk_size=512, progress=False)
    # 500 samples run as one padded chunk of 512: the shape of the `tiny` fixture.
    a = monte_carlo(LEADER0, REL0, TS, jax.random.key(5), 500, **kw)
    b = monte_carlo(LEADER0, REL0, TS, jax.random.key(5), 500, **kw)
    c = monte_carlo(LEADER0, REL0, TS, jax.random.key(6), 500, **kw)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    np.testing.assert_array_equal(a.min_leader_distance, b.min_leader_distance)
    assert not np.allclose(a.mean, c.mean, rtol=0, atol=1e-6)


class _Designed(eqx.Module):
    """A test sampler. Sample `index` is Gaussian draw number `source[index]` about REL0
    (leader fixed). With `antithetic`, samples 2k and 2k + 1 take opposite deviations, so
    their mean has no odd-order terms and isolates the second-order shift of the mean.
    Samples `nan_at`, `inside_at`, `dive_at`, `fall_at` are broken: NaN, a follower
    inside the Earth, a follower that falls below the surface during the run, a
    follower falling almost through the centre (its solve cannot finish). (One class for all
    tests, with array fields only, so that they share one compiled chunk.)"""

    root: Array
    key: Array
    source: Array
    antithetic: Array
    nan_at: Array
    inside_at: Array
    dive_at: Array
    fall_at: Array

    def __call__(self, key, index):
        del key
        src = self.source[jnp.minimum(index, self.source.shape[0] - 1)]
        draw = jnp.where(self.antithetic, src // 2, src)
        sign = jnp.where(self.antithetic, 1.0 - 2.0 * (src % 2), 1.0)
        noise = jax.random.normal(jax.random.fold_in(self.key, draw), REL0.shape)
        rel = jnp.asarray(REL0) + sign * noise @ self.root.T
        rel = jnp.where(index == self.nan_at, jnp.nan, rel)
        rel = jnp.where(index == self.inside_at, rel.at[0, 0].set(-6900.0), rel)
        # 400 km below the leader, co-moving with the frame: well below circular speed,
        # so its perigee (~4800 km) is inside the Earth.
        dive = jnp.array([-400.0, 0, 0, 0, 0, 0])
        rel = jnp.where(index == self.dive_at, rel.at[1].set(dive), rel)
        # 100 km above the leader with an ECI velocity of 0.1 m/s along track (in LVLH
        # axes: against the leader's velocity and the frame's rotation; y = z = 0, so
        # only w_z counts): a valid orbit whose perigee is ~1 mm from the centre.
        r, vx, h = LEADER0[0], LEADER0[1], LEADER0[2]
        rest = jnp.array([100.0, 0.0, 0.0, -vx, -h / r - h / r**2 * 100.0 + 1e-4, 0.0])
        rel = jnp.where(index == self.fall_at, rel.at[0].set(rest), rel)
        return jnp.asarray(LEADER0), rel


def _designed(cov, source, antithetic=False, broken=(-1, -1, -1, -1)):
    padded = np.zeros(1024, int)  # one shape for every test
    padded[: len(source)] = source
    return _Designed(jnp.asarray(np.linalg.cholesky(cov)), jax.random.key(11),
                     jnp.asarray(padded), jnp.asarray(antithetic),
                     *(jnp.asarray(b) for b in tuple(broken) + (-1,) * (4 - len(broken))))


@pytest.mark.slow
def test_second_order_mean_beats_linear_for_large_dispersions():
    cov = np.diag([2.0] * 3 + [2e-3] * 3) ** 2  # 2 km, 2 m/s
    sampler = _designed(cov, np.arange(1024), antithetic=True)
    res = monte_carlo(LEADER0, REL0, TS, jax.random.key(0), 1024, sampler=sampler,
                      chunk_size=512, progress=False)
    second = predict_covariance(LEADER0, REL0, TS, rel_cov=cov, order=2)
    sampled = res.mean[-1, :, :3]
    err_linear = np.linalg.norm(sampled - np.asarray(second.nominal)[-1, :, :3], axis=-1)
    err_second = np.linalg.norm(sampled - np.asarray(second.mean)[-1, :, :3], axis=-1)
    # The second-order shift is tens of metres here; the sampling error of P0 in it ~5 %.
    assert np.all(err_linear > 0.005)
    assert np.all(err_second < 0.2 * err_linear), (err_second, err_linear)


def test_failed_samples_are_reported_and_excluded():
    # 512 samples: one chunk of the shape the other tests compiled.
    n = 512
    broken = {3: FAIL_INPUT, 10: FAIL_INPUT, 200: FAIL_SURFACE}
    # At fixed tolerances: the agreement bounds below were set at rtol 1e-11.
    kw = dict(chunk_size=512, progress=False, rtol=1e-11, atol=1e-12)
    a = monte_carlo(LEADER0, REL0, TS, jax.random.key(0), n, **kw,
                    sampler=_designed(TINY_COV, np.arange(n), broken=(3, 10, 200)))
    np.testing.assert_array_equal(a.failed_indices, sorted(broken))
    for i, code in zip(a.failed_indices, a.failure_codes, strict=True):
        assert code & broken[int(i)], (i, code)
    assert a.n_ok == n - 3
    assert dict(a.failures())[3] == "invalid initial state"
    assert np.all(np.isnan(a.min_leader_distance[sorted(broken)]))

    # The same valid draws without the broken ones: the same statistics. The leader is
    # shared, so each chunk is one formation solve whose steps are sized for its worst
    # follower: with the diving sample in it, the kept samples take other steps than
    # without it and agree to the solver's accuracy (rtol 1e-11 of ~1 km: ~1e-11 km
    # here), not to rounding. Including a broken sample would move the mean by ~1 km
    # (or make it NaN), ~1e9 times these bounds.
    keep = np.setdiff1d(np.arange(n), sorted(broken))
    src = np.zeros(n, int)
    src[: keep.size] = keep
    b = monte_carlo(LEADER0, REL0, TS, jax.random.key(0), keep.size, **kw,
                    sampler=_designed(TINY_COV, src))
    assert b.n_failed == 0 and b.n_ok == a.n_ok
    np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-10)
    # Sample covariances (~1e-6 km^2 in position) move by ~ 2 * 1 m * 1e-11 km.
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-6, atol=1e-20)
    np.testing.assert_allclose(a.min_leader_distance[keep], b.min_leader_distance, rtol=0,
                               atol=1e-10)
    # A sample shifted by 1e-11 km may cross into a neighbouring bin: one bin's width.
    bin_width = (a.separation_max - a.separation_min) * 5 / 4096
    assert np.all(np.abs(a.separation_percentiles - b.separation_percentiles)
                  <= bin_width + 1e-12)


def test_failed_shared_solve_is_redone_per_sample_and_both_agree(monkeypatch):
    # The leader is shared, so a chunk is one formation solve. Sample 5 falls almost
    # through the centre: that solve hits max_steps, and the chunk is solved again
    # sample by sample, where only sample 5 fails.
    # At fixed tolerances (rtol 1e-11), at which sample 5 exhausts max_steps.
    kw = dict(chunk_size=8, progress=False, max_steps=4000, rtol=1e-11, atol=1e-12)
    key = jax.random.key(0)
    a = monte_carlo(LEADER0, REL0, TS, key, 8, **kw,
                    sampler=_designed(TINY_COV, np.arange(8), broken=(-1, -1, -1, 5)))
    np.testing.assert_array_equal(a.failed_indices, [5])
    assert a.failure_codes[0] & FAIL_SOLVER and a.n_ok == 7
    keep = np.array([0, 1, 2, 3, 4, 6, 7])
    shared = monte_carlo(LEADER0, REL0, TS, key, 7, **kw, sampler=_designed(TINY_COV, keep))
    monkeypatch.setattr(mc, "_leader_is_nominal", lambda *args: False)
    alone = monte_carlo(LEADER0, REL0, TS, key, 7, **kw, sampler=_designed(TINY_COV, keep))
    # Sample by sample both times: the same solves, equal up to the order of the sums.
    for f in ("mean", "cov", "separation_percentiles", "min_follower_distance"):
        np.testing.assert_allclose(getattr(a, f)[..., keep] if f == "min_follower_distance"
                                   else getattr(a, f), getattr(alone, f), rtol=1e-12,
                                   err_msg=f)
    # One shared solve against one solve per sample: the same samples, steps sized for
    # the worst follower of the chunk instead of each sample's own, so equal to the
    # solver's accuracy (rtol 1e-11 of ~1 km).
    assert shared.n_ok == alone.n_ok == 7
    np.testing.assert_allclose(shared.mean, alone.mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(shared.cov, alone.cov, rtol=1e-6, atol=1e-20)
    np.testing.assert_allclose(shared.min_leader_distance, alone.min_leader_distance,
                               rtol=0, atol=1e-10)


def test_per_follower_disturbance_in_the_shared_solve(monkeypatch):
    # In the shared solve a chunk's C samples are C * N followers: the per-follower
    # ballistic coefficients must follow each sample's followers. Against one solve per
    # sample, where they are used as given; follower 1's drag (B = 0.2 against 0.01)
    # moves it ~0.8 km in 5000 s at 400 km, so a mix-up could not hide in the tolerance.
    leader0 = fj.leader_from_elements(6378.137 + 400.0, 1e-3, 0.9, 0.3, 0.5, 0.2)
    d = fj.FormationDisturbance(fj.Drag(0.01), fj.Drag(jnp.array([0.01, 0.2])),
                                per_follower=("ballistic",))
    kw = dict(rel_cov=TINY_COV, disturbance=d, progress=False, chunk_size=4,
              solver=diffrax.Tsit5(), rtol=1e-9)
    ts = np.linspace(0.0, 5000.0, 3)
    shared = monte_carlo(leader0, REL0, ts, jax.random.key(0), 4, **kw)
    monkeypatch.setattr(mc, "_leader_is_nominal", lambda *args: False)
    alone = monte_carlo(leader0, REL0, ts, jax.random.key(0), 4, **kw)
    assert shared.n_ok == alone.n_ok == 4
    np.testing.assert_allclose(shared.mean, alone.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(shared.cov, alone.cov, rtol=1e-5, atol=1e-20)


_SHARDED_SCRIPT = textwrap.dedent("""
    import jax, numpy as np, diffrax
    jax.config.update("jax_enable_x64", True)
    import formation_jax as fj
    from formation_jax._montecarlo import monte_carlo
    assert len(jax.devices()) == 2, jax.devices()
    leader0 = fj.leader_from_elements(7000.0, 0.01, 0.9, 0.3, 0.5, 0.2)
    rel0 = np.array([[0.5, 1.0, 0.3, 1e-4, -2e-4, 3e-4], [-1.0, 0.2, 0.5, 0, 2e-4, -1e-4]])
    ts = np.linspace(0.0, 3000.0, 4)
    cov = np.diag([1e-2] * 3 + [1e-5] * 3) ** 2
    kw = dict(rel_cov=cov, leader_cov=np.diag([1e-3, 1e-6, 1e-3, 1e-7, 1e-7, 1e-7]) ** 2,
              solver=diffrax.Tsit5(), rtol=1e-8, progress=False)
    key = jax.random.key(7)
    one = monte_carlo(leader0, rel0, ts, key, 100, chunk_size=32,
                      devices=jax.devices()[:1], **kw)
    two = monte_carlo(leader0, rel0, ts, key, 100, chunk_size=32, **kw)
    small = monte_carlo(leader0, rel0, ts, key, 100, chunk_size=14, **kw)
    out = {}
    for name, r in (("one", one), ("two", two), ("small", small)):
        for f in ("mean", "cov", "separation_percentiles", "min_leader_distance",
                  "min_follower_distance", "separation_min"):
            out[f"{name}_{f}"] = getattr(r, f)
        out[f"{name}_n_ok"] = r.n_ok
    np.savez(OUT, **out)
""")


def test_sharded_equals_unsharded_and_chunk_size_is_irrelevant(tmp_path):
    out = tmp_path / "stats.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    script = f"OUT = {str(out)!r}\n" + _SHARDED_SCRIPT
    subprocess.run([sys.executable, "-c", script], env=env, check=True, timeout=600)
    s = np.load(out)
    assert s["one_n_ok"] == s["two_n_ok"] == s["small_n_ok"] == 100
    for other in ("two", "small"):
        for f in ("mean", "cov", "min_leader_distance", "min_follower_distance",
                  "separation_min"):
            np.testing.assert_allclose(s[f"{other}_{f}"], s[f"one_{f}"], rtol=1e-9,
                                       err_msg=f"{other} {f}")
    np.testing.assert_allclose(s["two_separation_percentiles"], s["one_separation_percentiles"],
                               rtol=1e-12)
    # Another chunk size bins from another first chunk: equal to within the histogram's
    # resolution (5 x the first chunk's spread / 4096 bins).
    spread = s["one_separation_percentiles"][-1] - s["one_separation_percentiles"][0]
    assert np.all(np.abs(s["small_separation_percentiles"] - s["one_separation_percentiles"])
                  <= 5 * spread / 4096 + 1e-12)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="positive semi-definite"):
        monte_carlo(LEADER0, REL0, TS, jax.random.key(0), 10, rel_cov=-np.eye(6))
    with pytest.raises(ValueError, match="rel_cov must have shape"):
        monte_carlo(LEADER0, REL0, TS, jax.random.key(0), 10, rel_cov=np.eye(5))
    with pytest.raises(ValueError, match="n_samples"):
        monte_carlo(LEADER0, REL0, TS, jax.random.key(0), 0, rel_cov=TINY_COV)
    with pytest.raises(ValueError, match="sampler or"):
        monte_carlo(LEADER0, REL0, TS, jax.random.key(0), 10)


def test_gaussian_sampler_draws_the_requested_covariances():
    # The sampler alone (no propagation): sample covariances of the drawn leader state,
    # leader elements and relative states against the requested ones, within 5 sigma of
    # the sampling error of a covariance entry, sqrt((P_ii P_jj + P_ij^2) / n).
    n = 8000
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(9), i))(jnp.arange(n))
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6)) * np.array([1e-3, 1e-6, 1e-3, 1e-6, 1e-6, 1e-6])
    leader_cov = a.T @ a + np.diag([1e-3, 1e-6, 1e-3, 1e-6, 1e-6, 1e-6]) ** 2
    rel_cov = np.stack([TINY_COV, 4 * TINY_COV])
    element_cov = np.diag([0.1, 1e-5, 1e-5, 1e-5, 1e-4, 1e-4]) ** 2

    def check(samples, cov):
        s = np.cov(np.asarray(samples).T)
        d = np.sqrt(np.diag(cov))
        sigma = np.sqrt((np.outer(d, d) ** 2 + cov**2) / n)
        assert np.max(np.abs(s - cov) / sigma) < 5.0

    draw = jax.jit(lambda sampler: jax.vmap(sampler)(keys, jnp.arange(n)))
    sampler = gaussian_sampler(LEADER0, REL0, leader_cov=leader_cov, rel_cov=rel_cov)
    leader, rel = draw(sampler)
    check(leader - LEADER0, leader_cov)
    for j in range(2):
        check(rel[:, j] - REL0[j], rel_cov[j])

    sampler = gaussian_sampler(LEADER0, REL0, leader_element_cov=element_cov)
    leader, _ = draw(sampler)
    elements = np.stack(fj.leader_elements(leader), axis=-1)
    nominal = np.stack(fj.leader_elements(jnp.asarray(LEADER0)), axis=-1)
    d = elements - nominal
    d[:, 3:] = (d[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    check(d, element_cov)


@pytest.mark.parametrize("n_devices", [1, 2])
def test_merged_moments_in_blocks_equal_numpy(monkeypatch, n_devices):
    # The merge reduces each device's samples in blocks of output times; blocks of 3
    # over 10 times: the last starts at 7, redoing two. Two chunks, failed samples holding NaN,
    # against numpy's mean and covariance of the valid samples.
    T, N, C = 10, 2, 40
    # A (6, 3, N, C / n_devices) float64 block per device.
    monkeypatch.setattr(mc, "_MOMENT_BLOCK_BYTES", 6 * 3 * N * (C // n_devices) * 8)
    rng = np.random.default_rng(3)
    chunks = [rng.normal(size=(6, T, N, C)) * [[[[1.0]]], [[[2.0]]], [[[3.0]]], [[[1e-3]]],
                                                 [[[2e-3]]], [[[3e-3]]]] + 5.0
              for _ in range(2)]
    oks = [rng.random(C) > 0.3 for _ in range(2)]
    for x, ok in zip(chunks, oks, strict=True):
        x[..., ~ok] = np.nan
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:n_devices]), ("samples",))
    shard = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, None, None,
                                                                        "samples"))
    merge = jax.jit(mc._merge, static_argnums=4)  # a new trace: the patched block size
    state = mc._init_running(T, N, 16, jnp.float64)
    for x, ok in zip(chunks, oks, strict=True):
        sep = np.sqrt(np.nan_to_num(x[0]) ** 2 + 1.0)
        state = merge(state, jax.device_put(x, shard), jnp.asarray(sep), jnp.asarray(ok), mesh)
    valid = np.concatenate([x[..., ok] for x, ok in zip(chunks, oks, strict=True)], axis=-1)
    assert int(state.count) == valid.shape[-1]
    np.testing.assert_allclose(np.asarray(state.mean), np.moveaxis(valid.mean(-1), 0, -1),
                               rtol=1e-13)
    dev = valid - valid.mean(-1, keepdims=True)
    m2 = np.einsum("itnc,jtnc->tnij", dev, dev)
    np.testing.assert_allclose(np.asarray(state.m2), m2, rtol=1e-11, atol=1e-12 * np.abs(m2).max())
