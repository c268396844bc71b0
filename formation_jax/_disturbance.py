"""Disturbance and control accelerations: the protocol and the built-in models.

A disturbance is an `eqx.Module` called as `model(t, r, v, frame) -> a`: time (s), the
satellite's ECI position (km) and velocity (km/s), and the leader's `DisturbanceFrame`; it returns
the ECI acceleration, km/s^2, shape (3,). Its parameters are pytree leaves, so
`jax.grad` reaches them (ballistic coefficients, J_n, thrust values). Models add up:
`Drag(...) + ZonalHarmonics()`.

`FormationDisturbance` says which model acts on the leader and which on the followers;
with `per_follower=True` every array leaf of the followers' model carries a leading
follower axis (one ballistic coefficient, one thrust profile per follower) and the
model is vmapped with the followers.
"""

import abc
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH

EARTH_ROTATION_RATE = 7.292115e-5  # rad/s


class DisturbanceFrame(NamedTuple):
    """What a model may know besides the satellite's own ECI state.

    - `c`: the leader's ECI <- LVLH rotation, `(3, 3)` (columns: radial, along-track,
      orbit normal).
    - `leader`: the leader state (r, vx, h, raan, inc, theta), `(6,)`.
    - `rel`: the satellite's LVLH relative state, `(6,)` (zeros for the leader).
    """

    c: Array
    leader: Array
    rel: Array


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(xs))


def _check(bad, name: str, what: str, value):
    """Raise ValueError naming `name` where `bad` holds (concrete values only: under a
    user's jit or grad the parameters are tracers and are checked by the user)."""
    if not _concrete(value):
        return
    value = np.asarray(value)
    if np.any(bad(value)):
        shown = np.ravel(value[bad(value)])[:5] if value.ndim else value
        raise ValueError(f"{name} {what}, got {shown}")


def rotate(c, x):
    """c @ x written out (vmapped, a batched 3x3 product is slow on CPU)."""
    return c[:, 0] * x[0] + c[:, 1] * x[1] + c[:, 2] * x[2]


def _norm3(x):
    return jnp.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)


class AbstractDisturbance(eqx.Module):
    """Base class: a pure acceleration model `(t, r, v, frame) -> a_eci` (km/s^2)."""

    @abc.abstractmethod
    def __call__(self, t, r: Float[Array, "3"], v: Float[Array, "3"], frame: DisturbanceFrame):
        raise NotImplementedError

    def jump_times(self):
        """Times (s) where the acceleration jumps, or None; the solver ends steps there."""
        return None

    def check_span(self, t0: float, t1: float) -> None:
        """Raise ValueError if the model is not defined on [t0, t1]."""

    def __add__(self, other):
        if not isinstance(other, AbstractDisturbance):
            return NotImplemented
        left = self.terms if isinstance(self, Sum) else (self,)
        right = other.terms if isinstance(other, Sum) else (other,)
        return Sum(left + right)


class Sum(AbstractDisturbance):
    """The sum of several models (what `a + b` builds)."""

    terms: tuple

    def __call__(self, t, r, v, frame):
        return sum(term(t, r, v, frame) for term in self.terms)

    def jump_times(self):
        jumps = [j for j in (term.jump_times() for term in self.terms) if j is not None]
        return jnp.concatenate([jnp.ravel(j) for j in jumps]) if jumps else None

    def check_span(self, t0, t1):
        for term in self.terms:
            term.check_span(t0, t1)


# ------------------------------------------------------------------------------ drag


class ExponentialDensity(eqx.Module):
    """Single-band exponential atmosphere rho(h) = rho0 exp(-(h - h0) / H).

    **Fields:** `rho0` density at `h0`, kg/m^3 (> 0); `h0` reference altitude, km;
    `scale_height` H, km (> 0). Defaults: Vallado's 400-450 km band.
    """

    rho0: ArrayLike = 3.725e-12
    h0: ArrayLike = 400.0
    scale_height: ArrayLike = 58.515

    def __check_init__(self):
        _check(lambda x: ~(x > 0), "rho0", "(density, kg/m^3) must be > 0", self.rho0)
        _check(lambda x: ~(x > 0), "scale_height", "(km) must be > 0", self.scale_height)
        _check(lambda x: ~np.isfinite(x), "h0", "(km) must be finite", self.h0)

    def __call__(self, h):
        return self.rho0 * jnp.exp(-(h - self.h0) / self.scale_height)


