"""Independent references written plainly in numpy/scipy: nothing here imports
formation_jax, so the library is checked against code that shares none of its paths."""

import numpy as np
from scipy.integrate import solve_ivp

MU = 398600.4418
RE = 6378.137
J2 = 1.08262668e-3


def j2_accel(r, mu=MU, re=RE, j2=J2):
    """Two-body + J2 acceleration in ECI, r shape (..., 3)."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    r2 = x * x + y * y + z * z
    rn = np.sqrt(r2)
    f = 1.5 * j2 * mu * re**2 / rn**5
    zz = 5 * z * z / r2
    ax = -mu * x / rn**3 - f * x * (1 - zz)
    ay = -mu * y / rn**3 - f * y * (1 - zz)
    az = -mu * z / rn**3 - f * z * (3 - zz)
    return np.stack([ax, ay, az], axis=-1)


def propagate_eci(r0, v0, ts, mu=MU, re=RE, j2=J2, rtol=1e-13, atol=1e-15):
    """DOP853 propagation of several satellites' ECI states; r0, v0 shape (M, 3).
    Returns r, v of shape (T, M, 3). Each satellite is integrated on its own, so that
    one's step size never sets another's."""
    r0, v0 = np.atleast_2d(r0), np.atleast_2d(v0)
    rs, vs = [], []
    for ri, vi in zip(r0, v0, strict=True):
        def f(t, s):
            return np.concatenate([s[3:], j2_accel(s[:3], mu, re, j2)])

        sol = solve_ivp(f, (ts[0], ts[-1]), np.concatenate([ri, vi]), method="DOP853",
                        t_eval=ts, rtol=rtol, atol=atol)
        assert sol.success
        rs.append(sol.y[:3].T)
        vs.append(sol.y[3:].T)
    return np.stack(rs, 1), np.stack(vs, 1)


def propagate_formation_eci(r_l, v_l, r_f, v_f, ts, mu=MU, re=RE, j2=J2, rtol=1e-13):
    """DOP853 propagation, in ECI, of a leader and of each follower's ECI offset from it
    (r_f - r_l, v_f - v_l), one follower at a time. Integrating the offset rather than
    the follower's absolute state puts the error control on the quantity compared:
    absolute ECI states at rtol 1e-13 drift apart by ~0.1 m over 20 orbits at e = 0.74,
    which would swamp a 1 mm check. Returns leader r, v (T, 3) and follower r, v
    (T, M, 3)."""
    r_f, v_f = np.atleast_2d(r_f), np.atleast_2d(v_f)
    rs = []
    for rf, vf in zip(r_f, v_f, strict=True):
        def f(t, s):
            rl, drho = s[:3], s[6:9]
            al = j2_accel(rl, mu, re, j2)
            return np.concatenate([s[3:6], al, s[9:12], j2_accel(rl + drho, mu, re, j2) - al])

        y0 = np.concatenate([r_l, v_l, rf - r_l, vf - v_l])
        # Absolute tolerances well below each component's size: 1e-6 mm on positions.
        atol = np.array([1e-12] * 3 + [1e-15] * 3 + [1e-12] * 3 + [1e-15] * 3)
        sol = solve_ivp(f, (ts[0], ts[-1]), y0, method="DOP853", t_eval=ts,
                        rtol=rtol, atol=atol)
        assert sol.success
        y = sol.y.T
        rs.append((y[:, :3], y[:, 3:6], y[:, 6:9], y[:, 9:12]))
    rl, vl = rs[0][0], rs[0][1]
    rf = np.stack([rl + s[2] for s in rs], 1)
    vf = np.stack([vl + s[3] for s in rs], 1)
    return rl, vl, rf, vf


def kepler_to_eci(a, e, i, raan, argp, nu, mu=MU):
    """Classical elements -> ECI via the perifocal frame (a different path from the
    library's LVLH-based one)."""
    p = a * (1 - e**2)
    r_pf = p / (1 + e * np.cos(nu)) * np.array([np.cos(nu), np.sin(nu), 0.0])
    v_pf = np.sqrt(mu / p) * np.array([-np.sin(nu), e + np.cos(nu), 0.0])

    def r3(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    def r1(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])

    q = r3(raan) @ r1(i) @ r3(argp)
    return q @ r_pf, q @ v_pf


def lvlh_basis(r, v):
    """Rows: LVLH x, y, z unit vectors in ECI, built from r, v by cross products."""
    x = r / np.linalg.norm(r, axis=-1, keepdims=True)
    h = np.cross(r, v)
    z = h / np.linalg.norm(h, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-2)


def frame_rate(r, v, mu=MU, re=RE, j2=J2):
    """LVLH angular velocity (in LVLH) from the leader's actual ECI acceleration:
    w_z = |h| / r^2, w_x = r (a . z_hat) / |h|."""
    a = j2_accel(r, mu, re, j2)
    h = np.linalg.norm(np.cross(r, v), axis=-1)
    b = lvlh_basis(r, v)
    rn = np.linalg.norm(r, axis=-1)
    w_x = rn * np.einsum("...i,...i->...", a, b[..., 2, :]) / h
    w_z = h / rn**2
    return w_x, w_z


def relative_lvlh(r_l, v_l, r_f, v_f, mu=MU, re=RE, j2=J2):
    """(x, y, z, x', y', z') of followers in the leader's LVLH frame, rotating-frame
    velocity. r_l, v_l (..., 3); r_f, v_f broadcast against them."""
    b = lvlh_basis(r_l, v_l)
    w_x, w_z = frame_rate(r_l, v_l, mu, re, j2)
    rho = np.einsum("...ij,...j->...i", b, r_f - r_l)
    drho_i = np.einsum("...ij,...j->...i", b, v_f - v_l)
    w = np.stack([w_x, np.zeros_like(w_x), w_z], -1)
    w = np.broadcast_to(w, rho.shape)
    return np.concatenate([rho, drho_i - np.cross(w, rho)], -1)


def energy(r, v, mu=MU, re=RE, j2=J2):
    """Specific energy with the J2 potential, per satellite."""
    rn = np.linalg.norm(r, axis=-1)
    k = 1.5 * j2 * mu * re**2
    return 0.5 * np.sum(v * v, -1) - mu / rn - k / (3 * rn**3) + k * r[..., 2] ** 2 / rn**5


def polar_angular_momentum(r, v):
    return r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0]


