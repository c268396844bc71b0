"""Tolerances chosen from an accuracy target, by calibrating on a few followers.

`propagate(..., accuracy=a)` asks for the worst follower's relative-position error over
the run to be at most `a` km. How much error a given `rtol` leaves depends on the orbit
(at the same rtol, e = 0.74 loses ~100x more than LEO), the separations, the length of
the run and how the followers move, so no fixed formula serves. The error of an
adaptive Dopri8 solve does scale close to a power of rtol, err ~ C rtol^p with p near
0.9, so C and p are measured: a few followers, those likely to carry the largest
errors, are solved with the leader at three tolerances a decade apart, the two looser
solves are differenced against the tightest, and the fit is solved for the rtol whose
predicted error is the target over a safety factor.

The calibration is one compiled program whatever N, T, the target and the tolerances
are: the followers are padded to `CAL_FOLLOWERS`, the output times to `CAL_TIMES`,
and the tolerances enter as arrays (the solve is an `eqx.filter_jit`, where a Python
float would be a static argument and each new value a new compilation).
"""

import concurrent.futures
import functools
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._validate import _number, in_graph_checks_off

DEFAULT_ACCURACY = 1e-6  # km: 1 mm
# km: atol = ATOL_PER_RTOL * rtol, today's default ratio (1e-12 / 1e-11): a follower
# closer than 100 m is controlled as if it were 100 m away, so a follower at the leader
# costs no steps, and its absolute error stays below a 100 m follower's.
ATOL_PER_RTOL = 0.1
CAL_FOLLOWERS = 4
# Output times of the calibration: the user's own, padded (with repeats of the last) or
# thinned to this fixed count. Steps end on the output times, so the outputs shape the
# step pattern and with it the error: calibrated on 33 times of its own (a few over the
# run, most in the last orbit), a drifting formation with 81 outputs over 10 orbits
# showed errors 4-7x larger than predicted; the errors the user sees are at ts.
CAL_TIMES = 128
# Predicted worst error = accuracy / SAFETY: the fit is made on a handful of followers
# at 32 times and the error is not exactly a power law (see tests/test_accuracy_target.py
# and benchmarks/bench_accuracy.py for the margins measured).
SAFETY = 3.0
PROBE_RATIO = 10.0
# Range of the chosen rtol: below 1e-13 float64 round-off dominates the step error;
# above 1e-5 Dopri8's error estimate is no longer reliable enough to extrapolate from.
RTOL_MIN = 1e-13
RTOL_MAX = 1e-5
# Chosen rtols are rounded down to 8 values per decade: a tiny change in the inputs
# (a finite difference, a Monte Carlo draw) then rarely changes the tolerance, and
# with it the step pattern; it costs at most 1.33x in rtol (~4 % in steps).
_GRID_PER_DECADE = 8


class Tolerances(eqx.Module):
    """Tolerances chosen for an accuracy target (arrays, so traced values work).

    - `rtol`, `atol`: the chosen tolerances (atol in km).
    - `predicted_error`: the calibration's predicted worst position error, km, at the
      chosen (rounded) rtol.
    """

    rtol: Float[Array, ""]
    atol: Float[Array, ""]
    predicted_error: Float[Array, ""]


def check_accuracy(accuracy, name: str = "accuracy") -> float:
    """`accuracy` as a finite float > 0 (km)."""
    v = _number(accuracy, name)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite number > 0 km, got {v:.10g}")
    return v


def resolve_tolerances(accuracy, rtol, atol, default_rtol, default_atol):
    """Which rule applies: returns `(accuracy, rtol, atol)` with exactly one of
    `accuracy` or the pair `(rtol, atol)` set (the other None)."""
    if accuracy is not None and (rtol is not None or atol is not None):
        given = ", ".join(
            f"{n}={v!r}" for n, v in (("rtol", rtol), ("atol", atol)) if v is not None
        )
        raise ValueError(
            f"pass either accuracy or rtol/atol, not both: got accuracy={accuracy!r} and "
            f"{given} (accuracy chooses rtol and atol itself)"
        )
    if rtol is None and atol is None:
        return DEFAULT_ACCURACY if accuracy is None else accuracy, None, None
    return None, default_rtol if rtol is None else rtol, default_atol if atol is None else atol