# Vallado, Fundamentals of Astrodynamics and Applications (4th ed., 2013), Table 8-4,
# "Exponential atmospheric model": base altitude (km), nominal density (kg/m^3).
# The table's scale height of the top band (1000 km and up) is 268 km.
_VALLADO_ALTITUDES = (
    0.0, 25.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0, 130.0,
    140.0, 150.0, 180.0, 200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0, 600.0, 700.0,
    800.0, 900.0, 1000.0,
)
_VALLADO_DENSITIES = (
    1.225, 3.899e-2, 1.774e-2, 3.972e-3, 1.057e-3, 3.206e-4, 8.770e-5, 1.905e-5,
    3.396e-6, 5.297e-7, 9.661e-8, 2.438e-8, 8.484e-9, 3.845e-9, 2.070e-9, 5.464e-10,
    2.789e-10, 7.248e-11, 2.418e-11, 9.518e-12, 3.725e-12, 1.585e-12, 6.967e-13,
    1.454e-13, 3.614e-14, 1.170e-14, 5.245e-15, 3.019e-15,
)


def _ramp_correction(x, w):
    """S_w(x) - max(x, 0), where S_w is max(x, 0) with its corner rounded over |x| < w:
    S_w' is the quintic smootherstep of t = (x + w) / (2 w), so S_w is C^3 and equals
    max(x, 0) exactly outside the window."""
    t = jnp.clip((x + w) / (2 * w), 0.0, 1.0)
    return 2 * w * t**4 * (t**2 - 3 * t + 2.5) + jnp.maximum(x - w, 0.0) - jnp.maximum(x, 0.0)


class PiecewiseExponentialDensity(eqx.Module):
    """Piecewise exponential atmosphere by altitude band (default: Vallado 2013, Table 8-4).

    ln(rho) is interpolated linearly between the tabulated base densities (so each
    band is an exponential, with H_i = (h_i+1 - h_i) / ln(rho_i / rho_i+1)), and each
    corner of that interpolant is rounded over a window of +-w_k (a quarter of the
    narrower adjacent band, 12.5 km at 400 km) so that rho(h) is smooth (C^3). Why: with
    the table's own scale heights rho(h) jumps by up to a few percent at band edges,
    and even a bare corner of a continuous fit costs an adaptive solver four times the
    steps whenever some follower crosses a base altitude. Outside the windows rho(h)
    is exactly the log-linear interpolant; at a base altitude ln(rho) differs from the
    table by 0.156 w_k times the change of slope there: at most 1.3 % in rho for the
    default table (0.3 % at 400 km), well inside the model's own uncertainty. The
    derived H_i differ from the table's by a few percent. Above the last base altitude
    `top_scale_height` is used; below the first the first band is extrapolated.

    **Fields:** `altitudes` (K,) km, strictly increasing; `densities` (K,) kg/m^3 (> 0);
    `top_scale_height` km (> 0).
    """

    altitudes: Array = eqx.field(converter=jnp.asarray, default=_VALLADO_ALTITUDES)
    densities: Array = eqx.field(converter=jnp.asarray, default=_VALLADO_DENSITIES)
    top_scale_height: ArrayLike = 268.0

    def __check_init__(self):
        if self.altitudes.ndim != 1 or self.altitudes.shape != self.densities.shape:
            raise ValueError(
                "altitudes and densities must be 1-d of the same length, got shapes "
                f"{self.altitudes.shape} and {self.densities.shape}"
            )
        if self.altitudes.shape[0] < 2:
            raise ValueError("altitudes must hold at least 2 base altitudes")
        _check(lambda x: ~(x > 0), "densities", "(kg/m^3) must be > 0", self.densities)
        _check(lambda x: ~(x > 0), "top_scale_height", "(km) must be > 0",
               self.top_scale_height)
        if _concrete(self.altitudes):
            steps = np.diff(np.asarray(self.altitudes))
            if np.any(~(steps > 0)):
                raise ValueError(f"altitudes must be strictly increasing, got {self.altitudes}")

    def __call__(self, h):
        hs, log_rho = self.altitudes, jnp.log(self.densities)
        k = hs.shape[0]
        widths = jnp.diff(hs)
        # Slope of ln(rho) in each band (the top band's from top_scale_height), its
        # change at each base altitude (none at the first) and the rounding windows.
        slopes = jnp.append(jnp.diff(log_rho) / widths, -1.0 / self.top_scale_height)
        kinks = jnp.concatenate([jnp.zeros(1, slopes.dtype), jnp.diff(slopes)])
        big = jnp.full(1, jnp.inf, widths.dtype)
        w = 0.25 * jnp.minimum(jnp.concatenate([big, widths]), jnp.concatenate([widths, big]))
        w = w.at[0].set(1.0)  # unused: no kink at the first base altitude
        # Band index by counting (cheaper than a binary search when vmapped).
        i = jnp.clip(jnp.sum(h >= hs) - 1, 0, k - 1)
        j = jnp.minimum(i + 1, k - 1)
        upper = jnp.where(i + 1 < k, kinks[j] * _ramp_correction(h - hs[j], w[j]), 0.0)
        log_q = (log_rho[i] + slopes[i] * (h - hs[i])
                 + kinks[i] * _ramp_correction(h - hs[i], w[i]) + upper)
        return jnp.exp(log_q)


