"""Input checks that name the bad value.

Concrete inputs are checked eagerly, so the error can quote the offending numbers.
Traced inputs (inside a user's jit, vmap or grad) fall back to `eqx.error_if`, which
raises at run time with the same description but without the numbers, since those are
not known at trace time.
"""

import contextlib
import sys
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class LowPrecisionWarning(UserWarning):
    """Raised when float32 state is used where float64 is needed for cm accuracy."""


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def array_namespace(*xs):
    """numpy when every value is concrete, else jax.numpy.

    Checks of concrete inputs then run on the host in microseconds instead of
    dispatching a dozen small jax operations on every call; under a user's jit, vmap or
    grad they stay traceable.
    """
    return np if _is_concrete(*xs) else jnp


def host_values(x):
    """`x` as a numpy array when concrete, else `x` itself (a tracer)."""
    return np.asarray(x) if _is_concrete(x) else x


def require(x, bad, what: str, shown=None):
    """Return `x` unchanged, raising `ValueError` where any entry of `bad` is True.

    `what` says what was expected; `shown` (same shape as `bad`) holds the values to
    quote in the message.
    """
    if _is_concrete(bad, shown):
        bad_np = np.asarray(bad)
        if bad_np.any():
            where = np.argwhere(bad_np)
            quoted = ""
            if shown is not None:
                vals = np.broadcast_to(np.asarray(shown), bad_np.shape)[bad_np]
                quoted = ", got " + ", ".join(f"{v:.10g}" for v in vals[:5])
            loc = ""
            if bad_np.ndim > 0:
                loc = " at index " + ", ".join(str(tuple(int(i) for i in w)) for w in where[:5])
            more = f" (and {len(where) - 5} more)" if len(where) > 5 else ""
            raise ValueError(f"{what}{quoted}{loc}{more}")
        return x
    return eqx.error_if(x, bad, what)


def require_finite(x, name: str):
    """Reject NaN or infinite entries of `x`, naming the array."""
    return require(x, ~array_namespace(x).isfinite(x), f"{name} must be finite", shown=x)