def calibration_followers(leader0, rel, t0, t1, body):
    """Indices `(CAL_FOLLOWERS,)` of the followers to calibrate on: the two widest at t0,
    then those whose separation is estimated to grow the most over the run (two-body
    energy difference -> semi-major axis offset -> along-track drift 1.5 n da t). With
    fewer followers, all of them, repeated."""
    n = rel.shape[0]
    if n <= CAL_FOLLOWERS:
        return jnp.arange(CAL_FOLLOWERS) % n
    r, vx, h = leader0[0], leader0[1], leader0[2]
    x, y, z, dx, dy, dz = (rel[:, k] for k in range(6))
    w_z = h / r**2
    # Follower's ECI velocity in LVLH axes (the small out-of-plane frame rate is left
    # out: this only ranks followers).
    v_f2 = (vx + dx - w_z * y) ** 2 + (h / r + dy + w_z * x) ** 2 + dz**2
    r_f = jnp.sqrt((r + x) ** 2 + y**2 + z**2)
    energy_l = 0.5 * (vx**2 + (h / r) ** 2) - body.mu / r
    d_energy = 0.5 * (v_f2 - vx**2 - (h / r) ** 2) - body.mu * (1 / r_f - 1 / r)
    a = -body.mu / (2 * energy_l)
    mean_motion = jnp.sqrt(body.mu / a**3)
    drift = 1.5 * mean_motion * jnp.abs(2 * a**2 * d_energy / body.mu) * (t1 - t0)
    sep0 = jnp.sqrt(x**2 + y**2 + z**2)
    n_widest = CAL_FOLLOWERS // 2
    _, widest = jax.lax.top_k(sep0, n_widest)
    growth = (sep0 + drift).at[widest].set(-jnp.inf)
    _, growing = jax.lax.top_k(growth, CAL_FOLLOWERS - n_widest)
    return jnp.concatenate([widest, growing])


@jax.jit
def _calibration_inputs(leader0, rel, ts, body):
    """The followers to calibrate on, their states and the calibration's output times,
    in one dispatch (compiled per N and T, but tiny; the calibration solve itself sees
    CAL_FOLLOWERS only): done eagerly, the indexing alone took ~2 ms a call (cProfile)."""
    idx = calibration_followers(leader0, rel, ts[0], ts[-1], body)
    return idx, rel[idx], calibration_times(ts)


def _subset_disturbance(disturbance, idx):
    if disturbance is None or not disturbance.per_follower or disturbance.followers is None:
        return disturbance
    followers = jax.tree_util.tree_map_with_path(
        lambda p, x: x[idx] if disturbance._batched(p, x) else x, disturbance.followers
    )
    return eqx.tree_at(lambda d: d.followers, disturbance, followers)


