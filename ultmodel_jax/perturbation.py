"""The paper's perturbation test: a cycle's apex with the trunk's height lowered by a
fraction (the paper's 7.5 %), everything else unchanged, and the steps a simulation
survives from there (docs/model.md, return maps and stability). Used by the tuning
objective's robustness term, the tuning checks, the screen and the figures."""

from __future__ import annotations

import jax.numpy as jnp

from .params import Params, Setpoints, Thresholds
from .results import Result
from .return_maps import SECTIONS, apex_to_state
from .solver import SolverOptions

#: index of `y_c` in the apex section's coordinates (`return_maps.SECTIONS`)
APEX_Y_C = SECTIONS["apex"].index("y_c")

#: the paper's perturbation: the apex height lowered by 7.5 %
FRACTION = 0.075


def perturb_apex(z, fraction):
    """The apex point with the trunk height `y_c` lowered by `fraction`."""
    return z.at[APEX_Y_C].multiply(1.0 - fraction)


def perturbed_start(z_apex, fraction: float = FRACTION):
    """`(x0, phi_d0)`: the cycle's apex with the trunk height lowered by `fraction`
    (the paper's perturbation test, docs/model.md), everything else unchanged."""
    x, phi_d = apex_to_state(perturb_apex(jnp.asarray(z_apex, jnp.float64), fraction))
    return x, phi_d


def perturbed_survival(z_apex, params: Params, setpoints: Setpoints,
                       thresholds: Thresholds | None = None, *,
                       fraction: float = FRACTION, n_steps: int = 100,
                       opts: SolverOptions | None = None):
    """Simulate `n_steps` from the perturbed apex; returns the `Simulation`."""
    from .simulation import simulate

    x0, phi_d0 = perturbed_start(z_apex, fraction)
    return simulate(x0, params, setpoints, n_steps=n_steps, phi_d0=phi_d0,
                    thresholds=thresholds, opts=opts)


def survival_check(z_apex, params: Params, setpoints: Setpoints,
                   thresholds: Thresholds | None = None, *, fraction: float = FRACTION,
                   n_steps: int = 100, opts: SolverOptions | None = None) -> dict:
    """`perturbed_survival` as JSON: `{"steps": steps completed, "result": label}`."""
    sim = perturbed_survival(z_apex, params, setpoints, thresholds, fraction=fraction,
                             n_steps=n_steps, opts=opts)
    return {"steps": int(sim.steps_completed), "result": Result(int(sim.result)).label}




__all__ = ["FRACTION", "perturb_apex", "perturbed_start", "perturbed_survival",
           "survival_check"]
