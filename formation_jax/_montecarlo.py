"""Monte Carlo dispersion analysis of a formation, chunked and sharded over devices.

Each sample i draws its initial leader and follower states with the key
`jax.random.fold_in(key, i)`, so a campaign is reproducible with the key and draws the
same samples whatever the chunk size or the number of devices. Chunks have a fixed
shape (the last is padded and masked), are jit-compiled once, and fold into running
statistics, so memory is bounded by the chunk, not by the number of samples: nothing
of size (n_samples, T) is ever stored.
"""

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Literal
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, ArrayLike, Float

from ._accuracy import (
    check_accuracy,
    choose_tolerances,
    compile_while_calibrating,
    resolve_tolerances,
)
from ._body import EARTH, Body, check_body
from ._distributed import global_mesh
from ._disturbance import check_disturbance
from ._elements import _elements_to_plane, leader_elements
from ._frames import check_leader
from ._propagate import _check_separation_for_zero_atol, _solve_nonlinear, check_relative
from ._solver import (
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    UNSET,
    FormationDopri8,
    SolverOptions,
    solver_options,
)
from ._validate import (
    check_times,
    floor_tolerances,
    in_graph_checks_off,
    is_low_precision,
    warn_if_low_precision,
)

# Failure codes are bit flags: one sample may fail for several reasons.
FAIL_INPUT = 1
"""Failure flag: the sampled initial state is invalid (non-finite, not an elliptic orbit
above the surface, or a follower inside the body)."""
FAIL_SOLVER = 2
"""Failure flag: the solver did not reach `ts[-1]` (e.g. `max_steps`); see `Trajectory.result`."""
FAIL_NONFINITE = 4
"""Failure flag: NaN or inf in the propagated states."""
FAIL_SURFACE = 8
"""Failure flag: the leader or a follower at or below the body's surface at an output time."""

_REASONS = {
    FAIL_INPUT: "invalid initial state",
    FAIL_SOLVER: "solver failure",
    FAIL_NONFINITE: "non-finite state",
    FAIL_SURFACE: "below the surface",
}


def failure_reasons(code: int) -> str:
    """Human-readable reasons of a Monte Carlo failure code (bit flags, `FAIL_*`)."""
    code = int(code)
    return ", ".join(text for bit, text in _REASONS.items() if code & bit) or "ok"


# --------------------------------------------------------------------------- samplers


def _psd_sqrt(cov, name, shape):
    """A square root S with S S^T = cov, allowing singular (PSD) covariances."""
    cov = jnp.asarray(cov)
    if cov.shape[-2:] != (6, 6) or cov.shape not in shape:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, shape))}, got {cov.shape}")
    c = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} must be finite")
    asym = np.max(np.abs(c - np.swapaxes(c, -1, -2)))
    scale = max(np.max(np.abs(c)), np.finfo(np.float64).tiny)
    if asym > 1e-10 * scale:
        raise ValueError(f"{name} must be symmetric, max |C - C^T| = {asym:.3g}")
    w, v = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    # Tolerance relative to each matrix's own largest eigenvalue.
    tol = 1e-10 * np.maximum(np.max(np.abs(w), axis=-1, keepdims=True), np.finfo(float).tiny)
    if np.any(w < -tol):
        raise ValueError(f"{name} must be positive semi-definite, min eigenvalue {w.min():.3g}")
    root = v * np.sqrt(np.clip(w, 0.0, None))[..., None, :]
    return jnp.asarray(root, dtype=cov.dtype if jnp.issubdtype(cov.dtype, jnp.floating) else None)


class GaussianSampler(eqx.Module):
    """Gaussian dispersions about a nominal formation; `sampler(key, index)` draws one
    sample `(leader (6,), rel (N, 6))`.

    Build with `gaussian_sampler`. The leader is dispersed in its state (r, vx, h, raan,
    inc, theta) or in its osculating elements (a, e, i, raan, argp, nu); each follower
    independently in its LVLH relative state (x, y, z, x', y', z'), about the nominal
    relative state and relative to the *dispersed* leader.
    """

    leader0: Array
    rel0: Array
    leader_root: Array | None
    element_root: Array | None
    rel_root: Array | None
    body: Body

    def __call__(self, key, index):
        del index
        k_leader, k_rel = jax.random.split(key)
        leader = self.leader0
        if self.leader_root is not None:
            leader = leader + self.leader_root @ jax.random.normal(k_leader, (6,), leader.dtype)
        if self.element_root is not None:
            d = self.element_root @ jax.random.normal(k_leader, (6,), leader.dtype)
            nominal = leader_elements(self.leader0, self.body)
            a, e, inc, raan, argp, nu = (x + dx for x, dx in zip(nominal, d, strict=True))
            # No validation here: an impossible draw (e >= 1, a <= 0) gives NaN or an
            # invalid leader, which monte_carlo reports as FAIL_INPUT.
            r, v_r, v_t = _elements_to_plane(a, e, nu, self.body.mu)
            leader = jnp.stack([r, v_r, r * v_t, raan, inc, argp + nu])
        rel = self.rel0
        if self.rel_root is not None:
            noise = jax.random.normal(k_rel, rel.shape, rel.dtype)
            rel = rel + jnp.einsum("...ij,...j->...i", self.rel_root, noise)
        return leader, rel


