"""Benchmark of issues 2 and 12: N followers around one J2 leader, 10 orbits in LEO,
relative LVLH states once per orbit, at 1 mm accuracy.

Compared, in the same run and on the same initial ECI states:

- formation_jax `propagate` at its defaults (no tolerance argument; `--accuracy A`
  passes `accuracy=A` where `propagate` takes one), on every local CPU device (set
  before JAX starts; `--devices`), and at the loosest rtol of a ladder that still meets
  1 mm here ("matched");
- heyoka's batch-mode Taylor integrator on the ECI state of every satellite, then
  differenced into LVLH, in this process and in P worker processes (`--heyoka-procs`,
  default 2: each worker integrates a contiguous share of the satellites; start-up and
  JIT compile are outside the timing, handing out the work and collecting it inside);
- scipy `solve_ivp` DOP853 on the same ECI states, looped in Python, then differenced;
  above `--scipy-max` followers it is timed on a subset and extrapolated (marked `*`).

The scipy and heyoka tolerances are the loosest of a ladder whose relative-position
error, on a calibration sample of followers, is within 0.5 mm of the truth (DOP853 on
the leader and each follower's ECI offset at rtol 3e-14, tests/reference.py). The
accuracy each tool then achieved is measured on a separate sample of followers.

Also printed (and in `--json`): the cost per follower per orbit at every N for every
tool, the ratios, and the FLOP rate formation_jax reaches (XLA's flop count of one
formation field evaluation x evaluations / wall time) against a float64 matmul's.

    python benchmarks/bench_propagate.py                  # N = 1, 100, 2000, 10000, 100000
    python benchmarks/bench_propagate.py --quick          # N = 1, 100
    python benchmarks/bench_propagate.py --n 2000 --json out.json

Needs the `bench` extra (scipy, heyoka): pip install -e ".[bench]"
"""

import argparse
import functools
import inspect
import json
import os
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import _baselines as bl  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402
from formation_jax import _dynamics  # noqa: E402

TARGET_MM = 1.0
# Tolerances are calibrated to half the target: errors vary between followers (by ~3x
# for heyoka here), and the calibration sample is small.
CAL_TARGET_MM = 0.5
# Followers whose error is reported (those < N), and a disjoint calibration sample.
EVAL_IDX = (0, 1, 2, 3, 10, 33, 57, 99, 500, 1999, 2500, 7000, 9999, 50_000, 99_999)
SCIPY_LADDER = (3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11, 3e-12, 1e-12)
HEYOKA_LADDER = (1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11)
FJ_LADDER = (1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11)
# atol (km) over rtol for the matched runs: the ratio of the defaults before issue 12
# (rtol 1e-11, atol 1e-12 km), fixed so that "matched" means the same after it.
FJ_ATOL_OVER_RTOL = 0.1
ALL_NS = (1, 100, 2000, 10_000, 100_000)
# Dopri8 (diffrax's DOP853 tableau): 14 stages, first same as last, so 13 new field
# evaluations per attempted step.
EVALS_PER_STEP = 13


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


def fj_run(form, repeats, **kw):
    """Compile time (first call minus median warm call), median warm wall and CPU time,
    steps, devices holding the output, and relative states (T, n, 6) of `propagate`."""
    leader0, rel0 = fj_inputs(form)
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
    stats = dict(compile_s=first - run, run_s=run, cpu_s=statistics.median(cpu),
                 steps=int(traj.num_steps),
                 devices_used=len(traj.relative.sharding.device_set))
    # Rejected steps are not in today's Trajectory; use them if a later one has them.
    rejected = getattr(traj, "num_rejected_steps", None)
    stats["rejected_steps"] = None if rejected is None else int(rejected)
    return stats, np.asarray(traj.relative)


def timed(fn, repeats):
    """Median wall and CPU time of `fn()`, and its last result."""
    wall, cpu = [], []
    for _ in range(repeats):
        start, cstart = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cstart)
    return statistics.median(wall), statistics.median(cpu), out


