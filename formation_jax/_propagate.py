"""Propagation of a leader and its followers with diffrax."""

import contextlib
import dataclasses
import functools
import warnings
from typing import Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from . import _solver
from ._accuracy import (
    RTOL_MIN,
    choose_tolerances,
    compile_while_calibrating,
    placeholder_tolerance,
    resolve_tolerances,
)
from ._body import EARTH, Body, check_body
from ._diffeqsolve import diffeqsolve
from ._distributed import gather, global_mesh, shard_host_array
from ._disturbance import check_disturbance
from ._dynamics import FormationState, disturbed_formation_field, formation_field
from ._elements import leader_mean_motion
from ._frames import check_leader
from ._linear import _apply_stm, _solve_stm
from ._relative import eci_from_relative

# The defaults, norm and controller live in _solver (below _linear and this module);
# the names not used here stay importable from here for the benchmarks
# (fj._propagate.DEFAULT_RTOL) and older code.
from ._solver import (  # noqa: F401
    _FOLLOWER_GROWTH,
    CHUNK,
    DEFAULT_ATOL,
    DEFAULT_MAX_STEPS,
    DEFAULT_RTOL,
    UNSET,
    FormationDopri8,
    SolverOptions,
    _adjoint,
    _CurrentStateScales,
    _FormationNorm,
    _pad,
    _position_scale,
    _worst_result,
    chunk_layout,
    leader_error_scale,
    reverse_checkpoints,
    solve_chunked,
    solver_options,
    split,
    split_disturbed_formation_field,
    split_formation_field,
    stacked_formation_field,
    step_controller,
    unsplit,
)
from ._validate import (
    array_namespace,
    check_last_axis,
    check_times,
    floor_tolerances,
    host_values,
    in_graph_checks_off,
    is_low_precision,
    require,
    require_finite,
    warn_if_low_precision,
)


class Trajectory(eqx.Module):
    """A propagated formation.

    **Fields:**

    - `ts`: output times, s, `(T,)`.
    - `leader`: leader states (r, vx, h, raan, inc, theta), `(T, 6)`.
    - `relative`: LVLH relative states, `(T, N, 6)`, or `(T, 6)` for a single follower
      given as `(6,)`.
    - `num_steps`: accepted solver steps (scalar int); where the followers were solved
      in chunks (see `propagate`'s `solver`), the most that any chunk took.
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


def _solve_block(leader0, rel, ts, body, rtol, atol, solver, max_steps, adjoint, throw,
                 progress_meter, dt0, step_to_outputs, disturbance):
    """One diffrax solve of the leader and a block of followers, `rel` six (n,) arrays.

    The fused solver (`FormationDopri8`) works on the six arrays as they are; another
    diffrax solver gets them stacked (6, n), the layout its generic step vectorizes best.
    Returns (ts, leader (T, 6), relative six (T, n), accepted steps, result, step-end
    surface times (n,) and the leader's)."""
    split_layout = isinstance(solver, FormationDopri8)
    sep0 = jnp.sqrt(rel[0] ** 2 + rel[1] ** 2 + rel[2] ** 2)
    # The error scales only choose step sizes: no derivative flows through them (and
    # diffrax.BacksolveAdjoint takes the controller as a non-differentiable argument).
    norm = jax.lax.stop_gradient(_FormationNorm(
        leader_error_scale(leader0, rtol), _position_scale(sep0, rtol, atol), rtol, atol,
        leader_mean_motion(leader0, body), sep0,
    ))
    if split_layout:
        field = split_formation_field
        if disturbance is not None:
            field = split_disturbed_formation_field
    else:
        field = functools.partial(formation_field, follower_axis=1)
        if isinstance(adjoint, diffrax.BacksolveAdjoint):
            # Its adjoint equation takes the field's vjp at every stage: the written-out one.
            field = stacked_formation_field
        if disturbance is not None:
            field = functools.partial(disturbed_formation_field, follower_axis=1)
    args, jumps = body, None
    if disturbance is not None:
        args = (body, disturbance)
        jumps = disturbance.jump_times()
        # Steps end on the jumps of piecewise-constant thrust.
        jumps = None if jumps is None else jax.lax.stop_gradient(jumps.astype(ts.dtype))
    controller = step_controller(norm, ts, step_to_outputs, jumps,
                                 jax.lax.stop_gradient(body.radius))
    sol = diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=dt0,
        y0=FormationState(leader0, rel if split_layout else jnp.stack(rel)),
        args=args,
        saveat=diffrax.SaveAt(ts=ts, controller_state=True),
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
        progress_meter=progress_meter,
    )
    relative = sol.ys.relative
    if not split_layout:
        relative = tuple(relative[:, k] for k in range(6))
    state = sol.controller_state
    _, t_f, t_l = getattr(state, "inner_state", state)
    return sol.ts, sol.ys.leader, relative, sol.stats["num_accepted_steps"], sol.result, t_f, t_l