def propagate_eci_extended(r0, v0, ts, mu=MU, re=RE, j2=J2, tol=1e-19):
    """Cartesian ECI J2 propagation in extended precision (80-bit long double) with
    heyoka's Taylor integrator, for checks that need a truth far below 1 mm over many
    eccentric orbits, where float64 DOP853 on absolute states is not converged.
    r0, v0 (M, 3); returns r, v (T, M, 3) as float64."""
    import heyoka as hy

    ld = np.longdouble
    x, y, z, vx, vy, vz = hy.make_vars("x", "y", "z", "vx", "vy", "vz")
    r2 = x * x + y * y + z * z
    rn = hy.sqrt(r2)
    f = 1.5 * j2 * mu * re**2 / rn**5
    zz = 5 * z * z / r2
    eqs = [(x, vx), (y, vy), (z, vz),
           (vx, -mu * x / rn**3 - f * x * (1 - zz)),
           (vy, -mu * y / rn**3 - f * y * (1 - zz)),
           (vz, -mu * z / rn**3 - f * z * (3 - zz))]
    r0, v0 = np.atleast_2d(r0), np.atleast_2d(v0)
    ta = hy.taylor_adaptive(eqs, np.zeros(6, dtype=ld), fp_type=ld, tol=ld(tol))
    grid = np.asarray(ts, dtype=ld)
    rs, vs = [], []
    for ri, vi in zip(r0, v0, strict=True):
        ta.time = grid[0]
        ta.state[:] = np.concatenate([ri, vi]).astype(ld)
        out = ta.propagate_grid(grid)
        states = np.asarray(out[-1], dtype=ld)
        rs.append(states[:, :3])
        vs.append(states[:, 3:])
    return np.stack(rs, 1), np.stack(vs, 1)