# --- FLOP counts and the machine's peak -------------------------------------------------

@functools.cache
def field_cost(n):
    """XLA's cost analysis of one evaluation of `formation_field` (leader + n followers,
    followers stored (6, n) as inside `propagate`): flops and transcendentals."""
    field = functools.partial(_dynamics.formation_field, follower_axis=1)
    leader = jnp.array([7078.0, 1e-3, 5.3e4, 0.3, 0.8, 0.6])
    y = _dynamics.FormationState(leader, jnp.full((6, n), 0.1))
    cost = jax.jit(field).lower(jnp.float64(0.0), y, fj.EARTH).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost  # a list in older jax
    return float(cost["flops"]), float(cost.get("transcendentals", 0.0))


def rk_combination_flops(n):
    """Flops of Dopri8's stage and output combinations per step (y0 + h sum a_ij k_j,
    the solution and error weights), 2 per nonzero coefficient and state component;
    the error norm and controller are not counted. An estimate from the tableau."""
    import diffrax

    tab = diffrax.Dopri8().tableau
    nnz = sum(int(np.count_nonzero(a)) for a in tab.a_lower)
    nnz += int(np.count_nonzero(tab.b_sol)) + int(np.count_nonzero(tab.b_error))
    return 2.0 * nnz * 6 * (n + 1)


def measured_peak(size, repeats=5):
    """Best float64 matmul rate (GFLOP/s) of numpy's BLAS and of XLA (one device),
    both multithreaded over all cores."""
    a = np.random.default_rng(0).random((size, size))
    flops = 2.0 * size**3
    a_jax, matmul = jnp.asarray(a), jax.jit(jnp.matmul)
    best = {}
    for name, mm in (("numpy", lambda: a @ a),
                     ("jax", lambda: jax.block_until_ready(matmul(a_jax, a_jax)))):
        mm()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            mm()
            times.append(time.perf_counter() - start)
        best[name] = flops / min(times) / 1e9
    return best


def add_flop_rate(row, peak_gflops):
    """FLOP rate of a formation_jax row: field flops x evaluations / wall time."""
    n = row["n"]
    field_flops, trans = field_cost(n)
    counted = row["steps"] + (row["rejected_steps"] or 0)
    evals = EVALS_PER_STEP * counted
    rk = rk_combination_flops(n) * counted
    row.update(
        field_flops_per_eval=field_flops, field_flops_per_follower=field_flops / n,
        transcendentals_per_eval=trans, field_evals=evals,
        steps_counted="accepted + rejected" if row["rejected_steps"] is not None
        else "accepted only (lower bound)",
        gflops_field=field_flops * evals / row["run_s"] / 1e9,
        gflops_field_rk=(field_flops * evals + rk) / row["run_s"] / 1e9,
    )
    row["peak_fraction_field"] = row["gflops_field"] / peak_gflops
    row["peak_fraction_field_rk"] = row["gflops_field_rk"] / peak_gflops


# --- main -------------------------------------------------------------------------------

def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="N = 1, 100 only")
    p.add_argument("--n", type=int, nargs="+",
                   help=f"follower counts (overrides --quick; default {list(ALL_NS)})")
    p.add_argument("--repeats", type=int, default=3, help="warm runs per timing (median)")
    p.add_argument("--devices", type=int, default=None,
                   help="CPU devices for JAX (jax_num_cpu_devices; default: os.cpu_count())")
    p.add_argument("--accuracy", type=float, default=None,
                   help="km; passed as propagate(accuracy=...) where propagate takes it "
                        "(default: propagate's own default)")
    p.add_argument("--scipy-max", type=int, default=2000,
                   help="above this N, scipy is timed on --scipy-subset followers and its "
                        "time extrapolated linearly (marked *)")
    p.add_argument("--scipy-subset", type=int, default=100)
    p.add_argument("--heyoka-procs", type=int, nargs="+", default=[2],
                   help="worker-process counts to run heyoka with besides 1 process")
    p.add_argument("--heyoka-threads", type=int, nargs="*", default=[],
                   help="also run heyoka in this process with these thread counts (> 1)")
    p.add_argument("--heyoka-batch", type=int, default=None,
                   help="SIMD batch size (default: heyoka.recommended_simd_size())")
    p.add_argument("--no-matched", action="store_true",
                   help="skip the formation_jax run at the calibrated ('matched') rtol")
    p.add_argument("--matmul-size", type=int, default=2048,
                   help="size of the float64 matmul that measures the peak FLOP rate")
    p.add_argument("--json", help="write every figure to this file")
    return p.parse_args()


