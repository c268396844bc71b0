"""The persistent compilation cache holds the solve itself: a second process takes every
program of the same `propagate` call from the cache."""

import json
import os
import subprocess
import sys

_JOB = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.monitoring as mon
import formation_jax as fj
fj.enable_compilation_cache(sys.argv[1])
events, compiles = [], []
mon.register_event_listener(lambda name, **kw: events.append(name))
mon.register_event_duration_secs_listener(lambda name, secs, **kw: compiles.append(name))
leader0 = fj.leader_from_elements(7078.137, 0.001, 0.9, 0.5, 0.0, 0.0)
rel0 = fj.hcw_initial_conditions(leader0, fj.pco(1.0, 0.0))
ts = jax.numpy.linspace(0.0, 6000.0, 11)
traj = fj.propagate(leader0, rel0, ts)
traj.relative.block_until_ready()
print(json.dumps({"programs": compiles.count("/jax/core/compile/backend_compile_duration"),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses")}))
"""


def _run(cache_dir):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", _JOB, str(cache_dir)], capture_output=True, text=True,
        env=env, timeout=600, check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_compiles_nothing(tmp_path):
    """Every program of the second process comes from the cache, the solve included.

    A program with host callbacks (equinox's in-graph checks) bypasses the cache without
    a hit or a miss being recorded, so hits are compared with all programs compiled:
    with the checks left in the solve this fails by one program."""
    first = _run(tmp_path)
    second = _run(tmp_path)
    assert first["misses"] > 0  # the listener does see compilations
    assert second["misses"] == 0, second
    assert second["hits"] == second["programs"], (first, second)


def test_checks_under_a_users_jit_still_raise_after_a_cacheable_eager_solve():
    """The eager solve is traced with equinox's checks in "nan" mode; that must not leak
    into later traces: under a user's jit the same shapes still raise with the message."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pytest

    import formation_jax as fj

    leader0 = fj.leader_from_elements(7078.137, 0.001, 0.9, 0.5, 0.0, 0.0)
    rel0 = fj.hcw_initial_conditions(leader0, fj.pco(1.0, 0.0))[None]
    ts = jnp.linspace(0.0, 6000.0, 11)
    fj.propagate(leader0, rel0, ts)  # eager: the cacheable trace
    run = eqx.filter_jit(lambda l0, r0, t: fj.propagate(l0, r0, t).relative)
    low = np.asarray(leader0).copy()
    low[2] *= 0.9  # perigee inside the Earth
    with pytest.raises(eqx.EquinoxRuntimeError, match="perigee radius must exceed"):
        run(jnp.asarray(low), rel0, ts)
    failing = eqx.filter_jit(lambda l0, r0, t: fj.propagate(l0, r0, t, max_steps=3).relative)
    with pytest.raises(eqx.EquinoxRuntimeError, match="maximum number of solver steps"):
        jax.block_until_ready(failing(leader0, rel0, ts))