class Drag(AbstractDisturbance):
    """Atmospheric drag a = -1/2 rho(h) B |v_rel| v_rel.

    **Fields:**

    - `ballistic`: B = C_D A / m, m^2/kg (>= 0). Per follower: shape `(N,)` inside a
      `FormationDisturbance(per_follower=True)`.
    - `density`: `rho(h)` in kg/m^3 of the altitude h in km, e.g. `ExponentialDensity` or
      `PiecewiseExponentialDensity` (default).
    - `rotation_rate`: rate (rad/s) of the atmosphere's rotation with the Earth about ECI
      Z; v_rel = v - omega x r. Default 7.292115e-5; 0 gives a still atmosphere.
    - `radius`: altitude reference, km: h = |r| - radius (a spherical Earth).

    Units: rho B v^2 is in m/s^2 for v in m/s; with v in km/s the same number times
    1e6 m/s^2 = 1e3 km/s^2, hence the factor 1e3 in the code.
    """

    ballistic: ArrayLike
    density: Callable = eqx.field(default_factory=PiecewiseExponentialDensity)
    rotation_rate: ArrayLike = EARTH_ROTATION_RATE
    radius: ArrayLike = EARTH.radius

    def __check_init__(self):
        _check(lambda x: ~(x >= 0), "ballistic", "(B = C_D A / m, m^2/kg) must be >= 0",
               self.ballistic)
        _check(lambda x: ~np.isfinite(x), "rotation_rate", "(rad/s) must be finite",
               self.rotation_rate)

    def __call__(self, t, r, v, frame):
        del t, frame
        w = self.rotation_rate
        v_rel = v - jnp.stack([-w * r[1], w * r[0], jnp.zeros_like(r[2])])
        # Sums of squares, not `r @ r`: vmapped, a length-3 dot becomes a batched
        # matrix product, several times slower on CPU than the elementwise form.
        h = _norm3(r) - self.radius
        speed = _norm3(v_rel)
        # rho [kg/m^3] B [m^2/kg] v^2 [km^2/s^2] = 1e3 km/s^2 x (the same number).
        return -0.5e3 * self.density(h) * self.ballistic * speed * v_rel


# ---------------------------------------------------------------------- zonal J3..J6

# EGM2008 unnormalized zonal coefficients J_n = -C_n0 (Pavlis et al. 2012).
EGM2008_ZONALS = (-2.53241051856772e-6, -1.61989759991697e-6, -2.27753590730836e-7,
                  5.40666576530422e-7)


