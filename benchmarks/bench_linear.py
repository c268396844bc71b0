"""Benchmark of issue 3: the linear J2 model propagates N followers as one
state-transition-matrix solve along the leader plus one matrix product, so its cost is
nearly flat in N.

Task: N followers of one LEO leader (700 km, e = 0.001, i = 45 deg), 10 orbits, LVLH
relative states once per orbit (11 output times). Timed, warm (compile excluded and
reported separately), median of `--repeats` runs:

- formation_jax `propagate(..., model="linear")` at its default rtol, N = 1 ... 1e6;
- formation_jax `propagate` (nonlinear model) at its default tolerances, N up to
  `--max-nonlinear`;
- heyoka's batch-mode Taylor integrator on every satellite's ECI state, differenced into
  LVLH (benchmarks/_baselines.py), at `--heyoka-tol`, N up to `--max-heyoka`.

The linear model is an approximation (its error grows like rho^2 / r, metres at 1 km
over 10 orbits, printed below), so this compares cost for the same task, not equal
accuracy. Followers beyond the first 1000 repeat those 1000 (cost does not depend on the
values).

    python benchmarks/bench_linear.py                # about 2-4 minutes on 2 cores
    python benchmarks/bench_linear.py --quick        # N = 1, 1000

Needs the `bench` extra (scipy, heyoka): pip install -e ".[bench]"
"""

import argparse
import os
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import _baselines as bl  # noqa: E402
import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402


def timed(fn, repeats):
    """(first-call wall time, median warm wall time, result) of `fn()`."""
    start = time.perf_counter()
    out = fn()
    first = time.perf_counter() - start
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - start)
    return first, statistics.median(walls), out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-nonlinear", type=int, default=10_000)
    p.add_argument("--max-heyoka", type=int, default=1_000_000,
                   help="above 1000 followers heyoka is extrapolated from the 1000 timing")
    p.add_argument("--heyoka-tol", type=float, default=1e-9)
    args = p.parse_args()
    sizes = [1, 1000] if args.quick else [1, 1000, 10_000, 100_000, 1_000_000]

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; jax "
          f"{jax.__version__} on {jax.devices()[0].platform}")
    form = bl.leo_formation(1000, orbits=10, outputs_per_orbit=1)
    leader0 = fj.leader_from_eci(form.r_l, form.v_l)
    base = np.asarray(fj.relative_from_eci(form.r_l, form.v_l, form.r_f, form.v_f))
    ts = form.ts
    print(f"LEO 700 km, 10 orbits, {len(ts)} output times; separations 0.1-10 km")

    def rel_for(n):
        return np.tile(base, (-(-n // len(base)), 1))[:n]

    rows = {}
    for n in sizes:
        rel0 = rel_for(n)
        row = {}
        first, wall, traj = timed(
            lambda rel0=rel0: fj.propagate(leader0, rel0, ts, model="linear")
            .relative.block_until_ready(),
            args.repeats)
        row["linear"] = (first - wall, wall)
        if n <= args.max_nonlinear:
            first, wall, rel_nl = timed(
                lambda rel0=rel0: fj.propagate(leader0, rel0, ts).relative.block_until_ready(),
                1 if n > 1000 else args.repeats)
            row["nonlinear"] = (first - wall, wall)
            if n == 1000:
                lin = fj.propagate(leader0, rel0, ts, model="linear").relative
                err = np.linalg.norm(np.asarray(lin - rel_nl)[..., :3], axis=-1)
                sep = np.linalg.norm(rel0[:, :3], axis=-1)
                near = err[:, sep < 1.0].max()
                far = err[:, sep > 5.0].max()
                print(f"linear vs nonlinear after 10 orbits: max {near * 1e3:.3g} m for "
                      f"separations < 1 km, {far * 1e3:.4g} m for 5-10 km")
        if n <= args.max_heyoka:
            if n <= form.n:
                hb = bl.HeyokaBatch(args.heyoka_tol)
                sub = form.take(np.arange(n))
                _, wall, _ = timed(lambda hb=hb, sub=sub: hb.formation(sub), args.repeats)
                row["heyoka"] = (hb.compile_s, wall)
            else:
                # Each satellite is integrated on its own, so the cost is linear in N:
                # N / 1000 times the measured 1000-follower time (leader counted once).
                row["heyoka"] = (None, rows[form.n]["heyoka"][1] * n / form.n)
        rows[n] = row

    print(f"\n{'N':>9} {'linear s':>9} {'nonlinear s':>12} {'heyoka s':>9} "
          f"{'nonlin/linear':>14} {'heyoka/linear':>14}")
    for n, row in rows.items():
        lin = row.get("linear", (None, None))[1]
        nl = row.get("nonlinear", (None, None))[1]
        hy = row.get("heyoka", (None, None))[1]

        def f(x, w=9):
            return f"{x:{w}.4f}" if x is not None else " " * (w - 1) + "-"

        def ratio(x, lin=lin):
            return f"{x / lin:14.3g}" if (x is not None and lin is not None) else " " * 13 + "-"

        print(f"{n:9d} {f(lin)} {f(nl, 12)} {f(hy)} {ratio(nl)} {ratio(hy)}")
    lin_compile = [r["linear"][0] for r in rows.values() if "linear" in r]
    print(f"\ncompile (first call minus warm), linear: {max(lin_compile):.1f} s max per shape; "
          f"heyoka LLVM build {rows[1]['heyoka'][0]:.1f} s (tol {args.heyoka_tol:g}).")
    if any(n > 1000 and "heyoka" in row for n, row in rows.items()):
        print("heyoka above N = 1000: the 1000-follower time scaled by N / 1000 (not run).")


if __name__ == "__main__":
    main()
