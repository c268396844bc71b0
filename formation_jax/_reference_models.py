"""Classical linear models of relative motion, for comparison and as analytical
starting points: Hill-Clohessy-Wiltshire, Schweighart-Sedwick and Yamanaka-Ankersen.

Every model works in the library's LVLH relative state (x, y, z, x', y', z'): x radial,
y along-track, z cross-track, km and km/s, velocities seen in the rotating frame.
Kernels act on ONE state; batch with vmap (the STM functions broadcast over times).
Everything is differentiable; the body constants are pytree leaves.

- HCW: system matrix, vector field, closed-form STM.
- Schweighart-Sedwick (2002): constants; in-plane closed form (and STM, with a plain
  harmonic cross-track block); the cross-track analytic solution of SS with its
  differential-regression terms (frequency q, secular rate l, phase), which depend on the
  follower's own z0, z'0, so that part has a vector field and a closed form but no STM.
- Yamanaka-Ankersen (2002): closed-form STM of the Tschauner-Hempel equations (their
  fundamental matrix, inverted numerically at the initial true anomaly), and the
  equivalent vector field in time.
Gim-Alfriend is not implemented.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import EARTH, Body
from ._elements import leader_elements
from ._mean_elements import eccentric_anomaly, true_to_mean_anomaly


def schweighart_sedwick_constants(
    a: ArrayLike, inc: ArrayLike, body: Body = EARTH
) -> tuple[Array, Array, Array, Array]:
    """Constants of the Schweighart-Sedwick (2002) J2 linear model.

    **Arguments:** `a`, radius of the reference circular orbit, km; `inc`, its
    inclination, rad; `body`, the central body (differentiable).

    **Returns:** `(s, c, n, k)`: `s = 3 J2 Re^2 (1 + 3 cos 2i) / (8 a^2)` and
    `c = sqrt(1 + s)` (dimensionless), the mean motion `n = sqrt(mu / a^3)` (rad/s) and
    the along-track rate `k = n c + 3 n J2 Re^2 cos^2 i / (2 a^2)` (rad/s). All broadcast
    over `a` and `inc`.
    """
    a, inc = jnp.asarray(a), jnp.asarray(inc)
    q = body.j2 * (body.radius / a) ** 2
    s = 3 * q * (1 + 3 * jnp.cos(2 * inc)) / 8
    c = jnp.sqrt(1 + s)
    n = jnp.sqrt(body.mu / a**3)
    k = n * c + 1.5 * n * q * jnp.cos(inc) ** 2
    return s, c, n, k


# --------------------------------------------------------------------------------------
# Hill-Clohessy-Wiltshire: circular reference orbit, no J2.


def hcw_matrix(n: ArrayLike) -> Float[Array, "6 6"]:
    """System matrix of the Hill-Clohessy-Wiltshire equations for mean motion `n`
    (rad/s): x'' = 3 n^2 x + 2 n y', y'' = -2 n x', z'' = -n^2 z. Shape `(6, 6)`."""
    n = jnp.asarray(n)
    z = jnp.zeros_like(n)
    lower = jnp.stack([
        jnp.stack([3 * n**2, z, z, z, 2 * n, z]),
        jnp.stack([z, z, z, -2 * n, z, z]),
        jnp.stack([z, z, -(n**2), z, z, z]),
    ])
    upper = jnp.concatenate([jnp.zeros((3, 3), lower.dtype), jnp.eye(3, dtype=lower.dtype)], 1)
    return jnp.concatenate([upper, lower], axis=0)


def hcw_field(t, rel: Float[Array, "6"], args: ArrayLike) -> Float[Array, "6"]:
    """diffrax vector field of one follower in the HCW model; `args` is the mean
    motion n, rad/s."""
    del t
    return hcw_matrix(args) @ rel


def hcw_stm(t: ArrayLike, n: ArrayLike) -> Float[Array, "*T 6 6"]:
    """Closed-form state-transition matrix Phi(t, 0) of the HCW equations.

    **Arguments:** `t`, time since the initial state, s, any shape `(*T)`; `n`, mean
    motion of the circular reference orbit, rad/s (broadcasts with `t`).

    **Returns:** `(*T, 6, 6)`.
    """
    t, n = jnp.broadcast_arrays(jnp.asarray(t), jnp.asarray(n))
    tau = n * t
    s, c = jnp.sin(tau), jnp.cos(tau)
    z, o = jnp.zeros_like(tau), jnp.ones_like(tau)
    rows = [
        [4 - 3 * c, z, z, s / n, 2 * (1 - c) / n, z],
        [6 * (s - tau), o, z, -2 * (1 - c) / n, (4 * s - 3 * tau) / n, z],
        [z, z, c, z, z, s / n],
        [3 * n * s, z, z, c, 2 * s, z],
        [-6 * n * (1 - c), z, z, -2 * s, 4 * c - 3, z],
        [z, z, -n * s, z, z, c],
    ]
    return jnp.stack([jnp.stack(row, -1) for row in rows], -2)


# --------------------------------------------------------------------------------------
# Schweighart-Sedwick: J2 averaged over a circular reference orbit.


class SchweighartSedwickParams(NamedTuple):
    """Coefficients of the Schweighart-Sedwick model for one follower.

    `n`, `c`, `k`: see `schweighart_sedwick_constants`. `q` (rad/s), `secular` (SS's
    l, km/s) and `psi` (rad): frequency, secular amplitude rate and phase of the
    cross-track solution z(t) = z0 cos qt + (z'0 - l sin psi) / q sin qt + l t sin(qt + psi),
    which depend on the follower's initial cross-track state (differential inclination
    and node).
    """

    n: Array
    c: Array
    k: Array
    q: Array
    secular: Array
    psi: Array


def schweighart_sedwick_params(
    a: ArrayLike, inc: ArrayLike, rel0: Float[ArrayLike, "6"], body: Body = EARTH
) -> SchweighartSedwickParams:
    """Schweighart-Sedwick coefficients for one follower with initial LVLH state
    `rel0` (km, km/s) about a circular reference orbit of radius `a` (km) and
    inclination `inc` (rad), the reference being at its ascending node at t = 0.

    The cross-track terms follow Schweighart & Sedwick (2002): the follower's
    inclination i2 = inc + z'0 / (k a) and node offset dO = Omega_ref - Omega_2 =
    z0 / (a sin inc) define the angle phi between the two orbit planes and the
    argument gamma (from the reference's node) of their line of intersection; the
    differential nodal regression turns both, giving q = k - (d gamma / d dO)
    (dOmega_ref - dOmega_2) and l = -a (d phi / d dO) (dOmega_ref - dOmega_2). The
    phase psi = -gamma0 is that of the plane intersection (SS fit a phase to z0 and
    z'0 instead; the two agree to first order in J2). Singular for an equatorial
    reference (inc = 0).
    """
    rel0 = jnp.asarray(rel0)
    s, c, n, k = schweighart_sedwick_constants(a, inc, body)
    z0, dz0 = rel0[2], rel0[5]
    i1 = jnp.asarray(inc)
    i2 = i1 + dz0 / (k * a)
    d_node = z0 / (a * jnp.sin(i1))
    rate = 1.5 * n * body.j2 * (body.radius / a) ** 2
    node_rate_1, node_rate_2 = -rate * jnp.cos(i1), -rate * jnp.cos(i2)
    # Spherical triangle of the equator and the two planes: cot(gamma) = D / sin(dO).
    dd = jnp.cos(i2) / jnp.sin(i2) * jnp.sin(i1) - jnp.cos(i1) * jnp.cos(d_node)
    sd = jnp.sin(d_node)
    r2 = dd**2 + sd**2
    coplanar = r2 == 0
    r2_safe = jnp.where(coplanar, 1.0, r2)
    gamma0 = jnp.arctan2(sd, jnp.where(coplanar, 1.0, dd))
    # d gamma / d dO = cos g sin g cot dO - sin^2 g cos i1, written without cot dO so
    # that dO = 0 (pure inclination difference) is regular.
    dgamma = (dd * jnp.cos(d_node) - sd**2 * jnp.cos(i1)) / r2_safe
    # d phi / d dO = sin i1 sin i2 sin dO / sin phi = sin i1 sin gamma (sine rule).
    dphi = jnp.sin(i1) * sd / jnp.sqrt(r2_safe)
    d_rate = node_rate_1 - node_rate_2
    q = n * c - node_rate_1 * jnp.cos(i1) - jnp.where(coplanar, 0.0, dgamma * d_rate)
    secular = jnp.where(coplanar, 0.0, -a * dphi * d_rate)
    return SchweighartSedwickParams(n, c, k, q, secular, -gamma0)


def schweighart_sedwick_matrix(params: SchweighartSedwickParams) -> Float[Array, "6 6"]:
    """Constant system matrix of the Schweighart-Sedwick model without the cross-track
    forcing: x'' = 2 n c y' + (5 c^2 - 2) n^2 x, y'' = -2 n c x', z'' = -q^2 z."""
    n, c, q = params.n, params.c, params.q
    z = jnp.zeros_like(n)
    lower = jnp.stack([
        jnp.stack([(5 * c**2 - 2) * n**2, z, z, z, 2 * n * c, z]),
        jnp.stack([z, z, z, -2 * n * c, z, z]),
        jnp.stack([z, z, -(q**2), z, z, z]),
    ])
    upper = jnp.concatenate([jnp.zeros((3, 3), lower.dtype), jnp.eye(3, dtype=lower.dtype)], 1)
    return jnp.concatenate([upper, lower], axis=0)


def schweighart_sedwick_field(
    t, rel: Float[Array, "6"], args: SchweighartSedwickParams
) -> Float[Array, "6"]:
    """diffrax vector field of one follower in the Schweighart-Sedwick model, with its
    cross-track forcing 2 l q cos(q t + psi); `t` is measured from the reference's
    ascending node; `args` from `schweighart_sedwick_params`."""
    p = args
    forcing = 2 * p.secular * p.q * jnp.cos(p.q * t + p.psi)
    return schweighart_sedwick_matrix(p) @ rel + jnp.zeros(6).at[5].set(1.0) * forcing


def _ss_in_plane(rel0, t, n, c):
    """Closed-form in-plane SS solution; linear in rel0."""
    x0, y0, dx0, dy0 = rel0[0], rel0[1], rel0[3], rel0[4]
    w = n * jnp.sqrt(2 - c**2)
    nc2 = 2 * n * c
    xc = (nc2 * dy0 + (nc2**2) * x0) / w**2
    sw, cw = jnp.sin(w * t), jnp.cos(w * t)
    x = xc + (x0 - xc) * cw + dx0 / w * sw
    dx = -(x0 - xc) * w * sw + dx0 * cw
    drift = dy0 - nc2 * (xc - x0)
    y = y0 + drift * t - nc2 * ((x0 - xc) * sw / w + dx0 * (1 - cw) / w**2)
    dy = dy0 - nc2 * (x - x0)
    return x, y, dx, dy


def schweighart_sedwick_stm(
    t: ArrayLike, a: ArrayLike, inc: ArrayLike, body: Body = EARTH, q: ArrayLike | None = None
) -> Float[Array, "*T 6 6"]:
    """State-transition matrix Phi(t, 0) of the constant-coefficient part of the
    Schweighart-Sedwick model (in-plane closed form; cross-track z'' = -q^2 z).

    **Arguments:** `t`, s, shape `(*T)`; `a` (km) and `inc` (rad) of the reference
    orbit; `q`, cross-track frequency, rad/s, default `k` (exact when the follower has
    no inclination difference; otherwise use `schweighart_sedwick_solution`, whose
    cross-track motion depends nonlinearly on z0, z'0 and so has no STM).

    **Returns:** `(*T, 6, 6)`.
    """
    _, c, n, k = schweighart_sedwick_constants(a, inc, body)
    q = k if q is None else jnp.asarray(q)
    t = jnp.asarray(t)

    def one(ti):
        def in_plane(rel0):
            return jnp.stack(_ss_in_plane(rel0, ti, n, c))

        m = jax.jacfwd(in_plane)(jnp.zeros(6, jnp.result_type(ti, n)))
        qt = q * ti
        cq, sq = jnp.cos(qt), jnp.sin(qt)
        phi = jnp.zeros((6, 6), m.dtype)
        phi = phi.at[jnp.array([0, 1, 3, 4])].set(m)
        phi = phi.at[2, 2].set(cq).at[2, 5].set(sq / q)
        return phi.at[5, 2].set(-q * sq).at[5, 5].set(cq)

    flat = jax.vmap(one)(t.reshape(-1))
    return flat.reshape(t.shape + (6, 6))


def schweighart_sedwick_solution(
    rel0: Float[ArrayLike, "6"], t: Float[ArrayLike, " T"], a: ArrayLike, inc: ArrayLike,
    body: Body = EARTH, u0: ArrayLike = 0.0,
) -> Float[Array, "T 6"]:
    """Closed-form Schweighart-Sedwick relative state of ONE follower.

    **Arguments:** `rel0`, LVLH state (km, km/s) at t = 0; `t`, times, s, `(T,)`; `a`
    (km) and `inc` (rad), the circular reference orbit; `u0`, the reference's argument
    of latitude at t = 0 (rad). SS's cross-track coefficients assume the reference at
    its ascending node; for `u0 != 0` they are computed from the follower's
    cross-track state carried back to the node along the unperturbed motion ((z, z'/k)
    rotated by -u0), and the secular term's phase is carried forward by q u0 / k; the
    solution itself starts exactly at `rel0`.

    **Returns:** `(T, 6)`; vmap over followers.
    """
    rel0, t = jnp.asarray(rel0), jnp.asarray(t)
    _, _, _, k = schweighart_sedwick_constants(a, inc, body)
    cu, su = jnp.cos(u0), jnp.sin(u0)
    z_node = cu * rel0[2] - su * rel0[5] / k
    dz_node = k * (su * rel0[2] + cu * rel0[5] / k)
    p = schweighart_sedwick_params(a, inc, rel0.at[2].set(z_node).at[5].set(dz_node), body)
    p = p._replace(psi=p.psi + p.q * u0 / k)
    x, y, dx, dy = _ss_in_plane(rel0, t, p.n, p.c)
    z0, dz0 = rel0[2], rel0[5]
    qt = p.q * t
    ell = p.secular
    b = (dz0 - ell * jnp.sin(p.psi)) / p.q
    z = z0 * jnp.cos(qt) + b * jnp.sin(qt) + ell * t * jnp.sin(qt + p.psi)
    dz = (-z0 * p.q * jnp.sin(qt) + b * p.q * jnp.cos(qt)
          + ell * jnp.sin(qt + p.psi) + ell * p.q * t * jnp.cos(qt + p.psi))
    return jnp.stack([x, y, z, dx, dy, dz], axis=-1)


# --------------------------------------------------------------------------------------
# Yamanaka-Ankersen: eccentric Keplerian reference orbit, no J2.


class KeplerReference(NamedTuple):
    """A Keplerian reference orbit: semi-major axis `a` (km), eccentricity `e`, true
    anomaly `nu0` (rad) at t = 0, and the gravitational parameter `mu` (km^3/s^2)."""

    a: Array
    e: Array
    nu0: Array
    mu: Array


def kepler_reference(leader: Float[ArrayLike, "6"], body: Body = EARTH) -> KeplerReference:
    """The osculating Keplerian orbit of a leader state (r, vx, h, raan, inc, theta)."""
    a, e, _, _, _, nu = leader_elements(leader, body)
    return KeplerReference(a, e, nu, jnp.asarray(body.mu))


def _true_anomaly(ref: KeplerReference, t):
    """Keplerian true anomaly at time t (s), unwrapped (continuous in t)."""
    e = ref.e
    m = true_to_mean_anomaly(ref.nu0, e) + jnp.sqrt(ref.mu / ref.a**3) * t
    big_e = eccentric_anomaly(m, e, iterations=20)
    # nu - E is periodic; add it to E to keep the revolutions.
    nu_minus_e = 2 * jnp.arctan2(
        (jnp.sqrt(1 + e) - jnp.sqrt(1 - e)) * jnp.sin(big_e / 2) * jnp.cos(big_e / 2),
        jnp.sqrt(1 - e) * jnp.cos(big_e / 2) ** 2 + jnp.sqrt(1 + e) * jnp.sin(big_e / 2) ** 2,
    )
    return big_e + nu_minus_e


def _ya_fundamental(nu, e, big_j):
    """Fundamental matrix of the in-plane Tschauner-Hempel equations in the
    transformed variables (X, Y) = rho (x, y), derivatives in true anomaly, with x
    radial, y along-track; rows (X, Y, X', Y')."""
    rho = 1 + e * jnp.cos(nu)
    s, c = rho * jnp.sin(nu), rho * jnp.cos(nu)
    ds = jnp.cos(nu) + e * jnp.cos(2 * nu)
    dc = -(jnp.sin(nu) + e * jnp.sin(2 * nu))
    zero, one = jnp.zeros_like(nu), jnp.ones_like(nu)
    # Yamanaka & Ankersen (2002)'s solutions, written for X = -(their z) radial and
    # Y = (their x) along-track.
    return jnp.stack([
        jnp.stack([zero, -s, -c, -(2 - 3 * e * s * big_j)], -1),
        jnp.stack([one, -c * (1 + 1 / rho), s * (1 + 1 / rho), 3 * rho**2 * big_j], -1),
        jnp.stack([zero, -ds, -dc, 3 * e * (ds * big_j + s / rho**2)], -1),
        jnp.stack([zero, 2 * s, 2 * c - e, 3 * (1 - 2 * e * s * big_j)], -1),
    ], -2)


def _to_tilde(nu, e, k2):
    """Matrix taking (x, y, z, x', y', z') (time derivatives) to the transformed
    (X, Y, Z, X', Y', Z') = (rho r, d(rho r)/d nu)."""
    rho = 1 + e * jnp.cos(nu)
    drho = -e * jnp.sin(nu)
    eye = jnp.eye(3, dtype=jnp.result_type(nu))
    zero = jnp.zeros_like(rho)[..., None, None] * eye
    top = jnp.concatenate([rho[..., None, None] * eye, zero], -1)
    bottom = jnp.concatenate(
        [drho[..., None, None] * eye, (1 / (k2 * rho))[..., None, None] * eye], -1
    )
    return jnp.concatenate([top, bottom], -2)


def yamanaka_ankersen_stm(t: ArrayLike, ref: KeplerReference) -> Float[Array, "*T 6 6"]:
    """Closed-form state-transition matrix Phi(t, 0) of the linearized Keplerian
    relative motion about an eccentric orbit (Tschauner-Hempel), in the form of
    Yamanaka & Ankersen (2002).

    **Arguments:** `t`, time since the initial state, s, shape `(*T)`; `ref`, the
    reference orbit (`kepler_reference`), 0 <= e < 1.

    **Returns:** `(*T, 6, 6)` acting on (x, y, z, x', y', z') with x radial, y
    along-track, z orbit normal and rotating-frame velocities, km and km/s.
    """
    t = jnp.asarray(t)
    e = ref.e
    p = ref.a * (1 - e**2)
    k2 = jnp.sqrt(ref.mu / p**3)  # h / p^2: d nu/dt = k2 rho^2
    nu = _true_anomaly(ref, t)
    nu0 = ref.nu0 + jnp.zeros_like(nu)
    f = _ya_fundamental(nu, e, k2 * t)
    f0 = _ya_fundamental(nu0, e, jnp.zeros_like(nu))
    in_plane = f @ jnp.linalg.inv(f0)
    dnu = nu - nu0
    cz, sz = jnp.cos(dnu), jnp.sin(dnu)
    psi = jnp.zeros(t.shape + (6, 6), in_plane.dtype)
    idx = jnp.array([0, 1, 3, 4])
    psi = psi.at[..., idx[:, None], idx[None, :]].set(in_plane)
    psi = psi.at[..., 2, 2].set(cz).at[..., 2, 5].set(sz)
    psi = psi.at[..., 5, 2].set(-sz).at[..., 5, 5].set(cz)
    return jnp.linalg.inv(_to_tilde(nu, e, k2)) @ psi @ _to_tilde(nu0, e, k2)


def tschauner_hempel_field(t, rel: Float[Array, "6"], args: KeplerReference) -> Float[Array, "6"]:
    """diffrax vector field of one follower in the linearized Keplerian relative
    motion (Tschauner-Hempel) about the eccentric orbit `args`, in time: the
    differential equation that `yamanaka_ankersen_stm` solves."""
    ref = args
    e = ref.e
    p = ref.a * (1 - e**2)
    nu = _true_anomaly(ref, t)
    rho = 1 + e * jnp.cos(nu)
    r = p / rho
    k2 = jnp.sqrt(ref.mu / p**3)
    w = k2 * rho**2  # nu'
    dw = -2 * k2**2 * rho**3 * e * jnp.sin(nu)  # nu''
    g = ref.mu / r**3
    x, y, z, dx, dy, dz = rel
    ddx = 2 * w * dy + dw * y + w**2 * x + 2 * g * x
    ddy = -2 * w * dx - dw * x + w**2 * y - g * y
    ddz = -g * z
    return jnp.stack([dx, dy, dz, ddx, ddy, ddz])
