"""Solver options, the formation's error norm and the step-size controller.

Shared by every solve of the package: `propagate`, the STM solve of the linear model,
the sensitivities, covariance prediction, Monte Carlo and the design loop take their
options as one `SolverOptions`, and the nonlinear and STM solves size their steps with
the controller defined here. This module sits below all of them and imports none of
them (only the dynamics and the input checks).

The formation solver (`FormationDopri8`, below) is Dopri8 written out as one fused step
for a leader and N followers. (For small formations, where compiling the step is most
of a call's cost, the step loops over its stages instead: `FormationDopri8.looped`.)

Why not `diffrax.Dopri8` on the formation state: its generic Runge-Kutta step keeps the
stage derivatives in one stacked buffer and forms every stage from it, and XLA:CPU then
fuses the follower field into the consumers of its result. Written out here, each stage
is one linear combination followed by one field evaluation, and the field is kept in
kernels of its own by evaluating it inside a `lax.cond` on a predicate XLA cannot fold
(`optimization_barrier` does not survive XLA:CPU's fusion passes). The followers are six
separate `(N,)` arrays (x, y, z, x', y', z'): every kernel is then elementwise over
contiguous arrays and vectorizes; with the stacked `(6, N)` layout XLA:CPU emitted
scalar loops. Same tableau, error estimate and controller as `diffrax.Dopri8`, so step
counts and accuracy are those of the generic solver.

The follower axis is cut into chunks of about `CHUNK` followers solved one after another
(`lax.map`), each with its own step sizes: a chunk's stage buffers stay in the core's
cache. Over several devices the chunks are split between them with `jax.shard_map`, an
independent solve per device.
"""

import dataclasses
import functools
import math
import weakref
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.extend
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._accuracy import check_accuracy
from ._body import EARTH, Body
from ._dynamics import (
    FormationState,
    LeaderTerms,
    accelerations_vjp,
    disturbed_follower_derivative,
    disturbed_leader_terms,
    follower_derivative,
    formation_field,
    leader_derivative,
    leader_terms,
)
from ._elements import orbit_shape
from ._validate import check_atol, check_dt0, check_max_steps, check_rtol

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
        y0, y1 = jax.lax.stop_gradient((_primal(y0), _primal(y1)))
        sep2 = jnp.maximum(_sum3(y0.relative, 0), _sum3(y1.relative, 0))
        sep = jnp.maximum(self.initial_separation, jnp.sqrt(sep2) / _FOLLOWER_GROWTH)
        return eqx.tree_at(
            lambda s: s.position_scale, self, _position_scale(sep, self.rtol, self.atol)
        )

    def __call__(self, err: FormationState):
        err = _primal(err)
        leader = jnp.sqrt(jnp.mean((err.leader / self.leader_scale) ** 2))
        inv = 1 / self.position_scale
        inv_v = inv / self.mean_motion
        pos2 = _sum3(err.relative, 0) * inv**2
        vel2 = _sum3(err.relative, 3) * inv_v**2
        followers = jnp.sqrt((pos2 + vel2) / 6)
        return jnp.maximum(leader, jnp.max(followers, initial=0.0))


def _primal(y):
    """The formation state of a solve's state: `y` itself, or, in the backward solve of
    `diffrax.BacksolveAdjoint`, the first entry of its augmented state (y, adjoint of y,
    adjoints of the parameters). Steps there are sized on the re-solved formation alone,
    as in the forward solve: the adjoint obeys the linearized equations, with the same
    time scales, and has no natural error scale of its own."""
    return y if isinstance(y, FormationState) else y[0]


def _sum3(rel, k):
    """rel[k]^2 + rel[k+1]^2 + rel[k+2]^2 for followers stored (6, N) or as six (N,)
    arrays (both index the same way)."""
    return rel[k] ** 2 + rel[k + 1] ** 2 + rel[k + 2] ** 2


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
        never = jnp.full(jnp.shape(_primal(y0).relative[0]), jnp.inf, dtype=jnp.result_type(t0))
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
        y1 = _primal(y1_candidate)
        r_l, rel = y1.leader[0], y1.relative  # (6, N) or six (N,)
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


def _adjoint(adjoint, checkpoints=None):
    """The diffrax adjoint for `adjoint=`; "reverse" stores `checkpoints` solver states
    (None: diffrax's own count, sqrt(2 max_steps); see `reverse_checkpoints`)."""
    if adjoint == "reverse":
        return diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    if adjoint == "forward":
        return diffrax.ForwardMode()
    if isinstance(adjoint, diffrax.AbstractAdjoint):
        return adjoint
    raise ValueError(
        f"adjoint must be 'reverse', 'forward' or a diffrax.AbstractAdjoint, got {adjoint!r}"
    )


