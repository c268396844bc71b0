"""The conversions as compiled programs, against the earlier op-by-op ones.

The frame and element conversions (`relative_from_eci`, `eci_from_relative`,
`leader_from_eci`, `eci_from_leader`, `leader_from_elements`, `elements_to_eci`,
`eci_to_elements`, `leader_elements`, `leader_mean_motion`) check their inputs on the
host, then run their arithmetic as one jitted program each. Before, each operation was
dispatched (and, on its first use for a shape, compiled) on its own. The
comparison runs this script on two checkouts in the same run: this one and `--baseline`,
a checkout of the earlier code (a git worktree), each in fresh processes:

- first calls: one fresh process per function and checkout;
- warm calls: one process per checkout, median of `--repeats` calls of each function.

    git worktree add /tmp/prev 158738e
    python benchmarks/bench_conversions.py --baseline /tmp/prev
"""

import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import formation_jax as fj  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _checkouts import checkouts, last_json, run_in  # noqa: E402

# The inputs come from the tests' plain-numpy reference, not from the library, so that a
# first call really is the first of its program.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import reference as ref  # noqa: E402

N = 8


def cases():
    """(name, thunk) for each conversion, on one leader and N followers."""
    elements = (ref.RE + 700.0, 1e-3, np.radians(45.0), 0.3, 0.5, 0.1)
    r_l, v_l = ref.kepler_to_eci(*elements)
    h = np.linalg.norm(np.cross(r_l, v_l))
    # (r, vx, h, raan, inc, theta), theta = argp + nu.
    leader0 = np.array([np.linalg.norm(r_l), r_l @ v_l / np.linalg.norm(r_l), h,
                        elements[3], elements[2], elements[4] + elements[5]])
    rng = np.random.default_rng(0)
    rel = rng.normal(size=(N, 6)) * np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3])
    d = rng.normal(size=(N, 3))
    r_f, v_f = r_l + d, v_l + 1e-3 * d
    zonal = fj.ZonalHarmonics()
    return {
        "leader_from_elements": lambda: fj.leader_from_elements(*elements),
        "elements_to_eci": lambda: fj.elements_to_eci(*elements),
        "eci_to_elements": lambda: fj.eci_to_elements(r_l, v_l),
        "leader_elements": lambda: fj.leader_elements(leader0),
        "leader_mean_motion": lambda: fj.leader_mean_motion(leader0),
        "eci_from_leader": lambda: fj.eci_from_leader(leader0),
        "leader_from_eci": lambda: fj.leader_from_eci(r_l, v_l),
        "eci_from_relative": lambda: fj.eci_from_relative(leader0, rel),
        "relative_from_eci": lambda: fj.relative_from_eci(r_l, v_l, r_f, v_f),
        "relative_from_eci, zonal": lambda: fj.relative_from_eci(r_l, v_l, r_f, v_f,
                                                                 disturbance=zonal),
    }


def timed(thunk):
    t = time.perf_counter()
    jax.block_until_ready(thunk())
    return time.perf_counter() - t


def first_call(tree, name):
    """Seconds of the first call of conversion `name` in a fresh process."""
    return float(run_in(tree, f"import bench_conversions as b; "
                              f"print(b.timed(b.cases()[{name!r}]))").split()[-1])


def warm_calls(tree, repeats):
    """{name: median seconds of a warm call} in one fresh process."""
    code = ("import json, statistics, bench_conversions as b\n"
            "out = {}\n"
            "for name, c in b.cases().items():\n"
            "    b.timed(c)\n"
            f"    out[name] = statistics.median(b.timed(c) for _ in range({repeats}))\n"
            "print(json.dumps(out))")
    return last_json(tree, code)


def main():
    args, trees = checkouts(__doc__, 50)
    print(f"{N} followers, float64, CPU; baseline {trees['baseline']}; "
          f"warm: median of {args.repeats}")
    print(f"{'':26s} {'baseline':>10s} {'this':>10s} {'ratio':>7s}")
    warm = {k: warm_calls(t, args.repeats) for k, t in trees.items()}
    for name in cases():
        old, new = warm["baseline"][name], warm["this"][name]
        print(f"{name:26s} {old * 1e3:8.2f} ms {new * 1e3:8.2f} ms {old / new:6.1f}x  (warm)")
    for name in cases():
        old, new = (first_call(trees[k], name) for k in ("baseline", "this"))
        print(f"{name:26s} {old * 1e3:8.0f} ms {new * 1e3:8.0f} ms {old / new:6.1f}x  "
              "(first call, fresh process)")


if __name__ == "__main__":
    main()