def main():
    args = parse_args()
    # Before anything starts JAX's backend: one CPU device per core, so that a
    # propagate that shards the followers over local devices can use them all.
    devices_asked = args.devices or os.cpu_count() or 1
    jax.config.update("jax_num_cpu_devices", devices_asked)
    ns = args.n or ([1, 100] if args.quick else list(ALL_NS))

    import heyoka
    import scipy

    sig = inspect.signature(fj.propagate).parameters
    if "accuracy" in sig:
        default_kw = {} if args.accuracy is None else {"accuracy": args.accuracy}
        from formation_jax._accuracy import DEFAULT_ACCURACY

        acc = args.accuracy if args.accuracy is not None else DEFAULT_ACCURACY
        default_label = f"default, accuracy {acc} km" if args.accuracy is None else (
            f"accuracy {acc} km")
    else:
        if args.accuracy is not None:
            print("note: propagate takes no `accuracy` argument in this version; "
                  "--accuracy is ignored")
        default_kw = {}
        default_label = (f"default, rtol {sig['rtol'].default}, "
                         f"atol {sig['atol'].default}")

    info = dict(
        machine=platform.processor() or platform.machine(), cores=os.cpu_count(),
        load_start=os.getloadavg()[0], jax=jax.__version__,
        diffrax=__import__("diffrax").__version__, scipy=scipy.__version__,
        heyoka=heyoka.__version__, devices=len(jax.devices()),
        devices_asked=devices_asked, platform=jax.devices()[0].platform,
        propagate_has_accuracy="accuracy" in sig, default_label=default_label,
    )
    print(f"machine: {info['machine']}, {info['cores']} cores, load average "
          f"{info['load_start']:.2f} at start")
    print(f"jax {jax.__version__} ({info['platform']}, {info['devices']} devices, "
          f"jax_num_cpu_devices = {devices_asked}), diffrax {info['diffrax']}, scipy "
          f"{scipy.__version__}, heyoka {heyoka.__version__}")

    peak = measured_peak(args.matmul_size)
    peak_gflops = max(peak.values())
    print(f"peak: float64 matmul {args.matmul_size}^2, best of 5: numpy "
          f"{peak['numpy']:.1f} GFLOP/s, XLA {peak['jax']:.1f} GFLOP/s (all cores)")

    full = bl.leo_formation(max(max(ns), 100))
    orbits = float(full.ts[-1] / full.period)
    eval_all = [k for k in EVAL_IDX if k < max(ns)]
    cal = calibration_idx(full, set(EVAL_IDX))
    seps = np.linalg.norm(full.r_f - full.r_l, axis=1)
    print(f"scenario: LEO 700 km, i = 45 deg, e = 1e-3, {orbits:g} orbits "
          f"({full.ts[-1]:.0f} s), {len(full.ts)} output times; separations "
          f"{seps.min():.2f}-{seps.max():.2f} km")

    start = time.perf_counter()
    truth = dict(zip(eval_all + cal, np.moveaxis(bl.truth(full.take(eval_all + cal)), 1, 0),
                     strict=True))
    print(f"truth (DOP853 rtol 3e-14 on ECI offsets) for {len(truth)} followers: "
          f"{time.perf_counter() - start:.1f} s")

    def error_mm(rel, idx_in_run):
        """Error of followers `idx_in_run` (formation indices) given rel (T, n_run, 6)
        whose columns are those followers in that order."""
        return bl.position_error_mm(rel, np.stack([truth[k] for k in idx_in_run], 1))

    # --- calibration: loosest tolerance within 0.5 mm on the calibration sample ---
    cal_form = full.take(cal)
    s_tol, _, s_tried = bl.loosest_tolerance(
        lambda tol: error_mm(bl.scipy_formation(cal_form, tol)[0], cal), SCIPY_LADDER,
        CAL_TARGET_MM)
    h_tol, _, h_tried = bl.loosest_tolerance(
        lambda tol: error_mm(bl.HeyokaBatch(tol, args.heyoka_batch).formation(cal_form)[0],
                             cal), HEYOKA_LADDER, CAL_TARGET_MM)
    calibration = dict(sample=cal, target_mm=CAL_TARGET_MM, scipy=s_tried, heyoka=h_tried)
    print(f"calibration: loosest tolerance within {CAL_TARGET_MM} mm on followers {cal} "
          "(error mm per tolerance, loose to tight):")
    print("  scipy  rtol " + ", ".join(f"{t:.0e}: {e:.3g}" for t, e in s_tried))
    print("  heyoka tol  " + ", ".join(f"{t:.0e}: {e:.3g}" for t, e in h_tried))
    if not args.no_matched:
        f_tol, _, f_tried = bl.loosest_tolerance(
            lambda tol: error_mm(fj_run(cal_form, 1, rtol=tol,
                                        atol=tol * FJ_ATOL_OVER_RTOL)[1], cal),
            FJ_LADDER, CAL_TARGET_MM)
        calibration["formation_jax"] = f_tried
        print("  formation_jax rtol " + ", ".join(f"{t:.0e}: {e:.3g}" for t, e in f_tried))

    # Worker processes for heyoka, started (and compiled) once for all N.
    pools = {p: bl.HeyokaProcesses(h_tol, args.heyoka_batch, p) for p in args.heyoka_procs}
    for p, pool in pools.items():
        print(f"heyoka {p} processes: start-up incl. compile {pool.startup_s:.2f} s, "
              f"compile {pool.compile_s:.2f} s (both untimed)")
    h_desc = None
    rows = []
    try:
        for n in ns:
            form = full.take(range(n))
            ev = [k for k in eval_all if k < n]

            stats, rel = fj_run(form, args.repeats, **default_kw)
            rows.append(dict(tool="formation_jax", tol=default_label, n=n,
                             error_mm=error_mm(rel[:, ev], ev), **stats))
            if not args.no_matched:
                stats, rel = fj_run(form, args.repeats, rtol=f_tol,
                                    atol=f_tol * FJ_ATOL_OVER_RTOL)
                rows.append(dict(tool="formation_jax matched",
                                 tol=f"rtol {f_tol:g}, atol {f_tol * FJ_ATOL_OVER_RTOL:g}",
                                 n=n, error_mm=error_mm(rel[:, ev], ev), **stats))
            for r in rows:
                if r["tool"].startswith("formation_jax") and r["n"] == n:
                    add_flop_rate(r, peak_gflops)

            for th in [1, *args.heyoka_threads]:
                hb = bl.HeyokaBatch(h_tol, args.heyoka_batch, th)
                h_desc = f"tol {h_tol:g}, order {hb.order}, batch {hb.batch_size}"
                wall, cpu, (rel, steps) = timed(functools.partial(hb.formation, form),
                                                args.repeats)
                name = "heyoka 1 process" if th == 1 else f"heyoka {th} threads"
                rows.append(dict(tool=name, n=n, compile_s=hb.compile_s, run_s=wall,
                                 cpu_s=cpu, steps=float(np.mean(steps)),
                                 error_mm=error_mm(rel[:, ev], ev), tol=h_desc))
            for p, pool in pools.items():
                pool.load(form)
                wall, cpu, (rel, steps) = timed(pool.formation, args.repeats)
                rows.append(dict(tool=f"heyoka {p} processes", n=n,
                                 compile_s=pool.compile_s, run_s=wall,
                                 cpu_s=cpu + pool.worker_cpu_s(),
                                 steps=float(np.mean(steps)),
                                 error_mm=error_mm(rel[:, ev], ev), tol=h_desc))

            if n <= args.scipy_max:
                sub, note = list(range(n)), ""
            else:  # a subset that contains the evaluated followers, spread over all n
                spread = np.linspace(0, n - 1, max(1, args.scipy_subset - len(ev)))
                sub = sorted(set(ev) | {int(round(i)) for i in spread})
                note = f"extrapolated from {len(sub)} followers"
            wall, cpu, (rel, steps) = timed(
                functools.partial(bl.scipy_formation, full.take(sub), s_tol),
                args.repeats if len(sub) <= 10 else 1)
            scale = (n + 1) / (len(sub) + 1)
            rows.append(dict(tool="scipy", n=n, compile_s=0.0, run_s=wall * scale,
                             cpu_s=cpu * scale, steps=float(np.mean(steps)),
                             error_mm=error_mm(rel[:, [sub.index(k) for k in ev]], ev),
                             tol=f"rtol {s_tol:g}, atol {1e-3 * s_tol:g}", note=note))
            load = os.getloadavg()[0]
            for r in rows:
                r.setdefault("load_after", load)
            print(f"N = {n} done, load average {load:.2f}", flush=True)
    finally:
        for pool in pools.values():
            pool.close()

    for r in rows:
        r["s_per_follower_orbit"] = r["run_s"] / r["n"] / orbits
    ratios = ratio_table(rows)
    print_table(rows, info, peak, peak_gflops, ratios, args.heyoka_procs)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(info=info | dict(load_end=os.getloadavg()[0]), ns=ns,
                           orbits=orbits, peak_gflops=peak, peak_used_gflops=peak_gflops,
                           matmul_size=args.matmul_size, calibration=calibration,
                           evals_per_step=EVALS_PER_STEP, rows=rows, ratios=ratios,
                           per_follower_curve=curve(rows)), f, indent=1)


