"""Propagation of a leader and its followers with diffrax."""

import contextlib
import functools
import sys
import warnings
from typing import Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._accuracy import RTOL_MIN, check_accuracy, choose_tolerances, resolve_tolerances
from ._body import EARTH, Body, check_body
from ._disturbance import check_disturbance
from ._dynamics import FormationState, disturbed_formation_field, formation_field
from ._elements import leader_mean_motion
from ._frames import check_leader
from ._relative import eci_from_relative
from ._validate import (
    array_namespace,
    check_atol,
    check_dt0,
    check_last_axis,
    check_max_steps,
    check_rtol,
    floor_tolerances,
    host_values,
    is_low_precision,
    require,
    require_finite,
    warn_if_low_precision,
)

# The default is an accuracy target (_accuracy.DEFAULT_ACCURACY, 1 mm). These are the
# tolerances used where one is not calibrated (model="linear", no followers, or an
# rtol/atol given alone): relative positions within 1 mm of an ECI truth over 20 orbits,
# separations to 50 km, LEO and e = 0.74 (tests/test_accuracy.py).
DEFAULT_RTOL = 1e-11
DEFAULT_ATOL = 1e-12  # km: a 1 nm floor on each follower's position error per step
DEFAULT_MAX_STEPS = 1_000_000


class Trajectory(eqx.Module):
    """A propagated formation.

    **Fields:**

    - `ts`: output times, s, `(T,)`.
    - `leader`: leader states (r, vx, h, raan, inc, theta), `(T, 6)`.
    - `relative`: LVLH relative states, `(T, N, 6)`, or `(T, 6)` for a single follower
      given as `(6,)`.
    - `num_steps`: accepted solver steps (scalar int).
    - `result`: a `diffrax.RESULTS` value; `diffrax.RESULTS.successful` unless the
      solve failed and `throw=False` was passed.
    - `surface_time`: per follower, `(*N)`, the time (s) at which it first went below the
      body's surface, `inf` if it never did (see `below_surface`).
    - `leader_surface_time`: the same for the leader (scalar).
    - `rtol`, `atol`: the tolerances the solve used (scalar arrays; atol in km): those
      chosen for `accuracy`, or those given. Pass them back to `propagate(rtol=, atol=)`
      to repeat the solve without calibrating.

    Surface crossings are found at the output times, the time interpolated linearly
    in altitude between the last output above the surface and the first below it, and
    (nonlinear model) at the end of every accepted solver step, where the time is that
    step's end: a pass below the surface between two outputs is caught as long as a
    step ends during it; one shorter than a solver step may still be missed.
    """

    ts: Float[Array, " T"]
    leader: Float[Array, "T 6"]
    relative: Float[Array, "T *N 6"]  # noqa: F821
    num_steps: Int[Array, ""]
    result: diffrax.RESULTS
    surface_time: Float[Array, "*N"] | None = None  # noqa: F821
    leader_surface_time: Float[Array, ""] | None = None
    rtol: Float[Array, ""] | None = None
    atol: Float[Array, ""] | None = None

    @property
    def succeeded(self):
        """Boolean array: True where the solve reached the final time."""
        return self.result == diffrax.RESULTS.successful

    @property
    def below_surface(self):
        """Boolean `(*N)`: True for each follower that went below the body's surface at
        an output time, or whose leader did."""
        return jnp.isfinite(self.surface_time) | jnp.isfinite(self.leader_surface_time)

    def separation(self) -> Float[Array, "T *N"]:  # noqa: F821
        """Distance of each follower from the leader, km."""
        return jnp.linalg.norm(self.relative[..., :3], axis=-1)

    def follower_eci(self, body: Body = EARTH, disturbance=None):
        """ECI position (km) and velocity (km/s) of each follower, `(T, *N, 3)` each.
        Pass the `disturbance` given to `propagate`: the frame rate depends on it."""
        if self.relative.ndim == 2:
            return eci_from_relative(self.leader, self.relative, body, t=self.ts,
                                     disturbance=disturbance)
        return eci_from_relative(self.leader[:, None, :], self.relative, body,
                                 t=self.ts[:, None], disturbance=disturbance)


