"""Analytical initial conditions for a requested geometry: Hill/CW, Schweighart-Sedwick
and J2-invariant mean elements (Schaub & Alfriend 2001).

All take the leader state (r, vx, h, raan, inc, theta) at the initial time and a
`RelativeOrbit` (unbatched or with N followers) and return LVLH relative states
`(*N, 6)`, km and km/s. They are starting points: in the full nonlinear J2 model the
Hill/CW and Schweighart-Sedwick conditions drift by metres per orbit at 1 km, the
mean-element ones by centimetres; `design_bounded` removes what is left.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._elements import elements_to_eci, leader_elements, leader_mean_motion
from ._frames import check_leader
from ._geometry import RelativeOrbit
from ._mean_elements import (
    j2_secular_rates,
    mean_to_osculating,
    mean_to_true_anomaly,
    osculating_to_mean,
    true_to_mean_anomaly,
)
from ._reference_models import schweighart_sedwick_constants
from ._relative import relative_from_eci


def _check(leader0, geometry, body):
    if not isinstance(geometry, RelativeOrbit):
        raise ValueError(f"geometry must be a RelativeOrbit, got {type(geometry).__name__}")
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    return check_leader(leader0, body, "leader0")


def hcw_initial_conditions(
    leader0: Float[ArrayLike, "6"], geometry: RelativeOrbit, body: Body = EARTH
) -> Float[Array, "*N 6"]:
    """Hill-Clohessy-Wiltshire initial conditions: the geometry's positions at u = 0 and
    velocities of the CW solution with the leader's mean motion n = sqrt(mu/a^3), so
    that y'0 = -2 n x0 (no drift in the CW model)."""
    return _hcw(_check(leader0, geometry, body), geometry, body)


@eqx.filter_jit
def _hcw(leader0, geometry, body):
    return geometry.hill_state(leader_mean_motion(leader0, body))


def ss_initial_conditions(
    leader0: Float[ArrayLike, "6"], geometry: RelativeOrbit, body: Body = EARTH
) -> Float[Array, "*N 6"]:
    """Schweighart-Sedwick (2002) initial conditions: the geometry's positions at u = 0,
    the in-plane velocity of the SS solution (frequency n sqrt(1 - s)) and
    y'0 = -2 n c x0, which removes the drift of the SS linear J2 model. The SS constants
    (s, c, n) are those of the leader's semi-major axis and inclination."""
    return _ss(_check(leader0, geometry, body), geometry, body)


@eqx.filter_jit
def _ss(leader0, geometry, body):
    a, _, inc = leader_elements(leader0, body)[:3]
    s, c, n, _ = schweighart_sedwick_constants(a, inc, body)
    g = geometry
    x0 = g.radial_amplitude * jnp.sin(g.phase)
    return jnp.stack(
        [
            x0,
            g.along_offset + 2 * g.radial_amplitude * jnp.cos(g.phase),
            g.cross_amplitude * jnp.sin(g.cross_phase),
            g.radial_amplitude * n * jnp.sqrt(1 - s) * jnp.cos(g.phase),
            -2 * n * c * x0,
            g.cross_amplitude * n * jnp.cos(g.cross_phase),
        ],
        axis=-1,
    )


def j2_invariant_delta_a_circular(
    a: ArrayLike, inc: ArrayLike, delta_inc: ArrayLike, body: Body = EARTH
) -> Array:
    """Schaub & Alfriend's near-circular J2-invariance condition, km:

        delta_a = -7 J2 (Re^2 / a) sin i cos i delta_i

    which equalizes the mean along-track rate theta_dot + cos i Omega_dot of leader and
    follower to first order in J2 and in delta_i (rad)."""
    a, inc, delta_inc = jnp.asarray(a), jnp.asarray(inc), jnp.asarray(delta_inc)
    return -7 * body.j2 * body.radius**2 / a * jnp.sin(inc) * jnp.cos(inc) * delta_inc


def j2_invariant_conditions(
    a: ArrayLike, e: ArrayLike, inc: ArrayLike, delta_inc: ArrayLike, body: Body = EARTH
) -> tuple[Array, Array]:
    """Schaub & Alfriend's J2-invariance conditions for an eccentric reference orbit:
    the (delta_a km, delta_eta) that, with the inclination difference `delta_inc` (rad),
    give leader and follower equal mean node rates and equal mean argument-of-latitude
    rates, to first order in the differences (eta = sqrt(1 - e^2)). To leading order in
    J2 this is delta_eta = -(eta/4) tan i delta_i. Needs e > 0: a circular orbit cannot
    move eta to first order (use `j2_invariant_delta_a_circular`)."""
    a, e, inc, delta_inc = (jnp.asarray(x, dtype=float) for x in (a, e, inc, delta_inc))

    def rates(p):
        a_, eta_, inc_ = p
        raan_dot, argp_dot, m_dot = j2_secular_rates(a_, jnp.sqrt(1 - eta_**2), inc_, body)
        return jnp.stack([raan_dot, argp_dot + m_dot])

    def one(a, e, inc, di):
        p = jnp.stack([a, jnp.sqrt(1 - e**2), inc])
        jac = jax.jacfwd(rates)(p)
        sol = jnp.linalg.solve(jac[:, :2], -jac[:, 2] * di)
        return sol[0], sol[1]

    shape = jnp.broadcast_shapes(a.shape, e.shape, inc.shape, delta_inc.shape)
    args = [jnp.broadcast_to(x, shape).ravel() for x in (a, e, inc, delta_inc)]
    da, deta = jax.vmap(one)(*args)
    return da.reshape(shape), deta.reshape(shape)


