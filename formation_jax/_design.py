"""Gradient-based design of bounded formations in the full nonlinear J2 model.

The unknowns are corrections to each follower's initial relative VELOCITY; its initial
position stays that of the analytical guess, which pins the requested geometry (radius,
phase, offset). Only the along-track drift can be removed by initial conditions without
changing the geometry; it comes from a mismatch of mean along-track rates, which the
velocity (the follower's mean semi-major axis) sets, so a correction of millimetres per
second at most is needed and the geometry moves by a fraction of a millimetre. The
cross-track drift that an inclination difference causes (the geometry fixes delta_i)
cannot be removed this way and is reported, not optimized: trading it away would mean
shrinking the cross-track motion. The result reports the fitted geometry next to the
requested one, so "held" is checked, not assumed.

The objective is half the sum of squares of the followers' along-track drifts (in
mm/orbit) over the horizon, measured with the unbiased two-phase fit of `drift` (the
in-plane ellipse turns with the perigee, so a fit in harmonics of u alone is biased by
~2 pi eps^2 rho per orbit, and an optimizer drives that biased number to zero while the
truth drifts). The horizon is a whole number of the leader's in-plane (anomalistic)
periods. All followers are propagated together in one solve, and their problems are
independent, so one forward-mode tangent per velocity component, applied to every
follower at once, gives the whole gradient: three JVPs whatever N. The optimizer is
optax's L-BFGS with unit learning rate and a backtracking step check done outside jit,
so that the compiled kernel is shared by every later design of the same shapes.

The design is then checked over `check_factor` times the horizon at the propagator's
default (tight) tolerances, with the same unbiased measure, together with the analytical
guess: `drift_before`/`drift_after` are those long-horizon figures, and if the optimized
conditions do not beat the guess there, the guess is returned (`improved` is False).
"""

import time
import warnings
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._disturbance import check_disturbance
from ._drift import (
    Drift,
    _phases,
    along_track_rows,
    drift_basis,
    drift_from_projector,
    drift_phases,
    drift_projector,
    in_plane_harmonics,
    trajectory_drift,
)
from ._geometry import RelativeOrbit, pco
from ._initial_conditions import initial_conditions
from ._propagate import propagate
from ._solver import UNSET, SolverOptions, solver_options

_METHODS = ("mean", "ss", "hcw")
_DRIFT_SCALE = 1e-6  # km per orbit: the objective counts drift in mm/orbit
_MAX_BACKTRACK = 12


class GeometryError(NamedTuple):
    """How far the fitted geometry at the start of the horizon is from the requested one
    (fitted over the long check horizon, so the figures are those of the mean motion).

    - `amplitude`: largest relative error of the x, y and z first-harmonic amplitudes
      (against A, 2 A and B; zero requested amplitudes are skipped), `(*N)`.
    - `cross_phase`: error of the cross-track phase, rad, `(*N)`.
    - `in_plane_phase`: error of the in-plane phase, rad, `(*N)`.
    - `shear_per_orbit`: rad per orbit by which the in-plane phase falls behind the
      cross-track one under J2 (the in-plane motion runs at the anomalistic rate, the
      cross-track one at the draconitic rate), for any initial conditions: about
      0.36 deg per orbit at 45 deg in LEO, so a PCO's in-plane and cross-track phases
      part by that much per orbit.
    """

    amplitude: Array
    cross_phase: Array
    in_plane_phase: Array
    shear_per_orbit: Array


class DesignResult(NamedTuple):
    """A bounded-formation design.

    - `rel0`: designed LVLH initial states, `(6,)` or `(N, 6)`, km and km/s.
    - `rel0_guess`: the analytical starting point (`guess` method).
    - `guess`: name of the starting method, `"mean"`, `"ss"` or `"hcw"`.
    - `drift_before`, `drift_after`: `Drift` of the guess and of `rel0` over
      `check_orbits` orbits at the propagator's default tolerances, unbiased measure
      (km per anomalistic orbit).
    - `geometry`: the requested `RelativeOrbit`.
    - `geometry_error`: `GeometryError` of `rel0`.
    - `n_orbits`: design horizon, in-plane orbits of the leader.
    - `check_orbits`: horizon of the check that `drift_before`/`drift_after` report.
    - `iterations`: optimizer iterations taken.
    - `improved`: whether the optimized conditions beat the guess over the check
      horizon for every follower; where not, `rel0` is the guess for that follower.
    - `seconds`: wall time of the design, including compilation and the check.
    """

    rel0: Array
    rel0_guess: Array
    guess: str
    drift_before: Drift
    drift_after: Drift
    geometry: RelativeOrbit
    geometry_error: GeometryError
    n_orbits: float
    check_orbits: float
    iterations: int
    improved: bool
    seconds: float