class _FormationNorm(eqx.Module):
    """Error norm for the step-size controller, in each satellite's own units.

    The leader's error is measured relative to its orbit (r, v, h, and radians); each
    follower's relative to its own separation, positions in km and velocities in km
    times the mean motion. The step is sized for the worst satellite, so a close
    follower is never controlled by the leader's tolerance. `at_state` rebuilds the
    scales from the current states of a step (see _FOLLOWER_GROWTH).
    """

    leader_scale: Array
    position_scale: Array  # (N,), km
    rtol: float
    atol: float
    mean_motion: Array
    initial_separation: Array

    def at_state(self, y0: FormationState, y1: FormationState) -> "_FormationNorm":
        # One square root per follower: the larger squared separation of the step's ends.
        # Scales only choose step sizes, so no derivative flows through them.
        y0, y1 = jax.lax.stop_gradient((y0, y1))
        sep2 = jnp.maximum(jnp.sum(y0.relative[:3] ** 2, axis=0),
                           jnp.sum(y1.relative[:3] ** 2, axis=0))
        sep = jnp.maximum(self.initial_separation, jnp.sqrt(sep2) / _FOLLOWER_GROWTH)
        return eqx.tree_at(
            lambda s: s.position_scale, self, _position_scale(sep, self.rtol, self.atol)
        )

    def __call__(self, err: FormationState):
        leader = jnp.sqrt(jnp.mean((err.leader / self.leader_scale) ** 2))
        # Followers are (6, N) inside the solve.
        inv = 1 / self.position_scale
        inv_v = inv / self.mean_motion
        pos2 = jnp.sum(err.relative[:3] ** 2, axis=0) * inv**2
        vel2 = jnp.sum(err.relative[3:] ** 2, axis=0) * inv_v**2
        followers = jnp.sqrt((pos2 + vel2) / 6)
        return jnp.maximum(leader, jnp.max(followers, initial=0.0))


def leader_error_scale(leader0, rtol):
    """Per-component error scale of the leader state: rtol times (r, speed, h, 1 rad)."""
    r, h = leader0[0], leader0[2]
    one = jnp.ones_like(r)
    return rtol * jnp.stack([r, h / r, h, one, one, one])


class _CurrentStateScales(diffrax.AbstractAdaptiveStepSizeController):
    """PID control whose error scales are rebuilt from the states of each step, through
    `norm.at_state(y0, y1)` where the norm has it (else the norm is used as built).

    With the followers' scales fixed at t0, an orbit at e = 0.999 started at perigee
    measures a follower's apogee errors against its perigee separation, ~2000x smaller:
    the solve ground through 1e6 steps (from apogee, likewise through perigee). The
    leader's scale stays fixed at t0: measured, it is not what costs the steps (with the
    followers loosened, e = 0.999 takes 510 steps from perigee and 399 from apogee), and
    rebuilding it per step made the finite-difference sensitivity checks noisier. The
    initial step selection uses the scales of the initial state.
    """

    controller: diffrax.PIDController
    rtol: float = 0.0
    atol: float = 1.0
    # With a body radius (formation solves only), the state also records the end of
    # the first accepted step at which each follower, and the leader, is at or below
    # the surface: a crossing between two output times is then caught too.
    body_radius: Array | float | None = None

    @property
    def norm(self):
        return self.controller.norm

    def wrap(self, direction):
        return eqx.tree_at(lambda s: s.controller, self, self.controller.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t1, state = self.controller.init(terms, t0, t1, y0, dt0, args, func, error_order)
        if self.body_radius is None:
            return t1, state
        never = jnp.full(y0.relative.shape[-1:], jnp.inf, dtype=jnp.result_type(t0))
        return t1, (state, never, never[0] if never.size else jnp.asarray(jnp.inf))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order,
                        controller_state):
        norm = self.controller.norm
        if hasattr(norm, "at_state"):
            norm = norm.at_state(y0, y1_candidate)
        controller = eqx.tree_at(lambda c: c.norm, self.controller, norm)
        if self.body_radius is None:
            return controller.adapt_step_size(t0, t1, y0, y1_candidate, args, y_error,
                                              error_order, controller_state)
        inner, t_f, t_l = controller_state
        keep, next_t0, next_t1, jump, inner, result = controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, inner
        )
        r_l, rel = y1_candidate.leader[0], y1_candidate.relative  # relative is (6, N)
        r_f = jnp.sqrt((r_l + rel[0]) ** 2 + rel[1] ** 2 + rel[2] ** 2)
        t_f = jnp.where(keep & (r_f <= self.body_radius) & jnp.isinf(t_f), t1, t_f)
        t_l = jnp.where(keep & (r_l <= self.body_radius) & jnp.isinf(t_l), t1, t_l)
        return keep, next_t0, next_t1, jump, (inner, t_f, t_l), result