def _per_follower_leaves(disturbance):
    """(batched, rest) of the followers' disturbance model: the leaves with one entry
    per follower, which are chunked with the followers, and the shared rest."""
    if disturbance is None or not disturbance.per_follower or disturbance.followers is None:
        return None, disturbance
    mask = jax.tree_util.tree_map_with_path(disturbance._batched, disturbance.followers)
    batched, shared = eqx.partition(disturbance.followers, mask)
    return batched, eqx.tree_at(lambda d: d.followers, disturbance, shared)


@eqx.filter_jit
def _solve_nonlinear(leader0, rel0, ts, body, rtol, atol, solver, max_steps, adjoint, throw,
                     progress_meter, dt0, step_to_outputs, disturbance=None,
                     host_checked=False, devices=None, chunk_size=CHUNK, split_output=False):
    del host_checked  # static: keeps the callback-free trace apart in jit's cache
    inputs = (leader0, rel0, ts, body, disturbance, rtol, atol, dt0)

    def solve(solver, devices, inputs):
        leader0, rel0, ts, body, disturbance, rtol, atol, dt0 = inputs
        return _solve_formation(leader0, rel0, ts, body, rtol, atol, solver, max_steps,
                                adjoint, throw, progress_meter, dt0, step_to_outputs,
                                disturbance, devices, chunk_size, split_output)

    checkpointed = isinstance(adjoint, diffrax.RecursiveCheckpointAdjoint)
    if solver is not None:
        if isinstance(solver, FormationDopri8) and checkpointed:
            # A static field: not a pytree leaf for eqx.tree_at.
            solver = dataclasses.replace(solver, checkpointed=True)
        return solve(solver, devices, inputs)
    if isinstance(adjoint, diffrax.BacksolveAdjoint):
        return solve(diffrax.Dopri8(), None, inputs)
    fused = FormationDopri8(dense=not step_to_outputs, second_order=True,
                            checkpointed=checkpointed)
    return solve(fused, devices, inputs)