def kepler_propagate(r0, v0, ts, mu=MU):
    """Closed-form two-body motion: ECI states at times ts (from ts[0]) of satellites
    with ECI states r0, v0 (M, 3) at ts[0], through Kepler's equation in the
    eccentric-anomaly change and the Lagrange f and g coefficients (no element angles,
    so nothing is singular at e = 0 or i = 0). Elliptic orbits only.
    Returns r, v of shape (T, M, 3)."""
    r0, v0 = np.atleast_2d(np.asarray(r0, float)), np.atleast_2d(np.asarray(v0, float))
    dt = np.asarray(ts, float)[:, None] - float(ts[0])  # (T, 1)
    rn0 = np.linalg.norm(r0, axis=-1)  # (M,)
    a = 1.0 / (2.0 / rn0 - np.sum(v0 * v0, -1) / mu)
    assert np.all(a > 0), "kepler_propagate: orbit not elliptic"
    n = np.sqrt(mu / a**3)
    sigma = np.sum(r0 * v0, -1) / np.sqrt(mu)  # r0 . v0 / sqrt(mu)
    c0, s0 = 1.0 - rn0 / a, sigma / np.sqrt(a)  # e cos E0, e sin E0
    # Remove whole orbits first so that the Newton iteration works on an angle < 2 pi.
    period = 2 * np.pi / n
    k = np.floor(dt / period)
    tau = dt - k * period
    m = n * tau  # (T, M)
    de = m + 0.0
    for _ in range(60):
        f = de - c0 * np.sin(de) + s0 * (1 - np.cos(de)) - m
        fp = 1 - c0 * np.cos(de) + s0 * np.sin(de)
        step = f / fp
        de = de - step
        if np.max(np.abs(step)) < 1e-15:
            break
    cde, sde = np.cos(de), np.sin(de)
    rn = a + (rn0 - a) * cde + sigma * np.sqrt(a) * sde
    f = 1 - a / rn0 * (1 - cde)
    g = tau - (de - sde) / n
    fdot = -np.sqrt(mu * a) / (rn * rn0) * sde
    gdot = 1 - a / rn * (1 - cde)
    r = f[..., None] * r0 + g[..., None] * v0
    v = fdot[..., None] * r0 + gdot[..., None] * v0
    return r, v


def leader_state(r, v):
    """(r, vx, h, raan, inc, theta) from ECI r, v (3,) by textbook vector formulas
    (node vector; arccos for the inclination), for orbits that are not equatorial."""
    r, v = np.asarray(r, float), np.asarray(v, float)
    rn = np.linalg.norm(r)
    hv = np.cross(r, v)
    h = np.linalg.norm(hv)
    inc = np.arccos(hv[2] / h)
    node = np.cross([0.0, 0.0, 1.0], hv)
    raan = np.arctan2(node[1], node[0])
    node = node / np.linalg.norm(node)
    theta = np.arctan2(np.cross(node, r) @ hv / h, node @ r)
    return np.array([rn, r @ v / rn, h, raan, inc, theta])


def bounded_followers(r_l, v_l, seps, seed, mu=MU):
    """ECI states of followers at the given separations (km) from the leader, in random
    directions, with random relative velocities of size ~ n * sep. Each follower's
    speed is then rescaled to the leader's two-body energy, so that it keeps roughly
    the leader's period and stays a formation (a random velocity of size n * sep would
    otherwise drift ~ 6 pi sep per orbit)."""
    rng = np.random.default_rng(seed)
    a = 1 / (2 / np.linalg.norm(r_l) - v_l @ v_l / mu)
    n = np.sqrt(mu / a**3)
    energy = v_l @ v_l / 2 - mu / np.linalg.norm(r_l)
    r_f, v_f = [], []
    for sep in seps:
        d = rng.normal(size=3)
        u = rng.normal(size=3)
        r = r_l + sep * d / np.linalg.norm(d)
        v = v_l + n * sep * u / np.linalg.norm(u)
        v = v * np.sqrt(2 * (energy + mu / np.linalg.norm(r))) / np.linalg.norm(v)
        r_f.append(r)
        v_f.append(v)
    return np.array(r_f), np.array(v_f)