def reverse_checkpoints(ts, leader0, rtol, body: Body = EARTH) -> int:
    """Number of solver states the default reverse mode stores (checkpointing).

    Each stored state (the formation, the solver's last stage and the controller's
    state, ~13 N floats) costs about a twentieth of the forward solve's memory at T = 11
    outputs (~(184 + 6 T) N floats: stages, outputs, loop state), and the backward pass
    needs about 0.7x the forward's on top (XLA's memory analysis at N = 1,000; see
    benchmarks/bench_gradients.py). `16 + T // 3` states keep the gradient within ~3x
    the forward's memory at any N and T; diffrax's own count, sqrt(2 max_steps) = 1414,
    cost ~100x. Fewer states than steps cost recomputation, about one more sweep of the
    forward per level of the binomial schedule (C(c + r, r) >= steps: two levels for 19
    states and 125 steps). Where `ts` and `leader0` are concrete, the count is lowered to
    the steps expected (Dopri8 takes ~1.25 rtol^(-1/8) steps per orbit in LEO; 1.5x
    that, plus one step per output), so short solves store no unused states; a traced
    `leader0` counts orbits at the period of a circular orbit at the body's surface.
    """
    cap = 16 + int(np.shape(ts)[0]) // 3
    if not _concrete(ts, body, rtol):
        return cap
    ts = np.asarray(ts, dtype=float)
    if _concrete(leader0):
        # On numpy floats: leader_mean_motion's eager jnp operations cost ~2 ms a call.
        r, vx, h = np.asarray(leader0, float)[:3]
        mu = float(body.mu)
        a = orbit_shape(r, vx, h, mu)[2]
        period = 2 * np.pi * np.sqrt(a**3 / mu) if a > 0 else np.nan
    else:
        # Under a user's grad or jit: no orbit with its perigee above the surface is
        # faster than the circular one at the surface, so this bounds the orbits.
        period = 2 * np.pi * np.sqrt(float(body.radius) ** 3 / float(body.mu))
    if not (np.isfinite(period) and period > 0):
        return cap
    orbits = (ts[-1] - ts[0]) / period
    expected = 1.5 * orbits * 1.25 * float(rtol) ** (-1 / 8) + ts.shape[0]
    return int(min(cap, np.ceil(expected)))


def _concrete(*trees) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def _check_accuracy(accuracy):
    return None if accuracy is None else check_accuracy(accuracy)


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

    - `accuracy`: a target for the worst follower's position error over the run, km
      (> 0), from which `propagate` and `monte_carlo` choose the tolerances; default
      `None`: 1 mm there unless `rtol` or `atol` is given (see `propagate`). Not with
      `rtol`/`atol`.
    - `rtol`: relative accuracy of each step, 0 < rtol < 1; default `None`: chosen from
      `accuracy` where an entry point has accuracy targets, else 1e-11. For the
      leader relative to its orbit (r, v, h, 1 rad), for each follower relative to its
      own separation (see `propagate`).
    - `atol`: floor on each follower's per-step position error, km, >= 0 (velocities
      use the same times the mean motion); default `None`: as `rtol`, else 1e-12 km.
    - `solver`: a `diffrax.AbstractSolver`; default `None`: for formation solves the
      fused formation solver (`FormationDopri8`, the Dopri8 method written out for many
      followers), for the linear model's STM `diffrax.Dopri8()`.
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
        rtol: float | None = None,
        atol: float | None = None,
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
        self.rtol = None if rtol is None else check_rtol(rtol)
        self.atol = None if atol is None else check_atol(atol)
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

    def fixed_tolerances(self) -> "SolverOptions":
        """These options with `rtol` and `atol` filled in with the fixed defaults (1e-11,
        1e-12 km) where not given, for the solves that have no accuracy target (the
        sensitivities, covariance, the linear model); a target here is an error."""
        if self.accuracy is not None:
            raise ValueError(
                f"accuracy={self.accuracy!r}: accuracy targets are for propagate and "
                "monte_carlo; give rtol and atol here"
            )
        return self.replace(
            rtol=DEFAULT_RTOL if self.rtol is None else self.rtol,
            atol=DEFAULT_ATOL if self.atol is None else self.atol,
        )

    def diffrax_adjoint(self) -> diffrax.AbstractAdjoint:
        """`adjoint` as a `diffrax.AbstractAdjoint`."""
        return _adjoint(self.adjoint)

    def diffrax_solver(self) -> diffrax.AbstractSolver:
        """`solver`, or `diffrax.Dopri8()` when it is `None` (the STM solve; formation
        solves take `None` as the fused formation solver)."""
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


# ------------------------------------------------------------- the formation solver

# Followers per chunk. A chunk's working set is ~14 stage derivatives and a few states
# of 6 doubles per follower, ~1 MiB at 2048: inside a 2 MiB L2. Measured at N = 10,000
# (LEO, rtol 1e-8): 1000 and 2000 equally fast, 2500 and above 2x slower.
CHUNK = 2048


def split(relative):
    """`(N, 6)` relative states as the solver's six `(N,)` arrays."""
    return tuple(relative[..., k] for k in range(6))


def unsplit(parts, axis=-1):
    """The solver's six arrays back into one array with the state on `axis`."""
    return jnp.stack(parts, axis=axis)


def split_formation_field(t, y: FormationState, args) -> FormationState:
    """`formation_field` with `y.relative` as six `(N,)` arrays; `args` is the `Body`."""
    del t
    body = args
    terms = leader_terms(y.leader, body)

    # The kernel is written for one follower's (6,) state; batched over the six arrays,
    # each component is one batched scalar.
    def one(*rel):
        d = follower_derivative(jnp.stack(rel), terms, body)
        return tuple(d[k] for k in range(6))

    return FormationState(leader_derivative(y.leader, body), jax.vmap(one)(*y.relative))


def _split_field_vjp(y: FormationState, diff, static, cot: FormationState):
    """`(y_bar, diff_bar)` of `split_formation_field` at `y` for the output cotangent
    `cot`, with the followers' part written out (`accelerations_vjp`); `(diff, static)`
    are the partitioned `(terms, body)`. The field's first three relative outputs are
    the velocities themselves, in the first- and the second-order layout alike."""

    def leader_part(leader, diff):
        _, body = eqx.combine(diff, static)
        t = leader_terms(leader, body)
        constants = jnp.asarray([body.mu, body.k_j2], leader.dtype)
        used = (t.r, t.sin_i, t.cos_i, t.sin_theta, t.cos_theta, t.w_x, t.w_z, t.a_x,
                t.a_z, constants[0], constants[1])
        return leader_derivative(leader, body), used

    (_, used), pull = jax.vjp(leader_part, y.leader, diff)
    r, si, ci, st, ct, w_x, w_z, a_x, a_z, mu, k = used
    terms = LeaderTerms(r=r, vx=None, h=None, sin_i=si, cos_i=ci, sin_theta=st,
                        cos_theta=ct, w_x=w_x, w_z=w_z, a_x=a_x, a_z=a_z)
    rel_bar, terms_bar = accelerations_vjp(y.relative, terms, mu, k, cot.relative[3:])
    leader_bar, diff_bar = pull((cot.leader, terms_bar))
    rel_bar = (*rel_bar[:3], *(b + c for b, c in zip(rel_bar[3:], cot.relative[:3],
                                                       strict=True)))
    return FormationState(leader_bar, rel_bar), diff_bar