def step_controller(norm, ts, step_to_outputs, jump_ts=None, body_radius=None):
    """PID control on `norm` of the raw error (atol=1, rtol=0 hand it over unscaled; the
    norm applies each satellite's own scales, rebuilt per step where it can),
    optionally ending steps on `ts` and on the discontinuities `jump_ts`; with
    `body_radius`, surface crossings at step ends are recorded in the controller's
    state."""
    controller = _CurrentStateScales(
        diffrax.PIDController(rtol=0.0, atol=1.0, norm=norm), body_radius=body_radius
    )
    if step_to_outputs or jump_ts is not None:
        # Dense-output interpolation is not error-controlled: near perigee at e = 0.74 it
        # alone costs millimetres. Ending steps on the output times avoids it.
        controller = diffrax.ClipStepSizeController(
            controller, step_ts=ts if step_to_outputs else None, jump_ts=jump_ts
        )
    return controller


# A follower's error is controlled relative to its initial separation until that has
# grown 50-fold, then relative to a fiftieth of its current one. Near-circular and
# moderately eccentric formations (bounded ones at e = 0.74 swing ~7-fold; a follower
# drifting ~30 km per LEO orbit from 1 km) keep the fixed scale, and with it their
# accuracy, step counts and smooth dependence on the inputs (finite differences through
# the solve). At e = 0.999 the separation grows ~2000-fold from perigee to apogee: a
# fixed scale needed 8e5 steps per orbit, this 1.6e4 (a tenth instead of a fiftieth:
# 4e3, but the FD checks of tests/test_sensitivity.py then see the looser drifting
# follower's step pattern change, at 1e-5 of the derivative).
_FOLLOWER_GROWTH = 50.0


def _position_scale(sep, rtol, atol):
    # Velocities are scaled by the mean motion times this (see _FormationNorm): a
    # velocity error dv shifts the follower's semi-major axis and so grows into
    # along-track drift ~ dv / n per orbit.
    return rtol * sep + atol


def _adjoint(adjoint):
    if adjoint == "reverse":
        return diffrax.RecursiveCheckpointAdjoint()
    if adjoint == "forward":
        return diffrax.ForwardMode()
    if isinstance(adjoint, diffrax.AbstractAdjoint):
        return adjoint
    raise ValueError(
        f"adjoint must be 'reverse', 'forward' or a diffrax.AbstractAdjoint, got {adjoint!r}"
    )