def _along_rate(a, e, inc, cos_i_leader, body):
    raan_dot, argp_dot, m_dot = j2_secular_rates(a, e, inc, body)
    return argp_dot + m_dot + cos_i_leader * raan_dot


def _to_classical(a, theta, inc, q1, q2, raan):
    e = jnp.hypot(q1, q2)
    argp = jnp.arctan2(q2, q1)
    return a, e, inc, raan, argp, theta - argp


def mean_element_initial_conditions(
    leader0: Float[ArrayLike, "6"],
    geometry: RelativeOrbit,
    body: Body = EARTH,
    *,
    newton_iterations: int = 3,
) -> Float[Array, "*N 6"]:
    """J2-invariant initial conditions from mean elements (Schaub & Alfriend 2001).

    The leader's osculating elements are mapped to mean ones; the geometry gives the
    follower's mean element differences through the near-circular relative-orbit
    relations (x = da - a (dq1 cos th + dq2 sin th), y = a (dth + cos i dOmega) +
    2 a (dq1 sin th - dq2 cos th), z = a (di sin th - sin i dOmega cos th)), and the
    follower's mean semi-major axis is solved (Newton, nonlinear in the differences) so
    that its mean along-track rate theta_dot + cos i Omega_dot equals the leader's; to
    first order this is `j2_invariant_delta_a_circular`. Leader and follower mean
    elements are then both mapped to osculating ones and the relative state is their
    difference, so the map's own error largely cancels.

    Meant for near-circular leaders (the relative-orbit relations are first order in e).
    """
    leader0 = _check(leader0, geometry, body)
    if int(newton_iterations) != newton_iterations or newton_iterations < 0:
        raise ValueError(
            f"newton_iterations must be a non-negative integer, got {newton_iterations!r}"
        )
    return _mean_ic(leader0, geometry, body, int(newton_iterations))


@eqx.filter_jit
def _mean_ic(leader0, geometry, body, newton_iterations):
    a, e, inc, raan, argp, nu = leader_elements(leader0, body)
    osc = (a, e, inc, raan, argp, true_to_mean_anomaly(nu, e))
    am, em, im, raan_m, argp_m, m_m = osculating_to_mean(osc, body)
    q1, q2 = em * jnp.cos(argp_m), em * jnp.sin(argp_m)
    th_m = argp_m + m_m
    # u is measured from the start: phases relative to the leader's argument of latitude.
    th0 = leader0[5]
    g = geometry
    d_q1 = -g.radial_amplitude * jnp.sin(g.phase - th0) / am
    d_q2 = -g.radial_amplitude * jnp.cos(g.phase - th0) / am
    d_inc = g.cross_amplitude * jnp.cos(g.cross_phase - th0) / am
    d_raan = -g.cross_amplitude * jnp.sin(g.cross_phase - th0) / (am * jnp.sin(im))
    d_th = g.along_offset / am - jnp.cos(im) * d_raan
    e_f = jnp.hypot(q1 + d_q1, q2 + d_q2)
    target = _along_rate(am, em, im, jnp.cos(im), body)
    a_f = am + j2_invariant_delta_a_circular(am, im, d_inc, body)
    rate = jax.grad(lambda a_: _along_rate(a_, e_f, im + d_inc, jnp.cos(im), body).sum())
    for _ in range(newton_iterations):
        a_f = a_f - (_along_rate(a_f, e_f, im + d_inc, jnp.cos(im), body) - target) / rate(a_f)

    leader_mean = (am, em, im, raan_m, argp_m, m_m)
    follower_mean = _to_classical(
        a_f, th_m + d_th, im + d_inc, q1 + d_q1, q2 + d_q2, raan_m + d_raan
    )
    r_l, v_l = _eci_from_mean(leader_mean, body)
    r_f, v_f = _eci_from_mean(follower_mean, body)
    return relative_from_eci(r_l, v_l, r_f, v_f, body)


def _eci_from_mean(mean, body):
    a, e, inc, raan, argp, m = mean_to_osculating(mean, body)
    return elements_to_eci(a, e, inc, raan, argp, mean_to_true_anomaly(m, e), body)


def initial_conditions(
    leader0: Float[ArrayLike, "6"],
    geometry: RelativeOrbit,
    method: str = "mean",
    body: Body = EARTH,
) -> Float[Array, "*N 6"]:
    """Analytical initial conditions by name: `"hcw"`, `"ss"` or `"mean"`."""
    table = {
        "hcw": hcw_initial_conditions,
        "ss": ss_initial_conditions,
        "mean": mean_element_initial_conditions,
    }
    if method not in table:
        raise ValueError(f"method must be one of {sorted(table)}, got {method!r}")
    return table[method](leader0, geometry, body)
