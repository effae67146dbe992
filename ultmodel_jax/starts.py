"""Named start states: the paper's published apex states and a neutral upright start."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import controller as ctl
from .params import Params, Setpoints

# The paper's Fig. "eigen" fixed points (docs/model.md) in STATE_NAMES order,
# with the set-points (xd_c_des, l0_des) they were published for.
PAPER_STATES = {
    "diamond": (
        np.array([0.0, 1.0354, -0.3816, 0.0071, 0.4264, 3.9601, 0.0, 4.238, 2.7802,
                  -0.4410]),
        (5.0, 0.087),
    ),
    "X": (
        np.array([0.0, 1.0319, -0.893, 0.0075, 0.453, 3.994, 0.0, 5.723, 2.100, -0.286]),
        (4.6, 0.091),
    ),
}

START_NAMES = ("diamond", "X", "upright")

#: A stable cycle of this model (docs/cycles.md): with a stiffer swing and a lower VPP
#: (`STABLE_PARAMS`, the other values Table I) at `STABLE_SETPOINT`, a slow gait at
#: 1.02 m/s, max |multiplier| 0.770. `STABLE_GUESS`: its apex point, rounded (a Newton
#: guess, apex section coordinates).
STABLE_PARAMS = {"c": 3800.0, "d_vpp": 0.1}
STABLE_SETPOINT = (2.5, 0.05)
STABLE_GUESS = (1.1352, 0.1553, 0.0616, 0.2452, 1.0187, 1.3762, 2.0665, 0.3121, 1.4462)


def upright_state(params: Params, setpoints: Setpoints, foot_clearance=0.05):
    """`upright_start` as a traceable JAX function (vmapped over cells by sweeps)."""
    xd = jnp.asarray(setpoints.xd_c_des, jnp.float64)
    l = params.l0 - setpoints.l0_des
    phi = ctl.angle_of_attack(xd, params, setpoints)
    # foot relative to hip: -r_l = l (cos phi, -sin phi)
    y_h = foot_clearance + l * jnp.sin(phi)
    zero = 0.0 * xd
    return jnp.stack([zero, y_h + params.d, l * jnp.cos(phi), zero + foot_clearance, zero,
                      xd, zero, xd, zero, zero])


def upright_start(params: Params | None = None, setpoints: Setpoints | None = None,
                  foot_clearance: float = 0.05) -> np.ndarray:
    """A neutral apex start.

    Trunk vertical (`theta = 0`, `thetad = 0`), at apex (`yd_c = 0`), moving at the
    desired speed `xd_c_des`; leg at its swing rest length `l0 - l0_des` (no spring
    force) and at the angle of attack the law gives at that speed, `phi_d = phi0`; the
    foot moves with the hip and is `foot_clearance` (m) above the ground.
    """
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    return np.asarray(upright_state(params, setpoints, foot_clearance))


def start_state(name: str, params: Params | None = None,
                setpoints: Setpoints | None = None) -> np.ndarray:
    """The 10-vector of a named start (`diamond`, `X`, `upright`)."""
    if name == "upright":
        return upright_start(params, setpoints)
    if name in PAPER_STATES:
        return PAPER_STATES[name][0].copy()
    raise ValueError(f"unknown start {name!r}; allowed: {', '.join(START_NAMES)}")