@eqx.filter_custom_vjp
def _stacked_field_values(y_and_body):
    y, body = y_and_body
    return formation_field(None, y, body, follower_axis=1)


@_stacked_field_values.def_fwd
def _stacked_field_values_fwd(perturbed, y_and_body):
    del perturbed
    return _stacked_field_values.fn(y_and_body), None


@_stacked_field_values.def_bwd
def _stacked_field_values_bwd(residuals, grad_obj, perturbed, y_and_body):
    del residuals, perturbed
    y, body = y_and_body
    cot = jax.tree.map(lambda g, x: jnp.zeros_like(x) if g is None else g, grad_obj,
                       jax.eval_shape(_stacked_field_values.fn, y_and_body),
                       is_leaf=lambda x: x is None)
    diff, static = eqx.partition((None, body), eqx.is_inexact_array)
    y_bar, diff_bar = _split_field_vjp(
        FormationState(y.leader, tuple(y.relative)), diff, static,
        FormationState(cot.leader, tuple(cot.relative)))
    return FormationState(y_bar.leader, jnp.stack(y_bar.relative)), diff_bar[1]


def stacked_formation_field(t, y: FormationState, args) -> FormationState:
    """`formation_field` with the followers on axis 1 (`y.relative` `(6, N)`), whose
    reverse-mode derivative is the written-out one (`_split_field_vjp`); for diffrax's
    own solvers under `diffrax.BacksolveAdjoint`, whose adjoint equation takes the
    field's vjp at every stage. Reverse mode only (no `jax.jvp`); `args` is the `Body`."""
    del t
    return _stacked_field_values((y, args))


def _is_split_field(terms) -> bool:
    """Whether `terms` (as the solver gets them: diffrax wraps the user's term) is the
    undisturbed `split_formation_field`."""
    while not isinstance(terms, diffrax.ODETerm) and hasattr(terms, "term"):
        terms = terms.term
    return isinstance(terms, diffrax.ODETerm) and terms.vector_field is split_formation_field


def split_disturbed_formation_field(t, y: FormationState, args) -> FormationState:
    """`disturbed_formation_field` with `y.relative` as six `(N,)` arrays;
    `args = (body, disturbance)`."""
    body, dist = args
    terms, kin = disturbed_leader_terms(t, y.leader, body, dist.leader)

    def one(x, yy, z, dx, dy, dz, model):
        d = disturbed_follower_derivative(
            t, jnp.stack([x, yy, z, dx, dy, dz]), terms, kin, body, model
        )
        return tuple(d[k] for k in range(6))

    axes = (0,) * 6 + (dist.follower_axes(),)
    rel = eqx.filter_vmap(one, in_axes=axes)(*y.relative, dist.followers)
    return FormationState(kin.derivative, rel)


def _combine(y0, dt, coeffs, ks):
    """y0 + dt * sum_j coeffs[j] ks[j], leaf by leaf, skipping the zero coefficients."""
    used = [(float(c), k) for c, k in zip(coeffs, ks, strict=True) if c != 0]

    def leaf(y, *k):
        acc = used[0][0] * k[0]
        for (c, _), kj in zip(used[1:], k[1:], strict=True):
            acc = acc + c * kj
        return y + dt * acc

    return jax.tree.map(leaf, y0, *(k for _, k in used))


