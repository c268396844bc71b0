"""Gradient-based design of bounded formations in the full nonlinear J2 model.

The unknowns are corrections to each follower's initial relative VELOCITY; its initial
position stays that of the analytical guess, which pins the requested geometry (radius,
phase, offset). Only the along-track drift can be removed by initial conditions without
changing the geometry; it comes from a mismatch of mean along-track rates, which the
velocity (the follower's semi-major axis) sets, so a correction of millimetres per
second at most is needed and the geometry moves by a fraction of a millimetre. The
cross-track drift that an inclination difference causes (the geometry fixes delta_i)
cannot be removed this way and is reported, not optimized: trading it away would mean
shrinking the cross-track motion. The result reports the fitted geometry next to the
requested one, so "held" is checked, not assumed.

The objective is half the sum of squares of the followers' along-track drifts (in
mm/orbit) from `drift` over the horizon, evaluated through `propagate`. All followers
are propagated together in one solve, and their problems are independent, so one
forward-mode tangent per velocity component, applied to every follower at once, gives
the whole gradient: three JVPs whatever N. Measured at 700 km, 15 orbits, one
follower, 2 CPU cores: reverse mode (`jax.value_and_grad`, checkpointed) compiles in
7.7 s and runs in 0.058 s; the three forward tangents compile in 3.9 s and run in
0.025 s, so forward mode is used. The optimizer is optax's L-BFGS with unit learning
rate and a backtracking step check done outside jit, so that the compiled kernel is
shared by every later design of the same shapes (N followers, number of samples).
From the mean-element guess it converges in one or two iterations, because the drift
is nearly linear in the velocity correction. In the loop the solver runs at rtol 1e-8
with interpolated output, which resolves the drift to ~1e-5 m/orbit (checked against
rtol 1e-12 with steps ending on the output times).
"""

import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._drift import Drift, drift_basis, drift_from_projector, drift_projector
from ._elements import leader_elements
from ._geometry import RelativeOrbit, pco
from ._initial_conditions import initial_conditions
from ._propagate import propagate

_METHODS = ("mean", "ss", "hcw")
_DRIFT_SCALE = 1e-6  # km per orbit: the objective counts drift in mm/orbit
_MAX_BACKTRACK = 12


class GeometryError(NamedTuple):
    """How far the fitted mid-horizon geometry is from the requested one.

    - `amplitude`: largest relative error of the x, y and z first-harmonic amplitudes
      (against A, 2 A and B; zero requested amplitudes are skipped), `(*N)`.
    - `cross_phase`: error of the cross-track phase, rad, `(*N)`.
    - `in_plane_phase`: error of the in-plane phase, rad, `(*N)`. Under J2 the in-plane
      motion runs at the anomalistic rate and the cross-track one at the draconitic
      rate, so this grows by ~ (argp_dot / n) u, about 2.5 deg at mid-horizon over 15
      orbits at 45 deg, for any initial conditions.
    """

    amplitude: Array
    cross_phase: Array
    in_plane_phase: Array


class DesignResult(NamedTuple):
    """A bounded-formation design.

    - `rel0`: designed LVLH initial states, `(6,)` or `(N, 6)`, km and km/s.
    - `rel0_guess`: the analytical starting point (`guess` method).
    - `guess`: name of the starting method, `"mean"`, `"ss"` or `"hcw"`.
    - `drift_before`, `drift_after`: `Drift` of the guess and of the design over the
      horizon in the nonlinear model (km per orbit).
    - `geometry`: the requested `RelativeOrbit`.
    - `geometry_error`: `GeometryError` of the design.
    - `n_orbits`: horizon, orbits of the leader.
    - `iterations`: optimizer iterations taken.
    - `seconds`: wall time of the design, including compilation.
    """

    rel0: Array
    rel0_guess: Array
    guess: str
    drift_before: Drift
    drift_after: Drift
    geometry: RelativeOrbit
    geometry_error: GeometryError
    n_orbits: float
    iterations: int
    seconds: float


def _wrap(x):
    return jnp.arctan2(jnp.sin(x), jnp.cos(x))