def curve(rows):
    """{tool: {N: seconds per follower per orbit}}."""
    out = {}
    for r in rows:
        out.setdefault(r["tool"], {})[str(r["n"])] = r["s_per_follower_orbit"]
    return out


def ratio_table(rows):
    """Other tool's time over formation_jax's (> 1: formation_jax faster), wall and CPU,
    for every formation_jax row and every other tool: {key: {fj: {other: {N: x}}}}."""
    by = {(r["tool"], r["n"]): r for r in rows}
    ns = sorted({r["n"] for r in rows})
    fjs = [t for t in dict.fromkeys(r["tool"] for r in rows) if t.startswith("formation_jax")]
    others = [t for t in dict.fromkeys(r["tool"] for r in rows) if t not in fjs]
    return {key: {f: {o: {str(n): by[(o, n)][key] / by[(f, n)][key] for n in ns
                          if (o, n) in by and (f, n) in by} for o in others} for f in fjs}
            for key in ("run_s", "cpu_s")}


def print_table(rows, info, peak, peak_gflops, ratios, procs):
    print()
    print(f"{'tool':<22} {'N':>6} {'compile s':>9} {'run s':>9} {'cpu s':>9} {'steps':>7} "
          f"{'error mm':>9}  tolerance")
    for r in rows:
        star = "*" if r.get("note") else " "
        print(f"{r['tool']:<22} {r['n']:>6} {r['compile_s']:>9.2f} {r['run_s']:>9.4f}{star}"
              f"{r['cpu_s']:>9.4f} {r['steps']:>7.0f} {r['error_mm']:>9.4f}  {r['tol']}")
    for r in rows:
        if r.get("note"):
            print(f"* {r['tool']} N = {r['n']}: {r['note']} (time x (N + 1) / (subset + 1))")
    print("steps: formation_jax's are shared by the whole formation (accepted); heyoka's "
          "and scipy's are the mean per satellite (scipy: evaluations / 12).")
    print("error: max relative-position error vs the truth over the output times, on the "
          "evaluated followers < N.")
    print("cpu s: this process's CPU time (median); heyoka P processes: the parent's "
          "plus the workers' in the last run.")
    used = sorted({r["devices_used"] for r in rows if "devices_used" in r})
    print(f"formation_jax: {info['devices']} JAX CPU devices available; its output was "
          f"on {', '.join(map(str, used))} device(s).")

    ns = sorted({r["n"] for r in rows})
    head = " ".join(f"{'N=' + str(n):>10}" for n in ns)
    for key, what in (("run_s", "wall"), ("cpu_s", "CPU")):
        print()
        print(f"{'speed-up, ' + what + ': other time / formation_jax time':<50} {head}")
        for f, by_other in ratios[key].items():
            for o, cells in by_other.items():
                star = {n for n in ns for r in rows
                        if r["tool"] == o and r["n"] == n and r.get("note")}
                print(f"{'  ' + f + ' vs ' + o:<50} " + " ".join(
                    f"{cells[str(n)]:>9.3g}{'*' if n in star else ' '}" if str(n) in cells
                    else f"{'-':>10}" for n in ns))
    print("(> 1: formation_jax faster. Issue 12's goal, at N >= 2000 with the default: "
          f">= 1.0 vs heyoka {procs[0]} processes, >= 2 vs heyoka 1 process.)")

    print()
    tools = list(dict.fromkeys(r["tool"] for r in rows))
    cur = curve(rows)
    print(f"{'cost per follower per orbit, us':<50} {head}")
    for t in tools:
        star = {r["n"] for r in rows if r["tool"] == t and r.get("note")}
        print(f"{'  ' + t:<50} " + " ".join(
            f"{cur[t][str(n)] * 1e6:>9.3g}{'*' if n in star else ' '}" if str(n) in cur[t]
            else f"{'-':>10}" for n in ns))
    print("(wall time / N / orbits; at N = 1 the leader and fixed costs dominate.)")

    print()
    print(f"FLOP rate of formation_jax (peak: {peak_gflops:.1f} GFLOP/s, float64 matmul on "
          f"all {info['cores']} cores; numpy {peak['numpy']:.1f}, XLA {peak['jax']:.1f}):")
    print(f"{'tool':<22} {'N':>6} {'flop/fol':>8} {'evals':>7} {'GFLOP/s':>8} "
          f"{'of peak':>8} {'+RK GF/s':>8} {'of peak':>8}  steps counted")
    for r in rows:
        if "gflops_field" in r:
            print(f"{r['tool']:<22} {r['n']:>6} {r['field_flops_per_follower']:>8.0f} "
                  f"{r['field_evals']:>7} {r['gflops_field']:>8.2f} "
                  f"{r['peak_fraction_field']:>8.2%} {r['gflops_field_rk']:>8.2f} "
                  f"{r['peak_fraction_field_rk']:>8.2%}  {r['steps_counted']}")
    print(f"flop/fol: XLA cost_analysis flops of one formation_field evaluation at N "
          f"(followers (6, N)) / N, leader included; evals = {EVALS_PER_STEP} x steps "
          "(Dopri8, first stage same as last). GFLOP/s = field flops x evals / wall time; "
          "+RK adds the stage and output combinations of the Dopri8 tableau "
          "(2 flops per nonzero coefficient and state component). Transcendentals "
          "(one sqrt per follower) are not flops here. Without rejected steps the rates "
          "are lower bounds; the field is the library's formation_field, not a fused "
          "solver's own.")


if __name__ == "__main__":
    main()
