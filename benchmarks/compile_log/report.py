"""Summary of a folder of compile logs written by `sitecustomize.py` beside this file:
totals per event, then per function and per test file the XLA compiles that were not
persistent-cache hits (count, seconds) and the tracing time.

    python benchmarks/compile_log/report.py /tmp/clog [--top 25]
"""

import argparse
import collections
import json
import pathlib


def load(folder):
    records = []
    for path in pathlib.Path(folder).glob("*.jsonl"):
        for line in path.read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:  # a process killed mid-line
                pass
    return records


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args()
    records = load(args.folder)
    totals = collections.Counter()
    for r in records:
        totals[r["event"]] += r["seconds"]
    print("seconds per event:", {k: round(v, 1) for k, v in totals.items()})
    compiles = [r for r in records if r["event"] == "backend_compile_duration"]
    misses = [r for r in compiles if not r["hit"]]
    print(f"XLA compiles: {len(compiles)}, persistent-cache hits: {len(compiles) - len(misses)}")
    per_fun = collections.defaultdict(lambda: [0, 0.0, set()])
    per_file = collections.Counter()
    for r in misses:
        entry = per_fun[r["fun"]]
        where = r["test"].split("::")[0] or r["cwd"]
        entry[0] += 1
        entry[1] += r["seconds"]
        entry[2].add(where)
        per_file[where] += r["seconds"]
    traced = collections.Counter()
    for r in records:
        if r["event"] == "jaxpr_trace_duration":
            traced[f"jit({r['fun']})"] += r["seconds"]
    print(f"\n{'compile s':>10s} {'count':>6s} {'trace s':>8s}  function (test files)")
    for fun, (n, s, files) in sorted(per_fun.items(), key=lambda kv: -kv[1][1])[:args.top]:
        print(f"{s:10.1f} {n:6d} {traced[fun]:8.1f}  {fun[:60]} ({len(files)})")
    print(f"\n{'compile s':>10s}  test file or working folder")
    for where, s in per_file.most_common(args.top):
        print(f"{s:10.1f}  {where}")


if __name__ == "__main__":
    main()