def fit_rtol(rtols, errors, accuracy, safety=SAFETY):
    """rtol for `accuracy` from errors `(2,)` measured at the looser two of `rtols` (3,)
    (a decade apart, each differenced against the tightest). Returns (rtol, predicted
    error at that rtol)."""
    e_a, e_b = errors[0], errors[1]
    q = rtols[0] / rtols[1]
    # Both are differences from the tightest solve, whose own error is q^-2p of the
    # loosest's: with errors of one sign (the worst case), e_a = E_a (1 - q^-2p) and
    # e_b = E_b (1 - q^-p) for E = C rtol^p, so e_a / e_b = q^p + 1.
    ok = (e_b > 0) & (e_a > 2 * e_b)
    p = jnp.where(ok, jnp.log(jnp.where(ok, e_a / e_b - 1, q)) / jnp.log(q), 1.0)
    p = jnp.clip(p, 0.5, 1.5)
    c_b = e_b / (1 - q**-p)
    target = accuracy / safety
    rtol = jnp.where(c_b > 0, rtols[1] * (target / jnp.where(c_b > 0, c_b, 1.0)) ** (1 / p),
                     RTOL_MAX)
    rtol = jnp.clip(rtol, RTOL_MIN, RTOL_MAX)
    rtol = 10 ** (jnp.floor(_GRID_PER_DECADE * jnp.log10(rtol) + 1e-9) / _GRID_PER_DECADE)
    rtol = jnp.clip(rtol, RTOL_MIN, RTOL_MAX)
    return rtol, c_b * (rtol / rtols[1]) ** p


def probe_rtols(leader0, sep_max, t0, t1, accuracy, body):
    """Three probe tolerances a decade apart, the loosest at 3x the LEO rule of thumb
    err ~ 0.36 rtol * separation * orbits, so that LEO answers fall between the probes
    and eccentric ones (up to ~100x tighter) near the tightest."""
    r, vx, h = leader0[0], leader0[1], leader0[2]
    a = -body.mu / (2 * (0.5 * (vx**2 + (h / r) ** 2) - body.mu / r))
    orbits = jnp.maximum((t1 - t0) * jnp.sqrt(body.mu / a**3) / (2 * jnp.pi), 1.0)
    guess = accuracy / (0.36 * jnp.maximum(sep_max, ATOL_PER_RTOL) * orbits)
    loosest = jnp.clip(3 * guess, RTOL_MIN * PROBE_RATIO**2, RTOL_MAX)
    return loosest / jnp.array([1.0, PROBE_RATIO, PROBE_RATIO**2], dtype=loosest.dtype)


def calibration_times(ts):
    """`(CAL_TIMES,)` non-decreasing times from the output times `ts` (T,): all of them,
    then `ts[-1]` repeated, or for T > CAL_TIMES an evenly spaced selection with both
    ends."""
    n = ts.shape[0]
    if n <= CAL_TIMES:
        return jnp.concatenate([ts, jnp.broadcast_to(ts[-1], (CAL_TIMES - n,))])
    return ts[jnp.round(jnp.linspace(0, n - 1, CAL_TIMES)).astype(int)]


def _probe_solve(solve, leader0, rel_cal, ts, body, solver, max_steps, dt0, disturbance,
                 rtol):
    """One calibration solve at `rtol` (array): positions `(CAL_TIMES, CAL_FOLLOWERS, 3)`
    km and whether it succeeded."""
    # The user's adjoint does not matter: nothing is differentiated through here.
    _, _, rel, _, result, _ = solve(
        leader0, rel_cal, ts, body, rtol, ATOL_PER_RTOL * rtol, solver, max_steps,
        diffrax.RecursiveCheckpointAdjoint(), False, diffrax.NoProgressMeter(), dt0,
        True, disturbance, True,  # host_checked: traced without checks (see below)
    )
    return rel[..., :3], result == diffrax.RESULTS.successful


def _probe_tolerances_of(leader0, rel_cal, ts, accuracy, body):
    sep_max = jnp.max(jnp.linalg.norm(rel_cal[:, :3], axis=-1))
    return probe_rtols(leader0, sep_max, ts[0], ts[-1], accuracy, body)


def _fit_probes(rtols, positions, ok, accuracy):
    """Tolerances from the three probes' positions (each `(CAL_TIMES, CAL_FOLLOWERS,
    3)`, loose to tight) and their success flags."""
    loose, mid, tight = positions
    errors = jnp.stack([jnp.max(jnp.linalg.norm(p - tight, axis=-1)) for p in (loose, mid)])
    rtol, predicted = fit_rtol(rtols, errors, accuracy)
    # A failed calibration solve (max_steps) is left to the main solve to report; the
    # tolerance falls back to the tightest probe.
    all_ok = ok[0] & ok[1] & ok[2]
    rtol = jnp.where(all_ok, rtol, rtols[2])
    predicted = jnp.where(all_ok, predicted, jnp.nan)
    return Tolerances(rtol, ATOL_PER_RTOL * rtol, predicted)


