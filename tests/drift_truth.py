"""Truth for the drift of a formation: orbit-averaged along-track positions in an
independent Cartesian ECI J2 propagation (numpy/scipy only; nothing of formation_jax).

The along-track position y of each follower (leader's LVLH frame, from reference.py) is
averaged over consecutive windows of exactly one in-plane period of the relative motion,
by Gauss-Legendre quadrature on the solver's dense output, so that the in-plane ellipse
(which turns with the perigee, ~1e-3 slower than the argument of latitude in LEO)
averages out exactly and only the secular part remains. The in-plane period is measured
from the truth itself: for near-circular leaders as the frequency of the follower's
radial oscillation (a one-dimensional least-squares search), for eccentric leaders
(e > 0.05) as the mean spacing of the leader's perigee passages. The drift is the slope of
a straight line through the orbit means; the excursion is their range.
"""

import numpy as np
import reference as ref
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar


def leader_rv(alt_km, e, inc_deg, raan_deg=30.0, argp_deg=60.0, nu_deg=0.0):
    """ECI state of a leader with perigee altitude `alt_km`."""
    a = (ref.RE + alt_km) / (1 - e)
    d = np.pi / 180
    return ref.kepler_to_eci(a, e, inc_deg * d, raan_deg * d, argp_deg * d, nu_deg * d)


def _solve(r_l, v_l, dr, dv, t_end, rtol, accel=ref.j2_accel):
    def f(t, s):
        rl, d = s[:3], s[6:9]
        al = accel(rl)
        return np.concatenate([s[3:6], al, s[9:12], accel(rl + d) - al])

    atol = np.array([1e-12] * 3 + [1e-15] * 3 + [1e-12] * 3 + [1e-15] * 3)
    sol = solve_ivp(
        f,
        (0.0, t_end),
        np.concatenate([r_l, v_l, dr, dv]),
        method="DOP853",
        rtol=rtol,
        atol=atol,
        dense_output=True,
    )
    assert sol.success
    return sol.sol


def _lvlh(sol, t):
    y = sol(t).T
    rl, vl, rf, vf = y[:, :3], y[:, 3:6], y[:, :3] + y[:, 6:9], y[:, 3:6] + y[:, 9:12]
    return rl, vl, ref.relative_lvlh(rl, vl, rf, vf)


def argument_of_latitude(r, v):
    """Angle of r from the ascending node in the orbit plane; for an equatorial orbit
    (node undefined) from the ECI x axis, i.e. the longitude (or minus it, retrograde)."""
    h = np.cross(r, v)
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    node = np.cross(np.array([0.0, 0.0, 1.0]), h)
    nn = np.linalg.norm(node, axis=-1, keepdims=True)
    x_axis = np.broadcast_to(np.array([1.0, 0.0, 0.0]), node.shape)
    node = np.where(nn > 1e-9, node / np.maximum(nn, 1e-300), x_axis)
    ahead = np.cross(h, node)
    return np.arctan2(np.sum(r * ahead, -1), np.sum(r * node, -1))


def _in_plane_period(sol, t_end, p_kepler, e):
    ts = np.linspace(0.0, t_end, int(64 * t_end / p_kepler) + 1)
    rl, vl, rel = _lvlh(sol, ts)
    if e > 0.05:
        rn = np.linalg.norm(rl, axis=1)
        k = np.flatnonzero((rn[1:-1] < rn[:-2]) & (rn[1:-1] <= rn[2:])) + 1
        # Parabolic refinement of each perigee passage on the sample grid.
        y0, y1, y2 = rn[k - 1], rn[k], rn[k + 1]
        tp = ts[k] + 0.5 * (ts[1] - ts[0]) * (y0 - y2) / (y0 - 2 * y1 + y2)
        return np.polyfit(np.arange(tp.size), tp, 1)[0]
    u = np.unwrap(argument_of_latitude(rl, vl))
    w_d = np.polyfit(ts, u, 1)[0]
    x = rel[:, 0]
    if np.ptp(x) < 2e-3:  # no in-plane oscillation to time: any near-orbital window
        return 2 * np.pi / w_d

    def misfit(w):
        cols = [
            np.ones_like(ts),
            ts,
            np.cos(w * ts),
            np.sin(w * ts),
            np.cos(2 * w_d * ts),
            np.sin(2 * w_d * ts),
            np.cos(w_d * ts),
            np.sin(w_d * ts),
        ]
        basis = np.stack(cols, 1)
        coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
        return np.sum((basis @ coef - x) ** 2)

    coarse = np.linspace(0.99 * w_d, 1.01 * w_d, 401)
    w0 = coarse[np.argmin([misfit(w) for w in coarse])]
    step = coarse[1] - coarse[0]
    w = minimize_scalar(
        misfit, bounds=(w0 - step, w0 + step), method="bounded", options={"xatol": 1e-14}
    ).x
    return 2 * np.pi / w


