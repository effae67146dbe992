"""ultmodel_jax: a differentiable, batched simulator of the ULT-model hopper.

Importing the package enables float64 in JAX (`jax_enable_x64`): the model is
integrated at the paper's tolerances (rtol 1e-9, atol 1e-10), which float32 cannot hold.
"""

import os as _os

# Equinox's runtime checks (inside diffrax's event root finder and lineax's solves)
# are Python host callbacks under its default `EQX_ON_ERROR=raise`, and JAX's
# persistent compilation cache stores no program that holds one: Newton, the
# Jacobians and the tuning objective then compiled anew in every process. With
# `nan` a failed check returns NaN instead, which this package already turns into a
# result code (a lost cycle, a failed map), and those programs are cached like the
# others. Equinox reads the variable when it is first imported: a value set by the
# user is kept, and if equinox was imported before this package the checks stay
# callbacks (results unchanged, only not cached). docs/developer.md.
_os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from . import controller as controller  # noqa: E402
from . import dynamics as dynamics  # noqa: E402
from .dynamics import STATE_NAMES as STATE_NAMES  # noqa: E402
from .params import Params as Params  # noqa: E402
from .params import Setpoints as Setpoints  # noqa: E402
from .params import Thresholds as Thresholds  # noqa: E402
from .params import with_values as with_values  # noqa: E402
from .results import Result as Result  # noqa: E402
from .simulation import Simulation as Simulation  # noqa: E402
from .simulation import dense_trajectory as dense_trajectory  # noqa: E402
from .simulation import simulate as simulate  # noqa: E402
from .solver import SolverOptions as SolverOptions  # noqa: E402
from .starts import PAPER_STATES as PAPER_STATES  # noqa: E402
from .starts import start_state as start_state  # noqa: E402

__version__ = "0.1.0"

# The main function of each job, reachable from the package. Imported on first use, so
# that `import ultmodel_jax` stays light (sweeps bring xarray, tuning optax).
_LAZY = {
    "steps_to_fall": "sweep", "open_sweep": "sweep",
    "find_limit_cycle": "cycles", "find_cycles": "cycles", "LimitCycle": "cycles",
    "cycle_sensitivity": "cycles", "continue_cycle": "cycles", "continue_grid": "cycles",
    "tune_gains": "tuning", "Objective": "tuning", "perturbed_survival": "perturbation",
    "screen_gains": "screen", "screen_and_tune": "screen",
    "cycle_posture": "posture", "PostureBand": "posture",
    "apex_map": "return_maps", "touchdown_map": "return_maps",
    "liftoff_map": "return_maps", "return_map": "return_maps",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ultmodel_jax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
