"""Accuracy/cost trade-off of `propagate`'s tolerances (the README's table).

For each (rtol, atol), the worst relative-position error of four followers against an
extended-precision Cartesian ECI J2 truth (heyoka, 80-bit long double; tests/reference.py),
and the steps taken, over 20 orbits with 50 km separations, in LEO and at e = 0.74.

    python benchmarks/accuracy_cost.py

Needs the `bench` extra (scipy, heyoka): pip install -e ".[bench]"
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _requirements import require_extra  # noqa: E402

require_extra("bench", "benchmarks/accuracy_cost.py")

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from reference import MU, kepler_to_eci, propagate_eci_extended, relative_lvlh  # noqa: E402

import formation_jax as fj  # noqa: E402


def scenario(rp, e, sep, orbits=20, seed=0):
    a = rp / (1 - e)
    r_l, v_l = kepler_to_eci(a, e, np.radians(45), 0.3, 0.7, 0.2)
    period = 2 * np.pi * np.sqrt(a**3 / MU)
    ts = np.linspace(0, orbits * period, 201)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(4, 3))
    d = sep * d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.sqrt(MU / a**3)
    dv = rng.normal(size=(4, 3))
    dv = 0.5 * n * sep * dv / np.linalg.norm(dv, axis=1, keepdims=True)
    r_f, v_f = r_l + d, v_l + dv
    # Match each follower's two-body energy to the leader's, so that it stays within
    # about `sep` of the leader instead of drifting away along-track.
    energy = 0.5 * v_l @ v_l - MU / np.linalg.norm(r_l)
    speed = np.sqrt(2 * (energy + MU / np.linalg.norm(r_f, axis=1)))
    v_f = v_f * (speed / np.linalg.norm(v_f, axis=1))[:, None]
    R, V = propagate_eci_extended(np.vstack([r_l, r_f]), np.vstack([v_l, v_f]), ts)
    truth = relative_lvlh(R[:, :1], V[:, :1], R[:, 1:], V[:, 1:]).astype(float)
    return fj.leader_from_eci(r_l, v_l), fj.relative_from_eci(r_l, v_l, r_f, v_f), ts, truth


def main():
    cases = {
        "LEO 700 km, e=0.001": (7078.137 * 0.999, 0.001),
        "rp 6687 km, e=0.74": (6687.0, 0.74),
    }
    settings = [(1e-9, 1e-10), (1e-10, 1e-11), (1e-11, 1e-12), (1e-12, 1e-13)]
    print(f"{'case':<22} {'rtol':>7} {'atol km':>8} {'steps':>6} {'max err mm':>11} "
          f"{'run s':>6} {'max sep km':>8}")
    for name, (rp, e) in cases.items():
        leader0, rel0, ts, truth = scenario(rp, e, 50.0)
        for rtol, atol in settings:
            traj = fj.propagate(leader0, rel0, ts, rtol=rtol, atol=atol)
            start = time.perf_counter()
            traj = fj.propagate(leader0, rel0, ts, rtol=rtol, atol=atol)
            traj.relative.block_until_ready()
            run = time.perf_counter() - start
            err = np.linalg.norm(np.asarray(traj.relative[..., :3]) - truth[..., :3], axis=-1)
            sep = np.linalg.norm(truth[..., :3], axis=-1).max()
            print(f"{name:<22} {rtol:7.0e} {atol:8.0e} {int(traj.num_steps):6d} "
                  f"{err.max() * 1e6:11.4f} {run:6.3f} {sep:8.1f}")


if __name__ == "__main__":
    main()
