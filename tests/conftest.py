"""Shared helpers. Importing ultmodel_jax enables float64 (checked in test_params)."""

import os
import sys

import numpy as np

import ultmodel_jax  # noqa: F401  (enables x64 before any test builds arrays)
from ultmodel_jax.simulation import event_list  # noqa: F401  (shared helper)

sys.path.insert(0, os.path.dirname(__file__))

# A start that hops several steps before it falls, at c = 3800 Nm/rad and
# (xd_c_des, l0_des) = (2.5, 0.05): found by a random search of starts around the
# upright start (it completes 4 steps, then moves backwards at a touchdown).
MULTI_STEP_START = np.array([0.0, 1.06860388, 0.32491914, 0.05, 0.18930624, 1.86269904,
                             0.0, 1.86269904, 0.0, -1.13173128])

