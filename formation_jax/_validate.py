"""Input checks that name the bad value.

Concrete inputs are checked eagerly, so the error can quote the offending numbers.
Traced inputs (inside a user's jit, vmap or grad) fall back to `eqx.error_if`, which
raises at run time with the same description but without the numbers, since those are
not known at trace time.
"""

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
    """Warn when a state array is float32 (or lower): relative states are ~1e-4 of the
    leader's magnitude, so float32 loses centimetres to metres."""
    dtype = jnp.result_type(x)
    if jnp.issubdtype(dtype, jnp.floating) and jnp.finfo(dtype).bits < 64:
        warnings.warn(
            f"{name} is {dtype}: relative positions lose centimetres or more in float32. "
            "Enable float64 with jax.config.update('jax_enable_x64', True) before creating "
            "arrays.",
            LowPrecisionWarning,
            stacklevel=3,
        )