def geometry_error(fitted, geometry: RelativeOrbit) -> GeometryError:
    """Compare a `FittedGeometry` with the requested `RelativeOrbit` (see
    `GeometryError`)."""
    g = geometry
    targets = (
        (fitted.x_amplitude, g.radial_amplitude),
        (fitted.y_amplitude, 2 * g.radial_amplitude),
        (fitted.z_amplitude, g.cross_amplitude),
    )
    amp = jnp.zeros_like(fitted.x_amplitude)
    for got, want in targets:
        want = jnp.broadcast_to(want, got.shape)
        rel = jnp.where(want > 0, jnp.abs(got - want) / jnp.where(want > 0, want, 1.0), 0.0)
        amp = jnp.maximum(amp, rel)
    cross = jnp.where(g.cross_amplitude > 0, jnp.abs(_wrap(fitted.z_phase - g.cross_phase)), 0.0)
    in_plane = jnp.where(g.radial_amplitude > 0, jnp.abs(_wrap(fitted.x_phase - g.phase)), 0.0)
    return GeometryError(amp, cross, in_plane)


@eqx.filter_jit
def _drift_and_jacobian(p, leader0, rel_guess, ts, vel_scale, body, rtol):
    """`Drift` of the followers for velocity corrections `p` (N, 3), and the
    derivatives (3, N) of their along-track drifts with respect to each follower's own
    corrections.

    Forward mode: the followers' drifts are independent, so one tangent per velocity
    component, applied to all followers at once, gives every follower's gradient; three
    JVPs cost about as much as one reverse pass and compile in half the time. The fit
    uses the leader's angles, which do not depend on `p`."""

    def relative(q):
        rel0 = rel_guess.at[:, 3:].add(vel_scale * q)
        traj = propagate(
            leader0, rel0, ts, body=body, rtol=rtol, step_to_outputs=False, adjoint="forward"
        )
        return traj.relative, traj.leader

    tangents = jnp.broadcast_to(jnp.eye(3)[:, None, :], (3,) + p.shape).astype(p.dtype)
    jvp = jax.vmap(lambda t: jax.jvp(relative, (p,), (t,), has_aux=True), out_axes=(None, 0, None))
    rel, d_rel, leader = jvp(tangents)
    # The fit is linear in the samples, so the drift's derivative is the fit of theirs.
    u = leader[:, 5] - leader[0, 5]
    projector, basis = drift_projector(u), drift_basis(u)
    jac = 2 * jnp.pi * jnp.einsum("t,ktn->kn", projector[1], d_rel[..., 1])
    return drift_from_projector(projector, basis, rel), jac


_OPTIMIZER = optax.lbfgs(learning_rate=1.0, scale_init_precond=False, linesearch=None)
_lbfgs_update = jax.jit(_OPTIMIZER.update)


def _worst(d: Drift) -> float:
    return float(jnp.max(jnp.abs(d.along_track)))


def _check_design_args(n_orbits, samples_per_orbit, max_iterations):
    n_orbits_arr = np.asarray(n_orbits, dtype=float)
    if n_orbits_arr.ndim != 0 or not np.isfinite(n_orbits_arr) or n_orbits_arr < 2:
        raise ValueError(
            f"n_orbits must be a finite number >= 2 (the drift fit needs it), got {n_orbits!r}"
        )
    if int(samples_per_orbit) != samples_per_orbit or samples_per_orbit < 10:
        raise ValueError(f"samples_per_orbit must be an integer >= 10, got {samples_per_orbit!r}")
    if int(max_iterations) != max_iterations or max_iterations < 0:
        raise ValueError(f"max_iterations must be a non-negative integer, got {max_iterations!r}")


