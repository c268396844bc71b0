"""One process of a multi-process run, for tests/test_distributed.py.

    python tests/distributed_worker.py SCENARIOS OUT PROCESS_ID NUM_PROCESSES PORT

With NUM_PROCESSES > 1 it joins a `jax.distributed` run (coordinator 127.0.0.1:PORT,
the CPU devices XLA_FLAGS gives each process); with 1 it runs alone. It runs each of
the comma-separated SCENARIOS over all processes' devices and saves the results, as
this process sees them, to OUT (an .npz, keys "scenario/name"). A new case is one more
function in SCENARIOS returning a dict of arrays, the same on every process.
"""

import sys

import jax


def _setup():
    scenarios, out, pid, nproc, port = sys.argv[1:6]
    if int(nproc) > 1:
        # Before anything touches a device. CPU collectives between the processes use
        # gloo over TCP, jax's default (jax_cpu_collectives_implementation).
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}",
                                   num_processes=int(nproc), process_id=int(pid),
                                   initialization_timeout=120)
    jax.config.update("jax_enable_x64", True)
    return scenarios.split(","), out


NAMES, OUT = _setup()

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

import formation_jax as fj  # noqa: E402
from formation_jax._distributed import gather, global_mesh, shard_host_array  # noqa: E402

LEADER0 = np.asarray(fj.leader_from_elements(7000.0, 0.01, 0.9, 0.3, 0.5, 0.2))
REL0 = np.array([[0.5, 1.0, 0.3, 1e-4, -2e-4, 3e-4], [-1.0, 0.2, 0.5, 0.0, 2e-4, -1e-4]])
TS = np.linspace(0.0, 3000.0, 4)
REL_COV = np.diag([1e-2] * 3 + [1e-5] * 3) ** 2
LEADER_COV = np.diag([1e-3, 1e-6, 1e-3, 1e-7, 1e-7, 1e-7]) ** 2


def _monte_carlo(**cov):
    # 100 samples in chunks of 32: several chunks, the last padded.
    # Tsit5 at rtol 1e-9 compiles faster than the default Dopri8.
    res = fj.monte_carlo(LEADER0, REL0, TS, jax.random.key(7), 100, chunk_size=32,
                         rtol=1e-9, solver=diffrax.Tsit5(), progress=False, **cov)
    return {f: np.asarray(getattr(res, f)) for f in (
        "mean", "cov", "separation_percentiles", "separation_min", "separation_max",
        "min_leader_distance", "min_follower_distance", "failed_indices")} | {
        "n_ok": np.asarray(res.n_ok)}


def _helpers():
    # Host data sharded along an axis, a replicated operand, a cross-device sum (a
    # collective between the processes) and the result gathered onto every process.
    mesh = global_mesh("followers")
    x = np.arange(3.0 * 4 * mesh.size).reshape(3, 4 * mesh.size)
    w = np.array([1.0, -2.0, 0.5])
    f = jax.shard_map(
        lambda a, w: (a * w[:, None], jax.lax.psum(jnp.sum(a, axis=1), "followers")),
        mesh=mesh, in_specs=(P(None, "followers"), P()),
        out_specs=(P(None, "followers"), P()),
    )
    scaled, total = jax.jit(f)(shard_host_array(x, mesh, axis=1), shard_host_array(w, mesh, None))
    return {"x": x, "w": w, "scaled": gather(scaled), "total": gather(total)}


def _propagate():
    # Six followers split over every process's devices (explicit tolerances: no
    # calibration); every process receives the whole trajectory.
    rel0 = np.concatenate([REL0, REL0 * 2, REL0 * 3])
    traj = fj.propagate(LEADER0, rel0, TS, rtol=1e-9, atol=1e-10, devices=jax.devices())
    return {"relative": np.asarray(traj.relative), "leader": np.asarray(traj.leader),
            "num_steps": np.asarray(traj.num_steps)}


SCENARIOS = {
    "helpers": _helpers,
    "propagate": _propagate,
    # Followers dispersed only: each device solves its share of a chunk as one formation.
    "monte_carlo_rel": lambda: _monte_carlo(rel_cov=REL_COV),
    # With the leader dispersed: one solve per sample.
    "monte_carlo_leader": lambda: _monte_carlo(rel_cov=REL_COV, leader_cov=LEADER_COV),
}

if __name__ == "__main__":
    results = {f"{name}/{k}": v for name in NAMES for k, v in SCENARIOS[name]().items()}
    np.savez(OUT, n_devices=len(jax.devices()), n_local=len(jax.local_devices()),
             n_processes=jax.process_count(), **results)