@eqx.filter_jit
def _solve_nonlinear(leader0, rel0, ts, body, rtol, atol, solver, max_steps, adjoint, throw,
                     progress_meter, dt0, step_to_outputs, disturbance=None,
                     host_checked=False):
    del host_checked  # static: keeps the callback-free trace apart in jit's cache
    sep0 = jnp.linalg.norm(rel0[:, :3], axis=-1)
    norm = _FormationNorm(
        leader_error_scale(leader0, rtol), _position_scale(sep0, rtol, atol), rtol, atol,
        leader_mean_motion(leader0, body), sep0,
    )
    field, args, jumps = functools.partial(formation_field, follower_axis=1), body, None
    if disturbance is not None:
        field = functools.partial(disturbed_formation_field, follower_axis=1)
        args = (body, disturbance)
        jumps = disturbance.jump_times()
        # Steps end on the jumps of piecewise-constant thrust.
        jumps = None if jumps is None else jumps.astype(ts.dtype)
    controller = step_controller(norm, ts, step_to_outputs, jumps, body.radius)
    # Followers are stored (6, N) inside the solve: each state component is then
    # contiguous, which XLA vectorizes better (~1.4x faster at N = 10,000).
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=dt0,
        y0=FormationState(leader0, rel0.T),
        args=args,
        saveat=diffrax.SaveAt(ts=ts, controller_state=True),
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
        progress_meter=progress_meter,
    )
    relative = jnp.swapaxes(sol.ys.relative, -1, -2)
    t_f, t_l = surface_times(sol.ts, sol.ys.leader, relative, body.radius)
    state = sol.controller_state
    _, t_f_step, t_l_step = getattr(state, "inner_state", state)
    surface = jnp.minimum(t_f, t_f_step), jnp.minimum(t_l, t_l_step)
    return sol.ts, sol.ys.leader, relative, sol.stats["num_accepted_steps"], sol.result, surface


def _first_below(ts, radius_t, body_radius):
    """First time at which radius_t (T, ...) drops to the body's radius, interpolated
    linearly in altitude from the previous output; inf where it never does."""
    alt = radius_t - body_radius
    below = alt <= 0
    k = jnp.argmax(below, axis=0)
    hit = jnp.any(below, axis=0)
    prev = jnp.maximum(k - 1, 0)
    a0 = jnp.take_along_axis(alt, prev[None], axis=0)[0]
    a1 = jnp.take_along_axis(alt, k[None], axis=0)[0]
    t0, t1 = ts[prev], ts[k]
    frac = jnp.where(a0 > a1, a0 / jnp.where(a0 > a1, a0 - a1, 1.0), 0.0)
    t = jnp.where(k > 0, t0 + jnp.clip(frac, 0.0, 1.0) * (t1 - t0), t1)
    return jnp.where(hit, t, jnp.inf)


def surface_times(ts, leader, relative, body_radius):
    """(per-follower, leader) first times below the surface; `relative` is (T, N, 6)."""
    r_l = leader[:, 0]
    r_f = jnp.sqrt(
        (r_l[:, None] + relative[..., 0]) ** 2 + relative[..., 1] ** 2 + relative[..., 2] ** 2
    )
    return _first_below(ts, r_f, body_radius), _first_below(ts, r_l, body_radius)


_surface_times = jax.jit(surface_times)


def _raise_if_below_surface(traj: "Trajectory", body: Body):
    t_f, t_l = traj.surface_time, traj.leader_surface_time
    if isinstance(t_f, jax.core.Tracer) or isinstance(t_l, jax.core.Tracer):
        hit = jnp.any(jnp.isfinite(t_f)) | jnp.isfinite(t_l)
        return eqx.tree_at(
            lambda t: t.relative,
            traj,
            eqx.error_if(
                traj.relative,
                hit,
                "propagate: a follower or the leader went below the body's surface during "
                "the run (pass throw=False to get the trajectory, with "
                "Trajectory.surface_time)",
            ),
        )
    t_f, t_l = np.atleast_1d(np.asarray(t_f)), float(np.asarray(t_l))
    radius = "" if isinstance(body.radius, jax.core.Tracer) else f" {float(body.radius):.6g} km"
    if np.isfinite(t_l):
        raise eqx.EquinoxRuntimeError(
            f"propagate: the leader went below the body's surface{radius} at "
            f"t = {t_l:.6g} s (from the output times and solver steps). Pass throw=False "
            "to get the trajectory, with Trajectory.surface_time and leader_surface_time."
        )
    hit = np.flatnonzero(np.isfinite(t_f))
    if hit.size:
        which = ", ".join(f"follower {int(j)} at t = {t_f[j]:.6g} s" for j in hit[:5])
        more = f" (and {hit.size - 5} more)" if hit.size > 5 else ""
        raise eqx.EquinoxRuntimeError(
            f"propagate: {which}{more} went below the body's surface{radius}; "
            "times from the output times and solver steps. Pass throw=False to get the "
            "trajectory, with Trajectory.surface_time."
        )
    return traj