class FormationDopri8(diffrax.AbstractAdaptiveSolver):
    """Dormand-Prince 8(7) (the tableau of `diffrax.Dopri8`) with the vector field kept
    in kernels of its own; for the formation solve.

    `looped` chooses between two forms of the same step: `True` loops over the stages
    (`lax.fori_loop`: the compiled program holds one field evaluation), `False` writes
    the 13 stages out (each combination reads only its nonzero coefficients' stage
    derivatives). `None`, the default, loops for states under `LOOPED_STAGES_STATE`
    floats (about 170 followers for `propagate`, 13 for `stm` with the leader's columns),
    where compiling is most of a call's cost. Measured below that size
    (benchmarks/bench_stage_loop.py, benchmarks/README.md), the loop's first call (trace
    and compile) took 0.55-0.85x as long as the written-out step's, its warm calls
    0.9-1.25x as long for `propagate` and 1.1-1.45x for `stm`. Pass `looped=False` for
    many warm calls of one small formation. Under a `jax.vmap` the choice sees one lane's
    state, and either form can win: vmapped over 8-512 leaders with 3 followers each
    the loop compiled 2-3x faster and ran 0.74-0.91x as long, while `monte_carlo`'s
    leader-dispersed chunks ran faster written out in one noisy comparison of separate
    processes, so it uses that form.

    `dense=True` keeps all stages for Dopri8's 7th-order dense output (outputs between
    step ends); otherwise outputs are taken at step ends (`step_to_outputs`), and the
    interpolant is linear.

    `second_order=True` is the layout `propagate` solves in: the relative positions'
    derivatives are taken from the stage state's velocities instead of from the field.
    Give it when passing this solver to `propagate` (e.g. to set `looped`).

    `checkpointed=True` is for reverse mode through
    `diffrax.RecursiveCheckpointAdjoint` (`propagate` sets it there): the step's
    recomputation then runs the step itself, so every step the checkpointed loop
    recomputes has the forward's step sizes, and its backward pass is the step's
    Runge-Kutta adjoint, written out stage by stage. It makes the step reverse-mode only (no
    `jax.jvp`), so it is off by default.
    """

    dense: bool = eqx.field(static=True, default=False)
    # Whether the step loops over its stages (one field evaluation in the program,
    # compiled in about half the time) or has them written out (faster per step);
    # None: looped for states under `LOOPED_STAGES_STATE` floats. See `_stages`.
    looped: bool | None = eqx.field(static=True, default=None)
    # The state is a FormationState with the followers as six arrays (x, y, z, x', y',
    # z'): the first three derivatives are then the stage's own velocities, taken from
    # it rather than from the field, whose copies of them are otherwise kernels of
    # their own (six per stage: 136 copies per solve program at 1,000 followers, 58
    # without them).
    second_order: bool = eqx.field(static=True, default=False)
    checkpointed: bool = eqx.field(static=True, default=False)
    term_structure: ClassVar = diffrax.AbstractTerm

    @property
    def interpolation_cls(self):
        if self.dense:
            return diffrax.Dopri8.interpolation_cls
        return diffrax.LocalLinearInterpolation

    def order(self, terms):
        del terms
        return 8

    def init(self, terms, t0, t1, y0, args):
        del t1
        return terms.vf(t0, y0, args)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        inputs = (terms, t0, t1, y0, args, solver_state)
        if self.checkpointed:
            y1, y_error, ks = _replayed_stages(inputs, made_jump, self.second_order,
                                               self.looped)
        else:
            y1, y_error, ks = _stages(inputs, made_jump, self.second_order, self.looped)
        if self.dense:
            # Dopri8's interpolant takes the stage increments dt * f_i.
            dt = t1 - t0
            dense_info = dict(y0=y0, y1=y1, k=jax.tree.map(lambda *k: dt * jnp.stack(k), *ks))
        else:
            dense_info = dict(y0=y0, y1=y1)
        return y1, y_error, dense_info, ks[-1], diffrax.RESULTS.successful


def kernel_cond(pred, true_fn, false_fn, *operands):
    """`lax.cond(pred, true_fn, false_fn, *operands)`, kept a `cond` under `jax.vmap`.

    The fused step keeps the field in kernels of its own by evaluating it in a `cond`
    (see the module docstring). Batched, a `cond` whose predicate is batched becomes a
    `select` of both branches, inlined: under a user's `jax.vmap` of `propagate` (each
    lane has its own times, so the predicate is batched) XLA then fused the field into
    every later stage: at three followers the vmapped solve compiled in 68 s against
    6 s unbatched, and ran slower than a Python loop (benchmarks/README.md, 2026-12-24).
    Batched here, it stays a `cond`, on whether all lanes, none or some take the true
    branch; the last runs both branches and selects per lane, as the `select` would.
    Derivatives are those of the plain `cond`, with one difference under a vmap of
    reverse mode: a lane's unselected branch is not cut from the graph, so a branch
    whose derivative is not finite there (NaN times its operands, say) spreads NaN to
    the shared parameters' cotangents. The solver's branches (the field at finite
    times, a NaN constant) have none.

    The values the branches close over are passed on as operands: a batched one must
    be (`jax.custom_batching.custom_vmap`)."""
    true_fn, true_consts = _closure_converted(true_fn, operands)
    false_fn, false_consts = _closure_converted(false_fn, operands)
    n, n_true, n_false = len(operands), len(true_consts), len(false_consts)
    return _kernel_cond(_Branch(true_fn, n, n, n + n_true),
                        _Branch(false_fn, n, n + n_true, n + n_true + n_false), pred,
                        *operands, *true_consts, *false_consts)


# Closure conversions made by `_closure_converted`, by branch function and argument
# types: a branch is traced once per step, not once per stage.
_CONVERTED = weakref.WeakKeyDictionary()


def _closure_converted(fn, operands):
    """`(converted, consts)`: `converted(*operands, *consts)` is `fn(*operands)`, with
    every value `fn` closes over (tracers of any dtype, arrays) in `consts`.
    (`jax.closure_convert` hoists only the values that may carry a tangent, which a
    batched value outside `jit` does not.)"""
    flat, tree = jax.tree.flatten(operands)
    key = (tree, tuple((jnp.shape(x), jnp.result_type(x)) for x in flat))
    cache = _CONVERTED.setdefault(fn, {})
    if key not in cache:
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*operands)
        jaxpr, out_tree, n = closed.jaxpr, jax.tree.structure(out_shape), len(operands)

        def converted(*args):
            run = jax.extend.core.jaxpr_as_fun(jax.extend.core.ClosedJaxpr(jaxpr, args[n:]))
            return jax.tree.unflatten(out_tree, run(*jax.tree.leaves(args[:n])))

        cache[key] = converted, tuple(closed.consts)
    return cache[key]


