"""Secular drift and geometry of a relative orbit under J2, from a least-squares fit in
the leader's two mean phases.

Why two phases. Under J2 a follower's relative motion is quasi-periodic with two
fundamental rates of the leader's mean orbit: the in-plane (anomalistic) rate M_dot, at
which the relative ellipse (set by the eccentricity-vector difference, which turns with
the perigee) repeats, and the draconitic rate u_dot = M_dot + argp_dot, at which the
cross-track oscillation (set by the tilt of the follower's plane) and the J2
short-period terms repeat. With eps = argp_dot / u_dot (~1e-3 in LEO) the in-plane phase
is (1 - eps) u. A fit in harmonics of u alone cannot follow the in-plane ellipse as it
turns against u: even with a first-order (u - u_m) cos u term, the residual of the
turning, of order eps^2 rho u^2, is not orthogonal to the slope column and leaks into it,
a bias of order 2 pi eps^2 rho per orbit that no horizon removes (measured up to
0.15 m/orbit in truth for a few-km formation at e ~ 0.01).

What is fitted. With phi = phi0 + M_dot (t - t0) (in-plane), psi = phi0 + u_dot (t - t0)
(draconitic), tau = M_dot (t - t0) / 2 pi (anomalistic orbits since the start), and
phi0 = mean minus osculating argument of latitude of the leader at t0 (so that phases
refer to "u since the start" as a user measures it), each in-plane coordinate q in
(x, y) is fitted with

    q = c + b tau + sum_{k=1..K} (a_k + a'_k tau) cos k phi + (s_k + s'_k tau) sin k phi
                  + sum_{k=1..3} (cos k psi, sin k psi)

(the modulated terms tau cos k phi, tau sin k phi carry the r(f)-weighted along-track
drift of an eccentric leader, where a drifting follower's y grows like t r(f), and
absorb first-order errors of the rates), and z with

    z = c + b tau + sum_{k=1..3} (cos k psi, sin k psi) + tau (A cos psi + B sin psi).

Why it is unbiased. Every term of the motion at first order in J2, e and the separation
lies in the span of these columns: the in-plane ellipse at exactly (1 - eps) u, the
cross-track oscillation at u with its amplitude growth, J2 short-period terms at
harmonics of u; what is left (products at mixed frequencies, second order) is small and
oscillating, and its projection on the slope column shrinks with the horizon instead of
staying. The along-track drift is b of the y fit, in km per anomalistic orbit: the
change per orbit of the orbit-averaged along-track position, which for an eccentric
leader is the meaningful "per orbit". Where eps is so small over the horizon that u and
(1 - eps) u cannot be told apart (near the critical inclination), the u harmonics are
dropped from the in-plane fit: the phi terms then represent them. The cross-track drift
is |(A, B)|, the rate at which the cross-track oscillation itself moves, km per orbit:
the drift an inclination difference causes and that no initial condition removes.

The rates come from the leader's first-order Brouwer mean elements (errors ~J2^2 of the
rates, absorbed by the modulated terms). The basis depends only on the leader and the
sample times, so a design loop computes the projector once (`drift_projector`).
"""

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._elements import leader_elements
from ._mean_elements import j2_secular_rates, osculating_to_mean, true_to_mean_anomaly
from ._validate import check_last_axis, require_finite

_U_HARMONICS = 3
# Below this much separation of u and (1 - eps) u over the horizon (rad) the u
# harmonics are redundant with the in-plane ones and are left out of the in-plane fit.
_MIN_PHASE_SPLIT = 0.05


class FittedGeometry(NamedTuple):
    """First-harmonic geometry of a relative orbit at the start of the horizon, in the
    convention

        x = x_amplitude sin(phi + x_phase),  y = y_offset + y_amplitude cos(phi + y_phase),
        z = z_amplitude sin(psi + z_phase)

    with phi and psi the leader's in-plane and draconitic phases since the start (both
    equal to the leader's argument of latitude since the start, in the mean, at first;
    see the module notes). Km and rad; a projected circular orbit of radius rho and phase
    alpha has x_amplitude = rho/2, y_amplitude = z_amplitude = rho and all phases alpha.
    Each field has the batch shape of the fitted followers.
    """

    x_amplitude: Array
    x_phase: Array
    y_amplitude: Array
    y_phase: Array
    y_offset: Array
    z_amplitude: Array
    z_phase: Array