@eqx.filter_jit
def _calibrate(solve, leader0, rel_cal, ts, body, solver, max_steps, dt0, disturbance,
               accuracy):
    """The calibration as one program, for traced inputs (under a user's jit or vmap)."""
    rtols = _probe_tolerances_of(leader0, rel_cal, ts, accuracy, body)
    pos, ok = jax.lax.map(
        lambda rtol: _probe_solve(solve, leader0, rel_cal, ts, body, solver, max_steps,
                                  dt0, disturbance, rtol), rtols)
    return _fit_probes(rtols, (pos[0], pos[1], pos[2]), (ok[0], ok[1], ok[2]), accuracy)


_probe = eqx.filter_jit(_probe_solve)
_probe_tolerances = jax.jit(lambda *args: tuple(_probe_tolerances_of(*args)))
_fit = jax.jit(_fit_probes)
# The compiled probe solve per signature of its arguments (see _signature).
_PROBES = {}


@functools.cache
def _probe_pool():
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="formation_jax-probe")


def _calibrate_concrete(solve, leader0, rel_cal, ts, body, solver, max_steps, dt0,
                        disturbance, accuracy):
    """The calibration of concrete inputs, its three probe solves run two at a time.

    Each probe is a small program (a few followers, fixed costs per step), and XLA runs
    one program on one core whatever the number of CPU devices; two programs called from
    two Python threads do run side by side. So the tightest probe, the longest, runs in
    a worker thread while this one runs the other two (N = 2,000 LEO: 12.3-13.8 ms,
    against 17.6-20.0 ms in turn; benchmarks/README.md). The worker calls the compiled
    executable, never the jitted function: a trace there would miss this thread's JAX
    context (e.g. an `enable_x64` block) and equinox's check mode set by
    `in_graph_checks_off`."""
    rtols = _probe_tolerances(leader0, rel_cal, ts, accuracy, body)
    args = (solve, leader0, rel_cal, ts, body, solver, max_steps, dt0, disturbance)
    key = _signature(_probe, (*args, rtols[0]))
    if key is None:
        probes = [_probe(*args, rtol) for rtol in rtols]
    else:
        if key not in _PROBES:
            _PROBES[key] = _probe.lower(*args, rtols[0]).compile()
        compiled = _PROBES[key]
        tight = _probe_pool().submit(lambda: jax.block_until_ready(compiled(*args, rtols[2])))
        probes = [jax.block_until_ready(compiled(*args, rtol)) for rtol in rtols[:2]]
        probes.append(tight.result())
    positions, ok = zip(*probes, strict=True)
    return _fit(rtols, positions, ok, accuracy)