class ZonalHarmonics(AbstractDisturbance):
    """Zonal harmonics J3..J6 (J2 is in the main model): the acceleration is the
    gradient, by autodiff, of the potential

        V(r) = -(mu / r) sum_n J_n (Re / r)^n P_n(z / r),   n = 3..6,

    with P_n the Legendre polynomials and z the ECI polar coordinate.

    **Fields:** `j3`, `j4`, `j5`, `j6` (dimensionless; defaults EGM2008), `mu` km^3/s^2,
    `radius` km (defaults: Earth, as `EARTH`). Set a J_n to 0 to drop it.
    """

    j3: ArrayLike = EGM2008_ZONALS[0]
    j4: ArrayLike = EGM2008_ZONALS[1]
    j5: ArrayLike = EGM2008_ZONALS[2]
    j6: ArrayLike = EGM2008_ZONALS[3]
    mu: ArrayLike = EARTH.mu
    radius: ArrayLike = EARTH.radius

    def __check_init__(self):
        for name in ("j3", "j4", "j5", "j6"):
            _check(lambda x: ~np.isfinite(x), name, "must be finite", getattr(self, name))

    def potential(self, r: Float[Array, "3"]):
        """The J3..J6 potential V (km^2/s^2) at ECI position `r` (km); a = grad V."""
        rn = _norm3(r)
        s, q = r[2] / rn, self.radius / rn
        # Legendre recurrence (n + 1) P_{n+1} = (2n + 1) s P_n - n P_{n-1}.
        p_prev, p = jnp.ones_like(s), s
        total = jnp.zeros_like(s)
        for n, jn in zip(range(2, 7), (None, self.j3, self.j4, self.j5, self.j6), strict=True):
            p_prev, p = p, ((2 * n - 1) * s * p - (n - 1) * p_prev) / n  # P_n
            if jn is not None:
                total = total + jn * q**n * p
        return -self.mu / rn * total

    def __call__(self, t, r, v, frame):
        del t, v, frame
        # grad V in closed form (exact; cheaper to compile and run than autodiff of
        # `potential`, which the tests compare it with): with s = z / r,
        # grad V_n = -mu J_n Re^n [-(n + 1) P_n r_hat / r^(n+2) + P_n'(s) grad s / r^(n+1)],
        # grad s = (e_z - s r_hat) / r, and P_n' = s P_{n-1}' + n P_{n-1}.
        rn = _norm3(r)
        inv = 1 / rn
        r_hat = r * inv
        s, q = r[2] * inv, self.radius * inv
        p_prev, p = jnp.ones_like(s), s
        dp = jnp.ones_like(s)
        radial = jnp.zeros_like(s)  # coefficient of r_hat
        polar = jnp.zeros_like(s)  # coefficient of grad s * r
        for n, jn in zip(range(2, 7), (None, self.j3, self.j4, self.j5, self.j6), strict=True):
            p_new = ((2 * n - 1) * s * p - (n - 1) * p_prev) / n
            dp_new = s * dp + n * p
            p_prev, p, dp = p, p_new, dp_new
            if jn is not None:
                c = jn * q**n
                radial = radial - (n + 1) * c * p
                polar = polar + c * dp
        scale = -self.mu * inv**2
        coef = radial - polar * s  # along r_hat; grad s adds `polar` along e_z
        return scale * jnp.stack([coef * r_hat[0], coef * r_hat[1], coef * r_hat[2] + polar])


# ---------------------------------------------------------------------------- thrust


class ConstantThrust(AbstractDisturbance):
    """A constant acceleration in the leader's LVLH frame (radial, along-track, normal).

    **Fields:** `u`, km/s^2, `(3,)` (per follower: `(N, 3)`), finite.
    """

    u: Array = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        if self.u.shape[-1:] != (3,):
            raise ValueError(f"u must have shape (..., 3), got shape {self.u.shape}")
        _check(lambda x: ~np.isfinite(x), "u", "(thrust, km/s^2) must be finite", self.u)

    def __call__(self, t, r, v, frame):
        del t, r, v
        return rotate(frame.c, self.u)


class PiecewiseThrust(AbstractDisturbance):
    """An acceleration in the leader's LVLH frame, constant on each interval of a time
    grid: `values[i]` for `times[i] <= t < times[i + 1]`.

    **Fields:** `times` (K + 1,) s, strictly increasing, covering the propagation;
    `values` (K, 3) km/s^2, finite (one profile per follower: `(N, K, 3)` with
    `per_follower=True`). The solver ends a step at every grid time, so the jumps cost
    no accuracy.
    """

    times: Array = eqx.field(converter=jnp.asarray)
    values: Array = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        if self.times.ndim < 1 or self.values.shape[-2:] != (self.times.shape[-1] - 1, 3):
            raise ValueError(
                "values must have shape (..., K, 3) for times of shape (K + 1,), got "
                f"values {self.values.shape} and times {self.times.shape}"
            )
        _check(lambda x: ~np.isfinite(x), "values", "(thrust, km/s^2) must be finite",
               self.values)
        _check(lambda x: ~np.isfinite(x), "times", "(s) must be finite", self.times)
        if _concrete(self.times) and np.any(~(np.diff(np.asarray(self.times)) > 0)):
            raise ValueError(f"times must be strictly increasing, got {self.times}")

    def __call__(self, t, r, v, frame):
        del r, v
        k = self.values.shape[-2]
        i = jnp.clip(jnp.searchsorted(self.times, t, side="right") - 1, 0, k - 1)
        return rotate(frame.c, self.values[i])

    def jump_times(self):
        return self.times

    def check_span(self, t0, t1):
        if not _concrete(self.times):
            return
        times = np.asarray(self.times)
        lo, hi = times[..., 0].max(), times[..., -1].min()
        if not (lo <= t0 and hi >= t1):
            raise ValueError(
                f"thrust times must cover the propagation [{t0}, {t1}] s, got "
                f"[{lo}, {hi}] s"
            )


