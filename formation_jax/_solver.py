"""Solver options, the formation's error norm and the step-size controller.

Shared by every solve of the package: `propagate`, the STM solve of the linear model,
the sensitivities, covariance prediction, Monte Carlo and the design loop take their
options as one `SolverOptions`, and the nonlinear and STM solves size their steps with
the controller defined here. This module sits below all of them and imports none of
them (only the dynamics' state type and the input checks).
"""

import dataclasses
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._dynamics import FormationState
from ._validate import _number, check_atol, check_dt0, check_max_steps, check_rtol

# Defaults chosen by tests/test_accuracy.py and docs in README ("Accuracy and cost"):
# relative positions within 1 mm of an ECI truth over 20 orbits, separations to 50 km,
# LEO and e = 0.74.
DEFAULT_RTOL = 1e-11
DEFAULT_ATOL = 1e-12  # km: a 1 nm floor on each follower's position error per step
DEFAULT_MAX_STEPS = 1_000_000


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


def _check_accuracy(accuracy, name: str = "accuracy"):
    if accuracy is None:
        return None
    v = _number(accuracy, name)
    if not (np.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be None or a finite number > 0 km, got {v:.10g}")
    return v


def _check_instance(x, cls, name: str, what: str):
    if x is not None and not isinstance(x, cls):
        raise ValueError(f"{name} must be None or {what}, got {x!r}")
    return x


class SolverOptions(eqx.Module):
    """Options of the solver, shared by every entry point that integrates the formation.

    `propagate`, `linear_stm`, `stm`, `body_sensitivity`, `state_transition_tensors`,
    `trajectory_value_and_grad`, `predict_covariance`, `monte_carlo`, `design_bounded`
    and `reconfigure` take one as `options=` (`fidelity_study` passes it on to
    `propagate`). Their keywords of the same names still work: a keyword that is given
    replaces that field of `options` (or of the default `SolverOptions()` when `options`
    is not given), e.g. `propagate(..., options=opts, rtol=1e-9)` runs at `rtol=1e-9`
    with the rest of `opts`.

    **Fields** (keyword-only; every one is checked when the object is built, and a bad
    value raises `ValueError` naming the field):

    - `rtol`: relative accuracy of each step, 0 < rtol < 1; default 1e-11. For the
      leader relative to its orbit (r, v, h, 1 rad), for each follower relative to its
      own separation (see `propagate`).
    - `atol`: floor on each follower's per-step position error, km, >= 0 (velocities
      use the same times the mean motion); default 1e-12 km.
    - `accuracy`: a target for the worst follower's position error over the run, km
      (> 0), from which the tolerances are chosen; default `None` (use `rtol`, `atol`).
      Not implemented yet: an entry point given one raises `NotImplementedError`.
    - `solver`: a `diffrax.AbstractSolver`; default `None`, i.e. `diffrax.Dopri8()`.
    - `max_steps`: a positive integer, the most solver steps a solve may take; default
      1,000,000.
    - `dt0`: initial step, s (> 0); default `None`, chosen automatically.
    - `adjoint`: `"reverse"` (default; `jax.grad`, checkpointed), `"forward"`
      (`jax.jvp`, `jax.jacfwd`) or any `diffrax.AbstractAdjoint`. Entry points that fix
      the mode (the forward-mode sensitivities, the reverse-mode gradient) say so.
    - `step_to_outputs`: end solver steps exactly on the output times (default
      `True`); `False` interpolates between steps instead.
    - `progress_meter`: a `diffrax.AbstractProgressMeter`, e.g.
      `diffrax.TqdmProgressMeter()`; default `None`, none.

    The numbers and flags are static fields (fixed per compiled solve, never traced):
    pass the object to `eqx.filter_jit` functions or close over it. Use
    `options.replace(rtol=1e-9)` for a modified copy.
    """

    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    accuracy: float | None = eqx.field(static=True)
    solver: diffrax.AbstractSolver | None
    max_steps: int = eqx.field(static=True)
    dt0: float | None = eqx.field(static=True)
    adjoint: Any
    step_to_outputs: bool = eqx.field(static=True)
    progress_meter: diffrax.AbstractProgressMeter | None

    def __init__(
        self,
        *,
        rtol: float = DEFAULT_RTOL,
        atol: float = DEFAULT_ATOL,
        accuracy: float | None = None,
        solver: diffrax.AbstractSolver | None = None,
        max_steps: int = DEFAULT_MAX_STEPS,
        dt0: float | None = None,
        adjoint: Any = "reverse",
        step_to_outputs: bool = True,
        progress_meter: diffrax.AbstractProgressMeter | None = None,
    ):
        # The order of the checks is that of propagate's before this object existed, so
        # a call with several bad options reports the same one.
        self.rtol = check_rtol(rtol)
        self.atol = check_atol(atol)
        self.max_steps = check_max_steps(max_steps)
        self.dt0 = check_dt0(dt0)
        _adjoint(adjoint)
        # Kept as given: "reverse" is told apart from an explicit diffrax adjoint when a
        # forward-mode transform hits it (see propagate's hint).
        self.adjoint = adjoint
        self.accuracy = _check_accuracy(accuracy)
        self.solver = _check_instance(solver, diffrax.AbstractSolver, "solver",
                                      "a diffrax.AbstractSolver")
        if not isinstance(step_to_outputs, (bool, np.bool_)):
            raise ValueError(f"step_to_outputs must be True or False, got {step_to_outputs!r}")
        self.step_to_outputs = bool(step_to_outputs)
        self.progress_meter = _check_instance(
            progress_meter, diffrax.AbstractProgressMeter, "progress_meter",
            "a diffrax.AbstractProgressMeter",
        )

    def replace(self, **changes) -> "SolverOptions":
        """A copy with the fields in `changes` replaced (and checked again)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - set(fields))
        if unknown:
            raise TypeError(
                f"SolverOptions has no field {', '.join(map(repr, unknown))}; its fields "
                f"are {', '.join(fields)}"
            )
        return SolverOptions(**{**fields, **changes})

    def diffrax_adjoint(self) -> diffrax.AbstractAdjoint:
        """`adjoint` as a `diffrax.AbstractAdjoint`."""
        return _adjoint(self.adjoint)

    def diffrax_solver(self) -> diffrax.AbstractSolver:
        """`solver`, or `diffrax.Dopri8()` when it is `None`."""
        return diffrax.Dopri8() if self.solver is None else self.solver


class _Unset:
    """Default of an entry point's solver keywords: not given, so the value comes from
    `options` (or the defaults of `SolverOptions`)."""

    def __repr__(self):
        return "UNSET"


# Typed Any so that `rtol: float = UNSET` type-checks.
UNSET: Any = _Unset()


_DEFAULT_OPTIONS = SolverOptions()


def solver_options(options: SolverOptions | None, **keywords) -> SolverOptions:
    """`options` (default `SolverOptions()`) with the keywords that were given (not
    `UNSET`) put in place of its fields."""
    if options is None:
        options = _DEFAULT_OPTIONS
    elif not isinstance(options, SolverOptions):
        raise ValueError(f"options must be None or a SolverOptions, got {options!r}")
    given = {k: v for k, v in keywords.items() if v is not UNSET}
    return options.replace(**given) if given else options


def reject_accuracy(options: SolverOptions, where: str):
    """Until accuracy targets exist, a target is an error rather than silently ignored."""
    if options.accuracy is not None:
        raise NotImplementedError(
            f"{where}: SolverOptions.accuracy (a target position error, km) is not "
            "implemented yet; give rtol and atol instead"
        )