def gaussian_sampler(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "N 6"],
    *,
    leader_cov: Float[ArrayLike, "6 6"] | None = None,
    rel_cov: Float[ArrayLike, "*N 6 6"] | None = None,
    leader_element_cov: Float[ArrayLike, "6 6"] | None = None,
    body: Body = EARTH,
) -> GaussianSampler:
    """A Gaussian sampler for `monte_carlo`.

    **Arguments:**

    - `leader0` `(6,)`, `rel0` `(N, 6)`: the nominal formation.
    - `leader_cov`: covariance `(6, 6)` of the leader state (r km, vx km/s, h km^2/s,
      raan, inc, theta rad).
    - `leader_element_cov`: alternatively, covariance `(6, 6)` of the leader's osculating
      elements (a km, e, i, raan, argp, nu rad). Not with `leader_cov`.
    - `rel_cov`: covariance of each follower's LVLH relative state (km, km/s), `(6, 6)`
      for all or `(N, 6, 6)` per follower; followers are drawn independently.

    Covariances must be symmetric positive semi-definite (zero variances are allowed).
    """
    leader0 = jnp.asarray(leader0)
    rel0 = jnp.atleast_2d(jnp.asarray(rel0))
    n = rel0.shape[0]
    if leader_cov is not None and leader_element_cov is not None:
        raise ValueError("give leader_cov or leader_element_cov, not both")
    leader_root = None if leader_cov is None else _psd_sqrt(leader_cov, "leader_cov", [(6, 6)])
    element_root = (
        None if leader_element_cov is None
        else _psd_sqrt(leader_element_cov, "leader_element_cov", [(6, 6)])
    )
    rel_root = None
    if rel_cov is not None:
        rel_root = _psd_sqrt(rel_cov, "rel_cov", [(6, 6), (n, 6, 6)])
        rel_root = jnp.broadcast_to(rel_root, (n, 6, 6))
    dtype = jnp.result_type(leader0, rel0, float)
    cast = lambda x: None if x is None else jnp.asarray(x, dtype)  # noqa: E731
    body = jax.tree.map(lambda x: jnp.asarray(x, dtype), body)
    return GaussianSampler(cast(leader0), cast(rel0), cast(leader_root), cast(element_root),
                           cast(rel_root), body)


def _check_sampler(sampler, key, rel_shape):
    """Trace `sampler` once, abstractly (no computation), so that a sampler that is not
    JAX-traceable or returns the wrong shapes fails here with a message, not deep in the
    compiled chunk."""
    if not callable(sampler):
        raise ValueError(f"sampler must be a callable sampler(key, index), got {sampler!r}")
    try:
        out = jax.eval_shape(sampler, key, jnp.zeros((), jnp.int32))
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError,
            jax.errors.TracerArrayConversionError, jax.errors.TracerIntegerConversionError
            ) as err:
        raise ValueError(
            "sampler must be JAX-traceable: monte_carlo calls sampler(key, index) inside "
            "jit and vmap, with `index` a traced int32 and `key` a traced key, so it cannot "
            "use their values in Python control flow, numpy or int(): use jax.numpy and "
            f"jax.random instead. Tracing it raised {type(err).__name__}: "
            f"{str(err).splitlines()[0]}"
        ) from err
    n = rel_shape[0]
    ok = (
        isinstance(out, tuple | list)
        and len(out) == 2
        and all(hasattr(x, "shape") for x in out)
    )
    if not ok:
        raise ValueError(
            "sampler(key, index) must return a pair (leader (6,), rel (N, 6)), got "
            f"{jax.tree.map(lambda x: getattr(x, 'shape', x), out)}"
        )
    leader_shape, rel_out = tuple(out[0].shape), tuple(out[1].shape)
    rel_ok = rel_out == (n, 6) or (n == 1 and rel_out == (6,))
    if leader_shape != (6,) or not rel_ok:
        raise ValueError(
            f"sampler(key, index) must return (leader (6,), rel ({n}, 6)), matching rel0; "
            f"got shapes {leader_shape} and {rel_out}"
        )


def _nominal_tolerances(leader0, rel0, ts, body, options, accuracy):
    """rtol, atol for `accuracy`, calibrated on the nominal formation (as `propagate`)."""
    if is_low_precision(leader0.dtype):
        return floor_tolerances(leader0.dtype, DEFAULT_RTOL, DEFAULT_ATOL)
    solver = options["solver"]
    chosen = choose_tolerances(
        _solve_nonlinear, leader0, rel0, ts, body, solver, options["max_steps"],
        options["dt0"], options.get("disturbance"), accuracy,
    )
    return float(chosen.rtol), float(chosen.atol)


# ---------------------------------------------------------------------- per sample


def _valid_initial(leader, rel, body):
    """Trace-time version of the checks `propagate` makes (`check_leader`,
    `check_relative`), as a boolean: a sample failing them inside the chunk would raise
    there and abort the whole campaign."""
    r, vx, h, inc, theta = leader[0], leader[1], leader[2], leader[4], leader[5]
    finite = jnp.all(jnp.isfinite(leader)) & jnp.all(jnp.isfinite(rel))
    p = h**2 / body.mu
    ecc = jnp.hypot(p / r - 1.0, vx * h / body.mu)
    leader_ok = (r > 0) & (h > 0) & (ecc < 1) & (p / (1 + ecc) > body.radius)
    pos = rel[:, :3] + jnp.stack([r, 0.0, 0.0])
    # A follower whose ECI orbit is rectilinear (check_relative): its ECI velocity from
    # the LVLH state, v_f = (vx, h / r, 0) + rho' + w x rho.
    w_z = h / r**2
    w_x = -body.k_j2 * jnp.sin(2 * inc) * jnp.sin(theta) / (h * r**3)
    x, y, z, dx, dy, dz = (rel[:, k] for k in range(6))
    vel = jnp.stack([vx + dx - w_z * y, h / r + dy + w_z * x - w_x * z, dz + w_x * y], -1)
    h_f = jnp.linalg.norm(jnp.cross(pos, vel), axis=-1)
    speed = jnp.linalg.norm(vel, axis=-1) + jnp.hypot(vx, h / r)
    r_f = jnp.linalg.norm(pos, axis=-1)
    falls = h_f <= 1e-9 * r_f * speed
    return finite & leader_ok & jnp.all(r_f > body.radius) & ~jnp.any(falls)