def along_track_truth(r_l, v_l, rel0, n_orbits, rtol=1e-12, nodes=None, accel=ref.j2_accel):
    """Orbit means of the along-track position of each follower `rel0` (N, 6) over
    `n_orbits` in-plane periods, and first-orbit geometry. `accel(r)` is the ECI gravity
    acceleration of position-only forces (default J2).

    Returns dict(drift m/orbit (N,), excursion m (N,), means km (n_orbits, N),
    period s, geometry: list of dicts with first-orbit amplitudes (km) and phases of
    x = A sin(u + ax), y = yc + B cos(u + ay), z = C sin(u + az), u since the start)."""
    rel0 = np.atleast_2d(rel0)
    a = -ref.MU / (2 * (0.5 * v_l @ v_l - ref.MU / np.linalg.norm(r_l)))
    hv = np.cross(r_l, v_l)
    ev = np.cross(v_l, hv) / ref.MU - r_l / np.linalg.norm(r_l)
    e = np.linalg.norm(ev)
    p_kep = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    t_end = (n_orbits + 0.1) * p_kep * 1.01
    if nodes is None:
        nodes = 48 if e < 0.05 else 256
    gx, gw = np.polynomial.legendre.leggauss(nodes)
    out = dict(drift=[], excursion=[], means=[], geometry=[], period=[])
    for row in rel0:
        dr, dv = ref.eci_from_lvlh(r_l, v_l, row[None])
        sol = _solve(r_l, v_l, dr[0] - r_l, dv[0] - v_l, t_end, rtol, accel)
        period = _in_plane_period(sol, n_orbits * p_kep, p_kep, e)
        starts = period * np.arange(n_orbits)
        t = (starts[:, None] + 0.5 * period * (gx[None] + 1)).ravel()
        _, _, rel = _lvlh(sol, t)
        means = (rel[:, 1].reshape(n_orbits, nodes) @ gw) / 2
        slope = np.polyfit(np.arange(n_orbits), means, 1)[0]
        out["drift"].append(slope * 1e3)
        out["excursion"].append(np.ptp(means) * 1e3)
        out["means"].append(means)
        out["period"].append(period)
        # First orbit: fit x, y, z in u - u0 with harmonics 1..2.
        ts = np.linspace(0.0, period, 129)[:-1]
        rl, vl, rel = _lvlh(sol, ts)
        u = np.unwrap(argument_of_latitude(rl, vl))
        u = u - u[0]
        basis = np.stack([np.ones_like(u), np.cos(u), np.sin(u), np.cos(2 * u), np.sin(2 * u)], 1)
        cx, cy, cz = (np.linalg.lstsq(basis, rel[:, k], rcond=None)[0] for k in range(3))
        out["geometry"].append(
            dict(
                x_amp=np.hypot(cx[1], cx[2]),
                x_phase=np.arctan2(cx[1], cx[2]),
                y_amp=np.hypot(cy[1], cy[2]),
                y_phase=np.arctan2(-cy[2], cy[1]),
                y_offset=cy[0],
                z_amp=np.hypot(cz[1], cz[2]),
                z_phase=np.arctan2(cz[1], cz[2]),
            )
        )
    out["drift"] = np.array(out["drift"])
    out["excursion"] = np.array(out["excursion"])
    out["means"] = np.stack(out["means"], 1)
    return out