def check_last_axis(x, size: int, name: str, *, max_ndim: int | None = None):
    """Structural check at trace time: `x.shape[-1] == size`."""
    if jnp.ndim(x) == 0 or jnp.shape(x)[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got shape {jnp.shape(x)}")
    if max_ndim is not None and jnp.ndim(x) > max_ndim:
        raise ValueError(
            f"{name} must have at most {max_ndim} dimensions, got shape {jnp.shape(x)}"
        )


def warn_if_low_precision(x, name: str):
    """Warn when a state array is float32 (or lower).

    Measured after one LEO orbit against float64: float32 puts the relative positions
    ~2 % of the separation off for bounded (Hill/CW) followers at 0.1 to 10 km (23 m at
    1 km) and up to ~20 % for drifting ones, whatever the tolerance (1e-9 to 1e-4 give
    the same error), so the solvers also floor their tolerances at float32's resolution.
    """
    dtype = jnp.result_type(x)
    if is_low_precision(dtype):
        warnings.warn(
            f"{name} is {dtype}: in float32 relative positions are off by ~2 % (bounded "
            "followers) to ~20 % (drifting ones) of the separation per orbit (23 m at 1 km "
            "after one LEO orbit, measured against float64), whatever the tolerance; "
            f"tolerances are raised to rtol >= {LOW_PRECISION_RTOL_FLOOR:g}, "
            f"atol >= {LOW_PRECISION_ATOL_FLOOR:g} km. Enable float64 with "
            "jax.config.update('jax_enable_x64', True) before creating arrays.",
            LowPrecisionWarning,
            stacklevel=3,
        )


def check_times(ts):
    """`ts` as a jax array of output times, s: 1-d, at least 2, finite and strictly
    increasing (concrete values checked on the host, traced ones in the graph)."""
    ts = jnp.asarray(ts)
    if ts.ndim != 1 or ts.shape[0] < 2:
        raise ValueError(f"ts must be a 1-d array of at least 2 times, got shape {ts.shape}")
    xp = array_namespace(ts)
    vals = require_finite(host_values(ts), "ts")
    steps = xp.diff(vals)
    vals = require(
        vals, steps <= 0, "ts must be strictly increasing; step ts[i+1] - ts[i]", shown=steps
    )
    return ts if xp is np else vals


# ------------------------------------------------------------------ solver options
# Options are Python numbers fixed per compiled solve, so they are always checked on the
# host, before anything is traced or compiled.


def _number(x, name: str) -> float:
    if isinstance(x, jax.core.Tracer):
        raise ValueError(
            f"{name} must be a concrete number: it is a static solver option and cannot be "
            "traced (do not pass it through jit, vmap or grad)"
        )
    if isinstance(x, bool):
        raise ValueError(f"{name} must be a real number, got {x!r}")
    try:
        return float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {x!r}") from None


def check_rtol(rtol, name: str = "rtol") -> float:
    """`rtol` as a float in (0, 1)."""
    v = _number(rtol, name)
    if not 0.0 < v < 1.0:
        raise ValueError(f"{name} must satisfy 0 < {name} < 1, got {v:.10g}")
    return v


def check_atol(atol, name: str = "atol") -> float:
    """`atol` as a finite float >= 0 (km)."""
    v = _number(atol, name)
    if not (np.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0 km, got {v:.10g}")
    return v


def check_dt0(dt0, name: str = "dt0"):
    """`dt0` as None or a finite float > 0 (s)."""
    if dt0 is None:
        return None
    v = _number(dt0, name)
    if not (np.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be None or a finite number > 0 s, got {v:.10g}")
    return v


def check_max_steps(max_steps, name: str = "max_steps") -> int:
    """`max_steps` as a Python int >= 1."""
    if isinstance(max_steps, jax.core.Tracer) or isinstance(max_steps, bool):
        raise ValueError(f"{name} must be a positive integer, got {max_steps!r}")
    try:
        v = float(max_steps)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive integer, got {max_steps!r}") from None
    if not (np.isfinite(v) and v == int(v) and v >= 1):
        raise ValueError(f"{name} must be a positive integer, got {max_steps!r}")
    return int(v)


# A float32 solve cannot resolve tolerances below its own resolution: asked for 1e-11, it
# rejects step after step (161k steps for one LEO orbit). Floors of ~100 eps (relative)
# and 1e-8 km keep it at ~100 steps per orbit; the error is then set by float32
# arithmetic, not by the tolerance.
LOW_PRECISION_RTOL_FLOOR = 1e-5
LOW_PRECISION_ATOL_FLOOR = 1e-8


def is_low_precision(dtype) -> bool:
    return jnp.issubdtype(dtype, jnp.floating) and jnp.finfo(dtype).bits < 64


def floor_tolerances(dtype, rtol: float, atol: float) -> tuple[float, float]:
    """Tolerances raised to what `dtype` can resolve (unchanged in float64)."""
    if not is_low_precision(dtype):
        return rtol, atol
    return max(rtol, LOW_PRECISION_RTOL_FLOOR), max(atol, LOW_PRECISION_ATOL_FLOOR)


# ------------------------------------------------------------------ covariances


def check_covariance(cov, name: str):
    """Reject a covariance (..., 6, 6) that is non-finite, asymmetric or not positive
    semi-definite. Concrete values are checked on the host (the message quotes the
    smallest eigenvalue); traced ones through `eqx.error_if`."""
    if jnp.shape(cov)[-2:] != (6, 6):
        raise ValueError(f"{name} must have shape (..., 6, 6), got {jnp.shape(cov)}")
    if _is_concrete(cov):
        c = np.asarray(cov, dtype=np.float64)
        bad = ~np.isfinite(c)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} must be finite, got {c[where]} at index {where}")
        scale = max(float(np.max(np.abs(c))), np.finfo(np.float64).tiny)
        asym = float(np.max(np.abs(c - np.swapaxes(c, -1, -2))))
        if asym > 1e-10 * scale:
            raise ValueError(f"{name} must be symmetric, got max |C - C^T| = {asym:.3g}")
        w = np.linalg.eigvalsh(0.5 * (c + np.swapaxes(c, -1, -2)))
        tol = 1e-10 * np.maximum(np.max(np.abs(w), axis=-1), np.finfo(np.float64).tiny)
        low = w.min(axis=-1)
        if np.any(low < -tol):
            raise ValueError(
                f"{name} must be positive semi-definite (all eigenvalues >= 0), got smallest "
                f"eigenvalue {low.min():.6g}"
            )
        return cov
    cov = require_finite(cov, name)
    w = jnp.linalg.eigvalsh(0.5 * (cov + jnp.swapaxes(cov, -1, -2)))
    tol = 1e-10 * jnp.max(jnp.abs(w), axis=-1, keepdims=True)
    return eqx.error_if(cov, jnp.any(w < -tol), f"{name} must be positive semi-definite")


# ------------------------------------------------------------ in-graph checks


@contextlib.contextmanager
def in_graph_checks_off(active: bool):
    """Trace the solve without equinox's in-graph runtime checks (host callbacks).

    JAX does not write programs with host callbacks to its persistent compilation cache,
    and diffrax puts such checks (of `saveat.ts`, `dt0`, ...) in every solve. When every
    input is concrete, `propagate` has already checked them all on the host and reads
    the solver's `result` there, so the in-graph copies are traced in equinox's "nan"
    mode, which has no callback: the compiled solve is then cached across processes
    (`fj.enable_compilation_cache`). This sets equinox's module-level default for the
    duration of the trace only; where those private names are absent (another equinox
    version) nothing changes and the solve is merely not cacheable. Only the entry
    point's own eager call is traced this way: kernels that call `propagate` with
    traced inputs (the design loop, `stm`) keep the checks, since a nested trace made
    here would be reused by a user's jit of the same shapes. The exceptions are the
    accuracy calibration (`choose_tolerances`) and Monte Carlo's chunks, traced this way
    always: their solves are their own, with the static `host_checked=True`, so that
    check-free trace is never reused where checks are due.
    """
    errors = sys.modules.get("equinox._errors")
    names = ("EQX_ON_ERROR", "branched_error_if_impl_jit", "branched_error_if_impl")
    if not active or not all(hasattr(errors, n) for n in names) or errors.EQX_ON_ERROR != "raise":
        yield
        return
    jitted = errors.branched_error_if_impl_jit
    # equinox caches its jitted check per message and shapes: a check traced here in
    # "nan" mode would be reused later, in the default mode, by a user's jit (e.g. a
    # traced leader0 with a perigee inside the Earth would then give NaN instead of an
    # error). The un-jitted implementation is traced inline and cached nowhere.
    errors.EQX_ON_ERROR, errors.branched_error_if_impl_jit = "nan", errors.branched_error_if_impl
    try:
        yield
    finally:
        errors.EQX_ON_ERROR, errors.branched_error_if_impl_jit = "raise", jitted
