"""Benchmark of issue 2: N followers around one J2 leader, 10 orbits in LEO, relative
LVLH states once per orbit, at 1 mm accuracy.

Compared, in the same run and on the same initial ECI states:

- formation_jax `propagate` at its default tolerances (which target 1 mm over 20 orbits
  and 50 km), and at the loosest rtol of a ladder that still meets 1 mm here ("matched");
- scipy `solve_ivp` DOP853 on the ECI state of every satellite, looped in Python, then
  differenced into LVLH;
- heyoka's batch-mode Taylor integrator on the same ECI states, then differenced.

The scipy and heyoka tolerances are the loosest of a ladder whose relative-position
error, on a calibration sample of followers, is within 1 mm of the truth (DOP853 on the
leader and each follower's ECI offset at rtol 3e-14, tests/reference.py). The accuracy
each tool then achieved is measured on a separate sample of followers.

    python benchmarks/bench_propagate.py            # N = 1, 100, 10000 (a few minutes)
    python benchmarks/bench_propagate.py --quick    # N = 1, 100
    python benchmarks/bench_propagate.py --n 1000 --json out.json

Needs the `bench` extra (scipy, heyoka): pip install -e ".[bench]"
"""

import argparse
import json
import os
import platform
import statistics
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)

import _baselines as bl  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

TARGET_MM = 1.0
# Tolerances are calibrated to half the target: errors vary between followers (by ~3x
# for heyoka here), and the calibration sample is small.
CAL_TARGET_MM = 0.5
# Followers whose error is reported (those < N), and a disjoint calibration sample.
EVAL_IDX = (0, 1, 2, 3, 10, 33, 57, 99, 500, 2500, 7000, 9999)
SCIPY_LADDER = (3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11, 3e-12, 1e-12)
HEYOKA_LADDER = (1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11)
FJ_LADDER = (1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11)
FJ_ATOL_OVER_RTOL = fj._propagate.DEFAULT_ATOL / fj._propagate.DEFAULT_RTOL


def calibration_idx(form, exclude, seed=1):
    """Eight of followers 0..99 not in `exclude`: the two largest and two smallest
    initial separations (the extremes bracket how each tool's error depends on it) and
    four at random."""
    cand = [k for k in range(min(100, form.n)) if k not in exclude]
    sep = np.linalg.norm(form.r_f[cand] - form.r_l, axis=1)
    order = list(np.argsort(sep))
    picked = {cand[i] for i in (*order[:2], *order[-2:])}
    rest = [k for k in cand if k not in picked]
    picked |= set(np.random.default_rng(seed).choice(rest, 4, replace=False).tolist())
    return sorted(picked)


def fj_inputs(form):
    leader0 = fj.leader_from_eci(form.r_l, form.v_l)
    rel0 = fj.relative_from_eci(form.r_l, form.v_l, form.r_f, form.v_f)
    return leader0, rel0


def fj_run(form, repeats, rtol=None, atol=None):
    """Compile time (first call minus median warm call), median warm wall and CPU time,
    steps and relative states (T, n, 6) of formation_jax."""
    leader0, rel0 = fj_inputs(form)
    kw = {} if rtol is None else {"rtol": rtol, "atol": atol}
    start = time.perf_counter()
    jax.block_until_ready(fj.propagate(leader0, rel0, form.ts, **kw))
    first = time.perf_counter() - start
    wall, cpu = [], []
    for _ in range(repeats):
        start, cstart = time.perf_counter(), time.process_time()
        traj = jax.block_until_ready(fj.propagate(leader0, rel0, form.ts, **kw))
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cstart)
    run = statistics.median(wall)
    return dict(compile_s=first - run, run_s=run, cpu_s=statistics.median(cpu),
                steps=int(traj.num_steps)), np.asarray(traj.relative)


