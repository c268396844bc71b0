"""Benchmark of issue 8: bounded J2 formations that stay bounded in an independent truth.

Task: a grid of leaders and formations over the ranges of the issue (perigee altitude
350-2000 km, e <= 0.02, i 0-180 deg incl. equatorial and retrograde, PCO/GCO radius
0.1-20 km, various phases) plus an e = 0.5 leader. For each scenario, four initial
conditions for the same requested geometry:

- Hill/CW (`hcw_initial_conditions`), Schweighart-Sedwick (`ss_initial_conditions`),
  J2-invariant mean elements (`mean_element_initial_conditions`);
- the design (`design_bounded` at its defaults: 15-orbit horizon, checked over 150).

Compared against: an independent Cartesian ECI J2 truth (scipy DOP853 on leader and
follower offsets, tests/drift_truth.py, no formation_jax code), in which the drift is
the slope of orbit means of the along-track position over windows of exactly one
in-plane period, over 100 orbits; the excursion is the range of those orbit means.
Also printed: the design's own long-horizon report (`DesignResult.drift_after`), its
ratio to the truth, and the design time, first call (compiling, in a fresh process the
first scenario also compiles the analytical guesses) and a repeat of the same call.

    python benchmarks/bench_design.py            # ~15-25 minutes on 2 busy cores
    python benchmarks/bench_design.py --quick    # 3 scenarios
"""

import argparse
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from drift_truth import along_track_truth, leader_rv  # noqa: E402

import formation_jax as fj  # noqa: E402

DEG = np.pi / 180
# perigee altitude km, e, i deg, kind, radius km, phase deg
SCENARIOS = [
    (350.0, 0.001, 5.0, "pco", 0.1, 0.0),
    (500.0, 0.01, 10.0, "pco", 3.0, 30.0),
    (700.0, 0.0005, 45.0, "pco", 1.0, 90.0),
    (700.0, 0.0, 0.0, "pco", 1.0, 90.0),
    (700.0, 0.0, 180.0, "gco", 5.0, 200.0),
    (514.0, 0.001, 97.44, "pco", 10.0, 270.0),
    (600.0, 0.015, 97.8, "gco", 10.0, 135.0),
    (1000.0, 0.005, 63.4, "pco", 2.0, 300.0),
    (1500.0, 0.02, 30.0, "gco", 0.5, 60.0),
    (2000.0, 0.02, 175.0, "pco", 20.0, 45.0),
    (800.0, 0.008, 120.0, "pco", 20.0, 180.0),
    (400.0, 0.003, 80.0, "gco", 0.2, 330.0),
    (7000.0 - 6378.137, 0.5, 30.0, "pco", 1.0, 90.0),
]
METHODS = ("hcw", "ss", "mean")


def run(case, n_orbits):
    alt, e, inc, kind, radius, phase = case
    r, v = leader_rv(alt, e, inc, 30.0, 60.0, 10.0)
    leader0 = fj.leader_from_eci(jnp.asarray(r), jnp.asarray(v))
    geom = (fj.pco if kind == "pco" else fj.gco)(radius, phase * DEG)
    t0 = time.perf_counter()
    res = fj.design_bounded(leader0, geom)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    fj.design_bounded(leader0, geom)
    repeat = time.perf_counter() - t0
    guesses = [np.asarray(fj.initial_conditions(leader0, geom, m)) for m in METHODS]
    # The large drifts of HCW and SS need no tight truth; the design's do.
    loose = along_track_truth(r, v, np.stack(guesses[:2]), n_orbits, rtol=1e-10)
    tight = along_track_truth(r, v, np.stack([guesses[2], np.asarray(res.rel0)]), n_orbits)
    drift = np.concatenate([loose["drift"], tight["drift"]])
    excursion = np.concatenate([loose["excursion"], tight["excursion"]])
    g = tight["geometry"][1]
    z_want = radius if kind == "pco" else np.sqrt(3) / 2 * radius
    geo_err = max(
        abs(2 * g["x_amp"] / radius - 1), abs(g["y_amp"] / radius - 1), abs(g["z_amp"] / z_want - 1)
    )
    return dict(
        drift=drift,
        excursion=excursion,
        report=float(res.drift_after.along_track) * 1e3,
        first=first,
        repeat=repeat,
        iterations=res.iterations,
        improved=res.improved,
        geo_err=geo_err,
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--orbits", type=int, default=100)
    args = parser.parse_args()
    cases = SCENARIOS[1:4] if args.quick else SCENARIOS
    print(
        f"jax {jax.__version__}, {platform.processor() or platform.machine()}, "
        f"truth over {args.orbits} orbits"
    )
    head = (
        f"{'alt km':>7} {'e':>6} {'i deg':>6} {'geom':>10} {'phase':>5} | "
        f"{'HCW':>9} {'SS':>9} {'mean':>9} {'design':>9} m/orbit | {'exc m':>7} | "
        f"{'report':>9} {'geo err':>7} | {'first s':>7} {'rep. s':>6} it"
    )
    print(head)
    print("-" * len(head))
    for case in cases:
        out = run(case, args.orbits)
        alt, e, inc, kind, radius, phase = case
        d = out["drift"]
        print(
            f"{alt:7.0f} {e:6.4f} {inc:6.2f} {kind + f' {radius:g} km':>10} {phase:5.0f} | "
            f"{d[0]:9.3f} {d[1]:9.3f} {d[2]:9.5f} {d[3]:9.5f}         | "
            f"{out['excursion'][3]:7.3f} | {out['report']:9.5f} {out['geo_err']:7.4f} | "
            f"{out['first']:7.1f} {out['repeat']:6.2f} {out['iterations']}"
            + ("" if out["improved"] else " (guess kept)"),
            flush=True,
        )


if __name__ == "__main__":
    main()
