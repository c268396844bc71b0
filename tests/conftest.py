import os
import shutil
import sys
import tempfile

import jax

# Tests run in float64; the library itself never flips this flag.
jax.config.update("jax_enable_x64", True)
# Two CPU devices, as a user gets them (README, "All cores"): propagate splits large
# formations between them, and tests/test_formation_solver.py checks that split.
jax.config.update("jax_num_cpu_devices", 2)

# Compiling the solves is most of the suite's time, and without a shared cache every
# test process (each pytest-xdist worker, each notebook's kernel, each process of
# tests/test_distributed.py) compiles the same programs again. JAX's persistent cache,
# in a folder of this run's own, lets the later ones load them: the first process to
# load this file (pytest itself, before it starts its workers) makes the folder, and
# the workers, kernels and subprocesses inherit it through the environment.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="formation_jax_tests_jit_")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


sys.path.insert(0, os.path.dirname(__file__))
