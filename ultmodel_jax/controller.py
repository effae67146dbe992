"""The paper's phase-switching controller (docs/model.md, controller, assumption A2)."""

from __future__ import annotations

import jax.numpy as jnp

from . import dynamics as dyn
from .params import Params, Setpoints


def stance_torque(x, params: Params):
    """VPP torque, $\\tau = |F|\\,l\\tan\\gamma$ with the sign that makes $F - F_\\tau$
    parallel to $r_{VPP}$.

    With $F = f\\,r_l$ this is $\\tau = f\\,l^2 (r_{VPP}\\times r_l)/(r_{VPP}\\cdot r_l)$,
    equal to $|F|\\,l\\,(r_{VPP}\\times r_l)/(r_{VPP}\\cdot r_l)$ whenever the leg is
    compressed ($f > 0$, always so in stance).
    """
    r = dyn.leg_vector(x, params)
    l2 = r[0] ** 2 + r[1] ** 2
    f = params.k * (params.l0 / jnp.sqrt(l2) - 1.0)
    rv = dyn.vpp_vector(x, params)
    return f * l2 * dyn.cross(rv, r) / dyn.dot(rv, r)


def swing_torque(x, params: Params, phi_d):
    """$\\tau = c(\\varphi_d - \\varphi) - b\\dot\\varphi$."""
    return params.c * (phi_d - dyn.leg_angle(x, params)) - params.b * dyn.leg_angle_rate(
        x, params
    )


def controls(x, params: Params, setpoints: Setpoints, phi_d, stance):
    """$u = (\\tau, \\xi)$: VPP torque and $\\xi = 0$ in stance; swing law and
    $\\xi = -l_0^{des}$ in flight."""
    tau = jnp.where(stance, stance_torque(x, params), swing_torque(x, params, phi_d))
    xi = jnp.where(stance, 0.0, -setpoints.l0_des)
    return tau, xi


def angle_of_attack(xd_c, params: Params, setpoints: Setpoints):
    """Touchdown law
    $\\varphi_d \\leftarrow \\varphi_0 + K(\\dot x_c^{des} - \\dot x_c)$."""
    return params.phi0 + params.K * (setpoints.xd_c_des - xd_c)


def vector_field(t, x, args):
    """Closed-loop hybrid vector field; `args = (params, setpoints, phi_d, stance)`.

    `stance` is a boolean array so that lanes in different phases share one program.
    """
    del t
    params, setpoints, phi_d, stance = args[:4]
    tau, xi = controls(x, params, setpoints, phi_d, stance)
    return dyn.equations_of_motion(x, params, tau, xi, stance)