@dataclasses.dataclass(frozen=True)
class _Branch:
    """A closure-converted branch of `kernel_cond`, called with the operands and both
    branches' constants. Compared by value, so that JAX's trace cache sees the same
    branch at every stage of a step (the field is traced once per step, not per stage)."""

    fn: Any
    n_operands: int
    lo: int
    hi: int

    def __call__(self, *args):
        return self.fn(*args[: self.n_operands], *args[self.lo: self.hi])


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _kernel_cond(true_fn, false_fn, pred, *operands):
    @jax.custom_batching.custom_vmap
    def cond(pred, *operands):
        return jax.lax.cond(pred, true_fn, false_fn, *operands)

    @cond.def_vmap
    def batched(axis_size, in_batched, pred, *operands):
        pred_batched, *ops_batched = in_batched
        if not any(jax.tree.leaves(ops_batched)):
            # Only the predicate is batched: the operands as one lane each.
            operands = jax.tree.map(lambda x: jnp.broadcast_to(x, (axis_size, *x.shape)),
                                    operands)
            ops_batched = jax.tree.map(lambda _: True, ops_batched)
        axes = jax.tree.map(lambda b: 0 if b else None, tuple(ops_batched))
        leaves, tree = jax.tree.flatten(axes, is_leaf=lambda x: x is None)
        on_true, on_false = _Vmapped(true_fn, tuple(leaves), tree), _Vmapped(
            false_fn, tuple(leaves), tree)
        if not pred_batched:
            out = jax.lax.cond(pred, on_true, on_false, *operands)
        else:
            branches = (dataclasses.replace(on_true, takes_pred=True),
                        dataclasses.replace(on_false, takes_pred=True),
                        _PerLane(on_true, on_false))
            branch = jnp.where(jnp.all(pred), 0, jnp.where(jnp.any(pred), 2, 1))
            out = jax.lax.switch(branch, branches, pred, *operands)
        return out, jax.tree.map(lambda _: True, out)

    return cond(pred, *operands)


@dataclasses.dataclass(frozen=True)
class _Vmapped:
    """`jax.vmap(fn, in_axes)` of a branch, compared by value (see `_Branch`), the
    in_axes flattened to be hashable. With `takes_pred`, a first argument (the batched
    predicate, which all three branches of the batched switch receive) is dropped."""

    fn: Any
    axes: tuple
    axes_tree: Any
    takes_pred: bool = False

    def __call__(self, *args):
        if self.takes_pred:
            args = args[1:]
        in_axes = jax.tree.unflatten(self.axes_tree, self.axes)
        return jax.vmap(self.fn, in_axes=in_axes)(*args)


@dataclasses.dataclass(frozen=True)
class _PerLane:
    """Both batched branches, selected lane by lane on the predicate."""

    on_true: _Vmapped
    on_false: _Vmapped

    def __call__(self, pred, *operands):
        return jax.tree.map(
            lambda a, b: jnp.where(pred.reshape(-1, *[1] * (a.ndim - 1)), a, b),
            self.on_true(*operands), self.on_false(*operands))


@_kernel_cond.defjvp
def _kernel_cond_jvp(true_fn, false_fn, primals, tangents):
    pred, *operands = primals
    _, *operand_tangents = tangents
    return jax.jvp(lambda *ops: jax.lax.cond(pred, true_fn, false_fn, *ops),
                   tuple(operands), tuple(operand_tangents))


def _second_order_derivative(y, leader_rate, accelerations):
    """The derivative of state `y` in the second-order layout: the relative positions'
    rates are the state's own velocities, so the field supplies only the leader's rate
    and the three (N,) accelerations."""
    return FormationState(leader_rate, (*y.relative[3:], *accelerations))


def _stages(inputs, made_jump, second_order=False, looped=None):
    """(y1, error estimate, the stage derivatives) of one Dopri8 step.

    Two forms of the same step (`looped`; by default chosen from the state's size,
    `LOOPED_STAGES_STATE`): the stages written out (below), or a `lax.fori_loop` over
    them (`_looped_stages`)."""
    if looped is None:
        looped = sum(x.size for x in jax.tree.leaves(inputs[3])) < LOOPED_STAGES_STATE
    if looped:
        return _looped_stages(inputs, made_jump, second_order)
    terms, t0, t1, y0, args, solver_state = inputs
    tableau = diffrax.Dopri8.tableau
    f0 = kernel_cond(made_jump, lambda y0, state: terms.vf(t0, y0, args),
                     lambda y0, state: state, y0, solver_state)
    dt = t1 - t0

    def evaluated(t, y):
        f = terms.vf(t, y, args)
        return (f.leader, f.relative[3:]) if second_order else f

    def not_finite(t, y):
        return jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype),
                            jax.eval_shape(evaluated, t, y))

    def field(t, y):
        # The predicate is always true for a finite step; XLA cannot prove it, so
        # the field stays a computation of its own (see the module docstring), also
        # under a vmap (`kernel_cond`). The branches are the same two functions at
        # every stage, taking (t, y) as operands: the field is then traced once per
        # step, not once per stage (13x less tracing; the compiled program is the same).
        f = kernel_cond(jnp.isfinite(t), evaluated, not_finite, t, y)
        if second_order:
            return _second_order_derivative(y, *f)
        return f

    ks = [f0]
    for a, c in zip(tableau.a_lower, tableau.c, strict=True):
        y_stage = _combine(y0, dt, a, ks)
        ks.append(field(t0 + float(c) * dt, y_stage))
    # First same as last: the last stage is taken at t1 on the solution itself.
    y1 = y_stage
    y_error = jax.tree.map(
        lambda *k: dt * sum(
            float(b) * kj for b, kj in zip(tableau.b_error, k, strict=True) if b != 0
        ),
        *ks,
    )
    return y1, y_error, tuple(ks)


# State size (floats) below which the step loops over its stages (FormationDopri8.looped):
# up to ~170 followers in `propagate`, where the loop's warm calls took 0.9-1.25x the
# written-out step's and its first call 0.55-0.85x. Above it the loop's warm calls took
# 1.3-1.55x as long (300 and 1,000 followers; benchmarks/bench_stage_loop.py).
LOOPED_STAGES_STATE = 1024


