import os
import sys

import jax

# Tests run in float64; the library itself never flips this flag.
jax.config.update("jax_enable_x64", True)
# Two CPU devices, as a user gets them (README, "All cores"): propagate splits large
# formations between them, and tests/test_formation_solver.py checks that split.
jax.config.update("jax_num_cpu_devices", 2)

sys.path.insert(0, os.path.dirname(__file__))