def choose_tolerances(solve, leader0, rel, ts, body, solver, max_steps, dt0, disturbance,
                      accuracy) -> Tolerances:
    """Tolerances for `propagate(..., accuracy=)`: `rel` (N, 6) with N >= 1, `solve`
    the nonlinear formation solve (`_propagate._solve_nonlinear`, passed in so that this
    module does not import propagate's). Not differentiated: the inputs are cut from
    the graph, so gradients of a propagation see fixed tolerances.

    The calibration is traced without equinox's in-graph checks, whatever its inputs:
    they are the caller's, checked by it or by its main solve, and a failed calibration
    solve only falls back to the tightest probe. Concrete inputs take
    `_calibrate_concrete`, whose probe executable is compiled once per signature: eager
    calls, and those under an eager `jax.grad` or `jax.jvp`, whose cut inputs reach it as
    concrete values (the README's quick start once compiled the calibration a second
    time for its `jax.grad`, ~2 s). Traced inputs (a user's `jit`, `vmap`, or
    `jax.jacfwd`, a vmap) take `_calibrate`, the same probes in one program."""
    stop = functools.partial(jax.tree.map, lambda x: jax.lax.stop_gradient(x)
                             if isinstance(x, jax.core.Tracer) else x)
    leader0, rel, ts, body = stop((leader0, rel, ts, body))
    # The constants as arrays of one dtype: Python floats would be static in the jitted
    # calibration, so that an eager call (floats) and one under jax.grad (arrays) would
    # compile it twice.
    body = jax.tree.map(lambda x: jnp.asarray(x, rel.dtype), body)
    idx, rel_cal, ts_cal = _calibration_inputs(leader0, rel, ts, body)
    if solver is None:
        # The formation solver's default is the fused Dopri8. On the calibration's four
        # followers diffrax's own Dopri8 (same tableau and controller, so the same steps
        # and errors) compiles in about half the time (3.2 s against 5.8 s, LEO,
        # N = 2,000) and costs ~1 ms more a call (the three probes: 10.4-11.0 ms against
        # 9.7 ms with the fused step, same process, 2026-12-18).
        solver = diffrax.Dopri8()
    disturbance = stop(_subset_disturbance(disturbance, idx))
    concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(
        (leader0, rel_cal, ts_cal, body, disturbance)))
    with in_graph_checks_off(True):
        return (_calibrate_concrete if concrete else _calibrate)(
            solve, leader0, rel_cal, ts_cal, body, solver, max_steps, dt0, disturbance,
            jnp.asarray(accuracy, rel.dtype))


def compile_while_calibrating(jitted, args, calibrate, checks_off: bool):
    """`calibrate()`, while XLA compiles `jitted(*args)` in another thread.

    `jitted` (an `eqx.filter_jit` function) takes the tolerances the calibration will
    choose as arrays, so `args` may hold placeholders of the same dtype. It is traced
    and lowered here, before the calibration (both traces may set equinox's
    module-level check mode, so they stay on this thread; `checks_off`: traced as by
    `in_graph_checks_off(True)`), then compiled beside the calibration's own compile
    and run. The executable lands in the jit cache that the later call `jitted(*args')`
    reads, so that call compiles nothing. Measured on 2 cores (benchmarks/README.md):
    most of the calibration's compile is hidden behind the main program's.

    Only the first call with a signature (shapes, dtypes, static arguments) does this:
    the lowering and the thread cost ~0.7 ms a call (N = 2,000), which warm calls must
    not pay."""
    key = _signature(jitted, args)
    if key is None or key in _COMPILED:
        return calibrate()
    with in_graph_checks_off(checks_off):
        lowered = jitted.lower(*args)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        compiling = pool.submit(lowered.compile)
        chosen = calibrate()
        compiling.result()
    _COMPILED.add(key)
    return chosen


@functools.cache
def placeholder_tolerance(dtype):
    """A tolerance array of `dtype` to compile with before the calibration has chosen
    one (its value does not matter). Kept: each warm call builds the placeholder
    arguments just to look up their signature, and making a new array from a float
    takes ~80 us."""
    return jnp.asarray(1e-9, dtype)


# Signatures already compiled by compile_while_calibrating.
_COMPILED = set()


def _signature(jitted, args):
    """What jit's cache distinguishes, roughly: the tree, the arrays' shapes, dtypes and
    shardings (a compiled executable is bound to its devices), the other leaves (static,
    hence hashable); None if a leaf is not hashable."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = (id(jitted), treedef, tuple(
        (x.shape, x.dtype, getattr(x, "weak_type", False), getattr(x, "sharding", None))
        if eqx.is_array(x) else x
        for x in leaves))
    try:
        hash(key)
    except TypeError:
        return None
    return key