class FeedbackThrust(AbstractDisturbance):
    """A control law in the leader's LVLH frame: `law(t, leader, rel) -> u` (km/s^2,
    (3,)) of the time, the leader state and the satellite's relative state (zeros for the
    leader). Make `law` an `eqx.Module` to differentiate with respect to its gains.
    """

    law: Callable

    def __call__(self, t, r, v, frame):
        del r, v
        return rotate(frame.c, jnp.asarray(self.law(t, frame.leader, frame.rel)))


# ------------------------------------------------------------------------- formation


class FormationDisturbance(eqx.Module):
    """Which model acts on the leader and which on the followers.

    **Fields:**

    - `leader`: model of the leader's disturbance, or None.
    - `followers`: model of the followers', or None.
    - `per_follower`: which leaves of `followers` carry a leading axis of length N, one
      entry per follower: a tuple of field names (e.g. `("ballistic",)` for
      `Drag(ballistic=jnp.array([...]))`, `("values",)` for one `PiecewiseThrust`
      profile per follower; a leaf is batched if any attribute on its path has one of
      these names), True for every array leaf, or False (default) for one model shared
      by all followers.

    Passing a bare model to `propagate(disturbance=...)` means the same model for the
    leader and every follower.
    """

    leader: AbstractDisturbance | None = None
    followers: AbstractDisturbance | None = None
    per_follower: bool | tuple[str, ...] = eqx.field(static=True, default=False)

    def __check_init__(self):
        ok = isinstance(self.per_follower, bool) or (
            isinstance(self.per_follower, tuple)
            and all(isinstance(n, str) for n in self.per_follower)
        )
        if not ok:
            raise ValueError(
                "per_follower must be a bool or a tuple of field names, got "
                f"{self.per_follower!r}"
            )

    def _batched(self, path, leaf) -> bool:
        if not eqx.is_array(leaf) or self.per_follower is False:
            return False
        if self.per_follower is True:
            return True
        names = {getattr(k, "name", None) for k in path}
        return bool(names & set(self.per_follower))

    def follower_axes(self):
        """vmap `in_axes` for `followers`: 0 for per-follower leaves, None otherwise."""
        if not self.per_follower or self.followers is None:
            return None
        return jax.tree_util.tree_map_with_path(
            lambda p, x: 0 if self._batched(p, x) else None, self.followers
        )

    def jump_times(self):
        jumps = [m.jump_times() for m in (self.leader, self.followers) if m is not None]
        jumps = [jnp.ravel(j) for j in jumps if j is not None]
        return jnp.sort(jnp.concatenate(jumps)) if jumps else None


def as_formation_disturbance(disturbance) -> FormationDisturbance | None:
    """None, a model (shared by all satellites) or a `FormationDisturbance`."""
    if isinstance(disturbance, FormationDisturbance):
        none = disturbance.leader is None and disturbance.followers is None
        return None if none else disturbance
    if disturbance is None:
        return None
    if isinstance(disturbance, AbstractDisturbance):
        return FormationDisturbance(disturbance, disturbance)
    raise ValueError(
        "disturbance must be None, a disturbance model (e.g. fj.Drag) or a "
        f"fj.FormationDisturbance, got {type(disturbance).__name__}"
    )


def check_disturbance(disturbance, n_followers: int, span=None):
    """Normalize `disturbance` and check it against the formation and the time span
    `(t0, t1)` (s; None when the times are traced)."""
    d = as_formation_disturbance(disturbance)
    if d is None:
        return None
    if d.per_follower and d.followers is not None:
        n_batched = 0
        for path, leaf in jax.tree_util.tree_leaves_with_path(d.followers):
            if not d._batched(path, leaf):
                continue
            n_batched += 1
            if leaf.ndim == 0 or leaf.shape[0] != n_followers:
                raise ValueError(
                    f"disturbance.followers: per_follower={d.per_follower!r} needs a "
                    f"leading axis of length N = {n_followers} on "
                    f"{jax.tree_util.keystr(path)}, which has shape {jnp.shape(leaf)}"
                )
        if n_batched == 0:
            raise ValueError(
                f"disturbance.per_follower={d.per_follower!r} names no array leaf of "
                "disturbance.followers"
            )
    for m in (d.leader, d.followers):
        if m is not None and span is not None:
            m.check_span(*span)
    return d
