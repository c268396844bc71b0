"""Vector fields: the J2 leader, one nonlinear follower, and the whole formation.

All fields have the diffrax signature `f(t, y, args)` and are plain functions: no jit,
so callers may compose jit, vmap and the autodiff transforms freely.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._body import Body
from ._disturbance import DisturbanceFrame
from ._frames import lvlh_to_eci_matrix


class LeaderTerms(NamedTuple):
    """Quantities of the leader's orbit shared by every follower at one instant.

    Angular velocity `(w_x, 0, w_z)` (rad/s) and acceleration `(a_x, 0, a_z)` (rad/s^2)
    of the LVLH frame, in LVLH components; the rest are the leader's radius and the
    sines and cosines of its inclination and argument of latitude.
    """

    r: Array
    vx: Array
    h: Array
    sin_i: Array
    cos_i: Array
    sin_theta: Array
    cos_theta: Array
    w_x: Array
    w_z: Array
    a_x: Array
    a_z: Array


class FormationState(NamedTuple):
    """State of a formation: `leader` (6,) and `relative` (N, 6) LVLH states."""

    leader: Array
    relative: Array


def _sin_cos(inc, theta):
    """sin and cos of the inclination and the argument of latitude."""
    # One kernel each for the pair: in the formation solver every separate scalar
    # transcendental or division of the leader is a kernel of its own per stage, which
    # costs as much as a follower kernel at ~1,000 followers.
    angles = jnp.stack([inc, theta])
    s, c = jnp.sin(angles), jnp.cos(angles)
    return s[0], c[0], s[1], c[1]


def _reciprocals(r, h):
    """1/r and 1/h, in one division (see _sin_cos); every other power of r and h the
    leader and follower equations need is a product of these."""
    inv = 1 / jnp.stack([r, h])
    return inv[0], inv[1]


def leader_terms(leader: Float[ArrayLike, "6"], body: Body) -> LeaderTerms:
    """Frame angular velocity and acceleration for a J2 leader state (r, vx, h, raan,
    inc, theta). These are the only leader quantities the follower equations need."""
    r, vx, h, _, inc, theta = leader
    k = body.k_j2
    si, ci, st, ct = _sin_cos(inc, theta)
    q, ih = _reciprocals(r, h)
    q2 = q * q
    q3, q4 = q2 * q, q2 * q2
    q5 = q4 * q
    s2i = 2 * si * ci
    w_x = -k * s2i * st * ih * q3
    w_z = h * q2
    a_z = -2 * h * vx * q3 - k * si**2 * (2 * st * ct) * q5
    a_x = (
        -k * s2i * ct * q5
        + 3 * vx * k * s2i * st * q4 * ih
        # ~0.1 % of a_x, but dropping it costs metres over 20 orbits.
        - 8 * k**2 * si**3 * ci * st**2 * ct * (q3 * ih) ** 2
    )
    return LeaderTerms(r, vx, h, si, ci, st, ct, w_x, w_z, a_x, a_z)


def leader_derivative(leader: Float[ArrayLike, "6"], body: Body) -> Float[Array, "6"]:
    """d/dt of a J2 leader state (r, vx, h, raan, inc, theta); shape (6,)."""
    r, vx, h, _, inc, theta = leader
    k = body.k_j2
    si, ci, st, ct = _sin_cos(inc, theta)
    q, ih = _reciprocals(r, h)
    q2 = q * q
    q3 = q2 * q
    d_vx = h**2 * q3 - body.mu * q2 - k * q2 * q2 * (1 - 3 * si**2 * st**2)
    d_h = -k * si**2 * (2 * st * ct) * q3
    d_raan = -2 * k * ci * st**2 * ih * q3
    d_inc = -k * (2 * si * ci) * (2 * st * ct) * (0.5 * ih * q3)
    d_theta = h * q2 + 2 * k * ci**2 * st**2 * ih * q3
    return jnp.stack([vx, d_vx, d_h, d_raan, d_inc, d_theta])


def leader_field(t, leader: Float[Array, "6"], args: Body) -> Float[Array, "6"]:
    """diffrax vector field of the J2 leader; `args` is the `Body`."""
    del t
    return leader_derivative(leader, args)


def _inv_pow_diffs(r, d):
    """1/r_j^n - 1/r^n for n = 3, 5, 7 without cancellation, where r_j^2 = r^2 + d.

    With r_j - r = d / (r_j + r) and r_j^n - r^n = (r_j - r) S_n, S_n = sum_k r_j^k
    r^(n-1-k) (all terms positive), only one square root is needed: transcendental
    functions dominate the cost of a follower evaluation.
    """
    r_j = jnp.sqrt(r**2 + d)
    dr = d / (r_j + r)
    s3 = r_j**2 + r_j * r + r**2
    s5 = r_j**2 * s3 + r**3 * (r + r_j)  # S_{n+2} = r_j^2 S_n + r^n (r + r_j)
    s7 = r_j**2 * s5 + r**5 * (r + r_j)
    inv_rj = 1 / (r_j * r)
    inv3 = inv_rj**3
    inv5 = inv3 * inv_rj**2
    return -dr * s3 * inv3, -dr * s5 * inv5, -dr * s7 * inv5 * inv_rj**2


def coriolis_acceleration(terms: LeaderTerms, dx, dy, dz):
    """The LVLH Coriolis acceleration -2 w x v (km/s^2), as its three components, for
    relative velocities `dx, dy, dz` (km/s, any shape) in the frame of rate w = (w_x, 0,
    w_z) (`terms`). It is the only place where the velocities enter the undisturbed
    relative accelerations, which `stm` relies on."""
    w_x, w_z = terms.w_x, terms.w_z
    return 2 * w_z * dy, 2 * w_x * dz - 2 * w_z * dx, -2 * w_x * dy


def follower_derivative(
    rel: Float[ArrayLike, "6"], terms: LeaderTerms, body: Body, accel=None
) -> Float[Array, "6"]:
    """d/dt of ONE follower's LVLH state (x, y, z, x', y', z') in the exact nonlinear J2
    model (Xu & Wang 2008), given the shared leader quantities. `accel` (optional, (3,),
    km/s^2): an extra LVLH acceleration of the follower relative to the leader."""
    x, y, z, dx, dy, dz = rel
    r, si, ci, st, ct = terms.r, terms.sin_i, terms.cos_i, terms.sin_theta, terms.cos_theta
    w_x, w_z, a_x, a_z = terms.w_x, terms.w_z, terms.a_x, terms.a_z
    mu, k = body.mu, body.k_j2

    # Differences of follower and leader gravity terms are formed from d = r_j^2 - r^2
    # and the follower's extra ECI Z, so that nothing cancels for small separations.
    d = x * (2 * r + x) + y**2 + z**2
    z_leader = r * si * st
    dz_eci = x * si * st + y * si * ct + z * ci
    # The same division as leader_terms' (XLA computes it once).
    q = _reciprocals(r, terms.h)[0]
    inv_r3 = q**3
    inv_r5 = inv_r3 * q * q
    inv_r7 = inv_r5 * q * q
    g3, g5, g7 = _inv_pow_diffs(r, d)
    eta2 = mu * inv_r3 + k * inv_r5 - 5 * k * z_leader**2 * inv_r7
    # eta_j^2 - eta^2 and zeta_j - zeta, expanded around the leader.
    d_z2 = dz_eci * (2 * z_leader + dz_eci)  # r_jZ^2 - Z^2
    d_eta2 = mu * g3 + k * g5 - 5 * k * (d_z2 * (inv_r7 + g7) + z_leader**2 * g7)
    d_zeta = 2 * k * (dz_eci * (inv_r5 + g5) + z_leader * g5)
    eta_j2 = eta2 + d_eta2

    c_x, c_y, c_z = coriolis_acceleration(terms, dx, dy, dz)
    ddx = (
        c_x - x * (eta_j2 - w_z**2) + y * a_z - z * w_x * w_z
        - d_zeta * si * st - r * d_eta2
    )
    ddy = c_y - x * a_z - y * (eta_j2 - w_z**2 - w_x**2) + z * a_x - d_zeta * si * ct
    ddz = c_z - x * w_x * w_z - y * a_x - z * (eta_j2 - w_x**2) - d_zeta * ci
    if accel is not None:
        ddx, ddy, ddz = ddx + accel[0], ddy + accel[1], ddz + accel[2]
    return jnp.stack([dx, dy, dz, ddx, ddy, ddz])


def polar_axis(terms: LeaderTerms):
    """The body's polar axis in the leader's LVLH frame, (s_i s_theta, s_i c_theta,
    c_i): three arrays shaped like the leader's terms."""
    return (terms.sin_i * terms.sin_theta, terms.sin_i * terms.cos_theta, terms.cos_i)