def _draw(index, key, sampler, leader0, rel0, body):
    """Sample `index`: `(leader (6,), rel (N, 6), valid)`. A bad draw is replaced by the
    nominal, which propagates safely, and flagged: one sample must not abort the chunk."""
    leader_s, rel_s = sampler(jax.random.fold_in(key, index), index)
    leader_s = jnp.asarray(leader_s, leader0.dtype)
    rel_s = jnp.broadcast_to(jnp.asarray(rel_s, rel0.dtype), rel0.shape)
    ok_in = _valid_initial(leader_s, rel_s, body)
    return jnp.where(ok_in, leader_s, leader0), jnp.where(ok_in, rel_s, rel0), ok_in


# The chunk's per-sample outputs are laid out sample-minor: `rel6` `(6, T, N, C)` (the
# six components, output times, followers, samples), `sep` `(T, N, C)`. Every statistic
# then reduces over the contiguous last axis or works elementwise, and sums over the
# components are written out term by term: XLA:CPU compiled the sample-major layout, and
# `jnp.sum` / `jnp.linalg.norm` over a 3- or 6-long axis, to slow loops (the closest pair
# of followers of a 1,024-sample chunk took ~300 ms as a broadcast (T, N, N) per sample,
# 6 ms as the loop below; see benchmarks/README.md, 2026-12-22).


def _outcome(ok_in, solved, r_l, leader_finite, rel6, body):
    """Per sample of a chunk: failure code `(C,)`, separations `(T, N, C)`, each
    follower's closest approach to the leader `(C, N)` and the closest pair of followers
    `(C,)`, from `rel6` `(6, T, N, C)`, the leader's radius `r_l` `(T, 1, C)` or
    `(T, 1, 1)`, whether its states are finite, `(C,)` or scalar, and whether the solve
    succeeded, likewise."""
    x, y, z = rel6[0], rel6[1], rel6[2]
    finite = jnp.all(jnp.isfinite(rel6), axis=(0, 1, 2)) & leader_finite
    r_f = jnp.sqrt((r_l + x) ** 2 + y**2 + z**2)
    above = jnp.all(r_l > body.radius, axis=(0, 1)) & jnp.all(r_f > body.radius, axis=(0, 1))
    code = (
        jnp.where(ok_in, 0, FAIL_INPUT)
        | jnp.where(solved, 0, FAIL_SOLVER)
        | jnp.where(finite, 0, FAIL_NONFINITE)
        | jnp.where(above | ~finite, 0, FAIL_SURFACE)
    )
    sep = jnp.sqrt(x**2 + y**2 + z**2)
    n, c = x.shape[1:]
    if n > 1:
        later = jnp.arange(n)[None, :, None]

        def closer(i, best):
            # Squared distances of follower i to every follower after it, (T, N, C).
            d2 = sum((u - jax.lax.dynamic_slice_in_dim(u, i, 1, axis=1)) ** 2 for u in (x, y, z))
            return jnp.minimum(best, jnp.min(jnp.where(later > i, d2, jnp.inf), axis=(0, 1)))

        min_follower = jnp.sqrt(jax.lax.fori_loop(0, n - 1, closer,
                                                  jnp.full((c,), jnp.inf, rel6.dtype)))
    else:
        min_follower = jnp.full((c,), jnp.inf, rel6.dtype)
    return code.astype(jnp.int32), sep, jnp.min(sep, axis=0).T, min_follower


def _solve(leader0, rel, ts, body, tol, options, split_output=False):
    """`propagate(leader0, rel, ts, adjoint="forward", throw=False)` inside a chunk, at
    the tolerances `tol = (rtol, atol)`, arrays: the chunk is then one compiled program
    whatever the tolerances, and can be compiled while the calibration chooses them.
    propagate's input checks are not repeated: `_draw` has made them on each sample
    (`_valid_initial`) and `monte_carlo` on everything else, on the host. Returns
    relative states `(T, N, 6)` (with `split_output`, six `(T, N)` arrays), leader states
    `(T, 6)` and whether the solve succeeded."""
    disturbance = options["disturbance"]
    if disturbance is not None:
        disturbance = check_disturbance(disturbance, rel.shape[0], None)
    solver = options["solver"]
    if solver is None:
        # propagate's own solver, with its stages written out whatever the follower
        # count: vmapped over a chunk's samples, the looped stages (the default for
        # the one sample's state the trace sees) ran the leader-dispersion benchmark at
        # 513 samples/s against 949-983 (benchmarks/README.md, 2026-12-25).
        solver = FormationDopri8(dense=not options["step_to_outputs"], second_order=True,
                                 looped=False)
    _, leader, relative, _, result, _ = _solve_nonlinear(
        leader0, rel, ts, body, tol[0], tol[1], solver, options["max_steps"],
        diffrax.ForwardMode(), False, diffrax.NoProgressMeter(), options["dt0"],
        options["step_to_outputs"], disturbance, True, split_output=split_output,
    )
    return relative, leader, result == diffrax.RESULTS.successful


def _one_sample(index, key, sampler, leader0, rel0, ts, body, tol, options):
    """One sample with its own leader and its own solve (leader dispersions): relative
    states `(T, N, 6)`, leader states `(T, 6)`, whether the solve succeeded, whether the
    drawn initial state was valid."""
    leader_s, rel_s, ok_in = _draw(index, key, sampler, leader0, rel0, body)
    return (*_solve(leader_s, rel_s, ts, body, tol, options), ok_in)