def _looped_stages(inputs, made_jump, second_order):
    """`_stages` as a `lax.fori_loop` over the 13 stages after the first: the program
    holds one field evaluation instead of 13, and XLA compiled it in 0.45-0.6x the time
    (`_solve_nonlinear` and `_stm` at a few followers, benchmarks/README.md);
    each stage reads all 14 stage derivatives (zeros beyond its own), and its warm
    calls were 1.3-1.55x the written-out step's at 300 and 1,000 followers (the cause
    was not measured). The state is raveled into one array inside the loop, so a
    stage is a few kernels (its combination, the field, the write of its derivative)
    whatever the number of the state's leaves."""
    terms, t0, t1, y0, args, solver_state = inputs
    a, c, b_err = _tableau()
    last = a.shape[0] - 1
    dt = t1 - t0
    flat0, unravel = jax.flatten_util.ravel_pytree(y0)
    a_, c_ = jnp.asarray(a, flat0.dtype), jnp.asarray(c, flat0.dtype)
    f0 = kernel_cond(made_jump, lambda y0, state: terms.vf(t0, y0, args),
                     lambda y0, state: state, y0, solver_state)

    def evaluated(t, flat):
        y = unravel(flat)
        f = terms.vf(t, y, args)
        if second_order:  # the velocities' derivatives are the state's own velocities
            f = _second_order_derivative(y, f.leader, f.relative[3:])
        return jax.flatten_util.ravel_pytree(f)[0]

    def not_finite(t, flat):
        return jnp.full(flat.shape, jnp.nan, flat.dtype)

    def stage(i, carry):
        ks, _ = carry
        row = a_[i]
        # sum_j a_ij k_j written as one elementwise sum (a dot over the stage axis is a
        # library call on the CPU).
        flat = flat0 + dt * functools.reduce(jnp.add, [row[j] * ks[j] for j in range(last + 1)])
        t_i = t0 + c_[i] * dt
        # The predicate is always true for a finite step; see `_stages`.
        return ks.at[i].set(kernel_cond(jnp.isfinite(t_i), evaluated, not_finite, t_i, flat)), flat

    ks = jnp.zeros((last + 1, flat0.size), flat0.dtype).at[0].set(
        jax.flatten_util.ravel_pytree(f0)[0])
    ks, y1 = jax.lax.fori_loop(1, last + 1, stage, (ks, flat0))  # first same as last
    y_error = dt * functools.reduce(
        jnp.add, [float(b) * ks[j] for j, b in enumerate(b_err) if b != 0])
    return unravel(y1), unravel(y_error), tuple(unravel(ks[j]) for j in range(last + 1))


# Why the checkpointed step has a backward pass of its own: RecursiveCheckpointAdjoint
# recomputes steps from its checkpoints inside `jax.vjp` of the loop body, i.e. it runs
# the linearized step, which XLA compiles, and rounds, differently from the forward's.
# The step-size control amplifies that rounding (at the first, tiny steps the error
# estimate is near rounding): measured, a recomputed step ended at 95.24 s instead of
# 95.65 s, the backward sweeps restarted from different checkpoints disagreed, so the
# steps whose transposes were taken overlapped (one ended at 9657.1 s, the next began
# at 9651.3 s), and gradients were off by percents (20x at other tolerances).
# diffrax.Dopri8's recomputed steps also differ from its forward's, but agree between
# sweeps (seen, not explained). Here the recomputation runs the plain step, the
# forward's own computation, and the step's backward pass is its Runge-Kutta adjoint
# (`_stages_adjoint`), evaluated at the stages that computation produced.
@eqx.filter_custom_vjp
def _replayed_stages(inputs, made_jump, second_order, looped):
    return _stages(inputs, made_jump, second_order, looped)


@_replayed_stages.def_fwd
def _replayed_stages_fwd(perturbed, inputs, made_jump, second_order, looped):
    del perturbed
    out = _stages(inputs, made_jump, second_order, looped)
    # The residuals are the stage derivatives, an output anyway; the backward pass has
    # the inputs.
    return out, out[2]


@_replayed_stages.def_bwd
def _replayed_stages_bwd(ks, grad_out, perturbed, inputs, made_jump, second_order, looped):
    del perturbed, looped
    return _stages_adjoint(inputs, made_jump, second_order, ks, grad_out)


def _tableau():
    """Dopri8's tableau over its 14 stages as numpy arrays: a (14, 14), lower
    triangular (row i: the weights of the stage derivatives in stage i's state), c (14,)
    and b_error (14,)."""
    tableau = diffrax.Dopri8.tableau
    stages = len(tableau.c) + 1
    a = np.zeros((stages, stages))
    for i, row in enumerate(tableau.a_lower, start=1):
        a[i, : len(row)] = row
    c = np.concatenate([[0.0], np.asarray(tableau.c, float)])
    return a, c, np.asarray(tableau.b_error, float)


# State size (floats) from which the step's backward pass is written out stage by stage
# instead of looped over the stages: about 256 followers. Reverse mode of
# bench_gradients.py's task, one core, one fresh process per form (first call / warm
# call, written out against looped; benchmarks/README.md, fifth session of 2026-12-25):
# 2 followers 30.1 s / 18.0 ms against 18.7 s / 19.8 ms; 30: 28.1 / 27.9 against
# 21.3 / 35.3; 100: 30.7 / 47.5 against 24.2 / 63.0; 300: 34.4 / 62 against 25.5 / 172;
# 2,000: 32.6 / 294 against 24.6 / 654. Writing it out costs 6-11 s more to compile,
# repaid after ~80 warm calls at 300 followers and ~400 at 100.
UNROLLED_ADJOINT_STATE = 6 * 256


