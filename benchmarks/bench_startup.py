"""Cold and warm starts: what a new process pays before its first result.

Compared against: the same job in a fresh process without the persistent compilation
cache ("no cache"). Each job runs in its own fresh `python` subprocess, three ways:

- no cache: JAX's persistent cache off (the library's default for library users);
- cold cache: `fj.enable_compilation_cache(tmp)` on an empty temporary folder (the first
  run on a machine: it compiles and writes the cache);
- warm cache: the same call, the same folder, a new process (every later run);
- cold/warm, nan: the same two with `EQX_ON_ERROR=nan` (a diagnostic: see `modes` below).

Jobs: `formation-jax --help`; the CLI demo (`formation-jax demo`, four followers, 10
orbits); the first `propagate`; the first `stm`; the first Monte Carlo chunk
(`monte_carlo` with one chunk of 256 samples). For each: the wall time of the whole
process, and, for the library jobs, the import time and the time of the first call
(compilation included). For the demo: when it prints its first line (the scenario, just
before the first solve starts: "starts computing") and its first table (the first
`propagate` done).

    python benchmarks/bench_startup.py              # about 3-6 minutes on 2 busy cores
    python benchmarks/bench_startup.py --repeat 2   # median of 2 runs per row

Needs only the core install (no extra). Uses `python -c` from the repository root, so it
measures this checkout's formation_jax.
"""

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]

PRELUDE = """
import json, sys, time
t_start = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import formation_jax as fj
CACHE = {cache!r}
if CACHE:
    fj.enable_compilation_cache(CACHE)
import jax.numpy as jnp
import numpy as np
leader0 = fj.leader_from_elements(7078.137, 1e-3, np.radians(45.0), 0.0, 0.0, 0.0)
n = float(fj.leader_mean_motion(leader0))
rel0 = jnp.array([[0.5, 0.0, 1.0, 0.0, -n, 0.0], [0.0, 1.0, 0.0, 0.5 * n, 0.0, n]])
ts = jnp.linspace(0.0, 10 * 2 * np.pi / n, 401)
t_import = time.perf_counter() - t_start
"""

JOBS = {
    "propagate": "out = fj.propagate(leader0, rel0, ts); out.relative.block_until_ready()",
    "stm": "out = fj.stm(leader0, rel0, ts); jax.block_until_ready(out)",
    "monte_carlo chunk": (
        "cov = jnp.diag(jnp.array([1e-3] * 3 + [1e-6] * 3) ** 2)\n"
        "out = fj.monte_carlo(leader0, rel0, ts[:41], jax.random.key(0), 256, rel_cov=cov,\n"
        "                     chunk_size=256, progress=False)\n"
        "jax.block_until_ready(out.mean)"
    ),
}

CALL = """
t0 = time.perf_counter()
{job}
t_first = time.perf_counter() - t0
print(json.dumps({{"import_s": t_import, "first_call_s": t_first}}))
"""

ENABLE = "import formation_jax as fj; fj.enable_compilation_cache({cache!r})"

CLI = """
import sys
{enable}
from formation_jax._cli import main
sys.exit(main({argv!r}))
"""


def run(code, env, marker=None):
    """Wall time of a fresh `python -c code`, the time of its first output line, the time
    of the first line starting with `marker`, and its output lines."""
    tic = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first_line_s = marker_s = None
    lines = []
    for line in proc.stdout:
        now = time.perf_counter() - tic
        if first_line_s is None and line.strip():
            first_line_s = now
        if marker and marker_s is None and line.startswith(marker):
            marker_s = now
        lines.append(line)
    err = proc.stderr.read()
    proc.wait()
    wall = time.perf_counter() - tic
    if proc.returncode != 0:
        raise RuntimeError(f"subprocess failed ({proc.returncode}):\n{err[-3000:]}")
    return wall, first_line_s, marker_s, lines


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=1, help="runs per row (median reported)")
    p.add_argument("--json", help="also write the rows to this file")
    args = p.parse_args()

    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    rows = []

    def record(job, mode, samples):
        walls = [s[0] for s in samples]
        row = {"job": job, "mode": mode, "wall_s": statistics.median(walls)}
        for key in ("first_line_s", "first_table_s", "import_s", "first_call_s"):
            vals = [s[1].get(key) for s in samples if s[1].get(key) is not None]
            if vals:
                row[key] = statistics.median(vals)
        rows.append(row)
        extra = "  ".join(
            f"{k} {v:6.2f}" for k, v in row.items() if k.endswith("_s") and k != "wall_s"
        )
        print(f"{job:18s} {mode:11s} wall {row['wall_s']:6.2f} s  {extra}", flush=True)

    # --help: no compilation at all, so the cache is irrelevant; only the import cost counts.
    code = CLI.format(enable="", argv=["--help"])
    helps = [(run(code, env)[0], {}) for _ in range(max(3, args.repeat))]
    record("formation-jax --help", "-", helps)

    # The last two modes are a diagnostic, not a recommendation: equinox's runtime checks
    # (`eqx.error_if`, used by diffrax inside every solve) are host callbacks, and JAX does
    # not write programs with host callbacks to the persistent cache. EQX_ON_ERROR=nan
    # turns those checks into NaNs instead of exceptions, which shows what the cache could
    # save if the solve had no callbacks.
    modes = [
        ("no cache", False, {}),
        ("cold cache", True, {}),
        ("warm cache", True, {}),
        ("cold, nan", True, {"EQX_ON_ERROR": "nan"}),
        ("warm, nan", True, {"EQX_ON_ERROR": "nan"}),
    ]
    for job in ["demo", *JOBS]:
        with tempfile.TemporaryDirectory(prefix="fj-cache-") as cache, \
                tempfile.TemporaryDirectory(prefix="fj-cache-nan-") as cache_nan:
            for mode, cached, extra_env in modes:
                use = (cache_nan if extra_env else cache) if cached else None
                job_env = {**env, **extra_env}
                samples = []
                for _ in range(1 if mode.startswith("cold") else args.repeat):
                    if job == "demo":
                        enable = ENABLE.format(cache=use) if use else ""
                        code = CLI.format(enable=enable, argv=["demo"])
                        wall, first, table, _ = run(code, job_env, marker="Hill/CW")
                        samples.append((wall, {"first_line_s": first, "first_table_s": table}))
                    else:
                        code = PRELUDE.format(cache=use) + CALL.format(job=JOBS[job])
                        wall, _, _, lines = run(code, job_env)
                        samples.append((wall, json.loads(lines[-1])))
                record(job, mode, samples)

    print()
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.1f} at the end; python {platform.python_version()}")
    by = {(r["job"], r["mode"]): r for r in rows}
    for job in ["demo", *JOBS]:
        base = by[(job, "no cache")]
        key = "first_call_s" if "first_call_s" in base else "first_table_s"
        for mode in ("warm cache", "warm, nan"):
            warm = by[(job, mode)]
            print(f"{job:18s} {mode} / no cache: process {warm['wall_s'] / base['wall_s']:.2f}, "
                  f"{key.removesuffix('_s')} {warm[key] / base[key]:.2f}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