def _vmapped_solve(index, key, sampler, leader0, rel0, ts, body, tol, options):
    """Samples `index` `(C,)`, each with its own leader and solve, as `_shared_solve`'s
    outputs (`solved` always true: failures are per sample, in `code`)."""
    rel, leader, solved, ok_in = jax.vmap(_one_sample, in_axes=(0,) + (None,) * 8)(
        index, key, sampler, leader0, rel0, ts, body, tol, options
    )
    rel6 = jnp.moveaxis(rel, (0, 3), (3, 0))  # (C, T, N, 6) -> (6, T, N, C)
    r_l = jnp.moveaxis(leader[..., 0], 0, 1)[:, None, :]
    leader_finite = jnp.all(jnp.isfinite(leader), axis=(1, 2))
    code, sep, min_leader, min_follower = _outcome(ok_in, solved, r_l, leader_finite, rel6, body)
    return rel6, sep, code, min_leader, min_follower, jnp.asarray(True)


def _repeat_followers(disturbance, copies):
    """The per-follower leaves of a `FormationDisturbance` with each follower's entry
    repeated `copies` times, for a formation ordered follower-major: follower j of
    sample c at j * copies + c."""
    if disturbance is None or not disturbance.per_follower or disturbance.followers is None:
        return disturbance
    followers = jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.repeat(x, copies, axis=0) if disturbance._batched(p, x) else x,
        disturbance.followers,
    )
    return eqx.tree_at(lambda d: d.followers, disturbance, followers)


def _shared_solve(index, key, sampler, leader0, rel0, ts, body, tol, options):
    """Samples `index` `(C,)` that share the leader `leader0`, as ONE formation of N * C
    followers: one leader, one step sequence, one while loop. Returns `rel6`
    `(6, T, N, C)`, then `_outcome`'s outputs, then whether the solve succeeded (a
    scalar: it is shared)."""
    _, rel_s, ok_in = jax.vmap(_draw, in_axes=(0,) + (None,) * 5)(
        index, key, sampler, leader0, rel0, body
    )
    c, n = rel_s.shape[:2]
    options = dict(options, disturbance=_repeat_followers(options["disturbance"], c))
    # Follower-major, so that the solution reshapes to the sample-minor layout.
    rel_s = jnp.swapaxes(rel_s, 0, 1).reshape(n * c, 6)
    relative, leader, solved = _solve(leader0, rel_s, ts, body, tol, options,
                                      split_output=True)
    # Follower-major, component by component: the layout reshapes for free.
    rel6 = jnp.stack(relative).reshape(6, ts.shape[0], n, c)
    r_l = leader[:, 0, None, None]
    leader_finite = jnp.all(jnp.isfinite(leader))
    code, sep, min_leader, min_follower = _outcome(ok_in, solved, r_l, leader_finite,
                                                   rel6, body)
    return rel6, sep, code, min_leader, min_follower, solved


# ------------------------------------------------------------------ running statistics


class _Running(eqx.Module):
    count: Array  # valid samples so far
    mean: Array  # (T, N, 6)
    m2: Array  # (T, N, 6, 6): sum of outer products of deviations from the mean
    sep_min: Array  # (T, N)
    sep_max: Array
    lo: Array  # (T, N): histogram range, fixed by the first chunk with a valid sample
    hi: Array
    have_range: Array
    hist: Array  # (T, N, bins + 2): under- and overflow at the ends


def _init_running(T, N, bins, dtype):
    # Every field its own buffer: the state is donated to the merge.
    full = lambda v: jnp.full((T, N), v, dtype)  # noqa: E731
    return _Running(
        jnp.zeros((), dtype), jnp.zeros((T, N, 6), dtype), jnp.zeros((T, N, 6, 6), dtype),
        full(jnp.inf), full(-jnp.inf), full(0.0), full(0.0), jnp.zeros((), bool),
        jnp.zeros((T, N, bins + 2), jnp.int32),
    )


# Output times per pass of `_moments`: a (6, k, N, C) block of about this many bytes.
# Chosen by timing, not by cache counters: for N = 4, 1,024 samples on one device, the
# moments took 29.1 ms over the whole (6, T, N, C) at once, 15.2 ms in blocks of 7 output
# times (1.4 MB), 18.0 ms in blocks of 23 and 30.6 ms one time at a time
# (benchmarks/README.md, "the moments reduced device by device").
_MOMENT_BLOCK_BYTES = 1 << 20
_PAIRS = tuple((i, j) for i in range(6) for j in range(i, 6))


