"""Mean <-> osculating classical elements to first order in J2, and the secular J2 rates.

The map is the short-period part of Brouwer's first-order theory in the form of Schaub &
Junkins, *Analytical Mechanics of Space Systems*, App. F (Brouwer with Lyddane's
rearrangement, so that nothing divides by e and near-circular orbits are regular).
Brouwer's long-period terms are left out: for J2 alone they are proportional to e,
constant over a design horizon (they turn with the perigee, ~1e-3 of the orbit rate),
and singular at the critical inclination. The same function maps mean to osculating
elements with gamma_2 = +J2 (Re/a)^2 / 2 and, to first order, back with the sign
flipped.

Elements are `(a, e, i, raan, argp, M)`: km and rad, with the MEAN anomaly M.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._body import EARTH, Body


def true_to_mean_anomaly(nu: ArrayLike, e: ArrayLike) -> Array:
    """Mean anomaly (rad) from the true anomaly `nu` and eccentricity `e` (< 1)."""
    nu, e = jnp.asarray(nu), jnp.asarray(e)
    ecc_anom = 2 * jnp.arctan2(jnp.sqrt(1 - e) * jnp.sin(nu / 2), jnp.sqrt(1 + e) * jnp.cos(nu / 2))
    return ecc_anom - e * jnp.sin(ecc_anom)


def eccentric_anomaly(m: ArrayLike, e: ArrayLike, iterations: int = 12) -> Array:
    """Eccentric anomaly (rad) from the mean anomaly by Newton's method on Kepler's
    equation, continuous in `m` (revolutions kept). A fixed number of iterations keeps it
    differentiable in both modes and jittable; 12 converge to machine precision for
    e < 0.9, 20 for e < 0.99."""
    m, e = jnp.broadcast_arrays(jnp.asarray(m), jnp.asarray(e))

    def newton(_, ecc_anom):
        return ecc_anom - (ecc_anom - e * jnp.sin(ecc_anom) - m) / (1 - e * jnp.cos(ecc_anom))

    return jax.lax.fori_loop(0, iterations, newton, m + e * jnp.sin(m))


def mean_to_true_anomaly(m: ArrayLike, e: ArrayLike, iterations: int = 12) -> Array:
    """True anomaly (rad), in (-pi, pi], from the mean anomaly (see `eccentric_anomaly`)."""
    m, e = jnp.broadcast_arrays(jnp.asarray(m), jnp.asarray(e))
    ecc_anom = eccentric_anomaly(m, e, iterations)
    return 2 * jnp.arctan2(
        jnp.sqrt(1 + e) * jnp.sin(ecc_anom / 2), jnp.sqrt(1 - e) * jnp.cos(ecc_anom / 2)
    )


def _short_period_map(elements, gamma2):
    """Add the first-order J2 short-period terms, scaled by `gamma2`, to `elements`."""
    a, e, inc, raan, argp, m = (jnp.asarray(x) for x in elements)
    eta = jnp.sqrt(1 - e**2)
    g2p = gamma2 / eta**4
    f = mean_to_true_anomaly(m, e)
    th = jnp.cos(inc)
    th2 = th**2
    sin_i = jnp.sin(inc)
    a_r = (1 + e * jnp.cos(f)) / eta**2
    cf = jnp.cos(f)
    c2wf2 = jnp.cos(2 * argp + 2 * f)
    s2wf2 = jnp.sin(2 * argp + 2 * f)
    c2wf, s2wf = jnp.cos(2 * argp + f), jnp.sin(2 * argp + f)
    c2wf3, s2wf3 = jnp.cos(2 * argp + 3 * f), jnp.sin(2 * argp + 3 * f)
    center = f - m + e * jnp.sin(f)  # equation of the centre, plus e sin f

    da = a * gamma2 * ((3 * th2 - 1) * (a_r**3 - 1 / eta**3) + 3 * (1 - th2) * a_r**3 * c2wf2)
    cubic = 3 * cf + 3 * e * cf**2 + e**2 * cf**3
    de = (
        0.5
        * eta**2
        * (
            gamma2
            * (
                (3 * th2 - 1) / eta**6 * (e * eta + e / (1 + eta) + cubic)
                + 3 * (1 - th2) / eta**6 * (e + cubic) * c2wf2
            )
            - g2p * (1 - th2) * (3 * c2wf + c2wf3)
        )
    )
    di = 0.5 * g2p * th * sin_i * (3 * c2wf2 + 3 * e * c2wf + e * c2wf3)
    sin_sum = 3 * s2wf2 + 3 * e * s2wf + e * s2wf3
    draan = -0.5 * g2p * th * (6 * center - sin_sum)
    dlam = 0.25 * g2p * (-6 * (1 - 5 * th2) * center + (3 - 5 * th2) * sin_sum) + draan
    aer2 = (a_r * eta) ** 2
    e_dm = (
        -0.25
        * g2p
        * eta**3
        * (
            2 * (3 * th2 - 1) * (aer2 + a_r + 1) * jnp.sin(f)
            + 3 * (1 - th2) * ((-aer2 - a_r + 1) * s2wf + (aer2 + a_r + 1 / 3) * s2wf3)
        )
    )

    # Rebuild e and M, i and raan from vector components, so that small e and small i
    # stay regular.
    d1 = (e + de) * jnp.sin(m) + e_dm * jnp.cos(m)
    d2 = (e + de) * jnp.cos(m) - e_dm * jnp.sin(m)
    m_new = jnp.arctan2(d1, d2)
    e_new = jnp.hypot(d1, d2)
    # Prograde: sin(i/2) e^{i raan} is regular at i = 0 and the mean longitude
    # M + argp + raan is the defined angle. Retrograde: cos(i/2) e^{i raan} is regular at
    # i = 180 deg, where only M + argp - raan is defined. (Using the prograde form near
    # 180 deg puts the node correction in quadrature with sin(i/2) ~ 1 and loses i.)
    retro = jnp.cos(inc) < 0
    half = jnp.where(retro, jnp.cos(inc / 2), jnp.sin(inc / 2))
    d_half = jnp.where(retro, -jnp.sin(inc / 2), jnp.cos(inc / 2)) * di / 2
    d3 = (half + d_half) * jnp.sin(raan) + half * draan * jnp.cos(raan)
    d4 = (half + d_half) * jnp.cos(raan) - half * draan * jnp.sin(raan)
    raan_new = jnp.arctan2(d3, d4)
    size = jnp.clip(jnp.hypot(d3, d4), 0.0, 1.0)
    inc_new = jnp.where(retro, 2 * jnp.arccos(size), 2 * jnp.arcsin(size))
    sign = jnp.where(retro, -1.0, 1.0)
    lam_new = m + argp + sign * raan + dlam + (sign - 1) * draan
    # Keep the node and perigee near their inputs (atan2 wraps them).
    raan_new = raan + jnp.arctan2(jnp.sin(raan_new - raan), jnp.cos(raan_new - raan))
    m_new = m + jnp.arctan2(jnp.sin(m_new - m), jnp.cos(m_new - m))
    argp_new = lam_new - m_new - sign * raan_new
    return a + da, e_new, inc_new, raan_new, argp_new, m_new


def mean_to_osculating(elements, body: Body = EARTH):
    """Osculating elements from Brouwer mean elements, first order in J2 (short-period
    terms; see the module notes).

    **Arguments:** `elements = (a, e, i, raan, argp, M)` in km and rad, each broadcastable
    to `(*batch)`; M is the mean anomaly.

    **Returns:** the osculating `(a, e, i, raan, argp, M)`, each `(*batch)`.
    """
    gamma2 = 0.5 * body.j2 * (body.radius / jnp.asarray(elements[0])) ** 2
    return _short_period_map(elements, gamma2)


def osculating_to_mean(elements, body: Body = EARTH):
    """Brouwer mean elements from osculating ones: the inverse of `mean_to_osculating`
    to first order in J2 (error ~J2^2, a few metres in a in LEO).

    Same arguments and return layout as `mean_to_osculating`.
    """
    gamma2 = -0.5 * body.j2 * (body.radius / jnp.asarray(elements[0])) ** 2
    return _short_period_map(elements, gamma2)


def j2_secular_rates(a: ArrayLike, e: ArrayLike, inc: ArrayLike, body: Body = EARTH):
    """First-order secular J2 rates of mean elements, rad/s.

    **Returns:** `(raan_dot, argp_dot, mean_anomaly_dot)`, each broadcast over the inputs
    (mean a in km, e, i in rad):

        raan_dot = -(3/2) J2 n (Re/p)^2 cos i
        argp_dot = (3/4) J2 n (Re/p)^2 (5 cos^2 i - 1)
        M_dot    = n + (3/4) J2 n (Re/p)^2 sqrt(1 - e^2) (3 cos^2 i - 1)
    """
    a, e, inc = jnp.asarray(a), jnp.asarray(e), jnp.asarray(inc)
    n = jnp.sqrt(body.mu / a**3)
    eta = jnp.sqrt(1 - e**2)
    q = body.j2 * (body.radius / (a * eta**2)) ** 2 * n
    c2 = jnp.cos(inc) ** 2
    return -1.5 * q * jnp.cos(inc), 0.75 * q * (5 * c2 - 1), n + 0.75 * q * eta * (3 * c2 - 1)
