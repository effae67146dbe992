"""Shared helpers. Importing ultmodel_jax enables float64 (checked in test_params)."""

import os
import sys
import tempfile

# One persistent XLA compilation cache for the whole run, shared with the subprocesses
# and notebook kernels the tests start (they inherit the environment): the same
# programs (return maps, their Jacobians, the tuning objective) are compiled once.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      tempfile.mkdtemp(prefix="ultmodel-jax-cache-"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

import ultmodel_jax  # noqa: F401, E402  (enables x64 before any test builds arrays)
from ultmodel_jax.simulation import event_list  # noqa: F401, E402  (shared helper)

sys.path.insert(0, os.path.dirname(__file__))

# A start that hops several steps before it falls, at c = 3800 Nm/rad and
# (xd_c_des, l0_des) = (2.5, 0.05): found by a random search of starts around the
# upright start (it completes 4 steps, then moves backwards at a touchdown).
MULTI_STEP_START = np.array([0.0, 1.06860388, 0.32491914, 0.05, 0.18930624, 1.86269904,
                             0.0, 1.86269904, 0.0, -1.13173128])