def _moments(rel6, ok):
    """Valid samples (`ok` `(C,)`) of `rel6` `(6, T, N, C)` reduced to `(count (1,),
    mean (1, T, N, 6), m2 (1, T, N, 6, 6))`: their number, mean and sum of outer
    products of the deviations from that mean, with a leading axis to stack pieces on."""
    _, T, N, C = rel6.shape
    n_b = jnp.sum(ok.astype(rel6.dtype))
    safe_n_b = jnp.maximum(n_b, 1.0)

    def block(x6):
        # A failed sample may hold NaN, which a zero weight would not remove (0 * NaN).
        comps = [jnp.where(ok, x6[k], 0.0) for k in range(6)]
        means = [jnp.sum(u, axis=-1) / safe_n_b for u in comps]
        devs = [jnp.where(ok, u - m[..., None], 0.0) for u, m in zip(comps, means, strict=True)]
        prods = [jnp.sum(devs[i] * devs[j], axis=-1) for i, j in _PAIRS]
        return jnp.stack(means, -1), jnp.stack(prods, -1)

    k = int(max(1, min(T, _MOMENT_BLOCK_BYTES // (6 * N * C * rel6.dtype.itemsize))))

    def body(i, acc):
        # The last block starts at T - k (dynamic slices clamp their start), so it redoes
        # a few output times, with the same values, instead of a second copy of `block`
        # for the remainder in the program.
        start = jnp.minimum(i * k, T - k)
        m, p = block(jax.lax.dynamic_slice_in_dim(rel6, start, k, axis=1))
        return tuple(jax.lax.dynamic_update_slice_in_dim(a, x, start, 0)
                     for a, x in zip(acc, (m, p), strict=True))

    acc = (jnp.zeros((T, N, 6), rel6.dtype), jnp.zeros((T, N, len(_PAIRS)), rel6.dtype))
    mean, prods = jax.lax.fori_loop(0, -(-T // k), body, acc)
    index = {pair: n for n, pair in enumerate(_PAIRS)}
    m2 = jnp.stack([jnp.stack([prods[..., index[min(i, j), max(i, j)]] for j in range(6)], -1)
                    for i in range(6)], -2)
    return n_b[None], mean[None], m2[None]


def _merge(state: _Running, rel6, sep, ok, mesh):
    """Fold one chunk, `rel6` `(6, T, N, C)`, `sep` `(T, N, C)`, `ok` `(C,)` (the sample
    axis sharded over `mesh`), into the running statistics. Each device reduces its own
    samples to moments, which are pooled with the state's (Chan et al.: the pieces' m2
    plus their means' spread about the pooled mean)."""
    if mesh.devices.size > 1:
        axis = mesh.axis_names[0]
        moments = jax.shard_map(_moments, mesh=mesh, in_specs=(P(None, None, None, axis),
                                                               P(axis)),
                                out_specs=(P(axis),) * 3, check_vma=False)(rel6, ok)
    else:
        moments = _moments(rel6, ok)
    n_b = jnp.sum(moments[0])
    # The running state is one more piece: pooled with the devices' pieces at once.
    counts, means, m2s = (jnp.concatenate([x[None], m]) for x, m in
                          zip((state.count, state.mean, state.m2), moments, strict=True))
    n = jnp.sum(counts)
    mean = jnp.einsum("k,ktni->tni", counts / jnp.maximum(n, 1.0), means)
    spread = means - mean
    m2 = jnp.sum(m2s, axis=0) + jnp.einsum("k,ktni,ktnj->tnij", counts, spread, spread)

    c_min = jnp.min(jnp.where(ok, sep, jnp.inf), axis=-1)
    c_max = jnp.max(jnp.where(ok, sep, -jnp.inf), axis=-1)
    sep_min = jnp.minimum(state.sep_min, c_min)
    sep_max = jnp.maximum(state.sep_max, c_max)

    # The histogram spans the first valid chunk's range widened by twice its width on
    # each side; anything outside lands in the end bins and is still counted.
    width = c_max - c_min
    pad = 2.0 * width + 1e-9 * jnp.abs(c_max) + 1e-12
    set_now = (~state.have_range) & (n_b > 0)
    lo = jnp.where(set_now, c_min - pad, state.lo)
    hi = jnp.where(set_now, c_max + pad, state.hi)
    bins = state.hist.shape[-1] - 2
    pos = (sep - lo[..., None]) / (hi - lo)[..., None] * bins
    b = jnp.where(pos < 0, 0, jnp.where(pos >= bins, bins + 1, 1 + jnp.floor(pos)))
    b = jnp.where(jnp.isfinite(pos), b, bins + 1).astype(jnp.int32)
    T, N, _ = sep.shape
    t_idx = jnp.broadcast_to(jnp.arange(T)[:, None, None], sep.shape)
    n_idx = jnp.broadcast_to(jnp.arange(N)[None, :, None], sep.shape)
    hist = state.hist.at[t_idx, n_idx, b].add(jnp.broadcast_to(ok, sep.shape).astype(jnp.int32))
    return _Running(n, mean, m2, sep_min, sep_max, lo, hi, state.have_range | (n_b > 0), hist)


@eqx.filter_jit
def _run_chunk(start, n_samples, key, sampler, leader0, rel0, ts, body, tol, options,
               chunk_size, mesh, shared):
    """Per-sample outputs of one chunk, the sample axis sharded over `mesh`: `rel6`
    `(6, T, N, C)`, `sep` `(T, N, C)`, `ok` `(C,)`, the replicated `(code, min_leader,
    min_follower)`, and whether every solve succeeded. With `shared` (every sample has
    the leader `leader0`) each device solves its samples as one formation."""
    index = start + jnp.arange(chunk_size)
    axis = mesh.axis_names[0]
    if shared:
        def local(idx):
            *out, solved = _shared_solve(idx, key, sampler, leader0, rel0, ts, body, tol,
                                         options)
            return (*out, solved[None])

        if mesh.devices.size > 1:
            # One independent solve per device, each with its own step sequence: under
            # plain jit the shared while loop would synchronize the devices every step.
            # check_vma=False: propagate's input checks are not replication-typed.
            local = jax.shard_map(
                local, mesh=mesh, in_specs=P(axis),
                out_specs=(P(None, None, None, axis), P(None, None, axis), P(axis), P(axis),
                           P(axis), P(axis)),
                check_vma=False,
            )
        rel6, sep, code, min_leader, min_follower, solved = local(index)
        solved = jnp.all(solved)
    else:
        if mesh.devices.size > 1:
            # The sample axis is split over the mesh and jit partitions the vmapped
            # solve. (jax.shard_map, with one while loop per device, compiled slower and
            # ran slower on CPU devices.) On one device the constraint only costs time.
            index = jax.lax.with_sharding_constraint(index, NamedSharding(mesh, P(axis)))
        # Failures are per sample here, and flagged in `code`.
        rel6, sep, code, min_leader, min_follower, solved = _vmapped_solve(
            index, key, sampler, leader0, rel0, ts, body, tol, options)
    in_run = index < n_samples
    code = jnp.where(in_run, code, 0)
    ok = in_run & (code == 0)
    small = (code, min_leader, min_follower, solved)
    if mesh.devices.size > 1:
        small = jax.lax.with_sharding_constraint(small, NamedSharding(mesh, P()))
    return rel6, sep, ok, small


def _chunk(*args):
    """`_run_chunk(*args)`, traced without equinox's in-graph checks: every input was
    checked on the host or, for the draws, by `_valid_initial`, and inside a chunk a
    check that fired would abort the whole campaign where a failed sample should only
    be flagged. Without their host callbacks the chunk's program also goes into JAX's
    persistent compilation cache. (`_run_chunk` is private, so this check-free trace
    is never reused by a user's own jit.)"""
    with in_graph_checks_off(True):
        return _run_chunk(*args)


def _leader_is_nominal(sampler, key, leader0) -> bool:
    """Whether every sample's leader is `leader0`: then a chunk is one formation solve.

    True for a `GaussianSampler` without leader dispersion, and for any sampler whose
    leader output does not depend on its arguments (read from its jaxpr) and equals
    `leader0`."""
    if isinstance(sampler, GaussianSampler):
        return (sampler.leader_root is None and sampler.element_root is None
                and bool(jnp.array_equal(sampler.leader0, leader0)))
    index = jnp.zeros((), jnp.int32)
    jaxpr = jax.make_jaxpr(lambda k, i: jnp.asarray(sampler(k, i)[0]))(key, index).jaxpr
    # Forward dependence: a variable depends on the arguments if any input of the
    # equation that made it does (sub-jaxprs are taken whole, conservatively).
    depends = set(jaxpr.invars)
    for eqn in jaxpr.eqns:
        if any(not isinstance(v, Literal) and v in depends for v in eqn.invars):
            depends.update(eqn.outvars)
    out = jaxpr.outvars[0]
    if not isinstance(out, Literal) and out in depends:
        return False
    leader = jnp.asarray(sampler(key, index)[0], leader0.dtype)
    return leader.shape == leader0.shape and bool(jnp.array_equal(leader, leader0))


# Compiled on its own: fused into the chunk above it costs far more compile time. The
# running state is donated, so the histogram is updated in place, not copied per chunk.
_merge_jit = jax.jit(_merge, donate_argnums=0, static_argnums=4)


# ------------------------------------------------------------------------- result


class MonteCarloResult(eqx.Module):
    """Statistics of a Monte Carlo campaign. Failed samples are excluded from every
    statistic and listed in `failed_indices` with their `failure_codes`.

    **Fields** (`T` output times, `N` followers, `n` = `n_samples`):

    - `ts` `(T,)` s; `n_samples`; `n_ok`: samples that entered the statistics.
    - `mean` `(T, N, 6)`, `cov` `(T, N, 6, 6)`: sample mean and (unbiased) covariance of
      each follower's LVLH relative state, km and km/s.
    - `percentiles` `(P,)` and `separation_percentiles` `(P, T, N)`: percentiles of the
      follower-leader distance, km, from a streaming histogram (`histogram_bins` bins
      over the first chunk's range widened 5-fold, interpolated within a bin; values
      beyond it are kept in end bins bounded by the exact extremes).
    - `separation_min`, `separation_max` `(T, N)`: exact extremes over valid samples.
    - `min_leader_distance` `(n, N)`: per sample, the smallest distance of each follower
      from the leader over the output times, km; NaN for failed samples.
    - `min_follower_distance` `(n,)`: per sample, the smallest distance between any two
      followers over the output times, km; NaN for failed samples or N = 1.
    - `failed_indices` `(n_failed,)`, `failure_codes` `(n_failed,)`: bit flags `FAIL_*`;
      `failure_reasons(code)` spells them out.
    - `rtol`, `atol` (km): the tolerances every sample was solved at: the ones given, or
      those `accuracy` chose on the nominal formation (the same as
      `propagate(leader0, rel0, ts, accuracy=...)` chooses).

    Distances are sampled at `ts` only: choose output times fine enough to resolve a
    close approach.
    """

    ts: np.ndarray
    n_samples: int
    n_ok: int
    mean: np.ndarray
    cov: np.ndarray
    percentiles: np.ndarray
    separation_percentiles: np.ndarray
    separation_min: np.ndarray
    separation_max: np.ndarray
    min_leader_distance: np.ndarray
    min_follower_distance: np.ndarray
    failed_indices: np.ndarray
    failure_codes: np.ndarray
    rtol: float
    atol: float

    @property
    def n_failed(self) -> int:
        return int(self.failed_indices.size)

    def failures(self) -> list[tuple[int, str]]:
        """`(sample index, reasons)` for every failed sample."""
        return [(int(i), failure_reasons(c)) for i, c in
                zip(self.failed_indices, self.failure_codes, strict=True)]

    def collision_probability(self, distance_km: float, *, with_leader: bool = True,
                              between_followers: bool = True) -> float:
        """Fraction of valid samples in which some pair came within `distance_km` at an
        output time (followers with the leader and/or with each other)."""
        ok = np.ones(self.n_samples, bool)
        ok[self.failed_indices] = False
        hit = np.zeros(self.n_samples, bool)
        if with_leader:
            hit |= np.any(self.min_leader_distance < distance_km, axis=-1)
        if between_followers:
            hit |= self.min_follower_distance < distance_km
        return float(np.sum(hit & ok) / max(np.sum(ok), 1))


def _histogram_percentiles(hist, lo, hi, smin, smax, qs):
    """Percentiles `(P, T, N)` from per-(t, j) histograms `(T, N, bins + 2)`, linear
    interpolation within a bin."""
    bins = hist.shape[-1] - 2
    inner = lo[..., None] + (hi - lo)[..., None] * np.arange(bins + 1) / bins
    # Edges of the under-/overflow bins are the exact extremes (clipped to the range).
    edges = np.concatenate(
        [np.minimum(smin, lo)[..., None], inner, np.maximum(smax, hi)[..., None]], axis=-1
    )
    cum = np.concatenate([np.zeros(hist.shape[:-1] + (1,)), np.cumsum(hist, -1)], -1)
    total = cum[..., -1]
    take = lambda a, i: np.take_along_axis(a, i[..., None], -1)[..., 0]  # noqa: E731
    out = np.full((len(qs),) + hist.shape[:-1], np.nan)
    for p, q in enumerate(qs):
        # np.interp(target, cum, edges) for all (t, j) at once: interpolate from the
        # last k - 1 with cum[k - 1] <= target (skipping a run of empty bins), and
        # edges[-1] at the total.
        target = q / 100.0 * total
        # cum is non-decreasing: the count of cum <= target is the first index above it.
        k = np.argmax(cum > target[..., None], axis=-1).clip(1, bins + 2)
        c0, c1, e0, e1 = take(cum, k - 1), take(cum, k), take(edges, k - 1), take(edges, k)
        frac = np.where(c1 > c0, (target - c0) / np.where(c1 > c0, c1 - c0, 1.0), 0.0)
        value = np.where(target >= total, edges[..., -1], e0 + frac * (e1 - e0))
        out[p] = np.where(total > 0, value, np.nan)
    return out


def monte_carlo(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "N 6"],
    ts: Float[ArrayLike, " T"],
    key: ArrayLike,
    n_samples: int,
    *,
    leader_cov: Float[ArrayLike, "6 6"] | None = None,
    rel_cov: Float[ArrayLike, "*N 6 6"] | None = None,
    leader_element_cov: Float[ArrayLike, "6 6"] | None = None,
    sampler: Callable | None = None,
    chunk_size: int = 1024,
    body: Body = EARTH,
    percentiles=(1.0, 5.0, 50.0, 95.0, 99.0),
    histogram_bins: int = 4096,
    devices=None,
    progress: bool = True,
    options: SolverOptions | None = None,
    accuracy: float | None = UNSET,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
    disturbance=None,
) -> MonteCarloResult:
    """Monte Carlo dispersion analysis of a formation.

    **Arguments:**

    - `leader0` `(6,)`, `rel0` `(N, 6)` (or `(6,)`): the nominal formation, as `propagate`.
    - `ts` `(T,)`: output times, s; statistics are given at each.
    - `key`: a `jax.random` key. Sample `i` uses `jax.random.fold_in(key, i)`: the same
      samples for any `chunk_size` or number of devices.
    - `n_samples`: number of samples.
    - `leader_cov`, `rel_cov`, `leader_element_cov`: Gaussian dispersions, see
      `gaussian_sampler`.
    - `sampler`: instead, a function `sampler(key, index) -> (leader (6,), rel (N, 6))`
      drawing sample `index` (a traced int) from its `key`; JAX-traceable. Pass the same
      function object again to reuse the compiled chunk.
    - `chunk_size`: samples per compiled chunk (rounded up to a multiple of the number of
      devices). Memory scales with it: roughly `chunk_size * T * N * 6 * 8` bytes times a
      small factor, independent of `n_samples` apart from the per-sample minimum
      distances `(n_samples, N)`.
    - `percentiles`: of separation, in percent.
    - `histogram_bins`: resolution of the streaming percentile histogram.
    - `devices`: devices to shard the sample axis over; default `jax.devices()`.
    - `progress`: show a tqdm bar over chunks.
    - solver options and `disturbance` as `propagate` (the same disturbance for every
      sample). `accuracy` (km, default 1e-6 when neither `rtol` nor `atol` is given)
      is calibrated once, on the nominal formation, and the chosen tolerances are used
      for every sample (`MonteCarloResult.rtol` and `.atol` give them). For
      dispersions that widen the formation well beyond the nominal's separations, pass
      a tighter `accuracy` or `rtol`.

    **Solver options:** `options`, a `SolverOptions` (default `SolverOptions()`); each
    of the keywords `rtol`, `atol`, `solver`, `max_steps`, `dt0` that is given replaces
    that field of `options`. The samples are solved in forward mode and without a
    progress meter whatever `options.adjoint` and `options.progress_meter` say (the
    `progress` bar counts chunks).

    **Failures.** A sample whose initial state is invalid (non-finite, not an elliptic
    orbit above the surface, or a follower inside the body), whose solve fails (e.g.
    `max_steps`), whose states turn non-finite, or which puts a satellite below the
    surface at an output time is excluded from the statistics and reported by index in
    `failed_indices` / `failure_codes`; the others are kept.

    **Speed.** When every sample has the nominal leader (`rel_cov` only, or a sampler
    whose leader output is the constant `leader0`), a chunk is one formation solve of
    `chunk_size * N` followers with one leader and one step sequence, sized for the
    chunk's worst follower: as fast per sample as one batched `propagate`, and every
    follower's step error still within its own tolerance (so results depend on
    `chunk_size` and on the devices at the solver's tolerance, not at rounding). If
    that solve fails (a sample that makes it hit `max_steps`), the chunk is solved
    again sample by sample, so only the culprits fail. With a dispersed leader each
    sample is its own solve, vmapped.

    **Scale-out.** The sample axis of every chunk is placed on a 1-d
    `jax.sharding.Mesh` over `devices` (`NamedSharding(mesh, P("samples"))`): each
    device propagates its share (with a shared leader, as its own formation solve,
    through `jax.shard_map`); the statistics are reduced across devices on device and
    come back replicated. The same call therefore runs on one CPU, on several CPU
    devices (`jax.config.update("jax_num_cpu_devices", K)` before JAX starts, see the
    README), on GPUs, and over several processes or hosts: call
    `jax.distributed.initialize(...)` in every process first and run the same script
    everywhere with the same key; `jax.devices()` then lists the devices of all
    processes and every process receives the same result (tested with two local CPU
    processes, tests/test_distributed.py).

    **Returns:** a `MonteCarloResult`.
    """
    options = solver_options(options, accuracy=accuracy, rtol=rtol, atol=atol, solver=solver,
                             max_steps=max_steps, dt0=dt0)
    accuracy, rtol, atol = resolve_tolerances(options.accuracy, options.rtol, options.atol,
                                              DEFAULT_RTOL, DEFAULT_ATOL)
    if accuracy is not None:
        accuracy = check_accuracy(accuracy)
    body = check_body(body)
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    leader0 = check_leader(leader0, body, "leader0")
    rel0 = jnp.atleast_2d(check_relative(jnp.asarray(rel0), leader0, body))
    ts = check_times(ts)
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if histogram_bins < 2:
        raise ValueError(f"histogram_bins must be >= 2, got {histogram_bins!r}")
    qs = np.asarray(percentiles, dtype=float).reshape(-1)
    if np.any((qs < 0) | (qs > 100)):
        raise ValueError(f"percentiles must lie in [0, 100], got {percentiles!r}")
    dispersions = [leader_cov, rel_cov, leader_element_cov]
    if sampler is None:
        if all(c is None for c in dispersions):
            raise ValueError("give a sampler or at least one of leader_cov, rel_cov, "
                             "leader_element_cov")
        sampler = gaussian_sampler(leader0, rel0, leader_cov=leader_cov, rel_cov=rel_cov,
                                   leader_element_cov=leader_element_cov, body=body)
    elif any(c is not None for c in dispersions):
        raise ValueError("give either a sampler or covariances, not both")
    else:
        _check_sampler(sampler, key, rel0.shape)

    dtype = jnp.result_type(leader0, rel0, ts, float)
    warn_if_low_precision(leader0, "leader0")
    warn_if_low_precision(rel0, "rel0")
    leader0, rel0, ts = (x.astype(dtype) for x in (leader0, rel0, ts))
    body = jax.tree.map(lambda x: jnp.asarray(x, dtype), body)
    # The samples are vmapped and solved in forward mode, without a progress meter.
    options = dict(solver=options.solver, max_steps=options.max_steps, dt0=options.dt0,
                   step_to_outputs=bool(options.step_to_outputs), disturbance=None)
    if disturbance is not None:
        span = (float(ts[0]), float(ts[-1]))
        options["disturbance"] = check_disturbance(disturbance, rel0.shape[0], span)
    if accuracy is None:
        rtol, atol = floor_tolerances(dtype, rtol, atol)
        if atol == 0.0:
            _check_separation_for_zero_atol(rel0)
    mesh = global_mesh("samples", devices)
    n_dev = mesh.devices.size
    n_samples = int(n_samples)
    # A run smaller than a chunk is padded to the next power of two only, which bounds
    # both the waste and the number of distinct compiled shapes.
    chunk = min(int(chunk_size), 1 << (n_samples - 1).bit_length())
    chunk = -(-chunk // n_dev) * n_dev
    n_chunks = -(-n_samples // chunk)
    T, N = ts.shape[0], rel0.shape[0]
    n_total = jnp.asarray(n_samples)
    shared = _leader_is_nominal(sampler, key, leader0)

    def chunk_args(start, rtol, atol):
        tol = (jnp.asarray(rtol, dtype), jnp.asarray(atol, dtype))
        return (jnp.asarray(start), n_total, key, sampler, leader0, rel0, ts, body, tol,
                options, chunk, mesh, shared)

    if accuracy is not None:
        # The first chunk compiles while the calibration chooses its tolerances.
        rtol, atol = compile_while_calibrating(
            _run_chunk, chunk_args(0, DEFAULT_RTOL, DEFAULT_ATOL),
            lambda: _nominal_tolerances(leader0, rel0, ts, body, options, accuracy),
            checks_off=True,
        )

    replicated = NamedSharding(mesh, P())
    state = jax.device_put(_init_running(T, N, int(histogram_bins), dtype), replicated)
    codes = np.zeros(n_samples, np.int32)
    min_leader = np.empty((n_samples, N))
    min_follower = np.empty(n_samples)
    starts = range(0, n_samples, chunk)
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, total=n_chunks, desc="Monte Carlo", unit="chunk")
    for start in starts:
        args = chunk_args(start, rtol, atol)
        rel6, sep, ok, (c, ml, mf, solved) = _chunk(*args)
        if shared and not bool(solved):
            # The chunk's one solve failed (e.g. max_steps, for a sample that falls
            # towards the centre): solved again sample by sample, only the culprits fail.
            rel6, sep, ok, (c, ml, mf, solved) = _chunk(*args[:-1], False)
        state = _merge_jit(state, rel6, sep, ok, mesh)
        stop = min(start + chunk, n_samples)
        codes[start:stop] = np.asarray(c)[: stop - start]
        min_leader[start:stop] = np.asarray(ml)[: stop - start]
        min_follower[start:stop] = np.asarray(mf)[: stop - start]

    failed = np.flatnonzero(codes)
    min_leader[failed] = np.nan
    min_follower[failed] = np.nan
    if N == 1:
        min_follower[:] = np.nan
    s = jax.tree.map(np.asarray, state)
    n_ok = int(round(float(s.count)))
    cov = s.m2 / (n_ok - 1) if n_ok > 1 else np.full_like(s.m2, np.nan)
    mean = s.mean if n_ok > 0 else np.full_like(s.mean, np.nan)
    sep_pct = _histogram_percentiles(s.hist, s.lo, s.hi, s.sep_min, s.sep_max, qs)
    sep_min = np.where(n_ok > 0, s.sep_min, np.nan)
    sep_max = np.where(n_ok > 0, s.sep_max, np.nan)
    return MonteCarloResult(
        np.asarray(ts), n_samples, n_ok, mean, cov, qs, sep_pct, sep_min, sep_max,
        min_leader, min_follower, failed, codes[failed], float(rtol), float(atol),
    )