class Drift(NamedTuple):
    """Secular drift of followers and their fitted geometry.

    **Fields:**

    - `along_track`: along-track drift, km per anomalistic orbit (signed): the change per
      orbit of the orbit-averaged along-track position.
    - `cross_track`: drift of the cross-track oscillation, km per orbit (>= 0).
    - `radial`: secular radial drift, km per orbit.
    - `geometry`: a `FittedGeometry` (at the start of the horizon).
    - `rms_residual`: RMS misfit of (x, y, z), km, `(*N, 3)`; small when the model fits.
    - `shear_per_orbit`: rad per orbit by which the in-plane phase falls behind the
      cross-track one (2 pi eps; the slow J2 shear of a PCO), a scalar.
    """

    along_track: Array
    cross_track: Array
    radial: Array
    geometry: FittedGeometry
    rms_residual: Array
    shear_per_orbit: Array


class DriftPhases(NamedTuple):
    """The leader's phases at the samples (see the module notes): `phi` (in-plane) and
    `psi` (draconitic), rad; `tau`, anomalistic orbits since the start; `shear`, rad
    per orbit; `harmonics`, the number K of in-plane harmonics; `split`, whether the
    draconitic harmonics enter the in-plane fit."""

    phi: Array
    psi: Array
    tau: Array
    shear: Array
    harmonics: int
    split: bool


def in_plane_harmonics(e: float) -> int:
    """Number of in-plane harmonics for a leader of eccentricity `e`: 3 for near-circular
    orbits, more as e grows (the Fourier series of an eccentric orbit in time decays
    like exp(-k (ln((1 + eta)/e) - eta)), eta = sqrt(1 - e^2); enough terms for 1e-4,
    at most 24)."""
    e = float(e)
    if e < 0.05:
        return 3
    eta = np.sqrt(1 - e * e)
    decay = np.log((1 + eta) / e) - eta
    return int(min(24, max(3, np.ceil(np.log(1e4) / decay))))


def drift_phases(
    ts: Float[ArrayLike, " T"],
    leader0: Float[ArrayLike, "6"],
    body: Body = EARTH,
    harmonics: int | None = None,
) -> DriftPhases:
    """The leader's in-plane and draconitic phases at times `ts` (s), from its mean
    elements at `ts[0]` (`leader0`, the leader state at that time). Concrete inputs."""
    ts = jnp.asarray(ts)
    phi, psi, tau, shear, e_mean, split_angle = _phases(ts, jnp.asarray(leader0, ts.dtype), body)
    if harmonics is None:
        harmonics = in_plane_harmonics(float(e_mean))
    split = bool(float(split_angle) > _MIN_PHASE_SPLIT)
    return DriftPhases(phi, psi, tau, shear, int(harmonics), split)


@eqx.filter_jit
def _phases(ts, leader0, body):
    a, e, inc, raan, argp, nu = leader_elements(leader0, body)
    am, em, im, raan_m, argp_m, m_m = osculating_to_mean(
        (a, e, inc, raan, argp, true_to_mean_anomaly(nu, e)), body
    )
    _, argp_dot, m_dot = j2_secular_rates(am, em, im, body)
    # Mean minus osculating argument of latitude at t0; the node's own shift moves the
    # in-plane origin by cos i of it (regular at i = 0 and 180 deg, where only the
    # combination is defined).
    d = argp_m + m_m - leader0[5] + jnp.cos(inc) * (raan_m - raan)
    phi0 = jnp.arctan2(jnp.sin(d), jnp.cos(d))
    dt = ts - ts[0]
    phi = phi0 + m_dot * dt
    psi = phi0 + (m_dot + argp_dot) * dt
    tau = m_dot * dt / (2 * jnp.pi)
    shear = 2 * jnp.pi * argp_dot / m_dot
    return phi, psi, tau, shear, em, jnp.abs(argp_dot) * dt[-1]


def anomalistic_period(leader0: Float[ArrayLike, "6"], body: Body = EARTH) -> float:
    """Period of the in-plane relative motion, s: 2 pi / M_dot of the leader's first-order
    mean orbit (the anomalistic period; under J2 ~1e-3 shorter or longer than the
    draconitic one). Means of the along-track position over windows of exactly this
    length are free of the turning in-plane ellipse. Concrete `leader0`, `(6,)`."""
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    ts = jnp.zeros(2, dtype=jnp.result_type(leader0.dtype, float)).at[1].set(1.0)
    tau = _phases(ts, leader0.astype(ts.dtype), body)[2]
    return float(1.0 / tau[1])


