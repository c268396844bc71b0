"""Multi-process runs with jax.distributed: two local CPU processes against one.

Each scenario of tests/distributed_worker.py runs in two processes joined by
`jax.distributed` (one CPU device each) and, for reference, in one process with two CPU
devices: the same mesh shape and the same share of the work per device, so the
results must agree to rounding, and both processes must receive the same result.
"""

import os
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import formation_jax as fj
from formation_jax._distributed import gather, global_mesh, shard_host_array

WORKER = os.path.join(os.path.dirname(__file__), "distributed_worker.py")
SCENARIOS = ("helpers", "propagate", "monte_carlo_rel", "monte_carlo_leader")
# Startup, compilation and 100 samples per Monte Carlo scenario, on 2 busy cores.
TIMEOUT_S = 420


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices_per_process):
    # This checkout's formation_jax first, as in the test process.
    root = os.path.dirname(os.path.dirname(os.path.abspath(fj.__file__)))
    path = os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return dict(os.environ, PYTHONPATH=path, JAX_PLATFORMS="cpu",
                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices_per_process}")


def start_processes(scenarios, tmp_path, num_processes, devices_per_process=1):
    """Start the worker as `num_processes` processes of one jax.distributed run (or one
    plain process for 1), each with `devices_per_process` CPU devices."""
    port = _free_port()
    procs = []
    for pid in range(num_processes):
        name = tmp_path / f"{num_processes}p_{pid}"
        cmd = [sys.executable, WORKER, ",".join(scenarios), f"{name}.npz", str(pid),
               str(num_processes), str(port)]
        with open(f"{name}.log", "w") as log:
            proc = subprocess.Popen(cmd, env=_env(devices_per_process), stdout=log,
                                    stderr=subprocess.STDOUT)
        procs.append((proc, name))
    return procs


def finish_processes(procs, timeout=TIMEOUT_S):
    """Each process's results, {key: array}. A hang (a process waiting for one that
    died, a collective that never completes) is killed after `timeout` seconds, and
    fails the test with every process's output."""
    deadline = time.monotonic() + timeout
    failed = []
    for pid, (proc, _) in enumerate(procs):
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            failed.append(f"process {pid} timed out after {timeout} s")
    for pid, (proc, _) in enumerate(procs):
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        elif proc.returncode != 0:
            failed.append(f"process {pid} exited with {proc.returncode}")
    if failed:
        logs = "\n".join(f"--- process {pid} ---\n" + open(f"{name}.log").read()[-3000:]
                         for pid, (_, name) in enumerate(procs))
        pytest.fail("; ".join(failed) + "\n" + logs)
    return [dict(np.load(f"{name}.npz")) for _, name in procs]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("distributed")
    # The reference runs alongside the pair.
    two = start_processes(SCENARIOS, tmp, num_processes=2)
    one = start_processes(SCENARIOS, tmp, num_processes=1, devices_per_process=2)
    return finish_processes(two), finish_processes(one)[0]


def test_two_processes_see_each_others_devices(runs):
    two, one = runs
    for r in two:
        assert (r["n_processes"], r["n_devices"], r["n_local"]) == (2, 2, 1)
    assert (one["n_processes"], one["n_devices"], one["n_local"]) == (1, 2, 2)


def test_helpers_shard_compute_and_gather_across_processes(runs):
    two, _ = runs
    for r in two:
        x, w = r["helpers/x"], r["helpers/w"]
        # Against numpy: every process holds the whole result, including the other
        # process's shard and the sum across both processes' devices.
        np.testing.assert_array_equal(r["helpers/scaled"], x * w[:, None])
        np.testing.assert_array_equal(r["helpers/total"], x.sum(axis=1))


@pytest.mark.parametrize("scenario", ["monte_carlo_rel", "monte_carlo_leader"])
def test_monte_carlo_over_two_processes_equals_one_process(runs, scenario):
    (a, b), one = runs
    keys = [k for k in one if k.startswith(scenario + "/")]
    assert f"{scenario}/mean" in keys and int(one[f"{scenario}/n_ok"]) == 100
    for k in keys:
        # Both processes return the same statistics...
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        # ...as the single process with the same devices, to rounding.
        np.testing.assert_allclose(a[k], one[k], rtol=1e-12, atol=0, err_msg=k)


def test_propagate_over_two_processes_equals_one_process(runs):
    two, one = runs
    # Each process's device solves three followers as one chunk: as the two devices of
    # one process do.
    for k in ("relative", "leader", "num_steps"):
        np.testing.assert_array_equal(two[0][f"propagate/{k}"], two[1][f"propagate/{k}"])
        np.testing.assert_allclose(two[0][f"propagate/{k}"], one[f"propagate/{k}"],
                                   rtol=0, atol=1e-12)
    assert two[0]["propagate/relative"].shape == (4, 6, 6)


def test_shard_host_array_and_gather_in_one_process():
    mesh = global_mesh("samples", jax.devices()[:1])
    x = np.arange(12.0).reshape(3, 4)
    g = shard_host_array(x, mesh, axis=1)
    assert g.shape == x.shape and g.sharding.spec == jax.sharding.PartitionSpec(None, "samples")
    np.testing.assert_array_equal(gather(g * 2), 2 * x)
    np.testing.assert_array_equal(gather(shard_host_array(x, mesh, None)), x)
    np.testing.assert_array_equal(gather(x), x)


def test_shard_host_array_names_bad_inputs():
    devices = jax.devices()
    mesh = global_mesh("samples", devices)
    if len(devices) > 1:
        with pytest.raises(ValueError, match=r"x.shape\[0\] = 1 must be a multiple"):
            shard_host_array(np.zeros((1, 6)), mesh)
    with pytest.raises(ValueError, match="axis 2 is out of range"):
        shard_host_array(np.zeros((4, 6)), mesh, axis=2)
    with pytest.raises(ValueError, match="devices must name at least one device"):
        global_mesh("samples", [])