def _stages_adjoint(inputs, made_jump, second_order, ks, grad_out, unrolled=None):
    """Cotangent of `inputs` for the cotangent `grad_out` of `_stages`' outputs (y1, error
    estimate, stage derivatives `ks`; None where not differentiated).

    The adjoint of the Runge-Kutta step, written out: stage i's state is
    y_i = y0 + dt sum_j a_ij k_j and k_i = f(t0 + c_i dt, y_i), so, from the last stage
    to the first, the cotangent of k_i (its own, plus dt a_mi times that of every later
    stage's state y_m) goes through the field's vjp at y_i to y_i's, which is handed on
    to y0, dt and the earlier k_j. The field is linearized at the y_i re-formed from
    `ks`; the steps themselves, and so the step sizes, are the forward's (see
    `_replayed_stages`). The undisturbed formation field's vjp is the written-out one
    (`_split_field_vjp`); other fields' are JAX's.

    Two forms of the same sums (`unrolled`; by default chosen from the state's size,
    `UNROLLED_ADJOINT_STATE`):
    - a `lax.fori_loop` over the stages, so the program holds one field vjp; each stage
      reads and rewrites all 14 stacked stage buffers;
    - the stages unrolled, as the forward's are: each combination reads only the
      buffers whose tableau coefficient is nonzero, with the coefficients as constants,
      and each vjp sits in a `lax.cond` whose branches are the same two functions at
      every stage, so that JAX traces it once per step and XLA keeps it in kernels of
      its own. Faster once the buffers outgrow the cache, slower to compile.
    Linearizing the written-out step instead (14 fields, each in its kernel-boundary
    `lax.cond`) made `jax.grad` of `propagate` take 2.7x longer to trace and compile at
    2,000 followers than the loop (benchmarks/README.md, 2026-12-22).
    """
    terms, t0, t1, y0, args, solver_state = inputs
    a, c, b_err = _tableau()
    last = a.shape[0] - 1
    dt = t1 - t0
    diff, static = eqx.partition((terms, args), eqx.is_inexact_array)
    add = functools.partial(jax.tree.map, jnp.add)
    zeros_like = functools.partial(jax.tree.map, jnp.zeros_like)
    if unrolled is None:
        unrolled = sum(x.size for x in jax.tree.leaves(y0)) >= UNROLLED_ADJOINT_STATE

    def given(g, like):
        # None if nothing flows back through this output, else a full tree (zeros where
        # only some of its leaves have cotangents).
        if g is None:
            return None
        return jax.tree.map(lambda gl, x: jnp.zeros_like(x) if gl is None else gl, g, like,
                            is_leaf=lambda x: x is None)

    g_y1, g_err, g_ks = grad_out
    g_y1, g_err = given(g_y1, y0), given(g_err, y0)
    g_ks = [given(None if g_ks is None else g_ks[i], solver_state) for i in range(last + 1)]

    def field(t, y, diff):
        terms, args = eqx.combine(diff, static)
        f = terms.vf(t, y, args)
        if second_order:
            return _second_order_derivative(y, f.leader, f.relative[3:])
        return f

    split_field = _is_split_field(terms)

    def field_vjp(t, y, diff, cot):
        if split_field:  # autonomous: no cotangent for t
            return (jnp.zeros_like(t), *_split_field_vjp(y, diff, static, cot))
        return jax.vjp(field, t, y, diff)[1](cot)

    def weighted(pairs):
        # sum of weight * tree over the pairs with a nonzero weight and a tree (not None).
        used = [(float(w), x) for w, x in pairs if w != 0 and x is not None]
        if not used:
            return None
        weights = [w for w, _ in used]

        def leaf(*xs):
            return functools.reduce(jnp.add, [w * x for w, x in zip(weights, xs, strict=True)])

        return jax.tree.map(leaf, *(x for _, x in used))

    def dot(u, v):
        return sum(jnp.sum(x * z) for x, z in zip(jax.tree.leaves(u), jax.tree.leaves(v),
                                                   strict=True))

    def k_cotangent(i, state_bars):
        # g_ks[i] + dt (b_err[i] g_err + sum_{m > i} a_mi ybar_m), ybar_m the cotangent
        # of stage m's state (None: not known yet, or none).
        later = weighted([(b_err[i], g_err)]
                         + [(a[m, i], state_bars.get(m)) for m in range(i + 1, last + 1)])
        if later is None:
            return zeros_like(solver_state) if g_ks[i] is None else g_ks[i]
        later = jax.tree.map(lambda x: dt * x, later)
        return later if g_ks[i] is None else add(g_ks[i], later)

    def written_out(dt_bar):
        def not_finite(t, y, diff, cot):
            return jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype),
                                jax.eval_shape(field_vjp, t, y, diff, cot))

        state_bars = {}
        t0_bar, diff_bar, y0_bar = jnp.zeros_like(t0), zeros_like(diff), None
        for i in range(last, 0, -1):
            combination = weighted(zip(a[i], ks, strict=True))
            y_i = jax.tree.map(lambda y, w: y + dt * w, y0, combination)
            # Always finite for a finite step: the predicate keeps the vjp's kernels apart.
            t_i = t0 + float(c[i]) * dt
            t_bar, y_bar, d_bar = jax.lax.cond(jnp.isfinite(t_i), field_vjp, not_finite,
                                               t_i, y_i, diff, k_cotangent(i, state_bars))
            if i == last and g_y1 is not None:
                y_bar = add(y_bar, g_y1)  # y1 is the last stage's state (first same as last)
            state_bars[i] = y_bar
            dt_bar = dt_bar + dot(combination, y_bar) + float(c[i]) * t_bar
            t0_bar = t0_bar + t_bar
            y0_bar = y_bar if y0_bar is None else add(y0_bar, y_bar)
            diff_bar = add(diff_bar, d_bar)
        return dt_bar, t0_bar, y0_bar, diff_bar, k_cotangent(0, state_bars)

    def looped(dt_bar):
        dtype = jnp.result_type(*jax.tree.leaves(y0))
        a_, c_ = jnp.asarray(a, dtype), jnp.asarray(c, dtype)

        def stacked_weigh(row, stacked):  # sum_j row[j] stacked[j], leaf by leaf
            return jax.tree.map(lambda x: jnp.tensordot(row, x, axes=1), stacked)

        def column(w, like):
            return w.reshape(-1, *[1] * like.ndim)

        stacked = jax.tree.map(lambda *k: jnp.stack(k), *ks)
        # The stage-derivative cotangents, all 14, built up as later stages hand theirs on.
        k_bar = jax.tree.map(lambda *k: jnp.stack(k), *[
            k_cotangent(i, {}) for i in range(last + 1)])

        def spread(row, weighed, y_bar, k_bar, dt_bar):
            # A stage state's cotangent handed on to the k_j and to dt.
            dt_bar = dt_bar + dot(weighed, y_bar)
            k_bar = jax.tree.map(lambda kb, yb: kb + dt * column(row, yb) * yb, k_bar, y_bar)
            return k_bar, dt_bar

        y0_bar = zeros_like(y0)
        if g_y1 is not None:  # y1 is the last stage's state (first same as last)
            k_bar, dt_bar = spread(a_[last], stacked_weigh(a_[last], stacked), g_y1, k_bar,
                                   dt_bar)
            y0_bar = g_y1

        def backward(j, carry):
            i = last - j
            k_bar, dt_bar, y0_bar, t0_bar, diff_bar = carry
            weighed = stacked_weigh(a_[i], stacked)
            y_i = jax.tree.map(lambda y, w: y + dt * w, y0, weighed)
            t_bar, y_bar, d_bar = field_vjp(t0 + c_[i] * dt, y_i, diff,
                                            jax.tree.map(lambda kb: kb[i], k_bar))
            k_bar, dt_bar = spread(a_[i], weighed, y_bar, k_bar, dt_bar + c_[i] * t_bar)
            return k_bar, dt_bar, add(y0_bar, y_bar), t0_bar + t_bar, add(diff_bar, d_bar)

        k_bar, dt_bar, y0_bar, t0_bar, diff_bar = jax.lax.fori_loop(
            0, last, backward, (k_bar, dt_bar, y0_bar, jnp.zeros_like(t0), zeros_like(diff)))
        return dt_bar, t0_bar, y0_bar, diff_bar, jax.tree.map(lambda kb: kb[0], k_bar)

    # y_error = dt sum_j b_err[j] k_j.
    dt_bar = jnp.zeros_like(dt)
    if g_err is not None:
        dt_bar = dot(weighted(zip(b_err, ks, strict=True)), g_err)
    dt_bar, t0_bar, y0_bar, diff_bar, k0_bar = (written_out if unrolled else looped)(dt_bar)
    # Stage 0: the field at (t0, y0) after a jump, else the solver state carried over.
    t_bar, y_bar, d_bar = jax.lax.cond(
        made_jump, lambda: field_vjp(t0, y0, diff, k0_bar),
        lambda: (jnp.zeros_like(t0), zeros_like(y0), zeros_like(diff)),
    )
    state_bar = jax.tree.map(lambda k: jnp.where(made_jump, jnp.zeros_like(k), k), k0_bar)
    terms_bar, args_bar = add(diff_bar, d_bar)
    return (terms_bar, t0_bar + t_bar - dt_bar, dt_bar, add(y0_bar, y_bar), args_bar,
            state_bar)


