"""Shared helpers. Importing ultmodel_jax enables float64 (checked in test_params)."""

import atexit
import os
import shutil
import sys
import tempfile

# One persistent XLA compilation cache for the whole run, shared with the subprocesses
# and notebook kernels the tests start (they inherit the environment): the same
# programs (return maps, their Jacobians, the tuning objective) are compiled once.
# The engine's program cache (`ultmodel_jax.compile_cache`) lives beside it, so that the
# command-line sweeps the tests start load the programs the tests compiled (same
# XLA_FLAGS: one CPU device, and a vector width given, so that the CLI keeps it). The
# width is XLA's default, 256. With the CLI's 512 here the suite took 2349 s (before,
# about 1000 s), and most of the increase was in tests the sweep engine does not enter
# (the tuning gradient check 461 s, the two long notebooks 504-516 s, the figures 399 s;
# before: 209-263 s), which points to the width (not measured apart).
if "ULTMODEL_CACHE_DIR" not in os.environ:  # this process owns it (pytest-xdist's
    # workers inherit it from the controlling process): removed when the run ends
    os.environ["ULTMODEL_CACHE_DIR"] = tempfile.mkdtemp(prefix="ultmodel-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["ULTMODEL_CACHE_DIR"], ignore_errors=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(os.environ["ULTMODEL_CACHE_DIR"], "xla"))
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1 "
                                   "--xla_cpu_prefer_vector_width=256")
os.environ.pop("ULTMODEL_NO_CACHE", None)

import jax  # noqa: E402
import numpy as np  # noqa: E402

import ultmodel_jax  # noqa: F401, E402  (enables x64 before any test builds arrays)
from ultmodel_jax import compile_cache  # noqa: E402

compile_cache.configure(os.environ["ULTMODEL_CACHE_DIR"])
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
from ultmodel_jax.simulation import event_list  # noqa: F401, E402  (shared helper)

sys.path.insert(0, os.path.dirname(__file__))

# A start that hops several steps before it falls, at c = 3800 Nm/rad and
# (xd_c_des, l0_des) = (2.5, 0.05): found by a random search of starts around the
# upright start (it completes 4 steps, then moves backwards at a touchdown).
MULTI_STEP_START = np.array([0.0, 1.06860388, 0.32491914, 0.05, 0.18930624, 1.86269904,
                             0.0, 1.86269904, 0.0, -1.13173128])



def strict_json(text):
    """Parse a command's `--json` output as strict JSON: the NaN and Infinity tokens
    that Python's `json` writes for non-finite floats are refused."""
    import json

    def refuse(token):
        raise ValueError(f"non-JSON token {token} in a command's JSON output")

    return json.loads(text, parse_constant=refuse)