def _wrap(x):
    return jnp.arctan2(jnp.sin(x), jnp.cos(x))


def geometry_error(fitted, geometry: RelativeOrbit, shear: ArrayLike = 0.0) -> GeometryError:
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
    return GeometryError(amp, cross, in_plane, jnp.asarray(shear))


@eqx.filter_jit
def _drift_and_jacobian(
    p, leader0, rel_guess, ts, vel_scale, projectors, bases, body, disturbance, options
):
    """`Drift` of the followers for velocity corrections `p` (N, 3), and the
    derivatives (3, N) of their along-track drifts with respect to each follower's own
    corrections.

    Forward mode: the followers' drifts are independent, so one tangent per velocity
    component, applied to all followers at once, gives every follower's gradient; three
    JVPs cost about as much as one reverse pass and compile in half the time. The fit's
    projectors depend only on the leader and the times, not on `p`."""

    def relative(q):
        rel0 = rel_guess.at[:, 3:].add(vel_scale * q)
        traj = propagate(leader0, rel0, ts, body=body, options=options, disturbance=disturbance)
        return traj.relative

    tangents = jnp.broadcast_to(jnp.eye(3)[:, None, :], (3,) + p.shape).astype(p.dtype)
    jvp = jax.vmap(lambda t: jax.jvp(relative, (p,), (t,)), out_axes=(None, 0))
    rel, d_rel = jvp(tangents)
    # The fit is linear in the samples, so the drift's derivative is the fit of theirs.
    jac = jnp.einsum("t,ktn->kn", along_track_rows(projectors), d_rel[..., 1])
    return drift_from_projector(projectors, bases, rel), jac


_OPTIMIZER = optax.lbfgs(learning_rate=1.0, scale_init_precond=False, linesearch=None)
_lbfgs_update = jax.jit(_OPTIMIZER.update)


def _worst(d: Drift) -> float:
    return float(jnp.max(jnp.abs(d.along_track)))


def _check_design_args(n_orbits, samples_per_orbit, max_iterations, check_factor):
    n_orbits_arr = np.asarray(n_orbits, dtype=float)
    if n_orbits_arr.ndim != 0 or not np.isfinite(n_orbits_arr) or n_orbits_arr < 2:
        raise ValueError(
            f"n_orbits must be a finite number >= 2 (the drift fit needs it), got {n_orbits!r}"
        )
    if int(samples_per_orbit) != samples_per_orbit or samples_per_orbit < 10:
        raise ValueError(f"samples_per_orbit must be an integer >= 10, got {samples_per_orbit!r}")
    if int(max_iterations) != max_iterations or max_iterations < 0:
        raise ValueError(f"max_iterations must be a non-negative integer, got {max_iterations!r}")
    factor = np.asarray(check_factor, dtype=float)
    if factor.ndim != 0 or not np.isfinite(factor) or factor < 1:
        raise ValueError(f"check_factor must be a finite number >= 1, got {check_factor!r}")


def _anomalistic_period(leader0, body):
    ts = jnp.asarray([0.0, 1.0], dtype=leader0.dtype)
    tau, e_mean = _phases(ts, leader0, body)[2:5:2]
    return 1.0 / float(tau[1]), float(e_mean)


@eqx.filter_jit
def _split(d_check, n_f):
    """Guess (first n_f) and design (rest) parts of the check's `Drift`, and the design
    kept only where it beats the guess."""
    before = jax.tree_util.tree_map(lambda x: x[:n_f] if jnp.ndim(x) else x, d_check)
    after = jax.tree_util.tree_map(lambda x: x[n_f:] if jnp.ndim(x) else x, d_check)
    better = jnp.abs(after.along_track) <= jnp.abs(before.along_track)

    def pick(b, a):
        if not jnp.ndim(a):
            return a
        return jnp.where(jnp.reshape(better, better.shape + (1,) * (jnp.ndim(a) - 1)), a, b)

    return before, jax.tree_util.tree_map(pick, before, after), better


def _stacked_twice(disturbance):
    """The same disturbance for the check's followers, the guesses then the designs."""
    if disturbance is None or not disturbance.per_follower or disturbance.followers is None:
        return disturbance
    followers = jax.tree_util.tree_map_with_path(
        lambda path, x: jnp.concatenate([x, x]) if disturbance._batched(path, x) else x,
        disturbance.followers,
    )
    return eqx.tree_at(lambda d: d.followers, disturbance, followers)


