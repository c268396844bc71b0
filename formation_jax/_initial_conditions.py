"""Analytical initial conditions for a requested geometry: Hill/CW, Schweighart-Sedwick
and J2-invariant mean elements (Schaub & Alfriend 2001).

All take the leader state (r, vx, h, raan, inc, theta) at the initial time and a
`RelativeOrbit` (unbatched or with N followers) and return LVLH relative states
`(*N, 6)`, km and km/s. They are starting points: in the full nonlinear J2 model the
Hill/CW and Schweighart-Sedwick conditions drift by metres per orbit at 1 km (more
around an eccentric leader, which they do not model), the mean-element ones by
millimetres to decimetres per orbit (the first-order mean map's J2^2 error in the mean
semi-major axis); `design_bounded` removes what is left. Every method first checks that
the geometry can be produced around the leader (`check_geometry`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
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

# Largest separation, as a fraction of the leader's semi-major axis, for which a
# relative orbit of this kind (first order in rho / a) is still what the request means.
_MAX_SIZE_FRACTION = 0.05


def _check(leader0, geometry, body):
    if not isinstance(geometry, RelativeOrbit):
        raise ValueError(f"geometry must be a RelativeOrbit, got {type(geometry).__name__}")
    leader0 = jnp.asarray(leader0)
    if leader0.shape != (6,):
        raise ValueError(f"leader0 must have shape (6,), got shape {leader0.shape}")
    leader0 = check_leader(leader0, body, "leader0")
    check_geometry(leader0, geometry, body)
    return leader0


def check_geometry(leader0, geometry: RelativeOrbit, body: Body = EARTH) -> None:
    """Raise `ValueError` where the requested relative orbit cannot be produced around
    this leader: a size not small compared with the orbit (its largest separation,
    2 A + |y_c| + B, above 5 % of the leader's semi-major axis: the relative-orbit
    geometry is first order in rho / a), or a follower whose radial excursion reaches
    the body's surface at the leader's perigee. Runs on concrete values only (under a
    trace it does nothing)."""
    values = (
        leader0,
        geometry.radial_amplitude,
        geometry.cross_amplitude,
        geometry.along_offset,
        body.mu,
        body.radius,
    )
    if any(isinstance(v, jax.core.Tracer) for v in values):
        return
    lead = np.asarray(leader0, dtype=float)
    r, vx, h = lead[0], lead[1], lead[2]
    mu, radius = float(body.mu), float(body.radius)
    p = h * h / mu
    ecc = np.hypot(p / r - 1.0, vx * h / mu)
    a = p / (1 - ecc * ecc)
    amp = np.abs(np.asarray(geometry.radial_amplitude, dtype=float))
    size = (
        2 * amp
        + np.abs(np.asarray(geometry.along_offset, dtype=float))
        + np.abs(np.asarray(geometry.cross_amplitude, dtype=float))
    )
    limit = _MAX_SIZE_FRACTION * a
    if np.any(size > limit):
        worst = float(np.max(size))
        raise ValueError(
            f"geometry: largest separation {worst:.6g} km is not small compared with the "
            f"leader's orbit (semi-major axis {a:.6g} km); a bounded relative orbit of "
            f"this kind is defined to first order in separation / a, so keep it below "
            f"{100 * _MAX_SIZE_FRACTION:g} % of a ({limit:.6g} km)"
        )
    lowest = a * (1 - ecc) - float(np.max(amp, initial=0.0))
    if lowest <= radius:
        raise ValueError(
            f"geometry: the follower's radial excursion ({float(np.max(amp)):.6g} km) "
            f"below the leader's perigee radius ({a * (1 - ecc):.6g} km) reaches the "
            f"body's surface (radius {radius:.6g} km)"
        )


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


def _along_rate(a, e2, cos_i, cos_i_leader, body):
    # Mean along-track rate theta_dot + cos(i_leader) raan_dot (J2 secular, first
    # order), written with e^2 so that it stays differentiable at e = 0.
    n = jnp.sqrt(body.mu / a**3)
    eta2 = 1 - e2
    q = body.j2 * (body.radius / (a * eta2)) ** 2 * n
    c2 = cos_i**2
    raan_dot = -1.5 * q * cos_i
    argp_dot = 0.75 * q * (5 * c2 - 1)
    m_dot = n + 0.75 * q * jnp.sqrt(eta2) * (3 * c2 - 1)
    return argp_dot + m_dot + cos_i_leader * raan_dot


def _rot3(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _rot1(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def _tilt(wx, wy):
    """Rotation by the small vector (wx, wy, 0) (Rodrigues), written so that it is
    smooth at zero: the follower's plane is the leader's turned about its node line by
    wx and about the in-plane axis 90 deg ahead by wy. This parametrization of the
    plane difference has no 1/sin i, so equatorial leaders are regular."""
    t2 = wx**2 + wy**2
    # sin(t)/t and (1 - cos t)/t^2 by their series (t <= ~0.05 here).
    s1 = 1 - t2 / 6 + t2**2 / 120
    s2 = 0.5 - t2 / 24 + t2**2 / 720
    z = jnp.zeros_like(wx)
    k = jnp.stack([jnp.stack([z, z, wy]), jnp.stack([z, z, -wx]), jnp.stack([-wy, wx, z])])
    return jnp.eye(3, dtype=wx.dtype) + s1 * k + s2 * (k @ k)


def _kepler_plane(a, q1, q2, lam, iterations=16):
    """In-plane position (X, Y) of a Keplerian orbit with eccentricity vector (q1, q2)
    and mean argument of latitude `lam`, in nonsingular (equinoctial-like) form: no
    division by e, so circular orbits are regular."""

    def newton(_, f):
        return f - (f + q2 * jnp.cos(f) - q1 * jnp.sin(f) - lam) / (
            1 - q2 * jnp.sin(f) - q1 * jnp.cos(f)
        )

    f = jax.lax.fori_loop(0, iterations, newton, lam)
    beta = 1 / (1 + jnp.sqrt(1 - q1**2 - q2**2))
    cf, sf = jnp.cos(f), jnp.sin(f)
    x = a * ((1 - q2**2 * beta) * cf + q1 * q2 * beta * sf - q1)
    y = a * ((1 - q1**2 * beta) * sf + q1 * q2 * beta * cf - q2)
    return x, y


_GEOMETRY_SAMPLES = 64


def _mean_geometry(p, lead, body):
    """First harmonics (x_c, x_s, z_c, z_s) and the mean of y over one orbit, km, of the
    relative motion between the leader's mean Keplerian orbit and a follower's, both
    advancing in mean argument of latitude together (their mean along-track rates are
    matched). `p` = (dq1, dq2, wx, wy, dlam) are the follower's differences; its mean
    semi-major axis comes from the rate condition."""
    am, q1, q2, r_l, lam0, c0, cos_i = lead
    dq1, dq2, wx, wy, dlam = p
    r_f = r_l @ _tilt(wx, wy)
    q1f, q2f = q1 + dq1, q2 + dq2
    e2f = q1f**2 + q2f**2
    cos_if = r_f[2, 2]
    target = _along_rate(am, q1**2 + q2**2, cos_i, cos_i, body)
    a_f = am
    for _ in range(3):
        val, slope = jax.jvp(
            lambda a_: _along_rate(a_, e2f, cos_if, cos_i, body), (a_f,), (jnp.ones_like(a_f),)
        )
        a_f = a_f - (val - target) / slope
    lam = lam0 + 2 * jnp.pi * jnp.arange(_GEOMETRY_SAMPLES) / _GEOMETRY_SAMPLES
    xl, yl = _kepler_plane(am, q1, q2, lam)
    xf, yf = _kepler_plane(a_f, q1f, q2f, lam + dlam)
    pos_l = r_l[:, :2] @ jnp.stack([xl, yl])  # (3, S)
    pos_f = r_f[:, :2] @ jnp.stack([xf, yf])
    x_hat = pos_l / jnp.linalg.norm(pos_l, axis=0)
    z_hat = jnp.broadcast_to(r_l[:, 2:3], x_hat.shape)
    y_hat = jnp.cross(z_hat, x_hat, axis=0)
    d = pos_f - pos_l
    x, y, z = (jnp.sum(d * b, axis=0) for b in (x_hat, y_hat, z_hat))
    u = lam - c0
    cu, su = jnp.cos(u), jnp.sin(u)
    two = 2.0 / _GEOMETRY_SAMPLES
    out = jnp.stack([two * x @ cu, two * x @ su, two * z @ cu, two * z @ su, jnp.mean(y)])
    return out, a_f


def mean_element_initial_conditions(
    leader0: Float[ArrayLike, "6"],
    geometry: RelativeOrbit,
    body: Body = EARTH,
    *,
    newton_iterations: int = 4,
) -> Float[Array, "*N 6"]:
    """J2-invariant initial conditions from mean elements (after Schaub & Alfriend 2001),
    with the geometry imposed in the mean sense.

    The leader's osculating elements are mapped to Brouwer mean ones. The follower's
    mean orbit differs from the leader's by an eccentricity-vector difference, a small
    tilt of its plane (a rotation about the leader's node line and about the in-plane
    axis 90 deg ahead: no 1/sin i, so equatorial and retrograde leaders are regular) and
    an along-track offset; its mean semi-major axis makes its mean along-track rate
    theta_dot + cos i raan_dot equal to the leader's (first order:
    `j2_invariant_delta_a_circular`). The near-circular relative-orbit relations give a
    first guess of the differences; Newton's method (`newton_iterations`) then solves
    them so that the mean relative motion (both mean orbits Keplerian, advancing
    together) has exactly the requested first harmonics of x and z and mean of y over
    an orbit, which takes up the terms of first order in e (~10 % of the in-plane size
    at low inclination and e ~ 0.01) and of second order in the separation. Leader and
    follower mean elements are then both mapped to osculating ones and the relative
    state is their difference, so the map's own error largely cancels.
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
    lam0 = argp_m + m_m
    r_l = _rot3(raan_m) @ _rot1(im)
    cos_i = jnp.cos(im)
    # Phases are measured from the leader's osculating argument of latitude at the
    # start (as `drift` reports them); the node's own mean-osculating shift moves the
    # in-plane origin by cos i of it.
    c0 = leader0[5] - jnp.cos(inc) * (raan_m - raan)
    lead = (am, q1, q2, r_l, lam0, c0, cos_i)

    g = geometry
    shape = jnp.shape(g.radial_amplitude)
    fields = [
        jnp.ravel(jnp.broadcast_to(x, shape))
        for x in (g.radial_amplitude, g.phase, g.cross_amplitude, g.cross_phase, g.along_offset)
    ]

    def one(amp, al, b, be, yc):
        p0 = jnp.stack(
            [
                -amp * jnp.sin(al - c0) / am,
                -amp * jnp.cos(al - c0) / am,
                b * jnp.cos(be - c0) / am,
                -b * jnp.sin(be - c0) / am,
                yc / am,
            ]
        )
        # x = A sin(u + alpha), z = B sin(u + beta) as cos/sin coefficients, and y_c.
        want = jnp.stack(
            [amp * jnp.sin(al), amp * jnp.cos(al), b * jnp.sin(be), b * jnp.cos(be), yc]
        )

        def resid(p):
            return _mean_geometry(p, lead, body)[0] - want

        def newton(_, p):
            return p - jnp.linalg.solve(jax.jacfwd(resid)(p), resid(p))

        p = jax.lax.fori_loop(0, newton_iterations, newton, p0)
        # Keep the linear guess where Newton did not land (it should not happen in the
        # geometries `_check` admits, but never return NaN).
        ok = jnp.all(jnp.isfinite(p)) & (jnp.max(jnp.abs(resid(p))) <= jnp.max(jnp.abs(resid(p0))))
        p = jnp.where(ok, p, p0)
        a_f = _mean_geometry(p, lead, body)[1]
        return _follower_mean_elements(p, a_f, lead)

    follower = jax.vmap(one)(*fields)
    leader_mean = (am, em, im, raan_m, argp_m, m_m)
    r_l0, v_l0 = _eci_from_mean(leader_mean, body)
    r_f0, v_f0 = _eci_from_mean(follower, body)
    rel = relative_from_eci(r_l0, v_l0, r_f0, v_f0, body)
    return rel.reshape(shape + (6,))


def _follower_mean_elements(p, a_f, lead):
    """Classical mean elements of the follower described by `p` (see `_mean_geometry`).
    Its node and perigee are read from its frame with atan2, so a follower in the
    equatorial plane gets some node and an argument of perigee consistent with it."""
    am, q1, q2, r_l, lam0, c0, cos_i = lead
    dq1, dq2, wx, wy, dlam = p
    r_f = r_l @ _tilt(wx, wy)
    h = r_f[:, 2]
    inc_f = jnp.arctan2(jnp.hypot(h[0], h[1]), h[2])
    raan_f = jnp.arctan2(h[0], -h[1])
    node = jnp.stack([jnp.cos(raan_f), jnp.sin(raan_f), jnp.zeros_like(raan_f)])
    # Angle from the follower's node to its frame's first axis, in its plane.
    kappa = jnp.arctan2(r_f[:, 0] @ jnp.cross(h, node), r_f[:, 0] @ node)
    q1f, q2f = q1 + dq1, q2 + dq2
    e_f = jnp.hypot(q1f, q2f)
    w_frame = jnp.arctan2(q2f, q1f)
    m_f = lam0 + dlam - w_frame
    return a_f, e_f, inc_f, raan_f, w_frame + kappa, m_f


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