def eci_from_lvlh(r_l, v_l, rel, mu=MU, re=RE, j2=J2):
    """Inverse of `relative_lvlh`: follower ECI position and velocity from the leader's
    ECI state r_l, v_l (3,) and LVLH relative states rel (..., 6) with rotating-frame
    velocity: r_f = r_l + B^T rho, v_f = v_l + B^T (rho' + w x rho)."""
    b = lvlh_basis(r_l, v_l)
    w_x, w_z = frame_rate(r_l, v_l, mu, re, j2)
    rel = np.asarray(rel, dtype=float)
    rho, drho = rel[..., :3], rel[..., 3:]
    w = np.broadcast_to(np.array([w_x, 0.0, w_z]), rho.shape)
    r_f = r_l + rho @ b
    v_f = v_l + (drho + np.cross(w, rho)) @ b
    return r_f, v_f


def argument_of_latitude(r, v):
    """Unwrapped argument of latitude (rad) of ECI states r, v (T, 3), measured from the
    ascending node, from the node vector and h by cross products."""
    h = np.cross(r, v)
    node = np.cross([0.0, 0.0, 1.0], h)
    node /= np.linalg.norm(node, axis=-1, keepdims=True)
    ahead = np.cross(h / np.linalg.norm(h, axis=-1, keepdims=True), node)
    return np.unwrap(np.arctan2(np.sum(r * ahead, -1), np.sum(r * node, -1)))


def _offset_accel(rl, d, mu, re, j2):
    """a(rl + d) - a(rl) in ECI, with the Kepler part factored so that nothing cancels:
    -mu [d / |rf|^3 + rl (|rf|^-3 - |rl|^-3)]."""
    rl2 = rl @ rl
    q = (2 * (rl @ d) + d @ d) / rl2
    inv3 = rl2**-1.5
    diff3 = inv3 * np.expm1(-1.5 * np.log1p(q))
    kepler = -mu * (d * (inv3 + diff3) + rl * diff3)

    def j2_only(r):
        return j2_accel(r, mu, re, j2) - j2_accel(r, mu, re, 0.0)

    return kepler + j2_only(rl + d) - j2_only(rl)


def relative_truth(r_l, v_l, r_f, v_f, ts, mu=MU, re=RE, j2=J2, rtol=3e-14):
    """LVLH relative states (T, M, 6) of followers r_f, v_f (M, 3) about a leader r_l, v_l
    (3,), from DOP853 on the leader and each follower's ECI offset (one solve per
    follower, its offset converted with the leader of the same solve), with a
    cancellation-free offset acceleration."""
    r_f, v_f = np.atleast_2d(r_f), np.atleast_2d(v_f)
    out = []
    for rf, vf in zip(r_f, v_f, strict=True):
        def f(t, s):
            rl, d = s[:3], s[6:9]
            return np.concatenate(
                [s[3:6], j2_accel(rl, mu, re, j2), s[9:12], _offset_accel(rl, d, mu, re, j2)]
            )

        y0 = np.concatenate([r_l, v_l, rf - r_l, vf - v_l])
        atol = np.array([1e-12] * 3 + [1e-15] * 3 + [1e-12] * 3 + [1e-15] * 3)
        sol = solve_ivp(f, (ts[0], ts[-1]), y0, method="DOP853", t_eval=ts, rtol=rtol,
                        atol=atol)
        assert sol.success
        y = sol.y.T
        rl, vl = y[:, :3], y[:, 3:6]
        out.append(relative_lvlh(rl, vl, rl + y[:, 6:9], vl + y[:, 9:12], mu, re, j2))
    return np.stack(out, 1)


# ------------------------------------------------------------------------------------
# General perturbations (issue 9): drag, zonal J3..J6 and LVLH thrust in Cartesian ECI.
# Written from the textbook formulas, without autodiff, so that it shares no path with
# formation_jax/_disturbance.py.

EARTH_ROT = 7.292115e-5
# Vallado (2013) Table 8-4: base altitude km, nominal density kg/m^3; top-band H 268 km.
VALLADO_H = np.array([0, 25, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120, 130, 140, 150, 180,
                      200, 250, 300, 350, 400, 450, 500, 600, 700, 800, 900, 1000.0])