def check_times(ts):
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


def check_relative(rel0, leader0, body, name="rel0"):
    rel0 = jnp.asarray(rel0)
    check_last_axis(rel0, 6, name, max_ndim=2)
    xp = array_namespace(rel0, leader0, body.radius)
    vals = require_finite(host_values(rel0) if xp is np else rel0, name)
    r = host_values(leader0[0]) if xp is np else leader0[0]
    r_f = xp.sqrt((r + vals[..., 0]) ** 2 + vals[..., 1] ** 2 + vals[..., 2] ** 2)
    vals = require(
        vals, r_f <= body.radius, f"{name}: follower is inside the body, radius r_j (km)", shown=r_f
    )
    # A follower at rest in ECI (or moving radially) falls through the centre, where the
    # field is singular: the solve would grind to max_steps. Its ECI state in LVLH axes:
    # r_f = (r + x, y, z), v_f = (vx, h / r, 0) + rho' + w x rho.
    xp = array_namespace(vals, leader0, body.mu, body.radius, body.j2)
    lead = host_values(leader0) if xp is np else leader0
    r, vx, h, inc, theta = lead[0], lead[1], lead[2], lead[4], lead[5]
    w_z = h / r**2
    w_x = -body.k_j2 * xp.sin(2 * inc) * xp.sin(theta) / (h * r**3)
    x, y, z, dx, dy, dz = (vals[..., k] for k in range(6))
    pos = xp.stack([r + x, y, z], axis=-1)
    vel = xp.stack([vx + dx - w_z * y, h / r + dy + w_z * x - w_x * z, dz + w_x * y], axis=-1)
    h_f = xp.linalg.norm(xp.cross(pos, vel), axis=-1)
    # Relative to |r_j| times the leader's speed too, so that an ECI velocity that is
    # zero up to rounding (a few 1e-16 km/s) still counts as zero.
    speed = xp.linalg.norm(vel, axis=-1) + xp.hypot(vx, h / r)
    bound = 1e-9 * xp.linalg.norm(pos, axis=-1) * speed
    vals = require(
        vals,
        h_f <= bound,
        f"{name}: the follower's ECI orbit is rectilinear (ECI velocity zero or along its "
        "position, so it falls through the centre); its angular momentum |r_j x v_j| must "
        "be > 0 km^2/s",
        shown=h_f,
    )
    return rel0 if xp is np else vals


