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
    for ri, vi in zip(r0, v0):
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
    rs, vs = [], []
    for rf, vf in zip(r_f, v_f):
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
    for ri, vi in zip(r0, v0):
        ta.time = grid[0]
        ta.state[:] = np.concatenate([ri, vi]).astype(ld)
        out = ta.propagate_grid(grid)
        states = np.asarray(out[-1], dtype=ld)
        rs.append(states[:, :3])
        vs.append(states[:, 3:])
    return np.stack(rs, 1), np.stack(vs, 1)
