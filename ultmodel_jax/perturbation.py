"""The paper's perturbation test: a cycle's apex with the trunk's height lowered by a
fraction (the paper's 7.5 %), everything else unchanged, and the steps a simulation
survives from there (docs/model.md, return maps and stability). Used by the tuning
objective's robustness term, the tuning checks, the screen and the figures.

`basin_fraction`: the fraction of a fixed box of start offsets around a cycle's apex
that survives `n_steps` steps, run on the sweep engine (`sweep.run_starts`). The box
(`BASIN_BOX`): the trunk's apex height `y_c` scaled by `1 + a`, `a` in [-0.1, 0.1]
(the paper's -7.5 % inside it); its forward speed `xd_c` scaled by `1 + b`, `b` in
[-0.1, 0.1] (a horizontal push on the trunk alone: the foot keeps its velocity);
its pitch rate `thetad` shifted by `c` in [-0.5, 0.5] rad/s; everything else, `phi_d`
included, at the cycle's values. `points` equally spaced values per axis, ends
included (default 5: 125 starts, the unperturbed apex among them)."""

from __future__ import annotations

import jax.numpy as jnp

from .params import Params, Setpoints, Thresholds
from .results import Result
from .return_maps import SECTIONS, apex_to_state
from .solver import SolverOptions

#: index of `y_c` in the apex section's coordinates (`return_maps.SECTIONS`)
APEX_Y_C = SECTIONS["apex"].index("y_c")
APEX_Y_F = SECTIONS["apex"].index("y_f")

#: the paper's perturbation: the apex height lowered by 7.5 %
FRACTION = 0.075


def perturb_apex(z, fraction):
    """The apex point with the trunk height `y_c` lowered by `fraction`."""
    return z.at[APEX_Y_C].multiply(1.0 - fraction)


def raise_apex(z, height):
    """The apex point `height` m higher above the ground (trunk and foot): what a step
    down of `height` met before touchdown does (docs/uneven.md)."""
    return z.at[APEX_Y_C].add(height).at[APEX_Y_F].add(height)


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


#: the basin box: state name -> (how the offset applies, half-width)
BASIN_BOX = {"y_c": ("relative", 0.1), "xd_c": ("relative", 0.1),
             "thetad": ("absolute", 0.5)}
BASIN_POINTS = 5


def basin_offsets(z_apex, points: int = BASIN_POINTS) -> dict:
    """The sweep axes `{"d_<state>": offsets}` of the basin box around `z_apex`."""
    import numpy as np

    if not (isinstance(points, (int, np.integer)) and points >= 2):
        raise ValueError(f"basin points must be an int >= 2, got {points!r}")
    x, _ = apex_to_state(jnp.asarray(z_apex, jnp.float64))
    x = np.asarray(x)
    from .dynamics import IX

    axes = {}
    for name, (how, half) in BASIN_BOX.items():
        u = np.linspace(-half, half, int(points))
        axes[f"d_{name}"] = u * abs(x[IX[name]]) if how == "relative" else u
    return axes


def basin_starts(z_apex, points: int = BASIN_POINTS):
    """`(x0 (points**3, 10), phi_d0)`: the basin box's starts around `z_apex`, in the
    C order of `basin_offsets`' axes (the order a sweep over those axes uses)."""
    import numpy as np

    from .dynamics import IX

    x, phi_d = apex_to_state(jnp.asarray(z_apex, jnp.float64))
    axes = basin_offsets(z_apex, points)
    grids = np.meshgrid(*axes.values(), indexing="ij")
    x0 = np.tile(np.asarray(x), (grids[0].size, 1))
    for name, g in zip(axes, grids, strict=True):
        x0[:, IX[name[2:]]] += g.ravel()
    return x0, float(phi_d)


def basin_fractions(cycles, thresholds: Thresholds | None = None, *,
                    points: int = BASIN_POINTS, n_steps: int = 100, lanes: int = 128):
    """`basin_fraction` of many cycles in one run of the sweep engine: `cycles` is a
    list of `(z_apex, params, setpoints)`; all their starts share the lanes (refilled
    as runs end), so the cost is about that of the starts, not of the cycles one after
    the other. Returns a numpy array, one fraction per cycle."""
    import numpy as np

    from .params import stack_rows
    from .sweep import run_starts

    cycles = list(cycles)
    if not cycles:
        return np.zeros(0)
    thresholds = Thresholds() if thresholds is None else thresholds
    x0s, phis = [], []
    for z, _, _ in cycles:
        x0, phi = basin_starts(z, points)
        x0s.append(x0)
        phis.append(np.full(len(x0), phi))
    m = len(x0s[0])
    p = stack_rows(c[1] for c in cycles for _ in range(m))
    s = stack_rows(c[2] for c in cycles for _ in range(m))
    res, _ = run_starts(p, s, thresholds, np.concatenate(x0s), np.concatenate(phis),
                        n_steps=n_steps, lanes=lanes)
    return (res["steps"].reshape(len(cycles), m) >= n_steps).mean(axis=1)


def basin_fraction(z_apex, params: Params, setpoints: Setpoints,
                   thresholds: Thresholds | None = None, *, points: int = BASIN_POINTS,
                   n_steps: int = 100, lanes: int = 128) -> float:
    """The fraction of the basin box's `points**3` starts around the apex `z_apex`
    (module docstring) that survive `n_steps` steps, on the sweep engine with its
    default solver (`sweep.DEFAULT_OPTS`: Dopri8, rtol 1e-9, atol 1e-10). `lanes` per
    device does not change the result (the engine's results do not depend on the
    schedule). Many cycles at once: `basin_fractions`."""
    return float(basin_fractions([(z_apex, params, setpoints)], thresholds, points=points,
                                 n_steps=n_steps, lanes=lanes)[0])


__all__ = ["BASIN_BOX", "BASIN_POINTS", "FRACTION", "basin_fraction", "basin_fractions",
           "basin_offsets", "basin_starts",
           "perturb_apex", "perturbed_start", "perturbed_survival", "raise_apex",
           "survival_check"]