VALLADO_RHO = np.array([1.225, 3.899e-2, 1.774e-2, 3.972e-3, 1.057e-3, 3.206e-4, 8.770e-5,
                        1.905e-5, 3.396e-6, 5.297e-7, 9.661e-8, 2.438e-8, 8.484e-9, 3.845e-9,
                        2.070e-9, 5.464e-10, 2.789e-10, 7.248e-11, 2.418e-11, 9.518e-12,
                        3.725e-12, 1.585e-12, 6.967e-13, 1.454e-13, 3.614e-14, 1.170e-14,
                        5.245e-15, 3.019e-15])
EGM2008_J = {3: -2.53241051856772e-6, 4: -1.61989759991697e-6, 5: -2.27753590730836e-7,
             6: 5.40666576530422e-7}


def exponential_density(h, rho0, h0, scale):
    return rho0 * np.exp(-(h - h0) / scale)


def vallado_density(h):
    """ln(rho) linear between the table's base altitudes (top band: H = 268 km), each
    corner max(h - h_k, 0) replaced by its C^3 rounding over |h - h_k| < w_k (a quarter
    of the narrower adjacent band): ln rho = ln rho_0 + s_0 (h - h_0)
    + sum_k (s_k - s_k-1) S_k(h - h_k), summed over every base altitude."""
    hs, lr = VALLADO_H, np.log(VALLADO_RHO)
    slopes = np.append(np.diff(lr) / np.diff(hs), -1 / 268.0)
    widths = np.diff(hs)
    total = lr[0] + slopes[0] * (h - hs[0])
    for k in range(1, len(hs)):
        w = 0.25 * min(widths[k - 1], widths[k] if k < len(widths) else np.inf)
        x = h - hs[k]
        if x <= -w:
            ramp = 0.0
        elif x >= w:
            ramp = x
        else:
            # S(x) = integral of the smootherstep 6t^5 - 15t^4 + 10t^3, t = (x + w) / 2w.
            t = (x + w) / (2 * w)
            ramp = 2 * w * (t**6 - 3 * t**5 + 2.5 * t**4)
        total += (slopes[k] - slopes[k - 1]) * ramp
    return float(np.exp(total))


def drag_accel(r, v, ballistic, density, omega=EARTH_ROT, re=RE):
    """-1/2 rho B |v_rel| v_rel in km/s^2 (rho kg/m^3, B m^2/kg, v km/s: factor 1e3)."""
    v_rel = v - np.cross([0.0, 0.0, omega], r)
    rho = density(np.linalg.norm(r) - re)
    return -0.5e3 * rho * ballistic * np.linalg.norm(v_rel) * v_rel


def _legendre(n, s):
    """P_n(s) and dP_n/ds for n = 3..6 from their closed forms."""
    p = {3: (5 * s**3 - 3 * s) / 2,
         4: (35 * s**4 - 30 * s**2 + 3) / 8,
         5: (63 * s**5 - 70 * s**3 + 15 * s) / 8,
         6: (231 * s**6 - 315 * s**4 + 105 * s**2 - 5) / 16}
    dp = {3: (15 * s**2 - 3) / 2,
          4: (140 * s**3 - 60 * s) / 8,
          5: (315 * s**4 - 210 * s**2 + 15) / 8,
          6: (1386 * s**5 - 1260 * s**3 + 210 * s) / 16}
    return p[n], dp[n]


def zonal_potential(r, js=EGM2008_J, mu=MU, re=RE):
    """V = -(mu/r) sum_n J_n (Re/r)^n P_n(z/r); the acceleration is +grad V."""
    rn = np.linalg.norm(r)
    s = r[2] / rn
    return -mu / rn * sum(j * (re / rn) ** n * _legendre(n, s)[0] for n, j in js.items())


def zonal_accel(r, js=EGM2008_J, mu=MU, re=RE):
    """grad V by the chain rule: V_n = -mu J_n Re^n r^-(n+1) P_n(s), s = z/r,
    grad r = r_hat, grad s = (e_z - s r_hat) / r."""
    rn = np.linalg.norm(r)
    rh = r / rn
    s = r[2] / rn
    grad_s = (np.array([0.0, 0.0, 1.0]) - s * rh) / rn
    a = np.zeros(3)
    for n, j in js.items():
        p, dp = _legendre(n, s)
        c = -mu * j * re**n
        a += c * (-(n + 1) * rn ** -(n + 2) * p * rh + rn ** -(n + 1) * dp * grad_s)
    return a