def _solve_formation(leader0, rel0, ts, body, rtol, atol, solver, max_steps, adjoint, throw,
                     progress_meter, dt0, step_to_outputs, disturbance, devices, chunk_size,
                     split_output=False):
    """The formation solve behind `_solve_nonlinear`: `(ts, leader (T, 6), relative,
    steps, result, (t_f (N,), t_l))`, `relative` `(T, N, 6)`, or with `split_output` the
    solver's own six `(T, N)` arrays (x, y, z, x', y', z'), for callers that want the
    components apart (monte_carlo: interleaving them into `(T, N, 6)` and taking them
    apart again cost ~40 ms a chunk of 4,096 followers and 161 outputs, more than its
    failure checks and distances, 28 ms); the surface times are then only those the
    step control saw."""
    n = rel0.shape[0]
    parts = 1 if devices is None else len(devices)
    n_chunks, chunk = chunk_layout(n, chunk_size, parts)
    total = parts * n_chunks * chunk
    rel = _pad(split(rel0), total)
    batched, shared = _per_follower_leaves(disturbance)
    batched = jax.tree.map(lambda x: _pad((x,), total)[0], batched)

    def block(leader0, rel_and_params):
        rel, params = rel_and_params
        dist = shared
        if params is not None:
            dist = eqx.tree_at(lambda d: d.followers, shared,
                               eqx.combine(params, shared.followers))
        return _solve_block(leader0, rel, ts, body, rtol, atol, solver, max_steps, adjoint,
                            throw, progress_meter, dt0, step_to_outputs, dist)

    def local(leader0, rel, params):
        m = rel[0].shape[0] // chunk
        blocks = (tuple(r.reshape(m, chunk) for r in rel),
                  jax.tree.map(lambda x: x.reshape(m, chunk, *x.shape[1:]), params))
        return solve_chunked(block, leader0, blocks, m)

    if parts == 1:
        out = local(leader0, rel, batched)
    else:
        # An independent solve per device: each gets a share of the chunks and its own
        # steps. The checks of values inside (diffrax's, equinox's) act on local data,
        # so nothing gathers the whole formation onto one device.
        mesh = jax.sharding.Mesh(np.asarray(devices), ("followers",))
        f, rep = jax.sharding.PartitionSpec("followers"), jax.sharding.PartitionSpec()

        def per_device(leader0, rel, params):
            ts_, leader, relative, steps, result, t_f, t_l = local(leader0, rel, params)
            return (ts_[None], leader[None], relative, steps[None],
                    jax.tree.map(lambda c: c[None], result), t_f, t_l[None])

        outs = jax.shard_map(
            per_device, mesh=mesh, in_specs=(rep, f, f),
            out_specs=(f, f, (jax.sharding.PartitionSpec(None, "followers"),) * 6, f, f, f, f),
            check_vma=False,
        )(leader0, rel, batched)
        ts_, leader, relative, steps, result, t_f, t_l = outs
        out = (ts_[0], leader[0], relative, jnp.max(steps), _worst_result(result), t_f,
               jnp.min(t_l))
    ts_out, leader, relative, steps, result, t_f_step, t_l_step = out
    if split_output:
        return (ts_out, leader, tuple(r[:, :n] for r in relative), steps, result,
                (t_f_step[:n], t_l_step))
    relative = unsplit(tuple(r[:, :n] for r in relative))
    t_f, t_l = surface_times(ts_out, leader, relative, body.radius)
    surface = jnp.minimum(t_f, t_f_step[:n]), jnp.minimum(t_l, t_l_step)
    return ts_out, leader, relative, steps, result, surface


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


