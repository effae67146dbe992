"""The test run's environment: one compilation cache for the whole run, XLA flags, float64
(importing ultmodel_jax enables it; checked in test_params). Shared helpers are in
`helpers.py`."""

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
# width is XLA's default, 256. (With the CLI's 512 the suite took 2349 s locally, with
# 256 2708 s on CI, against about 1000 s on an earlier, faster day: the increase came
# from the machine, which ran about 4x slower that day, not from the width.)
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

import ultmodel_jax  # noqa: F401, E402  (enables x64 before any test builds arrays)
from ultmodel_jax import compile_cache  # noqa: E402

compile_cache.configure(os.environ["ULTMODEL_CACHE_DIR"])
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

sys.path.insert(0, os.path.dirname(__file__))

# The heaviest test files first, so that the two pytest-xdist workers of the test
# command (`-n 2 --dist loadfile`, which hands whole files to whichever worker runs low)
# end together, instead of one starting the longest file when the other is nearly done:
# longest-first scheduling. Seconds per file (2026-12-21, commit 1246b39, summed per
# file): atlas 225, tuning 159, sweep 125, terrain 118, notebooks 89, figures 87,
# jacobians 77, compile_cache 62, uneven_tuning 36, notebook_gain_tuning 33, cycles 24,
# params 24, cli 12; the others 16 or less. A file not listed runs after these, in
# collection order. But files that need one program must not start together: the
# second waits, idle, for the first to compile it (the program cache's file lock).
# With atlas and tuning first, tuning waited 21 s for atlas's Newton program and atlas
# 41 s for tuning's objective; with terrain second and uneven_tuning third,
# uneven_tuning waited 48 s for that objective. So the first two are atlas and
# terrain (no program in common), sweep (its own engine programs) comes next, and the
# files that need the tuning objective (uneven_tuning, tuning) after it, when atlas has
# stored it; cycles (the IFT sensitivity program) before notebooks, whose stability
# notebook loads it.
HEAVY_FIRST = ("test_atlas.py", "test_terrain.py", "test_sweep.py",
               "test_uneven_tuning.py", "test_tuning.py", "test_cycles.py",
               "test_notebooks.py", "test_figures.py", "test_jacobians.py",
               "test_compile_cache.py", "test_notebook_gain_tuning.py", "test_params.py",
               "test_cli.py")


def pytest_configure(config):
    # pytest-xdist otherwise reorders the files by their number of tests
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # (stable)