def propagate(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    *,
    model: Literal["nonlinear", "linear"] = "nonlinear",
    body: Body = EARTH,
    accuracy: float | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    solver: diffrax.AbstractSolver | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    adjoint="reverse",
    throw: bool = True,
    progress_meter: diffrax.AbstractProgressMeter | None = None,
    dt0: float | None = None,
    step_to_outputs: bool = True,
    disturbance=None,
) -> Trajectory:
    """Propagate a J2 leader and its followers.

    **Arguments:**

    - `leader0`: leader state (r, vx, h, raan, inc, theta) at `ts[0]`, `(6,)`; km, km/s,
      km^2/s, rad.
    - `rel0`: LVLH relative states (x, y, z, x', y', z') of the followers, km and km/s,
      `(N, 6)`, or `(6,)` for one follower.
    - `ts`: output times, s, strictly increasing, `(T,)`; the solve runs from `ts[0]` to
      `ts[-1]`.
    - `model`: `"nonlinear"`, the exact J2 relative dynamics of Xu & Wang (2008), or
      `"linear"`, their linearization at rho = 0 (`system_matrix`): one
      state-transition matrix is integrated along the leader and applied to every
      follower, so the cost hardly depends on N. For `"linear"`, `rtol` bounds each
      follower's per-step error relative to its own separation (see `linear_stm`) and
      `atol` is unused, since a linear model has no separation scale.
    - `body`: central body constants; differentiable.
    - `accuracy`: target for the worst follower's relative-position error over the run,
      km, > 0; default 1e-6 (1 mm) when neither `rtol` nor `atol` is given. The
      tolerances are then chosen per call: a few followers (the two widest, and the two
      whose separation should grow most) are solved with the leader at three
      tolerances a decade apart, the error is fitted as C * rtol^p, and rtol is set for
      a predicted error of accuracy / 3 (rounded down to 8 values per decade,
      1e-13 <= rtol <= 1e-5; atol = 0.1 km * rtol). Measured against an ECI truth over
      20 orbits with separations to 50 km (LEO and e = 0.74), the worst error was 0.2
      to 0.4 times the target for targets from 1e-7 to 1e-3 km. Targets below what
      float64 resolves (~0.02 mm at e = 0.74 over 20 orbits) warn. The calibration
      costs about three solves of five satellites: at N = 1 it is ~4x the main solve,
      at thousands of followers a few percent. The chosen values are returned in
      `Trajectory.rtol` and `.atol`; pass them back to skip the calibration. Not
      differentiated: gradients see fixed tolerances. Nonlinear model only; an
      error together with `rtol` or `atol`.
    - `rtol`: set the tolerances directly instead of `accuracy` (for experts; the
      default `atol` is then 1e-12 km, and `rtol` 1e-11 if only `atol` is given):
      relative accuracy of each step, 0 < rtol < 1: for the leader relative to
      its orbit (r, v, h, 1 rad), for each follower relative to its initial separation
      or a fiftieth of its current one, whichever is larger. Following the current
      separation keeps highly eccentric orbits affordable from any starting point.
      `model="linear"` uses rtol 1e-11 by default (its cost hardly depends on N).
    - `atol`: floor on each follower's per-step position error, km, >= 0 (velocities
      use the same times the mean motion); 0 only if no follower starts at the leader.
    - `solver`: a diffrax solver; default `diffrax.Dopri8()`.
    - `max_steps`: a positive integer; the solve fails (see `throw`) if it needs more
      steps.
    - `adjoint`: `"reverse"` (default; `jax.grad`, `jax.vjp`, checkpointed),
      `"forward"` (`jax.jvp`, `jax.jacfwd`), or any `diffrax.AbstractAdjoint`.
      `jax.jacfwd` at the default raises a `TypeError` saying to pass
      `adjoint="forward"`.
    - `throw`: raise if the solve fails or a satellite goes below the body's surface at
      an output time (`equinox.EquinoxRuntimeError`, naming the follower and the time).
      With `throw=False` the trajectory is returned: `result` says whether the solve
      failed (its states after a failure are not valid), `surface_time` and
      `below_surface` whether and when each follower went below the surface.
    - `progress_meter`: e.g. `diffrax.TqdmProgressMeter()` for long runs.
    - `dt0`: initial step, s; chosen automatically by default.
    - `step_to_outputs`: end solver steps exactly on the output times (default), so every
      output carries the controlled accuracy. `False` interpolates between steps
      instead, which is cheaper for output grids much denser than the steps but adds an
      uncontrolled interpolation error (up to a few mm at 50 km near a low perigee).
    - `disturbance`: extra accelerations (drag, zonal J3..J6, thrust; physics.md,
      "General perturbations"): a model such as `Drag(...)`, acting on the leader and
      every follower alike, or a `FormationDisturbance` with the leader's and the
      followers' models (per-follower parameters batched). Differentiable in the
      models' array leaves. None (default) is the J2 model. Nonlinear model only.
      Convert ECI states with the same `disturbance` (`relative_from_eci(...,
      disturbance=)`), since the LVLH frame's rate depends on it.

    **Returns:** a `Trajectory`.

    **Errors.** Every argument is checked before anything is compiled: a bad option or
    a bad concrete value raises `ValueError` naming the argument, the value and the
    valid range (for arrays, also the index). Values traced by a user's `jit`, `vmap`
    or `grad` cannot be quoted; they are checked with `equinox.error_if`, which raises
    `equinox.EquinoxRuntimeError` with the same description when the computation runs
    (under `jax.jit`, JAX may wrap it in its own runtime error carrying that text).

    **float32** inputs warn (`LowPrecisionWarning`, with the error to expect: ~2 % of
    the separation per orbit) and the tolerances are raised to at least rtol = 1e-5 and
    atol = 1e-8 km, the most float32 can resolve, so the solver does not grind (with
    `accuracy`, these floors are used without calibrating).

    The solve is jit-compiled here; repeated calls with the same shapes, dtypes and
    static options do not recompile. It is differentiable in `leader0`, `rel0` and
    `body` and may be vmapped over scenarios.
    """
    if model not in ("nonlinear", "linear"):
        raise ValueError(f"model must be 'nonlinear' or 'linear', got {model!r}")
    # Options first: all are host values, so a bad one costs no tracing or compilation.
    if model == "linear" and accuracy is not None:
        raise ValueError(
            f"accuracy={accuracy!r} is for model='nonlinear' (it calibrates the nonlinear "
            "solve); with model='linear' pass rtol (default 1e-11)"
        )
    accuracy, rtol, atol = resolve_tolerances(accuracy, rtol, atol, DEFAULT_RTOL, DEFAULT_ATOL)
    if model == "linear" and accuracy is not None:
        # The linear solve's cost hardly depends on N: its fixed default is cheap.
        accuracy, rtol, atol = None, DEFAULT_RTOL, DEFAULT_ATOL
    if accuracy is not None:
        accuracy = check_accuracy(accuracy)
    else:
        rtol, atol = check_rtol(rtol), check_atol(atol)
    max_steps, dt0 = check_max_steps(max_steps), check_dt0(dt0)
    adjoint_ = _adjoint(adjoint)
    body = check_body(body)
    leader0 = jnp.asarray(leader0)
    rel0 = jnp.asarray(rel0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    warn_if_low_precision(leader0, "leader0")
    warn_if_low_precision(rel0, "rel0")
    leader0 = check_leader(leader0, body, "leader0")
    rel0 = check_relative(rel0, leader0, body)
    ts = check_times(ts)
    single = rel0.ndim == 1
    rel = rel0[None] if single else rel0
    if model == "nonlinear" and accuracy is None and atol == 0.0:
        rel = _check_separation_for_zero_atol(rel)
    dtype = jnp.result_type(leader0, rel, ts)
    if accuracy is not None and (is_low_precision(dtype) or rel.shape[0] == 0):
        # float32 resolves nothing tighter than its floors, which are then the choice;
        # with no followers there is no error to target.
        accuracy, rtol, atol = None, DEFAULT_RTOL, DEFAULT_ATOL
    if accuracy is None:
        rtol, atol = floor_tolerances(dtype, rtol, atol)
    # Casting also drops weak types, which would otherwise give filter_jit a new
    # signature; arrays that are already strongly typed in `dtype` skip the dispatch.
    leader0, rel, ts = (
        x if x.dtype == dtype and getattr(x, "weak_type", True) is False else x.astype(dtype)
        for x in (leader0, rel, ts)
    )
    solver = diffrax.Dopri8() if solver is None else solver
    if disturbance is not None:
        if model != "nonlinear":
            raise ValueError(f"disturbance is supported with model='nonlinear' only, got {model!r}")
        traced = isinstance(ts, jax.core.Tracer)
        span = None if traced else (float(ts[0]), float(ts[-1]))
        disturbance = check_disturbance(disturbance, rel.shape[0], span)
    meter = progress_meter or diffrax.NoProgressMeter()
    with _forward_mode_hint(adjoint):
        if model == "linear":
            from ._linear import _apply_stm, _solve_stm  # _linear imports this module

            ts_out, leader, stm, num_steps, result = _solve_stm(
                leader0, ts, body, rtol, solver, max_steps, adjoint_, throw, meter, dt0,
                bool(step_to_outputs),
            )
            relative = _apply_stm(stm, rel)
            t_f, t_l = _surface_times(ts_out, leader, relative, body.radius)
        else:
            host_checked = _all_concrete(leader0, rel, ts, body, disturbance, meter)
            with _in_graph_checks_off(host_checked):
                if accuracy is not None:
                    chosen = choose_tolerances(
                        _solve_nonlinear, leader0, rel, ts, body, solver, max_steps, dt0,
                        disturbance, accuracy, host_checked,
                    )
                    rtol, atol = chosen.rtol, chosen.atol
                    if host_checked and float(rtol) <= RTOL_MIN * (1 + 1e-6):
                        warnings.warn(
                            f"propagate: accuracy={accuracy:g} km needs rtol below "
                            f"{RTOL_MIN:g}, where float64 round-off takes over; using rtol "
                            f"{RTOL_MIN:g}, which may not reach the target "
                            f"(predicted {float(chosen.predicted_error):.3g} km).",
                            stacklevel=2,
                        )
                # Arrays, not Python floats (static in filter_jit): one compiled solve
                # serves every tolerance.
                rtol, atol = (jnp.asarray(x, dtype) for x in (rtol, atol))
                ts_out, leader, relative, num_steps, result, (t_f, t_l) = _solve_nonlinear(
                    leader0, rel, ts, body, rtol, atol, solver, max_steps, adjoint_,
                    throw and not host_checked, meter, dt0, bool(step_to_outputs),
                    disturbance, host_checked,
                )
            if throw and host_checked and result != diffrax.RESULTS.successful:
                raise eqx.EquinoxRuntimeError(f"propagate: {diffrax.RESULTS[result]}")
    if single:
        relative, t_f = relative[:, 0], t_f[0]
    rtol, atol = (jnp.asarray(x, dtype) for x in (rtol, atol))
    traj = Trajectory(ts_out, leader, relative, num_steps, result, t_f, t_l, rtol, atol)
    if throw:
        traj = _raise_if_below_surface(traj, body)
    return traj


def _all_concrete(*trees) -> bool:
    leaves = jax.tree_util.tree_leaves(trees)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves) and not any(
        isinstance(m, diffrax.TqdmProgressMeter) for m in trees
    )


@contextlib.contextmanager
def _in_graph_checks_off(active: bool):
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
    traced inputs (the design loop, `stm`, `monte_carlo`) keep the checks, since a
    nested trace made here would be reused by a user's jit of the same shapes.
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


def _check_separation_for_zero_atol(rel):
    sep = array_namespace(rel).linalg.norm(host_values(rel)[:, :3], axis=-1)
    return require(
        rel,
        sep <= 0,
        "atol=0 needs every follower at a nonzero separation (its error is controlled "
        "relative to it): pass atol > 0 km, or move the follower; rel0 separation (km)",
        shown=sep,
    )


@contextlib.contextmanager
def _forward_mode_hint(adjoint):
    """Turn JAX's message for jvp of the default (reverse-mode) adjoint into advice."""
    try:
        yield
    except TypeError as err:
        if "forward-mode autodiff" not in str(err) or not isinstance(adjoint, str):
            raise
        raise TypeError(
            f"propagate(adjoint={adjoint!r}) supports reverse-mode autodiff (jax.grad, "
            "jax.vjp, jax.jacrev) only; for jax.jvp, jax.jacfwd or jax.hessian pass "
            "adjoint='forward'."
        ) from err