class PointGravity(NamedTuple):
    """The J2 gravity terms at one point p from the body's centre (`point_gravity`):
    the acceleration there is -p eta2 - e zeta, e the polar axis."""

    eta2: Array  # mu/p^3 + k/p^5 - 5 k Z^2/p^7, s^-2 (Z = e . p)
    zeta: Array  # 2 k Z/p^5, km/s^2
    a: Array  # 3 mu/p^5 + 5 k/p^7 - 35 k Z^2/p^9; eta2's gradient is -a p - b e
    b: Array  # 10 k Z/p^7 = -d(eta2)/dZ
    c: Array  # 2 k/p^5 = d(zeta)/dZ; zeta's gradient is c e - b p
    inv3: Array  # 1/p^3 = d(eta2)/d(mu)
    eta2_k: Array  # d(eta2)/dk
    zeta_k: Array  # d(zeta)/dk


def point_gravity(p, e, mu, k) -> PointGravity:
    """The J2 gravity terms at the point `p` (three components from the body's centre,
    km, LVLH, any shape) for the polar axis `e` (`polar_axis`), with the gradient
    coefficients of `position_jacobian` and the derivatives in mu and k (km^3/s^2,
    km^5/s^2)."""
    inv2 = 1 / (p[0] ** 2 + p[1] ** 2 + p[2] ** 2)
    inv3 = inv2 * jnp.sqrt(inv2)
    inv5 = inv3 * inv2
    inv7 = inv5 * inv2
    z = e[0] * p[0] + e[1] * p[1] + e[2] * p[2]
    eta2_k = inv5 - 5 * z**2 * inv7
    zeta_k = 2 * z * inv5
    return PointGravity(
        eta2=mu * inv3 + k * eta2_k,
        zeta=k * zeta_k,
        a=3 * mu * inv5 + 5 * k * inv7 - 35 * k * z**2 * inv7 * inv2,
        b=10 * k * z * inv7,
        c=2 * k * inv5,
        inv3=inv3,
        eta2_k=eta2_k,
        zeta_k=zeta_k,
    )