def chunk_layout(n: int, chunk: int = CHUNK, parts: int = 1) -> tuple[int, int]:
    """(chunks per part, followers per chunk) for n followers split over `parts` devices:
    balanced chunks of at most `chunk`, so padding is under one follower per chunk."""
    per_part = math.ceil(n / parts)
    k = max(1, math.ceil(per_part / chunk))
    return k, math.ceil(per_part / k)


def _pad(rel, total):
    """Pad the (N, ...) arrays to `total` along their first axis with copies of the last
    follower: a copy has the same dynamics and so does not change its chunk's step
    sizes."""
    n = rel[0].shape[0]
    if total == n:
        return rel
    return tuple(
        jnp.concatenate([r, jnp.broadcast_to(r[-1:], (total - n, *r.shape[1:]))]) for r in rel
    )


def _worst_result(results):
    # diffrax.RESULTS items are pytrees over an integer code; 0 is success. Keep the
    # first failure of any chunk.
    codes = jax.tree.leaves(results)[0]
    idx = jnp.argmax(codes != 0)
    return jax.tree.map(lambda c: c[idx], results)


def solve_chunked(solve_block, leader0, blocks, n_chunks):
    """Run `solve_block(leader0, block)` over the `n_chunks` leading entries of `blocks`
    (a pytree whose leaves are batched over chunks) one after another. `solve_block`
    returns (ts, leader (T, 6), relative six (T, chunk), steps, result, t_f (chunk,),
    t_l); the chunks' results are joined along the follower axis."""
    if n_chunks == 1:
        return solve_block(leader0, jax.tree.map(lambda x: x[0], blocks))
    ts, leader, relative, steps, result, t_f, t_l = jax.lax.map(
        lambda b: solve_block(leader0, b), blocks
    )
    # Every chunk integrates the leader with its own steps; they agree to the tolerance.
    relative = tuple(jnp.moveaxis(r, 0, 1).reshape(r.shape[1], -1) for r in relative)
    return (ts[0], leader[0], relative, jnp.max(steps), _worst_result(result),
            t_f.reshape(-1), jnp.min(t_l))