def timed(fn, repeats):
    """Median wall and CPU time of `fn()`, and its last result."""
    wall, cpu = [], []
    for _ in range(repeats):
        start, cstart = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cstart)
    return statistics.median(wall), statistics.median(cpu), out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="N = 1, 100 only")
    p.add_argument("--n", type=int, nargs="+", help="follower counts (overrides --quick)")
    p.add_argument("--repeats", type=int, default=3, help="warm runs per timing (median)")
    p.add_argument("--scipy-max", type=int, default=100,
                   help="above this N, scipy is timed on this many followers and "
                        "extrapolated linearly")
    p.add_argument("--heyoka-threads", type=int, nargs="+", default=None,
                   help="thread counts to run heyoka with (default: 1 and all cores); "
                        "each thread owns an integrator and takes every k-th batch")
    p.add_argument("--heyoka-batch", type=int, default=None,
                   help="SIMD batch size (default: heyoka.recommended_simd_size())")
    p.add_argument("--no-matched", action="store_true",
                   help="skip the formation_jax run at the calibrated ('matched') rtol")
    p.add_argument("--json", help="write the rows to this file")
    args = p.parse_args()
    ns = args.n or ([1, 100] if args.quick else [1, 100, 10_000])
    threads = args.heyoka_threads or sorted({1, os.cpu_count() or 1})

    import heyoka
    import scipy

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    print(f"jax {jax.__version__} ({jax.devices()[0].platform}), diffrax "
          f"{__import__('diffrax').__version__}, scipy {scipy.__version__}, heyoka "
          f"{heyoka.__version__}")

    full = bl.leo_formation(max(max(ns), 100))
    eval_all = [k for k in EVAL_IDX if k < max(ns)]
    cal = calibration_idx(full, set(EVAL_IDX))
    print(f"scenario: LEO 700 km, i = 45 deg, e = 1e-3, 10 orbits ({full.ts[-1]:.0f} s), "
          f"{len(full.ts)} output times; separations "
          f"{np.linalg.norm(full.r_f - full.r_l, axis=1).min():.2f}-"
          f"{np.linalg.norm(full.r_f - full.r_l, axis=1).max():.2f} km")

    start = time.perf_counter()
    truth = dict(zip(eval_all + cal, np.moveaxis(bl.truth(full.take(eval_all + cal)), 1, 0),
                     strict=True))
    print(f"truth (DOP853 rtol 3e-14 on ECI offsets) for {len(truth)} followers: "
          f"{time.perf_counter() - start:.1f} s")

    def error_mm(rel, idx_in_run):
        """Error of followers `idx_in_run` (formation indices) given rel (T, n_run, 6)
        whose columns are those followers in that order."""
        return bl.position_error_mm(rel, np.stack([truth[k] for k in idx_in_run], 1))

    # --- calibration: loosest tolerance within 1 mm on the calibration sample ---
    cal_form = full.take(cal)
    s_tol, s_err, s_tried = bl.loosest_tolerance(
        lambda tol: error_mm(bl.scipy_formation(cal_form, tol)[0], cal), SCIPY_LADDER,
        CAL_TARGET_MM)
    h_tol, h_err, h_tried = bl.loosest_tolerance(
        lambda tol: error_mm(bl.HeyokaBatch(tol, args.heyoka_batch).formation(cal_form)[0],
                             cal), HEYOKA_LADDER, CAL_TARGET_MM)
    print(f"calibration: loosest tolerance within {CAL_TARGET_MM} mm on followers {cal} "
          "(error mm per tolerance, loose to tight):")
    print("  scipy  rtol " + ", ".join(f"{t:.0e}: {e:.3g}" for t, e in s_tried))
    print("  heyoka tol  " + ", ".join(f"{t:.0e}: {e:.3g}" for t, e in h_tried))
    if not args.no_matched:
        f_tol, f_err, f_tried = bl.loosest_tolerance(
            lambda tol: error_mm(fj_run(cal_form, 1, tol, tol * FJ_ATOL_OVER_RTOL)[1], cal),
            FJ_LADDER, CAL_TARGET_MM)
        print("  formation_jax rtol " + ", ".join(f"{t:.0e}: {e:.3g}" for t, e in f_tried))

    rows = []
    for n in ns:
        form = full.take(range(n))
        ev = [k for k in eval_all if k < n]

        stats, rel = fj_run(form, args.repeats)
        rows.append(dict(tool="formation_jax", tol=f"default rtol {fj._propagate.DEFAULT_RTOL:g}",
                         n=n, error_mm=error_mm(rel[:, ev], ev), **stats))
        if not args.no_matched:
            stats, rel = fj_run(form, args.repeats, f_tol, f_tol * FJ_ATOL_OVER_RTOL)
            rows.append(dict(tool="formation_jax matched", tol=f"rtol {f_tol:g}", n=n,
                             error_mm=error_mm(rel[:, ev], ev), **stats))

        for th in threads:
            hb = bl.HeyokaBatch(h_tol, args.heyoka_batch, th)
            wall, cpu, (rel, steps) = timed(partial(hb.formation, form), args.repeats)
            rows.append(dict(tool=f"heyoka {th} thread" + "s" * (th > 1), n=n,
                             compile_s=hb.compile_s, run_s=wall, cpu_s=cpu,
                             steps=float(np.mean(steps)), error_mm=error_mm(rel[:, ev], ev),
                             tol=f"tol {h_tol:g}, order {hb.order}, batch {hb.batch_size}"))

        if n <= args.scipy_max:
            sub, note = list(range(n)), ""
        else:  # time a subset that contains the evaluated followers, spread over all n
            rest = [int(k) for k in np.linspace(0, n - 1, args.scipy_max) if k not in ev]
            sub = sorted(set(ev) | set(rest[: args.scipy_max - len(ev)]))
            note = f"extrapolated from {len(sub)} followers"
        wall, cpu, (rel, steps) = timed(partial(bl.scipy_formation, full.take(sub), s_tol),
                                        args.repeats if len(sub) <= 10 else 1)
        scale = (n + 1) / (len(sub) + 1)
        rows.append(dict(tool="scipy", n=n, compile_s=0.0, run_s=wall * scale,
                         cpu_s=cpu * scale, steps=float(np.mean(steps)),
                         error_mm=error_mm(rel[:, [sub.index(k) for k in ev]], ev),
                         tol=f"rtol {s_tol:g}, atol {1e-3 * s_tol:g}", note=note))
        print(f"N = {n} done, load average {os.getloadavg()[0]:.2f}", flush=True)

    print_table(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(rows=rows, load_end=os.getloadavg()[0], ns=ns), f, indent=1)