def check_relative(rel0, leader0, body, name="rel0"):
    rel0 = jnp.asarray(rel0)
    check_last_axis(rel0, 6, name, max_ndim=2)
    xp = array_namespace(rel0, leader0, body.radius)
    vals = require_finite(host_values(rel0) if xp is np else rel0, name)
    r = host_values(leader0)[0] if xp is np else leader0[0]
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
    options: SolverOptions | None = None,
    accuracy: float | None = UNSET,
    rtol: float = UNSET,
    atol: float = UNSET,
    solver: diffrax.AbstractSolver | None = UNSET,
    max_steps: int = UNSET,
    adjoint=UNSET,
    throw: bool = True,
    progress_meter: diffrax.AbstractProgressMeter | None = UNSET,
    dt0: float | None = UNSET,
    step_to_outputs: bool = UNSET,
    disturbance=None,
    devices=None,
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
    - `options`: a `SolverOptions` holding the solver options (`accuracy`, `rtol`, `atol`, `solver`,
      `max_steps`, `adjoint`, `progress_meter`, `dt0`, `step_to_outputs`); default
      `SolverOptions()`, whose defaults are those given below. Each of these keywords
      that is given replaces that field of `options`.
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
    - `solver`: None (default): the formation solver, Dormand-Prince 8(7) with the
      tableau, error estimate and step control of `diffrax.Dopri8`, written out for a
      leader and many followers (followers in chunks of ~2,000 with their own step
      sizes, shared between devices; see `devices`). Or any diffrax solver, e.g.
      `diffrax.Dopri8()` for diffrax's generic implementation, solved in one piece.
    - `max_steps`: a positive integer (default 1,000,000); the solve fails (see
      `throw`) if it needs more steps.
    - `adjoint`: `"reverse"` (default; `jax.grad`, `jax.vjp`; checkpointed, storing
      `16 + T // 3` solver states, fewer for short solves: measured at 2,000
      followers, 10 orbits, ~4.8x the forward's time and ~2.5x its memory (at 10,000,
      ~6x and ~2.9x), benchmarks/README.md;
      `diffrax.RecursiveCheckpointAdjoint(checkpoints=...)` chooses),
      `"forward"` (`jax.jvp`, `jax.jacfwd`), or any `diffrax.AbstractAdjoint`, e.g.
      `diffrax.BacksolveAdjoint()` (nonlinear model: the least memory, ~2x the
      forward's; the continuous adjoint, equal to the default's gradient to about the
      tolerance).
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
    static options do not recompile. Eager calls of up to 256 followers are compiled
    for a rounded-up count (1, 2, 4, 8, 16, 32, 48, 64, ...; the extra followers are
    copies of the last, cut from the result), and for a rounded-up number of output
    times (powers of two up to 64, then at most 1/8 more, or at most 1/8 throughout
    above 256 followers; copies of `ts[0]` in front,
    cut from the result), so calls with a few more or fewer followers or output times
    reuse one program. It is differentiable in `leader0`, `rel0` and `body`
    and may be vmapped over scenarios.
    """
    if model not in ("nonlinear", "linear"):
        raise ValueError(f"model must be 'nonlinear' or 'linear', got {model!r}")
    # Options first: all are host values, so a bad one costs no tracing or compilation.
    options = solver_options(
        options, accuracy=accuracy, rtol=rtol, atol=atol, solver=solver,
        max_steps=max_steps, adjoint=adjoint, progress_meter=progress_meter, dt0=dt0,
        step_to_outputs=step_to_outputs,
    )
    accuracy, rtol, atol = options.accuracy, options.rtol, options.atol
    if model == "linear" and accuracy is not None:
        raise ValueError(
            f"accuracy={accuracy!r} is for model='nonlinear' (it calibrates the nonlinear "
            "solve); with model='linear' pass rtol (default 1e-11)"
        )
    accuracy, rtol, atol = resolve_tolerances(accuracy, rtol, atol, DEFAULT_RTOL, DEFAULT_ATOL)
    if model == "linear" and accuracy is not None:
        # The linear solve's cost hardly depends on N: its fixed default is cheap.
        accuracy, rtol, atol = None, DEFAULT_RTOL, DEFAULT_ATOL
    max_steps, dt0 = options.max_steps, options.dt0
    adjoint, adjoint_ = options.adjoint, options.diffrax_adjoint()
    step_to_outputs, progress_meter = options.step_to_outputs, options.progress_meter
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
    solver = options.solver
    if disturbance is not None:
        if model != "nonlinear":
            raise ValueError(f"disturbance is supported with model='nonlinear' only, got {model!r}")
        traced = isinstance(ts, jax.core.Tracer)
        span = None if traced else (float(ts[0]), float(ts[-1]))
        disturbance = check_disturbance(disturbance, rel.shape[0], span)
    meter = progress_meter or diffrax.NoProgressMeter()
    with _forward_mode_hint(adjoint):
        if model == "linear":
            ts_out, leader, stm, num_steps, result = _solve_stm(
                leader0, ts, body, rtol, solver or diffrax.Dopri8(), max_steps, adjoint_, throw,
                meter, dt0, bool(step_to_outputs),
            )
            relative = _apply_stm(stm, rel)
            t_f, t_l = _surface_times(ts_out, leader, relative, body.radius)
        else:
            host_checked = _all_concrete(leader0, rel, ts, body, disturbance, meter)
            shards = _shard_devices(devices, rel.shape[0], host_checked)
            n, n_times = rel.shape[0], ts.shape[0]
            rel_main, disturbance_main, ts_main = rel, disturbance, ts
            if host_checked:
                # Eager solves are compiled for a rounded-up follower count (shape_bucket)
                # and a rounded-up number of output times (time_bucket).
                rel_main, disturbance_main = _pad_followers(rel, disturbance, shape_bucket(n))
                t_bucket = time_bucket(n_times, n)
                if t_bucket != n_times:
                    ts_main = _pad_times(ts, t_bucket)
            other_processes = shards is not None and any(
                d.process_index != jax.process_index() for d in shards
            )

            def main_solve(rtol, atol):
                """The main solve and its arguments (rtol, atol: floats or arrays)."""
                solve_adjoint = adjoint_
                if adjoint == "reverse" and not host_checked:
                    # Concrete inputs are not differentiated, so the count matters
                    # only under a gradient; fixed otherwise, the eager solve is one
                    # program whatever rtol (and can be compiled before it is known).
                    solve_adjoint = _adjoint(adjoint, reverse_checkpoints(ts, leader0, rtol, body))
                # Arrays, not Python floats (static in filter_jit): one compiled solve
                # serves every tolerance.
                rtol, atol = (jnp.asarray(x, dtype) for x in (rtol, atol))
                arrays = (leader0, rel_main, ts_main, body, rtol, atol, disturbance_main)
                if other_processes:
                    # jax.distributed: every process holds the same inputs; as arrays
                    # replicated over all processes' devices, each device then solves
                    # its share of the followers.
                    mesh = global_mesh("followers", shards)
                    arrays = jax.tree.map(
                        lambda x: shard_host_array(np.asarray(x), mesh, None)
                        if eqx.is_array(x) else x, arrays,
                    )
                leader0_, rel_, ts_, body_, rtol_, atol_, disturbance_ = arrays
                return (leader0_, rel_, ts_, body_, rtol_, atol_, solver, max_steps,
                        solve_adjoint, throw and not host_checked, meter, dt0,
                        bool(step_to_outputs), disturbance_, host_checked, shards,
                        _solver.CHUNK)

            if accuracy is not None:
                def calibrate():
                    return choose_tolerances(
                        _solve_nonlinear, leader0, rel, ts, body, solver, max_steps, dt0,
                        disturbance, accuracy,
                    )

                if host_checked and not other_processes:
                    tol = placeholder_tolerance(dtype)
                    chosen = compile_while_calibrating(
                        _solve_nonlinear, main_solve(tol, tol), calibrate, checks_off=True,
                    )
                else:
                    chosen = calibrate()
                rtol, atol = chosen.rtol, chosen.atol
                if host_checked and float(rtol) <= RTOL_MIN * (1 + 1e-6):
                    warnings.warn(
                        f"propagate: accuracy={accuracy:g} km needs rtol below "
                        f"{RTOL_MIN:g}, where float64 round-off takes over; using rtol "
                        f"{RTOL_MIN:g}, which may not reach the target "
                        f"(predicted {float(chosen.predicted_error):.3g} km).",
                        stacklevel=2,
                    )
            with in_graph_checks_off(host_checked):
                out = _solve_nonlinear(*main_solve(rtol, atol))
                if other_processes:
                    # The whole result on every process.
                    out = jax.tree.map(lambda x: jnp.asarray(gather(x)) if eqx.is_array(x)
                                       else x, out)
                ts_out, leader, relative, num_steps, result, (t_f, t_l) = out
            if rel_main.shape[0] != n or ts_main.shape[0] != n_times:
                ts_out, leader, relative, t_f = _cut_padding(ts_out, leader, relative, t_f,
                                                             ts_main.shape[0] - n_times, n)
            if throw and host_checked and result != diffrax.RESULTS.successful:
                raise eqx.EquinoxRuntimeError(f"propagate: {diffrax.RESULTS[result]}")
    if single:
        relative, t_f = relative[:, 0], t_f[0]
    rtol, atol = (jnp.asarray(x, dtype) for x in (rtol, atol))
    traj = Trajectory(ts_out, leader, relative, num_steps, result, t_f, t_l, rtol, atol)
    if throw:
        traj = _raise_if_below_surface(traj, body)
    return traj


def shape_bucket(n: int) -> int:
    """The follower count an eager solve of `n` followers is compiled for: the next
    power of two up to 32, then multiples of 16 up to 256, above that `n` itself.
    Solves of 5 to 8 followers (or 17 to 32, 33 to 48, ...) then share one program,
    where each N compiled its own (~10-20 s). The extra followers cost little where
    the fixed costs per step dominate (benchmarks/bench_shapes.py, warm calls: at most
    1.15x, 17 followers compiled as 32); above 256 they would cost in proportion.
    (The output times are rounded up too: `time_bucket`.)"""
    if n <= 32:
        return 1 << max(n - 1, 0).bit_length() if n else 0
    if n > 256:
        return n
    return -(-n // 16) * 16


def time_bucket(t: int, n: int = 1) -> int:
    """The number of output times an eager solve of `t` times and `n` followers is
    compiled for: up to 256 followers, the next power of two up to 64, above that the
    next multiple of an eighth of the power of two below `t` (at most 1/8 more); above
    256 followers, where the outputs' memory grows with N as in `shape_bucket`, that
    finer rounding at every `t`. The extra times are copies of `ts[0]` put in front
    and cut from the result: the solution is saved there at the start, so they cost
    no step and change no state (the same steps and bit-identical states at 1 to 27
    extra times, with and without `step_to_outputs`; benchmarks/README.md). Padding
    at the end instead, with repeats of the last time, cost a step each."""
    if t <= 64 and n <= 256:
        return 1 << max(t - 1, 0).bit_length() if t else 0
    step = 1 << max(t.bit_length() - 4, 0)
    return -(-t // step) * step


@functools.partial(jax.jit, static_argnums=1)
def _pad_times(ts, total):
    """`ts` (T,) with `total - T` copies of `ts[0]` in front."""
    return jnp.concatenate([jnp.broadcast_to(ts[:1], (total - ts.shape[0],)), ts])


@functools.partial(jax.jit, static_argnums=(4, 5))
def _cut_padding(ts, leader, relative, t_f, front, n):
    # One dispatch (and one small compile per shape) for every cut: the padded times
    # at the front (time_bucket), the padded followers at the end (shape_bucket).
    return ts[front:], leader[front:], relative[front:, :n], t_f[:n]


def _pad_followers(rel, disturbance, total):
    """`rel` (N, 6) and the disturbance's per-follower leaves padded to `total` with
    copies of the last follower. A copy has the same dynamics, so it changes neither the
    step sizes (the error norm is the worst follower's) nor any other follower."""
    if total == rel.shape[0]:
        return rel, disturbance
    rel = _pad((rel,), total)[0]
    if disturbance is None or not disturbance.per_follower or disturbance.followers is None:
        return rel, disturbance
    followers = jax.tree_util.tree_map_with_path(
        lambda p, x: _pad((x,), total)[0] if disturbance._batched(p, x) else x,
        disturbance.followers,
    )
    return rel, eqx.tree_at(lambda d: d.followers, disturbance, followers)


# Below this many followers per device, splitting costs more than it saves. Measured
# (LEO, 10 orbits, rtol 1e-8, 2 CPU devices on 2 idle cores; 1 device / 2 devices):
# 32 followers 0.53x, 64 1.1x, 128 2.1x, 256 and 512 1.9x, 2048 1.9x.
MIN_FOLLOWERS_PER_DEVICE = 64


def _shard_devices(devices, n, host_checked):
    """The devices (a tuple, static for jit) to split `n` followers over, or None."""
    if devices is None:
        local = jax.local_devices()
        if not host_checked or len(local) < 2 or n < 2 * MIN_FOLLOWERS_PER_DEVICE:
            return None
        devices = local
    devices = tuple(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise ValueError(f"devices must be a non-empty sequence of jax devices, got {devices!r}")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices must not repeat a device, got {devices!r}")
    if len(devices) == 1 or n < len(devices):
        return None
    return devices


def _all_concrete(*trees) -> bool:
    leaves = jax.tree_util.tree_leaves(trees)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves) and not any(
        isinstance(m, diffrax.TqdmProgressMeter) for m in trees
    )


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
