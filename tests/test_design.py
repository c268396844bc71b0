"""Bounded J2 formation design, checked against the independent ECI truth.

Each design's initial conditions are converted to ECI with the plain numpy inverse of
the LVLH map (reference.eci_from_lvlh) and propagated by DOP853 on leader and follower
offsets; the along-track drift is measured there from orbit means of y over exactly one
in-plane period each (drift_truth.py: Gauss-Legendre on the dense output, the period
measured from the truth itself). Nothing of the library's propagation, frames or fit is
on this path, and the measure is a different one from the library's fit, so a bias of
the library's measure (which the optimizer would drive to zero) shows up here.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from drift_truth import along_track_truth, leader_rv

import formation_jax as fj
from formation_jax._design import bounded_pco, design_bounded
from formation_jax._geometry import along_track, evenly_phased_pco, formation, gco, pco
from formation_jax._initial_conditions import initial_conditions

DEG = np.pi / 180


def leader(alt_km, inc_deg, e=0.0):
    r, v = leader_rv(alt_km, e, inc_deg, 0.0, 0.0, 0.0)
    return r, v, np.asarray(fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))), ref.RE + alt_km


def truth(lead, rel0, n_orbits):
    r, v = lead[0], lead[1]
    return along_track_truth(r, v, np.atleast_2d(np.asarray(rel0)), n_orbits)


def agrees(reported_km, truth_m):
    """The library's report (km/orbit) agrees with the truth (m/orbit): within 20 % or
    1e-3 m/orbit."""
    rep = float(reported_km) * 1e3
    return abs(rep - truth_m) <= max(0.2 * abs(truth_m), 1e-3)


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
    hcw, ss, mean = truth(leo, rel, 15)["drift"]
    assert -14.0 < hcw < -12.5
    assert -11.0 < ss < -9.5
    # The J2-invariant mean-element conditions are two orders of magnitude better.
    assert abs(mean) < 0.1


def test_pco_alpha90_meets_target_in_truth(leo, pco90):
    res = pco90
    t = truth(leo, res.rel0, 30)
    assert abs(t["drift"][0]) <= 0.01
    assert t["excursion"][0] <= 1.0
    # Geometry held in the first orbit: a 1 km PCO, not a leader-follower string.
    g = t["geometry"][0]
    assert abs(g["y_amp"] - 1.0) < 0.02 and abs(g["z_amp"] - 1.0) < 0.02
    assert abs(2 * g["x_amp"] - 1.0) < 0.02
    assert abs(g["z_phase"] - 90 * DEG) < 0.02 and abs(g["x_phase"] - 90 * DEG) < 0.02
    assert float(res.geometry_error.amplitude) < 0.02
    # The report is the truth's: guess and design, over the long check horizon.
    assert res.check_orbits == 150
    assert agrees(res.drift_after.along_track, t["drift"][0])
    assert res.improved
    assert abs(float(res.drift_before.along_track)) > abs(float(res.drift_after.along_track))


def test_low_inclination_eccentric_pco_holds_in_truth():
    # The case the old (biased) objective failed: i = 10 deg, e = 0.01, 3 km PCO. The old
    # design reported -3e-9 m/orbit while this truth measured +0.069 m/orbit (6.8 m of
    # excursion over 100 orbits), and its mean-element guess was 4 % off in-plane.
    # Designed at the defaults (15 orbits), checked over 30 orbits in the truth.
    r, v = leader_rv(500.0, 0.01, 10.0, 30.0, 60.0, 0.0)
    lead = (r, v)
    leader0 = fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))
    res = bounded_pco(leader0, 3.0, 30 * DEG)
    t = truth(lead, np.stack([np.asarray(res.rel0_guess), np.asarray(res.rel0)]), 30)
    guess, design = t["drift"]
    assert abs(guess) > 0.05  # the guess alone is not enough here
    assert abs(design) <= 0.01
    assert t["excursion"][1] <= 0.5
    assert agrees(res.drift_after.along_track, design)
    assert agrees(res.drift_before.along_track, guess)
    g = t["geometry"][1]
    for got, want in ((2 * g["x_amp"], 3.0), (g["y_amp"], 3.0), (g["z_amp"], 3.0)):
        assert abs(got - want) < 0.02 * want
    assert abs(g["x_phase"] - 30 * DEG) < 0.02 and abs(g["z_phase"] - 30 * DEG) < 0.02


def test_pco_alpha0_along_track_and_unavoidable_cross_track(leo):
    res = bounded_pco(jnp.asarray(leo[2]), 1.0, 0.0, n_orbits=15)
    t = truth(leo, res.rel0, 15)
    assert abs(t["drift"][0]) <= 0.01
    # delta-i = rho/a makes the node drift: 2 pi (3/2) J2 (Re/a)^2 sin^2 i rho per orbit.
    a = ref.RE + 700.0
    expected = 2 * np.pi * 1.5 * ref.J2 * (ref.RE / a) ** 2 * np.sin(45 * DEG) ** 2 * 1e3
    assert abs(float(res.drift_after.cross_track) * 1e3 - expected) < 0.05 * expected
    assert abs(t["geometry"][0]["z_amp"] - 1.0) < 0.02
    # The slow J2 shear of in-plane vs cross-track phase is reported: 2 pi argp_dot/M_dot.
    shear = 2 * np.pi * 0.75 * ref.J2 * (ref.RE / a) ** 2 * (5 * np.cos(45 * DEG) ** 2 - 1)
    assert abs(float(res.geometry_error.shear_per_orbit) - shear) < 0.01 * shear


def test_sun_synchronous_pco():
    lead = leader(514.0, 97.44)
    res = bounded_pco(jnp.asarray(lead[2]), 1.0, 90 * DEG, n_orbits=15)
    t = truth(lead, res.rel0, 15)
    assert abs(t["drift"][0]) <= 0.01
    assert abs(t["geometry"][0]["z_amp"] - 1.0) < 0.02


def test_10km_pco(leo):
    res = bounded_pco(jnp.asarray(leo[2]), 10.0, 90 * DEG, n_orbits=15)
    t = truth(leo, res.rel0, 15)
    assert abs(t["drift"][0]) <= 0.01
    g = t["geometry"][0]
    assert abs(g["y_amp"] - 10.0) < 0.2 and abs(g["z_amp"] - 10.0) < 0.2


def test_eight_followers_designed_together(leo):
    geom = evenly_phased_pco(1.0, 8, 0.0)
    res = design_bounded(jnp.asarray(leo[2]), geom, n_orbits=15)
    assert res.rel0.shape == (8, 6)
    assert np.all(np.abs(np.asarray(res.drift_after.along_track)) < 1e-5)
    g = res.drift_after.geometry
    np.testing.assert_allclose(np.asarray(g.y_amplitude), 1.0, rtol=0.02)
    # Each follower keeps its own phase on the circle (no two collapse together).
    phases = np.asarray(g.z_phase)
    gaps = np.angle(np.exp(1j * (np.roll(phases, -1) - phases)))
    assert np.all(np.abs(gaps - 2 * np.pi / 8) < 3 * DEG)
    # Two of them in the truth (the others share the kernel and the measure).
    t = truth(leo, np.asarray(res.rel0)[[0, 3]], 15)
    assert np.all(np.abs(t["drift"]) <= 0.01), t["drift"]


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
    assert abs(float(res.drift_after.along_track)) < 1e-5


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


def test_geometry_that_cannot_be_produced_raises_before_any_solve(leo):
    lead = jnp.asarray(leo[2])
    # A 10,000 km "PCO" around a 7078 km orbit: not a relative orbit at all.
    with pytest.raises(ValueError, match="not small compared with the leader's orbit"):
        bounded_pco(lead, 1e4)
    with pytest.raises(ValueError, match="not small compared"):
        initial_conditions(lead, gco(400.0), "hcw")
    # A follower whose radial swing reaches the ground below a low perigee.
    r, v = leader_rv(60.0, 0.05, 45.0)
    low = fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))
    with pytest.raises(ValueError, match="surface"):
        design_bounded(low, fj.in_plane_ellipse(70.0))


@pytest.mark.parametrize("inc_deg", [0.0, 180.0])
def test_equatorial_leader_guess_is_the_requested_pco(inc_deg):
    # i = 0 used to raise ("semi-major axis a must be finite") and i = 180 to start the
    # follower 12,560 km away. The mean-element guess alone, over 10 orbits in truth.
    lead = leader(700.0, inc_deg)
    rel0 = np.asarray(initial_conditions(jnp.asarray(lead[2]), pco(1.0, 90 * DEG), "mean"))
    assert np.linalg.norm(rel0[:3]) < 1.2
    t = truth(lead, rel0, 10)
    g = t["geometry"][0]
    assert abs(g["y_amp"] - 1.0) < 0.02 and abs(g["z_amp"] - 1.0) < 0.02
    assert abs(g["z_phase"] - 90 * DEG) < 0.02
    assert abs(t["drift"][0]) < 0.1


# Across the ranges of the issue: altitude 350-2000 km, e <= 0.02, i 5-175 deg,
# PCO/GCO 0.1-20 km, any phase; equatorial and retrograde leaders; e = 0.5.
SLOW_CASES = [
    # perigee alt km, e, i deg, kind, radius km, phase deg
    (350.0, 0.001, 5.0, "pco", 0.1, 0.0),
    (500.0, 0.01, 10.0, "pco", 3.0, 30.0),
    (700.0, 0.0, 0.0, "pco", 1.0, 90.0),
    (700.0, 0.0, 180.0, "gco", 5.0, 200.0),
    (2000.0, 0.02, 175.0, "pco", 20.0, 45.0),
    (600.0, 0.015, 97.8, "gco", 10.0, 135.0),
    (1000.0, 0.005, 63.4, "pco", 2.0, 300.0),
    (7000.0 - 6378.137, 0.5, 30.0, "pco", 1.0, 90.0),  # a = 14,000 km
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "case", SLOW_CASES, ids=[f"{c[0]:.0f}km-e{c[1]}-i{c[2]}-{c[3]}{c[4]}" for c in SLOW_CASES]
)
def test_design_holds_over_100_orbits_in_truth(case):
    alt, e, inc, kind, radius, phase = case
    r, v = leader_rv(alt, e, inc, 30.0, 60.0, 10.0)
    leader0 = fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))
    geom = (pco if kind == "pco" else gco)(radius, phase * DEG)
    res = design_bounded(leader0, geom)
    t = along_track_truth(r, v, np.stack([np.asarray(res.rel0_guess), np.asarray(res.rel0)]), 100)
    guess, design = t["drift"]
    assert abs(design) <= 0.01, (design, guess)
    assert t["excursion"][1] <= 2.0, t["excursion"]
    assert abs(design) <= abs(guess) + 1e-4
    assert agrees(res.drift_after.along_track, design)
    if e <= 0.02:
        g = t["geometry"][1]
        z_want = radius if kind == "pco" else np.sqrt(3) / 2 * radius
        for got, want in ((2 * g["x_amp"], radius), (g["y_amp"], radius), (g["z_amp"], z_want)):
            assert abs(got - want) < 0.02 * want, (got, want)
        wrap = lambda x: np.angle(np.exp(1j * x))  # noqa: E731
        assert abs(wrap(g["x_phase"] - phase * DEG)) < 0.02
        assert abs(wrap(g["z_phase"] - phase * DEG)) < 0.02


@pytest.mark.slow
def test_design_under_zonal_harmonics_holds_in_a_j2_j6_truth():
    """With `disturbance=fj.ZonalHarmonics()` the design removes most of the drift that
    J3-J6 add (which a J2-only design leaves), checked in an ECI truth with J2..J6.

    Measured: J2-only design +0.056 m/orbit, zonal design -0.017 m/orbit in the truth over
    30 orbits, while the library's own check reports ~1e-5 m/orbit for the zonal design:
    its measure uses J2 secular phases, and J3's long-period motion of the leader's
    eccentricity (comparable to e = 0.001 here) is not in it. The report is therefore not
    asserted against the truth for disturbed designs (see design_bounded's docstring)."""
    r, v = leader_rv(700.0, 0.001, 45.0, 30.0, 60.0, 10.0)
    leader0 = fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))
    geom = pco(1.0, 0.3)
    j2_only = design_bounded(leader0, geom, n_orbits=5, check_factor=4)
    zonal = design_bounded(leader0, geom, n_orbits=5, check_factor=4,
                           disturbance=fj.ZonalHarmonics())
    t = along_track_truth(
        r, v, np.stack([np.asarray(j2_only.rel0), np.asarray(zonal.rel0)]), 30,
        accel=lambda x: ref.j2_accel(x) + ref.zonal_accel(x),
    )
    assert abs(t["drift"][0]) > 0.02, t["drift"]  # J3-J6 matter at this level
    assert abs(t["drift"][1]) <= abs(t["drift"][0]) / 3, t["drift"]