def position_jacobian(x, y, z, terms: LeaderTerms, body: Body):
    """d(ddx, ddy, ddz)/d(x, y, z) of `follower_derivative` (undisturbed), s^-2: a 3 x 3
    nested tuple, entry `[m][k]` the derivative of acceleration m along position k, each
    shaped like the positions `x, y, z` (km, any shape).

    With the follower's position from the Earth's centre rho_j = (r + x, y, z) (LVLH),
    the Earth's polar axis e = (s_i s_theta, s_i c_theta, c_i) and Z_j = e . rho_j, the
    follower's gravity terms eta_j^2 = mu/r_j^3 + k/r_j^5 - 5 k Z_j^2/r_j^7 and zeta_j =
    2 k Z_j/r_j^5 have the gradients grad eta_j^2 = -A rho_j - B e and grad zeta_j =
    C e - B rho_j (A = 3 mu/r_j^5 + 5 k/r_j^7 - 35 k Z_j^2/r_j^9, B = 10 k Z_j/r_j^7,
    C = 2 k/r_j^5). The accelerations -rho_j eta_j^2 - e zeta_j + frame terms then give
    A rho_j rho_j^T + B (rho_j e^T + e rho_j^T) - C e e^T - eta_j^2 I + F, F the frame's
    part (its rate and acceleration, the same for every follower). Used by `stm`, where
    three jvps of the field computed it before: 7.1x the forward's time at N = 2,000
    then, 6.0x now (benchmarks/README.md). No difference of nearly equal terms arises
    here, so the follower's own 1/r_j^n serve. At x = y = z = 0 it is the linear model's
    A2 (`system_matrix`, written there in physics.md's scalar form)."""
    r = terms.r
    w_x, w_z, a_x, a_z = terms.w_x, terms.w_z, terms.a_x, terms.a_z
    e = polar_axis(terms)
    p = (r + x, y, z)
    g = point_gravity(p, e, body.mu, body.k_j2)
    eta_j2, a, b, c = g.eta2, g.a, g.b, g.c
    frame = ((w_z**2, a_z, -w_x * w_z),
             (-a_z, w_z**2 + w_x**2, a_x),
             (-w_x * w_z, -a_x, w_x**2))
    return tuple(tuple(
        a * p[m] * p[n] + b * (p[m] * e[n] + e[m] * p[n]) - c * e[m] * e[n]
        - (eta_j2 if m == n else 0.0) + frame[m][n]
        for n in range(3)) for m in range(3))