def design_bounded(
    leader0: Float[ArrayLike, "6"],
    geometry: RelativeOrbit,
    *,
    n_orbits: float = 15,
    body: Body = EARTH,
    guess: str = "mean",
    samples_per_orbit: int = 30,
    rtol: float = 1e-8,
    max_iterations: int = 20,
    tolerance: float = 1e-7,
    progress: bool = False,
) -> DesignResult:
    """Initial conditions for a bounded formation in the full nonlinear J2 model.

    **Arguments:**

    - `leader0`: leader state (r, vx, h, raan, inc, theta) at the initial time, `(6,)`.
      The geometry's angle u is the leader's argument of latitude from this time.
    - `geometry`: a `RelativeOrbit` (e.g. `pco`, `evenly_phased_pco`, `formation`); a
      batched spec designs all its followers in one call.
    - `n_orbits`: horizon over which the along-track drift is fitted and minimized.
    - `body`: central body.
    - `guess`: analytical starting point, `"mean"` (J2-invariant mean elements,
      default), `"ss"` (Schweighart-Sedwick) or `"hcw"`.
    - `samples_per_orbit`, `rtol`: output grid and solver tolerance of the propagations
      in the loop. The defaults resolve the drift to ~1e-5 m/orbit at 1 km (measured
      against rtol = 1e-12 on the output times).
    - `max_iterations`: L-BFGS iterations at most; `tolerance`: stop when every
      follower's |along-track drift| is below this, km per orbit (1e-7 = 0.1 mm/orbit).
    - `progress`: print the drift at each iteration.

    **Returns:** a `DesignResult`; `drift_after.cross_track` is the drift that an
    inclination difference causes and no initial condition removes.
    """
    start = time.perf_counter()
    if guess not in _METHODS:
        raise ValueError(f"guess must be one of {_METHODS}, got {guess!r}")
    _check_design_args(n_orbits, samples_per_orbit, max_iterations)
    rel_guess = initial_conditions(leader0, geometry, guess, body)
    single = rel_guess.ndim == 1
    rel_guess2 = rel_guess[None] if single else rel_guess
    leader0 = jnp.asarray(leader0, dtype=rel_guess.dtype)

    a = leader_elements(leader0, body)[0]
    n = jnp.sqrt(body.mu / a**3)
    period = 2 * np.pi / float(n)
    n_samples = int(round(float(n_orbits) * samples_per_orbit)) + 1
    ts = jnp.linspace(0.0, float(n_orbits) * period, n_samples, dtype=rel_guess.dtype)

    # A unit parameter is a velocity change that moves the along-track drift by about
    # 1 mm/orbit (6 pi a dv/v per orbit from the semi-major axis), so the problem is
    # well scaled and L-BFGS can start from the plain gradient step.
    vel_scale = _DRIFT_SCALE * n / (6 * np.pi)
    kernel_args = (leader0, rel_guess2, ts, vel_scale, body)

    def evaluate(p):
        drift_now, jac = _drift_and_jacobian(p, *kernel_args, float(rtol))
        r = drift_now.along_track / _DRIFT_SCALE
        return drift_now, 0.5 * jnp.sum(r**2), r[:, None] * jac.T / _DRIFT_SCALE

    p = jnp.zeros((rel_guess2.shape[0], 3), dtype=rel_guess.dtype)
    state = _OPTIMIZER.init(p)
    drift_before, value, grad = evaluate(p)
    drift_after = drift_before
    iterations = 0
    while iterations < max_iterations and _worst(drift_after) > tolerance:
        updates, state = _lbfgs_update(grad, state, p)
        # Backtracking on the L-BFGS step, outside jit so the compiled kernel is shared
        # by every design of the same shapes.
        for _ in range(_MAX_BACKTRACK):
            drift_new, value_new, grad_new = evaluate(p + updates)
            if float(value_new) < float(value):
                break
            updates = jax.tree_util.tree_map(lambda x: 0.5 * x, updates)
        else:
            break
        p, drift_after, value, grad = p + updates, drift_new, value_new, grad_new
        iterations += 1
        if progress:
            print(
                f"  iteration {iterations}: worst along-track drift "
                f"{_worst(drift_after) * 1e3:.2e} m/orbit"
            )

    rel_best = rel_guess2.at[:, 3:].add(vel_scale * p)
    if single:
        rel_best = rel_best[0]
        drift_before = jax.tree_util.tree_map(lambda x: x[0], drift_before)
        drift_after = jax.tree_util.tree_map(lambda x: x[0], drift_after)
    err = geometry_error(drift_after.geometry, geometry)
    return DesignResult(
        rel0=rel_best,
        rel0_guess=rel_guess,
        guess=guess,
        drift_before=drift_before,
        drift_after=drift_after,
        geometry=geometry,
        geometry_error=err,
        n_orbits=float(n_orbits),
        iterations=iterations,
        seconds=time.perf_counter() - start,
    )


def bounded_pco(
    leader0: Float[ArrayLike, "6"],
    radius_km: ArrayLike,
    phase_rad: ArrayLike = 0.0,
    *,
    n_orbits: float = 15,
    body: Body = EARTH,
    **options,
) -> DesignResult:
    """Bounded projected circular orbit of radius `radius_km` and phase `phase_rad` in
    the nonlinear J2 model: `design_bounded(leader0, pco(radius_km, phase_rad), ...)`.

    Arrays of radii or phases design one follower each, together. Other keyword
    arguments go to `design_bounded`.
    """
    return design_bounded(
        leader0, pco(radius_km, phase_rad), n_orbits=n_orbits, body=body, **options
    )
