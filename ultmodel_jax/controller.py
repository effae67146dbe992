"""The paper's phase-switching controller (docs/model.md, controller, assumption A2)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from . import dynamics as dyn
from .dynamics import LIBRARY
from .params import Params, Setpoints, Thresholds


class SegmentArgs(eqx.Module):
    """The `args` of a segment solve, read by `vector_field` and the event functions.

    `stance` and `apex_enabled` are boolean arrays, so that lanes in different phases
    share one program; `trig` (static) picks the sin/cos/atan2 implementation
    (`dynamics.LIBRARY` or `dynamics.POLYNOMIAL`); `ground` is the piece of
    `thresholds.terrain` under the foot (int32; None or 0 on flat ground);
    `edge_only` (bool, uneven ground): where True every event but the edge is off."""

    params: Params
    setpoints: Setpoints
    phi_d: jnp.ndarray
    stance: jnp.ndarray
    apex_enabled: jnp.ndarray
    thresholds: Thresholds | None = None
    ground: jnp.ndarray | None = None
    edge_only: jnp.ndarray | None = None
    trig: str = eqx.field(static=True, default=LIBRARY)


def stance_torque(x, params: Params, trig: str = LIBRARY):
    """VPP torque, $\\tau = |F|\\,l\\tan\\gamma$ with the sign that makes $F - F_\\tau$
    parallel to $r_{VPP}$.

    With $F = f\\,r_l$ this is $\\tau = f\\,l^2 (r_{VPP}\\times r_l)/(r_{VPP}\\cdot r_l)$,
    equal to $|F|\\,l\\,(r_{VPP}\\times r_l)/(r_{VPP}\\cdot r_l)$ whenever the leg is
    compressed ($f > 0$, always so in stance).
    """
    r = dyn.leg_vector(x, params, trig)
    l2 = r[0] ** 2 + r[1] ** 2
    f = params.k * (params.l0 / jnp.sqrt(l2) - 1.0)
    rv = dyn.vpp_vector(x, params, trig)
    return f * l2 * dyn.cross(rv, r) / dyn.dot(rv, r)


def swing_torque(x, params: Params, phi_d, trig: str = LIBRARY):
    """$\\tau = c(\\varphi_d - \\varphi) - b\\dot\\varphi$."""
    return (params.c * (phi_d - dyn.leg_angle(x, params, trig))
            - params.b * dyn.leg_angle_rate(x, params, trig))


def controls(x, params: Params, setpoints: Setpoints, phi_d, stance,
             trig: str = LIBRARY):
    """$u = (\\tau, \\xi)$: VPP torque and $\\xi = 0$ in stance; swing law and
    $\\xi = -l_0^{des}$ in flight."""
    tau = jnp.where(stance, stance_torque(x, params, trig),
                    swing_torque(x, params, phi_d, trig))
    xi = jnp.where(stance, 0.0, -setpoints.l0_des)
    return tau, xi


def angle_of_attack(xd_c, params: Params, setpoints: Setpoints):
    """Touchdown law
    $\\varphi_d \\leftarrow \\varphi_0 + K(\\dot x_c^{des} - \\dot x_c)$."""
    return params.phi0 + params.K * (setpoints.xd_c_des - xd_c)


def vector_field(t, x, args: SegmentArgs):
    """Closed-loop hybrid vector field of a segment (`args`: `SegmentArgs`)."""
    del t
    a = args
    tau, xi = controls(x, a.params, a.setpoints, a.phi_d, a.stance, a.trig)
    return dyn.equations_of_motion(x, a.params, tau, xi, a.stance, a.trig)