def accelerations_vjp(rel, terms: LeaderTerms, mu, k, cot):
    """The reverse-mode derivative of the undisturbed relative accelerations of N
    followers (`follower_derivative`'s last three components, vmapped), written out.

    `rel` is the six (N,) arrays (x, y, z, x', y', z') (km, km/s), `cot` the three (N,)
    cotangents of the accelerations (per km/s^2). Returns `(rel_bar, terms_bar)`: the six
    (N,) cotangents of `rel` and, summed over the followers, those of the leader's
    quantities `(r, sin_i, cos_i, sin_theta, cos_theta, w_x, w_z, a_x, a_z, mu, k)` (the
    follower equations use no other; they enter the leader's own equations only through
    these), for the caller to take through `leader_terms`.

    The acceleration is g(rho_j) - g(rho_l) + F rho + c(rho'): g(p) = -p eta^2 - e zeta
    the gravity at p (`point_gravity`), rho_j = (r + x, y, z) and rho_l = (r, 0, 0) the
    follower's and leader's positions from the body's centre, F the frame's rate and
    acceleration terms (`position_jacobian`) and c the Coriolis term. So the position's
    cotangent is (G_j + F)^T v (G_j the symmetric gravity gradient), the velocity's
    C^T v, and r's the first component of G_j v - G_l v (rho_j and rho_l move with r
    alike). JAX's reverse mode of the field took 8.8x the field's own time at 2,000
    followers (210 against 24 us, one core, in a compiled loop), most of the checkpointed
    reverse mode's backward pass; this takes 1.8x (44 us; `bench_gradients.py --field-vjp`,
    benchmarks/README.md). The differences g(rho_j) - g(rho_l), which the forward forms
    without cancellation, are summed here as two terms: the cotangents of the leader and
    of the constants lose about log10(r / separation) digits (measured against JAX's
    reverse mode: 1e-7 relative at 1 m, 4e-13 at 5 km; the followers' own keep ~1e-13)."""
    x, y, z, dx, dy, dz = rel
    vx, vy, vz = cot
    r, w_x, w_z, a_x, a_z = terms.r, terms.w_x, terms.w_z, terms.a_x, terms.a_z
    e = polar_axis(terms)
    p = (r + x, y, z)
    g = point_gravity(p, e, mu, k)
    pv = p[0] * vx + p[1] * vy + p[2] * vz
    ev = e[0] * vx + e[1] * vy + e[2] * vz
    v = (vx, vy, vz)
    # G_j v = a p (p.v) + b (p (e.v) + e (p.v)) - c e (e.v) - eta^2 v
    gv = tuple(g.a * p[m] * pv + g.b * (p[m] * ev + e[m] * pv) - g.c * e[m] * ev
               - g.eta2 * v[m] for m in range(3))
    ww = w_x * w_z
    rel_bar = (
        gv[0] + w_z**2 * vx - a_z * vy - ww * vz,
        gv[1] + a_z * vx + (w_z**2 + w_x**2) * vy - a_x * vz,
        gv[2] - ww * vx + a_x * vy + w_x**2 * vz,
        -2 * w_z * vy,
        2 * w_z * vx - 2 * w_x * vz,
        2 * w_x * vy,
    )
    # dg/de^T v = b p (p.v) - zeta v - c p (e.v); dg/dmu = -p/p^3; dg/dk = -p eta2_k -
    # e zeta_k.
    e_bar = tuple(g.b * p[m] * pv - g.zeta * v[m] - g.c * p[m] * ev for m in range(3))
    per_follower = (
        gv[0], *e_bar, -g.inv3 * pv, -g.eta2_k * pv - g.zeta_k * ev,
        vy * dz - vz * dy, vx * dy - vy * dx,  # Coriolis: w_x, w_z
        x * vx + y * vy, vx * z + vz * x, y * vy + z * vz,  # frame: w_z^2, w_x w_z, w_x^2
        vy * z - vz * y, vx * y - vy * x,  # a_x, a_z
        vx, vy, vz,
    )
    # One reduction each: stacked into one sum or one matrix-vector product they ran
    # 1.2-1.35x slower at 2,000 and 10,000 followers (XLA:CPU, one core).
    sums = [jnp.sum(q) for q in per_follower]
    gv0, e0, e1, e2, mu_j, k_j, cor_x, cor_z, f_zz, f_xz, f_xx, a_x_bar, a_z_bar, *v_sum = sums
    # The leader's own gravity, -g(rho_l), with the summed cotangent.
    pl = (r, jnp.zeros_like(r), jnp.zeros_like(r))
    gl = point_gravity(pl, e, mu, k)
    plv = r * v_sum[0]
    elv = e[0] * v_sum[0] + e[1] * v_sum[1] + e[2] * v_sum[2]
    glv0 = gl.a * r * plv + gl.b * (r * elv + e[0] * plv) - gl.c * e[0] * elv - gl.eta2 * v_sum[0]
    el_bar = [gl.b * pl[m] * plv - gl.zeta * v_sum[m] - gl.c * pl[m] * elv for m in range(3)]
    e_bar = (e0 - el_bar[0], e1 - el_bar[1], e2 - el_bar[2])
    si, st, ct = terms.sin_i, terms.sin_theta, terms.cos_theta
    terms_bar = (
        gv0 - glv0,
        e_bar[0] * st + e_bar[1] * ct,  # sin_i
        e_bar[2],  # cos_i
        e_bar[0] * si,  # sin_theta
        e_bar[1] * si,  # cos_theta
        2 * cor_x - w_z * f_xz + 2 * w_x * f_xx,  # w_x
        2 * cor_z + 2 * w_z * f_zz - w_x * f_xz,  # w_z
        a_x_bar,
        a_z_bar,
        mu_j + gl.inv3 * plv,
        k_j + gl.eta2_k * plv + gl.zeta_k * elv,
    )
    return rel_bar, terms_bar