def _grid(n_orbits, per_orbit, period, dtype):
    n = int(round(n_orbits * per_orbit))
    return jnp.linspace(0.0, n * period / per_orbit, n + 1, dtype=dtype)


_LOOP_OPTIONS = SolverOptions(rtol=1e-9)


def design_bounded(
    leader0: Float[ArrayLike, "6"],
    geometry: RelativeOrbit,
    *,
    n_orbits: float = 15,
    body: Body = EARTH,
    guess: str = "mean",
    samples_per_orbit: int = 30,
    options: SolverOptions | None = None,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    dt0: float | None = UNSET,
    max_iterations: int = 20,
    tolerance: float = 1e-8,
    check_factor: float = 10,
    disturbance=None,
    progress: bool = False,
) -> DesignResult:
    """Initial conditions for a bounded formation in the full nonlinear J2 model.

    **Arguments:**

    - `leader0`: leader state (r, vx, h, raan, inc, theta) at the initial time, `(6,)`.
      The geometry's angle u is the leader's argument of latitude from this time.
    - `geometry`: a `RelativeOrbit` (e.g. `pco`, `evenly_phased_pco`, `formation`); a
      batched spec designs all its followers in one call. A geometry that cannot be
      produced (larger than 5 % of the orbit, or reaching the surface) raises
      `ValueError` before any solve.
    - `n_orbits`: horizon over which the along-track drift is measured and minimized,
      in-plane (anomalistic) orbits of the leader.
    - `body`: central body.
    - `guess`: analytical starting point, `"mean"` (J2-invariant mean elements,
      default), `"ss"` (Schweighart-Sedwick) or `"hcw"`.
    - `samples_per_orbit`: output grid of the propagations in the loop (more samples are
      taken where the leader's eccentricity needs more in-plane harmonics).
    - `options`, `rtol`, `atol`, `solver`, `max_steps`, `dt0`: the solver options of
      the propagations in the loop, a `SolverOptions`; default
      `SolverOptions(rtol=1e-9)`. Each of these keywords that is given replaces that
      field of `options`. The loop always runs in forward mode and interpolates between
      steps (`adjoint="forward"`, `step_to_outputs=False`), whatever `options` says.
    - `max_iterations`: L-BFGS iterations at most; `tolerance`: stop when every
      follower's |along-track drift| is below this, km per orbit (1e-8 = 0.01 mm/orbit).
    - `check_factor`: the design and the guess are then propagated over this many times
      the horizon at the default tolerances and measured again (`drift_before`,
      `drift_after`); the better of the two is returned for each follower.
    - `disturbance`: `None` (J2 only), a disturbance model or a `FormationDisturbance`
      (see `propagate`), acting in the loop and in the check: the design then removes
      the along-track drift under those forces too, as far as initial velocities can
      (a secular decay such as differential drag cannot be cancelled this way). The
      drift is then still measured with the J2 secular phases, which is not verified
      against a disturbed truth: with J3-J6 at 700 km, 45 deg, e = 0.001 the design's
      report was ~1e-5 m/orbit while an ECI J2-J6 truth gave 0.017 m/orbit over 30
      orbits (0.056 for the J2-only design).
    - `progress`: print the drift at each iteration.

    **Returns:** a `DesignResult`; `drift_after.cross_track` is the drift that an
    inclination difference causes and no initial condition removes.
    """
    start = time.perf_counter()
    if options is None:
        # The loop's own default, looser than propagate's; the check below runs at
        # propagate's defaults.
        options = _LOOP_OPTIONS
    options = solver_options(options, rtol=rtol, atol=atol, solver=solver,
                             max_steps=max_steps, dt0=dt0)
    options = options.fixed_tolerances().replace(
        adjoint="forward", step_to_outputs=False, progress_meter=None
    )
    if guess not in _METHODS:
        raise ValueError(f"guess must be one of {_METHODS}, got {guess!r}")
    _check_design_args(n_orbits, samples_per_orbit, max_iterations, check_factor)
    rel_guess = initial_conditions(leader0, geometry, guess, body)
    single = rel_guess.ndim == 1
    rel_guess2 = rel_guess[None] if single else rel_guess
    leader0 = jnp.asarray(leader0, dtype=rel_guess.dtype)

    period, e_mean = _anomalistic_period(leader0, body)
    harmonics = in_plane_harmonics(e_mean)
    per_orbit = max(int(samples_per_orbit), 4 * harmonics + 8)
    ts = _grid(float(n_orbits), per_orbit, period, rel_guess.dtype)
    phases = drift_phases(ts, leader0, body, harmonics)
    projectors, bases = drift_projector(phases), drift_basis(phases)

    # A unit parameter is a velocity change that moves the along-track drift by about
    # 1 mm/orbit (6 pi a dv/v per orbit from the semi-major axis), so the problem is
    # well scaled and L-BFGS can start from the plain gradient step.
    n = 2 * np.pi / period
    # An array, not a Python float: filter_jit would make a float static and recompile
    # the kernel for every leader.
    vel_scale = jnp.asarray(_DRIFT_SCALE * n / (6 * np.pi), dtype=rel_guess.dtype)
    n_f = rel_guess2.shape[0]
    disturbance = check_disturbance(disturbance, n_f, (0.0, float(ts[-1])))
    kernel_args = (leader0, rel_guess2, ts, vel_scale, projectors, bases, body, disturbance)

    def evaluate(p):
        drift_now, jac = _drift_and_jacobian(p, *kernel_args, options)
        r = drift_now.along_track / _DRIFT_SCALE
        return drift_now, 0.5 * jnp.sum(r**2), r[:, None] * jac.T / _DRIFT_SCALE

    p = jnp.zeros((rel_guess2.shape[0], 3), dtype=rel_guess.dtype)
    state = _OPTIMIZER.init(p)
    drift_loop, value, grad = evaluate(p)
    iterations = 0
    while iterations < max_iterations and _worst(drift_loop) > tolerance:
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
        p, drift_loop, value, grad = p + updates, drift_new, value_new, grad_new
        iterations += 1
        if progress:
            print(
                f"  iteration {iterations}: worst along-track drift "
                f"{_worst(drift_loop) * 1e3:.2e} m/orbit"
            )
    rel_opt = rel_guess2.at[:, 3:].add(vel_scale * p)

    # The check: guess and design together, over a long horizon, default tolerances.
    check_orbits = float(check_factor) * float(n_orbits)
    ts_check = _grid(check_orbits, per_orbit, period, rel_guess.dtype)
    traj = propagate(
        leader0, jnp.concatenate([rel_guess2, rel_opt]), ts_check, body=body,
        disturbance=_stacked_twice(disturbance),
    )
    d_check = trajectory_drift(traj, body, harmonics=harmonics)
    before, after, better = _split(d_check, n_f)
    improved = bool(jnp.all(better))
    if not improved:
        worse = [int(k) for k in np.flatnonzero(~np.asarray(better))]
        warnings.warn(
            f"design_bounded: the optimized conditions do not beat the {guess!r} guess over "
            f"the {check_orbits:g}-orbit check for follower(s) {worse}; returning the guess "
            "for them (DesignResult.improved is False)",
            stacklevel=2,
        )
    rel_best = jnp.where(better[:, None], rel_opt, rel_guess2)
    if single:
        rel_best = rel_best[0]
        before = jax.tree_util.tree_map(lambda x: x[0] if jnp.ndim(x) else x, before)
        after = jax.tree_util.tree_map(lambda x: x[0] if jnp.ndim(x) else x, after)
    err = geometry_error(after.geometry, geometry, after.shear_per_orbit)
    return DesignResult(
        rel0=rel_best,
        rel0_guess=rel_guess,
        guess=guess,
        drift_before=before,
        drift_after=after,
        geometry=geometry,
        geometry_error=err,
        n_orbits=float(n_orbits),
        check_orbits=check_orbits,
        iterations=iterations,
        improved=improved,
        seconds=time.perf_counter() - start,
    )


def bounded_pco(
    leader0: Float[ArrayLike, "6"],
    radius_km: ArrayLike,
    phase_rad: ArrayLike = 0.0,
    *,
    n_orbits: float = 15,
    body: Body = EARTH,
    **design_kwargs,
) -> DesignResult:
    """Bounded projected circular orbit of radius `radius_km` and phase `phase_rad` in
    the nonlinear J2 model: `design_bounded(leader0, pco(radius_km, phase_rad), ...)`.

    Arrays of radii or phases design one follower each, together. Other keyword
    arguments go to `design_bounded`.
    """
    return design_bounded(
        leader0, pco(radius_km, phase_rad), n_orbits=n_orbits, body=body, **design_kwargs
    )
