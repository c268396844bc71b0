"""Shared by the benchmarks that compare this checkout with a `--baseline` checkout of
earlier code (a git worktree), each run in fresh processes of the same run."""

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def checkouts(doc: str, repeats: int):
    """Parse `--baseline` and `--repeats`; returns (args, {"baseline": path, "this": path})."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--baseline", required=True, help="checkout of the earlier code")
    p.add_argument("--repeats", type=int, default=repeats)
    args = p.parse_args()
    return args, {"baseline": os.path.abspath(args.baseline), "this": os.path.dirname(HERE)}


def run_in(tree: str, code: str) -> str:
    """stdout of `code` in a fresh process importing formation_jax from `tree` (and the
    benchmark modules from this folder)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([tree, HERE]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env, cwd=HERE)
    return out.stdout


def last_json(tree: str, code: str):
    """The JSON value on the last line that `code` prints, run as in `run_in`."""
    return json.loads(run_in(tree, code).splitlines()[-1])