def follower_field(
    t, rel: Float[Array, "6"], args: tuple[Float[Array, "6"], Body]
) -> Float[Array, "6"]:
    """diffrax vector field of one follower about a FROZEN leader state.

    `args = (leader, body)`. Mostly useful for linearization and tests; to propagate,
    use `formation_field`, which moves the leader too.
    """
    del t
    leader, body = args
    return follower_derivative(rel, leader_terms(leader, body), body)


def formation_field(t, y: FormationState, args: Body, *, follower_axis: int = 0) -> FormationState:
    """diffrax vector field of a leader and N followers; `args` is the `Body`.

    `y.relative` is `(N, 6)`, or `(6, N)` with `follower_axis=1`. The leader's quantities
    are computed once per evaluation and shared by every follower; followers are
    batched with vmap.
    """
    del t
    body = args
    terms = leader_terms(y.leader, body)
    batched = jax.vmap(
        follower_derivative, in_axes=(follower_axis, None, None), out_axes=follower_axis
    )
    return FormationState(leader_derivative(y.leader, body), batched(y.relative, terms, body))


# ------------------------------------------------------------- general perturbations
# physics.md, "General perturbations": with a leader disturbance a_d (LVLH components)
#   vx' = h^2/r^3 - gU_x + a_dx,  h' = r (a_dy - gU_y),  w_x = r (a_dz - gU_z) / h,
#   I' = w_x c(theta),  raan' = w_x s(theta) / s(I),  theta' = h/r^2 - raan' c(I),
# and each follower's relative acceleration gains C^T a_dj - a_d.


class _LeaderKinematics(NamedTuple):
    derivative: Array  # (6,) d/dt of the leader state
    w_x: Array
    c: Array  # (3, 3) ECI <- LVLH
    r_eci: Array
    v_eci: Array
    a_lvlh: Array  # (3,) the leader's disturbance in LVLH
    leader: Array  # (6,) the leader state itself, for feedback laws


def _leader_kinematics(t, leader, body: Body, model) -> _LeaderKinematics:
    r, vx, h, _, inc, theta = leader
    k = body.k_j2
    si, ci = jnp.sin(inc), jnp.cos(inc)
    st, ct = jnp.sin(theta), jnp.cos(theta)
    c = lvlh_to_eci_matrix(leader[3], inc, theta)
    zero = jnp.zeros_like(r)
    r_eci = c[:, 0] * r
    v_eci = c @ jnp.stack([vx, h / r, zero])
    if model is None:
        a = jnp.zeros(3, leader.dtype)
    else:
        a = c.T @ model(t, r_eci, v_eci, DisturbanceFrame(c, leader, jnp.zeros(6, leader.dtype)))
    # Gradient of the J2 potential in LVLH.
    gu_x = body.mu / r**2 + k / r**4 * (1 - 3 * si**2 * st**2)
    gu_y = k * si**2 * (2 * st * ct) / r**4
    gu_z = k * (2 * si * ci) * st / r**4
    d_vx = h**2 / r**3 - gu_x + a[0]
    d_h = r * (a[1] - gu_y)
    w_x = r * (a[2] - gu_z) / h
    d_inc = w_x * ct
    # Singular at I = 0 once a disturbance has an out-of-plane part (physics.md).
    d_raan = w_x * st / si
    d_theta = h / r**2 - d_raan * ci
    deriv = jnp.stack([vx, d_vx, d_h, d_raan, d_inc, d_theta])
    return _LeaderKinematics(deriv, w_x, c, r_eci, v_eci, a, leader)


