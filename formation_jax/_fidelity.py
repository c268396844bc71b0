"""How far each linear model's relative positions drift from the nonlinear J2 model."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._elements import leader_elements
from ._propagate import Trajectory, propagate
from ._reference_models import (
    hcw_stm,
    kepler_reference,
    schweighart_sedwick_solution,
    yamanaka_ankersen_stm,
)
from ._relative import lvlh_angular_velocity
from ._validate import check_times

MODELS = ("linear", "hcw", "ss", "ya")
"""Model names understood by `fidelity_study`: the library's linearized J2 model, and
Hill-Clohessy-Wiltshire, Schweighart-Sedwick and Yamanaka-Ankersen."""


class ModelFidelity(NamedTuple):
    """One model's prediction and its position error against the nonlinear model.

    - `relative`: the model's LVLH relative states, km and km/s, `(T, *N, 6)`.
    - `error`: position error |rho_model - rho_nonlinear|, km, `(T, *N)`.
    - `max_per_orbit`, `rms_per_orbit`: the error's maximum and RMS over the output
      times within each orbit of the leader, km, `(orbits, *N)`.
    """

    relative: Array
    error: Array
    max_per_orbit: Array
    rms_per_orbit: Array


class FidelityStudy(NamedTuple):
    """Result of `fidelity_study`: output times `ts` (s), the leader's osculating
    `period` (s), orbit index of each time `orbit` `(T,)`, the nonlinear `reference`
    trajectory and, per model name, a `ModelFidelity`."""

    ts: Array
    period: Array
    orbit: np.ndarray
    reference: Trajectory
    models: dict


def predict_relative(
    model: str,
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    body: Body = EARTH,
    **propagate_kwargs,
) -> Float[Array, "T *N 6"]:
    """Relative states at `ts` predicted by one model from the same initial states.

    The classical models take their reference orbit from the leader's osculating
    elements at `ts[0]`: HCW the mean motion sqrt(mu / a^3); Schweighart-Sedwick a
    circular orbit of radius a at the leader's inclination, with the leader's argument
    of latitude as its phase; Yamanaka-Ankersen the Keplerian orbit (a, e, nu). Their
    frames rotate about the orbit normal only, so their initial velocity is
    re-expressed for such a frame (plus w_x x rho, with w_x the J2 leader frame's roll
    rate), which gives every model the same inertial initial state; the velocities they
    return are in their own frame's convention.
    `"linear"` and `"nonlinear"` use `propagate`, with `propagate_kwargs`.
    """
    leader0, rel0, ts = jnp.asarray(leader0), jnp.asarray(rel0), jnp.asarray(ts)
    if model in ("linear", "nonlinear"):
        return propagate(leader0, rel0, ts, model=model, body=body, **propagate_kwargs).relative
    a, _, inc, _, _, _ = leader_elements(leader0, body)
    dt = ts - ts[0]
    # The classical models' frames turn about the orbit normal only. Starting them from
    # the same inertial relative velocity means adding the J2 frame's roll w_x x rho;
    # skipping it put 20 m/orbit of spurious along-track drift into a 1 km cross-track
    # offset (LEO, i = 45 deg, theta = 0.9 rad).
    w_x = lvlh_angular_velocity(leader0, body)[0]
    y0, z0 = rel0[..., 1], rel0[..., 2]
    rel0 = rel0.at[..., 4].add(-w_x * z0).at[..., 5].add(w_x * y0)
    if model == "hcw":
        stm = hcw_stm(dt, jnp.sqrt(body.mu / a**3))
    elif model == "ya":
        stm = yamanaka_ankersen_stm(dt, kepler_reference(leader0, body))
    elif model == "ss":
        one = lambda r: schweighart_sedwick_solution(r, dt, a, inc, body, u0=leader0[5])  # noqa: E731
        return one(rel0) if rel0.ndim == 1 else jax.vmap(one, out_axes=1)(rel0)
    else:
        raise ValueError(f"model must be one of {MODELS + ('nonlinear',)}, got {model!r}")
    return jnp.einsum("tij,...j->t...i", stm, rel0)


def fidelity_study(
    leader0: Float[ArrayLike, "6"],
    rel0: Float[ArrayLike, "*N 6"],
    ts: Float[ArrayLike, " T"],
    models=MODELS,
    body: Body = EARTH,
    **propagate_kwargs,
) -> FidelityStudy:
    """Propagate the same formation with several models and measure each one's
    position error against the nonlinear J2 model.

    **Arguments:** `leader0` `(6,)`, `rel0` `(N, 6)` or `(6,)`, `ts` `(T,)` as for
    `propagate`; `models`, names from `MODELS`; `body`; `propagate_kwargs` go to both
    `propagate` calls (e.g. `rtol`).

    **Returns:** a `FidelityStudy`. An orbit is the leader's osculating period at
    `ts[0]`; output times are binned by the orbit they fall in (a time exactly at the
    end of the last orbit counts in it), so the per-orbit statistics are as fine as the
    output grid.
    """
    leader0, rel0 = jnp.asarray(leader0), jnp.asarray(rel0)
    ts = check_times(ts)
    reference = propagate(leader0, rel0, ts, body=body, **propagate_kwargs)
    a = leader_elements(leader0, body)[0]
    period = 2 * jnp.pi * jnp.sqrt(a**3 / body.mu)
    elapsed = np.asarray((ts - ts[0]) / period)
    orbits = max(int(np.ceil(elapsed[-1] - 1e-9)), 1)
    orbit = np.minimum(np.floor(elapsed).astype(int), orbits - 1)
    out = {}
    for name in models:
        rel = predict_relative(name, leader0, rel0, ts, body, **propagate_kwargs)
        err = jnp.linalg.norm(rel[..., :3] - reference.relative[..., :3], axis=-1)
        seg = jnp.asarray(orbit)
        mx = jax.ops.segment_max(err, seg, num_segments=orbits)
        count = jax.ops.segment_sum(jnp.ones_like(seg, err.dtype), seg, num_segments=orbits)
        ms = jax.ops.segment_sum(err**2, seg, num_segments=orbits)
        count = count.reshape((orbits,) + (1,) * (err.ndim - 1))
        out[name] = ModelFidelity(rel, err, mx, jnp.sqrt(ms / count))
    return FidelityStudy(ts, period, orbit, reference, out)