def refine_phases(phases: DriftPhases, leader: Float[ArrayLike, "T 6"]) -> DriftPhases:
    """`phases` with the draconitic rate measured from the leader's own trajectory
    (states at the same times): the mean slope of its argument of latitude theta (the
    cross-track oscillation runs with theta, measured from the node, which leader and
    follower share), fitted with the in-plane harmonics its eccentricity and J2 put into
    it. The first-order mean elements give the rate to ~J2^2 (at i = 0 a ~1e-5 error,
    ~0.06 m/orbit of spurious cross-track drift per km); the measured one is far better.
    The in-plane rate follows as the measured one minus the perigee rate (whose own
    error, ~J2 of argp_dot, is negligible)."""
    return _refine(phases, jnp.asarray(leader))


@eqx.filter_jit
def _refine(phases, leader):
    theta = jnp.unwrap(leader[:, 5] - leader[0, 5])
    in_plane, _ = drift_basis(phases)
    # Slope per unit tau, rad: 2 pi u_dot / M_dot_assumed.
    ratio = (_projector(in_plane, phases.tau) @ theta)[1] / (2 * jnp.pi)
    argp_ratio = phases.shear / (2 * jnp.pi)  # argp_dot / M_dot_assumed
    scale = ratio - argp_ratio  # M_dot_new / M_dot_assumed
    tau = phases.tau * scale
    phi0 = phases.phi[0]
    return DriftPhases(
        phi0 + 2 * jnp.pi * tau,
        phi0 + 2 * jnp.pi * phases.tau * ratio,
        tau,
        phases.shear / scale,
        phases.harmonics,
        phases.split,
    )


def _harmonics(angle, kmax, kmin=1):
    cols = []
    for k in range(kmin, kmax + 1):
        cols += [jnp.cos(k * angle), jnp.sin(k * angle)]
    return cols


def drift_basis(phases: DriftPhases) -> tuple[Array, Array]:
    """Design matrices `(in_plane (T, P), cross (T, Q))` of the fit (module notes).
    Column order: in-plane 1, tau, then (cos k phi, sin k phi, tau cos k phi,
    tau sin k phi) for k = 1..K, then the u harmonics if split; cross-track 1, tau,
    (cos k psi, sin k psi) k = 1..3, tau cos psi, tau sin psi."""
    phi, psi, tau = phases.phi, phases.psi, phases.tau
    ones = jnp.ones_like(tau)
    cols = [ones, tau]
    for k in range(1, phases.harmonics + 1):
        c, s = jnp.cos(k * phi), jnp.sin(k * phi)
        cols += [c, s, tau * c, tau * s]
    if phases.split:
        cols += _harmonics(psi, _U_HARMONICS)
    in_plane = jnp.stack(cols, axis=-1)
    cross = jnp.stack(
        [ones, tau, *_harmonics(psi, _U_HARMONICS), tau * jnp.cos(psi), tau * jnp.sin(psi)],
        axis=-1,
    )
    return in_plane, cross


def _projector(basis, tau):
    # Columns with tau grow to the horizon: scale them to O(1) for the pseudo-inverse.
    span = jnp.maximum(jnp.max(jnp.abs(tau)), 1.0)
    scale = jnp.where(jnp.max(jnp.abs(basis), axis=0) > 1.5, span, 1.0)
    return jnp.linalg.pinv(basis / scale) / scale[:, None]


def drift_projector(phases: DriftPhases) -> tuple[Array, Array]:
    """Least-squares projectors `(in_plane (P, T), cross (Q, T))`: coefficients are
    projector @ samples. They depend only on the leader and the times, so a design loop
    that keeps the leader fixed computes them once."""
    in_plane, cross = drift_basis(phases)
    return _projector(in_plane, phases.tau), _projector(cross, phases.tau)


def drift_from_projector(
    projectors: tuple[Array, Array],
    bases: tuple[Array, Array],
    rel: Float[ArrayLike, "T *N 6"],
    shear: ArrayLike = 0.0,
) -> Drift:
    """`drift` with the projectors and bases of `drift_projector`/`drift_basis` given,
    for loops that reuse them. `rel` is `(T, *N, 6)`; only positions are used."""
    rel = jnp.asarray(rel)
    pos = jnp.moveaxis(rel[..., :3], 0, -1)  # (*N, 3, T)
    (p_in, p_z), (b_in, b_z) = projectors, bases
    cx = jnp.einsum("pt,...t->...p", p_in, pos[..., 0, :])
    cy = jnp.einsum("pt,...t->...p", p_in, pos[..., 1, :])
    cz = jnp.einsum("pt,...t->...p", p_z, pos[..., 2, :])
    fitted = jnp.stack(
        [
            jnp.einsum("tp,...p->...t", b_in, cx),
            jnp.einsum("tp,...p->...t", b_in, cy),
            jnp.einsum("tp,...p->...t", b_z, cz),
        ],
        axis=-2,
    )
    rms = jnp.sqrt(jnp.mean((fitted - pos) ** 2, axis=-1))
    # A sin(phi + p) = A sin p cos phi + A cos p sin phi
    x_amp, x_phase = jnp.hypot(cx[..., 2], cx[..., 3]), jnp.arctan2(cx[..., 2], cx[..., 3])
    z_amp, z_phase = jnp.hypot(cz[..., 2], cz[..., 3]), jnp.arctan2(cz[..., 2], cz[..., 3])
    # B cos(phi + p) = B cos p cos phi - B sin p sin phi
    y_amp, y_phase = jnp.hypot(cy[..., 2], cy[..., 3]), jnp.arctan2(-cy[..., 3], cy[..., 2])
    geometry = FittedGeometry(x_amp, x_phase, y_amp, y_phase, cy[..., 0], z_amp, z_phase)
    return Drift(
        along_track=cy[..., 1],
        cross_track=jnp.hypot(cz[..., -2], cz[..., -1]),
        radial=cx[..., 1],
        geometry=geometry,
        rms_residual=rms,
        shear_per_orbit=jnp.asarray(shear),
    )


