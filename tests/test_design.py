"""Bounded J2 formation design, checked against the independent ECI truth.

Each design's initial conditions are converted to ECI with the plain numpy inverse of
the LVLH map (reference.eci_from_lvlh), propagated by DOP853 on leader and follower
offsets (reference.propagate_formation_eci), mapped back to LVLH with
reference.relative_lvlh, and their drift is fitted here by numpy least squares, with the
leader's argument of latitude from cross products. Nothing of the library's propagation,
frames or fit is on this path.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj
from formation_jax._design import bounded_pco, design_bounded
from formation_jax._drift import drift
from formation_jax._geometry import along_track, evenly_phased_pco, formation, gco, pco
from formation_jax._initial_conditions import initial_conditions

DEG = np.pi / 180
SAMPLES_PER_ORBIT = 30


def leader(alt_km, inc_deg):
    a = ref.RE + alt_km
    r, v = ref.kepler_to_eci(a, 0.0, inc_deg * DEG, 0.0, 0.0, 0.0)
    return r, v, np.asarray(fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))), a


def numpy_fit(u, q):
    """Least squares of q(u) on 1, u, harmonics 1..3 and (u - u_m) x first harmonic."""
    u_m = 0.5 * (u[0] + u[-1])
    cols = [np.ones_like(u), u]
    for k in (1, 2, 3):
        cols += [np.cos(k * u), np.sin(k * u)]
    cols += [(u - u_m) * np.cos(u), (u - u_m) * np.sin(u)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, 1), q, rcond=None)
    return coef


def truth(alt_km, inc_deg, rel0, n_orbits, rtol=1e-12):
    """Truth drift (m/orbit) and first-harmonic amplitudes (km) of followers rel0 (N, 6)."""
    r_l, v_l, _, a = leader(alt_km, inc_deg)
    period = 2 * np.pi * np.sqrt(a**3 / ref.MU)
    ts = np.linspace(0, n_orbits * period, int(n_orbits * SAMPLES_PER_ORBIT) + 1)
    r_f, v_f = ref.eci_from_lvlh(r_l, v_l, np.atleast_2d(rel0))
    rl, vl, rf, vf = ref.propagate_formation_eci(r_l, v_l, r_f, v_f, ts, rtol=rtol)
    rel = ref.relative_lvlh(rl[:, None], vl[:, None], rf, vf)
    u = ref.argument_of_latitude(rl, vl)
    u = u - u[0]
    out = []
    for j in range(rel.shape[1]):
        cy = numpy_fit(u, rel[:, j, 1])
        cz = numpy_fit(u, rel[:, j, 2])
        out.append(
            dict(
                along=2 * np.pi * cy[1] * 1e3,
                cross=2 * np.pi * np.hypot(cz[-2], cz[-1]) * 1e3,
                y_amp=np.hypot(cy[2], cy[3]),
                z_amp=np.hypot(cz[2], cz[3]),
                z_phase=np.arctan2(cz[2], cz[3]),
            )
        )
    return out


@pytest.fixture(scope="module")
def leo():
    return leader(700.0, 45.0)


@pytest.fixture(scope="module")
def pco90(leo):
    return bounded_pco(jnp.asarray(leo[2]), 1.0, 90 * DEG, n_orbits=15)


def test_analytical_guesses_drift_as_published(leo):
    # Issue targets: HCW about -13 m/orbit, SS about -10 m/orbit at 700 km, 45 deg, 1 km.
    geom = pco(1.0, 90 * DEG)
    rel = np.stack(
        [
            np.asarray(initial_conditions(jnp.asarray(leo[2]), geom, m))
            for m in ("hcw", "ss", "mean")
        ]
    )
    hcw, ss, mean = truth(700.0, 45.0, rel, 15)
    assert -14.0 < hcw["along"] < -12.5
    assert -11.0 < ss["along"] < -9.5
    # The J2-invariant mean-element conditions are two orders of magnitude better.
    assert abs(mean["along"]) < 0.1


def test_pco_alpha90_meets_target_in_truth(pco90):
    res = pco90
    (t,) = truth(700.0, 45.0, res.rel0, 15)
    assert abs(t["along"]) <= 0.01
    # Geometry held: a 1 km PCO, not a leader-follower string.
    assert abs(t["y_amp"] - 1.0) < 0.02 and abs(t["z_amp"] - 1.0) < 0.02
    assert abs(t["z_phase"] - 90 * DEG) < 1 * DEG
    assert float(res.geometry_error.amplitude) < 0.02
    # The library's own fit agrees with the truth's.
    assert abs(float(res.drift_after.along_track) * 1e3 - t["along"]) < 2e-3
    assert abs(float(res.drift_before.along_track)) > abs(float(res.drift_after.along_track))


@pytest.mark.slow
def test_pco_alpha90_over_60_orbits_in_truth(leo):
    res = bounded_pco(jnp.asarray(leo[2]), 1.0, 90 * DEG, n_orbits=60)
    (t,) = truth(700.0, 45.0, res.rel0, 60)
    assert abs(t["along"]) <= 0.02
    assert abs(t["z_amp"] - 1.0) < 0.02


def test_pco_alpha0_along_track_and_unavoidable_cross_track(leo):
    res = bounded_pco(jnp.asarray(leo[2]), 1.0, 0.0, n_orbits=15)
    (t,) = truth(700.0, 45.0, res.rel0, 15)
    assert abs(t["along"]) <= 0.001
    # delta-i = rho/a makes the node drift: 2 pi (3/2) J2 (Re/a)^2 sin^2 i rho per orbit.
    a = ref.RE + 700.0
    expected = 2 * np.pi * 1.5 * ref.J2 * (ref.RE / a) ** 2 * np.sin(45 * DEG) ** 2 * 1e3
    assert abs(t["cross"] - expected) < 0.05 * expected
    assert abs(float(res.drift_after.cross_track) * 1e3 - t["cross"]) < 0.05
    assert abs(t["z_amp"] - 1.0) < 0.02


def test_sun_synchronous_pco(leo):
    _, _, lead, _ = leader(514.0, 97.44)
    res = bounded_pco(jnp.asarray(lead), 1.0, 90 * DEG, n_orbits=15)
    (t,) = truth(514.0, 97.44, res.rel0, 15)
    assert abs(t["along"]) <= 0.005
    assert abs(t["z_amp"] - 1.0) < 0.02


def test_10km_pco(leo):
    res = bounded_pco(jnp.asarray(leo[2]), 10.0, 90 * DEG, n_orbits=15)
    (t,) = truth(700.0, 45.0, res.rel0, 15)
    assert abs(t["along"]) <= 0.07
    assert abs(t["y_amp"] - 10.0) < 0.2 and abs(t["z_amp"] - 10.0) < 0.2


def test_eight_followers_designed_together(leo):
    geom = evenly_phased_pco(1.0, 8, 0.0)
    res = design_bounded(jnp.asarray(leo[2]), geom, n_orbits=15)
    assert res.rel0.shape == (8, 6)
    rows = truth(700.0, 45.0, res.rel0, 15)
    for t, phase in zip(rows, np.asarray(geom.phase), strict=True):
        assert abs(t["along"]) <= 0.01, (phase, t)
        assert abs(t["y_amp"] - 1.0) < 0.02
    # Each follower keeps its own phase on the circle (no two collapse together).
    phases = np.array([t["z_phase"] for t in rows])
    gaps = np.angle(np.exp(1j * (np.roll(phases, -1) - phases)))
    assert np.all(np.abs(gaps - 2 * np.pi / 8) < 3 * DEG)


def test_mixed_formation_in_one_call(leo):
    # Different specs stacked into one batch (8 followers: the shapes of the test above,
    # so the compiled kernel is reused).
    geom = formation([evenly_phased_pco(2.0, 6, 0.2), gco(0.5, 1.0), along_track(0.3)])
    res = design_bounded(jnp.asarray(leo[2]), geom, n_orbits=15)
    assert res.rel0.shape == (8, 6)
    assert np.all(np.abs(np.asarray(res.drift_after.along_track)) < 1e-5)
    g = res.drift_after.geometry
    np.testing.assert_allclose(np.asarray(g.z_amplitude)[:6], 2.0, rtol=0.02)
    assert abs(float(g.z_amplitude[6]) - np.sqrt(3) / 4) < 0.01
    assert abs(float(g.y_offset[7]) - 0.3) < 0.003 and float(g.z_amplitude[7]) < 1e-3


def test_repeated_design_does_not_recompile(leo, pco90):
    # Same shapes as the fixture's design: the compiled drift-and-Jacobian kernel is
    # reused (speed itself is measured in benchmarks, not asserted here).
    traces = []

    def listener(event, duration, **kwargs):
        del duration
        if event.endswith("jaxpr_trace_duration") and "_drift_and_jacobian" in str(
            kwargs.get("fun_name", "")
        ):
            traces.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        res = bounded_pco(jnp.asarray(leo[2]), 1.5, 30 * DEG, n_orbits=15)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert traces == []
    assert abs(float(res.drift_after.along_track)) < 1e-6


def test_cli_design(tmp_path, capsys):
    from formation_jax._cli import main

    out = tmp_path / "design.png"
    assert (
        main(
            [
                "design",
                "--alt",
                "700",
                "--inc",
                "45",
                "--pco",
                "1.0",
                "--phase",
                "90",
                "--orbits",
                "15",
                "--plot",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    for word in ("Hill/CW", "Schweighart-Sedwick", "mean elements", "optimized", "m/orbit"):
        assert word in text
    assert out.stat().st_size > 10_000


def test_drift_fit_recovers_synthetic_coefficients():
    u = np.linspace(0, 2 * np.pi * 6, 6 * 30 + 1)
    b, c, rate_a, rate_b = 3e-4, 0.2, 2e-5, -1e-5
    u_m = 0.5 * u[-1]
    y = c + b * u + 0.9 * np.cos(u + 0.3) + 0.01 * np.sin(3 * u)
    z = 1.1 * np.sin(u + 0.7) + (u - u_m) * (rate_a * np.cos(u) + rate_b * np.sin(u))
    x = 0.45 * np.sin(u + 0.3)
    rel = np.zeros((u.size, 6))
    rel[:, 0], rel[:, 1], rel[:, 2] = x, y, z
    d = drift(jnp.asarray(u), jnp.asarray(rel))
    assert np.isclose(float(d.along_track), 2 * np.pi * b, rtol=1e-9)
    assert np.isclose(float(d.cross_track), 2 * np.pi * np.hypot(rate_a, rate_b), rtol=1e-8)
    g = d.geometry
    assert np.isclose(float(g.y_amplitude), 0.9) and np.isclose(float(g.y_phase), 0.3)
    assert np.isclose(float(g.x_amplitude), 0.45) and np.isclose(float(g.x_phase), 0.3)
    assert np.isclose(float(g.z_phase), 0.7, atol=1e-9) and np.isclose(float(g.y_offset), c)


@pytest.mark.parametrize("radius", [0.0, -1.0, np.nan, np.inf])
def test_bad_radius_raises(radius):
    with pytest.raises(ValueError, match="radius"):
        pco(radius, 0.0)


def test_bad_phase_and_counts_raise():
    with pytest.raises(ValueError, match="phase"):
        pco(1.0, np.nan)
    with pytest.raises(ValueError, match="n_followers"):
        evenly_phased_pco(1.0, 0)
    with pytest.raises(ValueError, match="separation"):
        along_track(0.0)


@pytest.mark.parametrize("n_orbits", [0, -3, np.nan, 1])
def test_bad_horizon_raises(leo, n_orbits):
    with pytest.raises(ValueError, match="n_orbits"):
        bounded_pco(jnp.asarray(leo[2]), 1.0, 0.0, n_orbits=n_orbits)


def test_bad_guess_and_leader_raise(leo):
    with pytest.raises(ValueError, match="guess"):
        bounded_pco(jnp.asarray(leo[2]), 1.0, 0.0, guess="magic")
    bad = np.asarray(leo[2]).copy()
    bad[0] = -1.0
    with pytest.raises(ValueError, match="radius"):
        bounded_pco(jnp.asarray(bad), 1.0, 0.0)