def print_table(rows):
    print()
    print(f"{'tool':<21} {'N':>6} {'compile s':>9} {'run s':>9} {'cpu s':>9} {'steps':>7} "
          f"{'error mm':>9}  tolerance")
    for r in rows:
        star = "*" if r.get("note") else " "
        print(f"{r['tool']:<21} {r['n']:>6} {r['compile_s']:>9.2f} {r['run_s']:>9.4f}{star}"
              f"{r['cpu_s']:>9.4f} {r['steps']:>7.0f} {r['error_mm']:>9.4f}  {r['tol']}")
    for r in rows:
        if r.get("note"):
            print(f"* {r['tool']} N = {r['n']}: {r['note']} (time x (N + 1) / (subset + 1))")
    print("steps: formation_jax's are shared by the whole formation; heyoka's and scipy's "
          "are the mean per satellite (scipy: evaluations / 12).")
    print("error: max relative-position error vs the truth over the output times, on the "
          "evaluated followers < N.")
    print()
    by = {(r["tool"], r["n"]): r for r in rows}
    ns = sorted({r["n"] for r in rows})
    others = [t for t in dict.fromkeys(r["tool"] for r in rows) if "formation_jax" not in t]
    for key, what in (("run_s", "wall"), ("cpu_s", "CPU")):
        print(f"{'ratio of ' + what + ' run times':<44} "
              + " ".join(f"{'N=' + str(n):>10}" for n in ns))
        for fj_tool in ("formation_jax", "formation_jax matched"):
            for other in others:
                if (fj_tool, ns[0]) not in by:
                    continue
                cells = [by[(fj_tool, n)][key] / by[(other, n)][key] for n in ns]
                print(f"{'  ' + fj_tool + ' / ' + other:<44} "
                      + " ".join(f"{c:>10.3g}" for c in cells))

if __name__ == "__main__":
    main()