def along_track_rows(projectors: tuple[Array, Array]) -> Array:
    """The row of the in-plane projector that gives the along-track drift (km per orbit
    per km of y), `(T,)`: the drift is linear in the samples."""
    return projectors[0][1]


def drift(
    ts: Float[ArrayLike, " T"],
    rel: Float[ArrayLike, "T *N 6"],
    leader0: Float[ArrayLike, "6"],
    body: Body = EARTH,
    *,
    harmonics: int | None = None,
    leader: Float[ArrayLike, "T 6"] | None = None,
) -> Drift:
    """Secular drift and first-harmonic geometry of followers over a horizon.

    **Arguments:**

    - `ts`: sample times, s, `(T,)`, increasing. At least ~2 orbits, and more than
      4 K + 4 samples per orbit (K in-plane harmonics: 3 for e < 0.05), are needed to
      separate drift from the oscillations; the longer the horizon, the better u and
      the in-plane phase (1 - eps) u are told apart.
    - `rel`: LVLH relative states at the same samples, `(T, *N, 6)`.
    - `leader0`: the leader state (r, vx, h, raan, inc, theta) at `ts[0]`, `(6,)`; its
      mean elements give the two phases (module notes). Concrete values.
    - `body`: central body.
    - `harmonics`: number of in-plane harmonics, by default from the leader's mean
      eccentricity (`in_plane_harmonics`).
    - `leader`: optionally the leader's states at `ts`, `(T, 6)`: the draconitic rate is
      then measured from them (`refine_phases`), which sharpens the cross-track drift.

    **Returns:** a `Drift` whose fields have shape `(*N)` (km per anomalistic orbit).
    """
    ts = require_finite(jnp.asarray(ts), "ts")
    rel = jnp.asarray(rel)
    check_last_axis(rel, 6, "rel")
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    if ts.ndim != 1 or rel.shape[0] != ts.shape[0]:
        raise ValueError(
            f"ts must be (T,) and rel (T, ..., 6) with the same T, got {ts.shape} and {rel.shape}"
        )
    if ts.shape[0] < 3 or not bool(jnp.all(jnp.diff(ts) > 0)):
        raise ValueError("ts must be strictly increasing with at least 3 samples")
    phases = drift_phases(ts, leader0, body, harmonics)
    if leader is not None:
        leader = jnp.asarray(leader)
        if leader.shape != (ts.shape[0], 6):
            raise ValueError(f"leader must have shape ({ts.shape[0]}, 6), got {leader.shape}")
        phases = refine_phases(phases, leader)
    n_orbits = float(phases.tau[-1])
    per_orbit = (ts.shape[0] - 1) / max(n_orbits, 1e-12)
    need = 4 * phases.harmonics + 4
    if n_orbits < 2 or per_orbit <= need:
        raise ValueError(
            f"drift needs at least 2 orbits and more than {need} samples per orbit "
            f"(K = {phases.harmonics} in-plane harmonics), got {n_orbits:.3g} orbits and "
            f"{per_orbit:.3g} samples per orbit"
        )
    return _fit(phases, rel)


@eqx.filter_jit
def _fit(phases, rel):
    return drift_from_projector(drift_projector(phases), drift_basis(phases), rel, phases.shear)


def trajectory_drift(traj, body: Body = EARTH, *, harmonics: int | None = None) -> Drift:
    """`drift` of a `Trajectory` over its whole span (times, relative states, its
    leader's initial state, and its leader's states for the draconitic rate)."""
    return drift(
        traj.ts, traj.relative, traj.leader[0], body, harmonics=harmonics, leader=traj.leader
    )