def lvlh_to_eci_vector(r_l, v_l, u):
    """An LVLH vector (radial, along-track, normal of the leader r_l, v_l) in ECI."""
    return np.asarray(u) @ lvlh_basis(r_l, v_l)


def frame_rate_disturbed(r, v, a_extra, mu=MU, re=RE, j2=J2):
    """LVLH angular velocity from the leader's total acceleration (J2 + a_extra, ECI)."""
    a = j2_accel(r, mu, re, j2) + a_extra
    h = np.linalg.norm(np.cross(r, v), axis=-1)
    b = lvlh_basis(r, v)
    rn = np.linalg.norm(r, axis=-1)
    w_x = rn * np.einsum("...i,...i->...", a, b[..., 2, :]) / h
    return w_x, h / rn**2


def relative_lvlh_disturbed(r_l, v_l, a_extra, r_f, v_f):
    """As `relative_lvlh`, for one leader state (3,), with the frame rate of a leader that
    also feels a_extra (3,)."""
    b = lvlh_basis(r_l, v_l)
    w_x, w_z = frame_rate_disturbed(r_l, v_l, a_extra)
    rho = b @ (r_f - r_l)
    drho = b @ (v_f - v_l) - np.cross([w_x, 0.0, w_z], rho)
    return np.concatenate([rho, drho])


def perturbed_relative_truth(r_l, v_l, r_f, v_f, ts, leader_accel, follower_accels,
                             rtol=3e-14, breaks=()):
    """LVLH relative states (T, M, 6) of followers with ECI r_f, v_f (M, 3) about a leader
    r_l, v_l (3,), under J2 plus extra accelerations: `leader_accel(t, rl, vl)` and, per
    follower, `follower_accels[m](t, rf, vf, rl, vl)` (ECI km/s^2; None: none).
    DOP853 on the leader and each follower's ECI offset; relative states formed with the
    leader's disturbed frame rate. `breaks`: times where an acceleration jumps; the
    solve restarts there (the state evaluated at a break belongs to the later piece)."""
    r_f, v_f = np.atleast_2d(r_f), np.atleast_2d(v_f)
    edges = np.unique(np.concatenate([[ts[0]], [b for b in breaks if ts[0] < b < ts[-1]],
                                      [ts[-1]]]))
    zero = lambda *a: np.zeros(3)  # noqa: E731
    la = leader_accel or zero
    out = []
    for m, (rf, vf) in enumerate(zip(r_f, v_f, strict=True)):
        fa = follower_accels[m] or zero

        def f(t, s, fa=fa):
            rl, vl, d, dv = s[:3], s[3:6], s[6:9], s[9:12]
            a_l = la(t, rl, vl)
            a_f = fa(t, rl + d, vl + dv, rl, vl)
            return np.concatenate([vl, j2_accel(rl) + a_l, dv,
                                   _offset_accel(rl, d, MU, RE, J2) + a_f - a_l])

        y0 = np.concatenate([r_l, v_l, rf - r_l, vf - v_l])
        atol = np.array([1e-12] * 3 + [1e-15] * 3 + [1e-12] * 3 + [1e-15] * 3)
        pieces = []
        for k, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
            last = k == len(edges) - 2
            sel = (ts >= a) & ((ts <= b) if last else (ts < b))
            # Outputs at a break are taken at the start of the later piece.
            t_eval = np.append(ts[sel], b) if not last else ts[sel]
            sol = solve_ivp(f, (a, b), y0, method="DOP853", t_eval=t_eval, rtol=rtol,
                            atol=atol)
            assert sol.success
            pieces.append(sol.y.T[: int(sel.sum())])
            y0 = sol.y[:, -1]
        y = np.concatenate(pieces)
        rel = [relative_lvlh_disturbed(s[:3], s[3:6], la(t, s[:3], s[3:6]),
                                       s[:3] + s[6:9], s[3:6] + s[9:12])
               for t, s in zip(ts, y, strict=True)]
        out.append(np.array(rel))
    return np.stack(out, 1)