def disturbed_leader_terms(t, leader: Float[ArrayLike, "6"], body: Body, model):
    """Leader quantities with a disturbance `model` acting on the leader (None: J2 only).

    **Returns:** `(terms, kinematics)`: the `LeaderTerms` with the disturbed frame rates,
    and the leader's state derivative, ECI state and disturbance (`_LeaderKinematics`).
    a_x = d/dt w_x contains the time derivative of the disturbance along the
    trajectory; it is computed exactly by forward-mode AD of w_x along the leader's
    state derivative.
    """
    leader = jnp.asarray(leader)
    t = jnp.asarray(t, leader.dtype)
    kin = _leader_kinematics(t, leader, body, model)
    if model is None:
        base = leader_terms(leader, body)
        return base, kin

    def w_x_of(t, leader):
        return _leader_kinematics(t, leader, body, model).w_x

    _, a_x = jax.jvp(w_x_of, (t, leader), (jnp.ones_like(t), kin.derivative))
    r, vx, h, _, inc, theta = leader
    w_z = h / r**2
    a_z = kin.derivative[2] / r**2 - 2 * h * vx / r**3
    terms = LeaderTerms(r, vx, h, jnp.sin(inc), jnp.cos(inc), jnp.sin(theta),
                        jnp.cos(theta), kin.w_x, w_z, a_x, a_z)
    return terms, kin


def rotate(c, x):
    """c @ x for a 3x3 matrix and a 3-vector, written out: vmapped over followers, a
    matrix-vector product becomes a batched dot that is several times slower on CPU."""
    return c[:, 0] * x[0] + c[:, 1] * x[1] + c[:, 2] * x[2]


def rotate_back(c, x):
    """c^T @ x, written out (see `rotate`)."""
    return c[0] * x[0] + c[1] * x[1] + c[2] * x[2]


def disturbed_follower_derivative(t, rel, terms: LeaderTerms, kin: _LeaderKinematics,
                                  body: Body, model) -> Float[Array, "6"]:
    """d/dt of ONE follower's LVLH state with the follower's disturbance `model` (None:
    none) and the leader's (in `kin`)."""
    if model is None:
        return follower_derivative(rel, terms, body, -kin.a_lvlh)
    else:
        rho, drho = rel[:3], rel[3:]
        w_x, w_z = terms.w_x, terms.w_z
        # rho' + w x rho with w = (w_x, 0, w_z): the inertial relative velocity in LVLH.
        v_rel = drho + jnp.stack([-w_z * rho[1], w_z * rho[0] - w_x * rho[2], w_x * rho[1]])
        r_f = kin.r_eci + rotate(kin.c, rho)
        v_f = kin.v_eci + rotate(kin.c, v_rel)
        a_f = rotate_back(kin.c, model(t, r_f, v_f, DisturbanceFrame(kin.c, kin.leader, rel)))
    return follower_derivative(rel, terms, body, a_f - kin.a_lvlh)


def disturbed_formation_field(t, y: FormationState, args, *, follower_axis: int = 0):
    """diffrax vector field of a leader and N followers under disturbances.

    `args = (body, disturbance)` with `disturbance` a `FormationDisturbance`. The
    leader's quantities (and the jvp for a_x) are computed once per evaluation; the
    followers, with their own model parameters when `per_follower`, are vmapped.
    """
    body, dist = args
    terms, kin = disturbed_leader_terms(t, y.leader, body, dist.leader)
    axes = dist.follower_axes()

    def one(rel, model):
        return disturbed_follower_derivative(t, rel, terms, kin, body, model)

    batched = eqx.filter_vmap(one, in_axes=(follower_axis, axes), out_axes=follower_axis)
    return FormationState(kin.derivative, batched(y.relative, dist.followers))
