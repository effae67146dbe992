"""Geometry, forces and equations of motion (docs/model.md: geometry, equations of motion).

State order (docs/model.md): `x = [x_c, y_c, x_f, y_f, theta, xd_c, yd_c, xd_f, yd_f,
thetad]`; `theta` is the trunk inclination from the vertical, positive = forward lean.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import fastmath as fm
from .params import Params

STATE_NAMES = ("x_c", "y_c", "x_f", "y_f", "theta", "xd_c", "yd_c", "xd_f", "yd_f",
               "thetad")


#: Index of each state component in `x` (`IX["xd_c"] == 5`).
IX = {name: i for i, name in enumerate(STATE_NAMES)}

#: The two implementations of sin, cos and atan2, a static choice passed down as the
#: `trig` argument of every function here that needs them (never global state, so
#: that programs traced at the same time in several threads cannot mix them up).
#: `LIBRARY` (`jnp.sin`, ...) everywhere but the sweep engine, which uses
#: `POLYNOMIAL` (`fastmath`): XLA:CPU evaluates float64 `jnp.sin`, `jnp.cos` and
#: `jnp.arctan2` by scalar library calls, which dominate a wide vectorised vector
#: field, while the polynomial versions vectorise (about 1 ulp apart). Elsewhere
#: (single runs, Jacobians, tuning) the polynomials compile about 1.4x slower and run
#: no faster.
LIBRARY, POLYNOMIAL = "library", "polynomial"
_TRIGS = {LIBRARY: (jnp.sin, jnp.cos, jnp.arctan2), POLYNOMIAL: (fm.sin, fm.cos, fm.atan2)}


def trig_functions(trig: str):
    """`(sin, cos, atan2)` of the implementation `trig` (`LIBRARY` or `POLYNOMIAL`)."""
    try:
        return _TRIGS[trig]
    except KeyError:
        raise ValueError(f"trig must be one of {tuple(_TRIGS)}, got {trig!r}") from None


def cross(a, b):
    """Planar cross product $a \\times b = a_x b_y - a_y b_x$."""
    return a[0] * b[1] - a[1] * b[0]


def dot(a, b):
    """Planar dot product, written out: the summation order is fixed, so a batched
    program gives every lane the same bits (a library reduction may reorder)."""
    return a[0] * b[0] + a[1] * b[1]


def norm(a):
    return jnp.sqrt(a[0] * a[0] + a[1] * a[1])


def trunk_axis(theta, trig: str = LIBRARY):
    """Unit trunk axis (hip to CoM) $e = (\\sin\\theta, \\cos\\theta)$."""
    sin, cos, _ = trig_functions(trig)
    return jnp.stack([sin(theta), cos(theta)])


def hip(x, params: Params, trig: str = LIBRARY):
    """Hip position $r_h = r_c - d\\,e$."""
    return x[0:2] - params.d * trunk_axis(x[4], trig)


def hip_velocity(x, params: Params, trig: str = LIBRARY):
    """$\\dot r_h = \\dot r_c - d\\,\\dot\\theta\\,(\\cos\\theta, -\\sin\\theta)$."""
    sin, cos, _ = trig_functions(trig)
    th, thd = x[4], x[9]
    return x[5:7] - params.d * thd * jnp.stack([cos(th), -sin(th)])


def leg_vector(x, params: Params, trig: str = LIBRARY):
    """Leg vector from foot to hip, $r_l = r_c + r_d - r_f$ (deviation 1 from the paper)."""
    return hip(x, params, trig) - x[2:4]


def leg_rate(x, params: Params, trig: str = LIBRARY):
    """$\\dot r_l = \\dot r_h - \\dot r_f$."""
    return hip_velocity(x, params, trig) - x[7:9]


def leg_length(x, params: Params, trig: str = LIBRARY):
    return norm(leg_vector(x, params, trig))


def leg_angle(x, params: Params, trig: str = LIBRARY):
    """Angle of attack $\\varphi = \\operatorname{atan2}(r_{l,y}, -r_{l,x})$."""
    r = leg_vector(x, params, trig)
    return trig_functions(trig)[2](r[1], -r[0])


def leg_angle_rate(x, params: Params, trig: str = LIBRARY):
    """$\\dot\\varphi = (r_{l,y}\\dot r_{l,x} - r_{l,x}\\dot r_{l,y}) / l^2$."""
    r = leg_vector(x, params, trig)
    rd = leg_rate(x, params, trig)
    return (r[1] * rd[0] - r[0] * rd[1]) / (r[0] ** 2 + r[1] ** 2)


def vpp_vector(x, params: Params, trig: str = LIBRARY):
    """Foot to VPP: $r_c + d_{VPP} R(\\delta) e - r_f$."""
    th = x[4] + params.delta  # R(delta) e, delta measured like theta (clockwise)
    return x[0:2] + params.d_vpp * trunk_axis(th, trig) - x[2:4]


def spring_force(x, params: Params, xi, stance, trig: str = LIBRARY):
    """Leg force on the trunk (at the hip), $F = k((l_0+\\xi)/l - 1)\\,r_l$.

    In flight the optional damper adds $-b_{leg}\\,\\dot l\\,r_l/l$ (docs/model.md).
    """
    r = leg_vector(x, params, trig)
    l = norm(r)
    f = params.k * ((params.l0 + xi) / l - 1.0)
    ldot = dot(r, leg_rate(x, params, trig)) / l
    damper = jnp.where(stance, 0.0, params.b_leg * ldot / l)
    return (f - damper) * r


def torque_force(x, params: Params, tau, trig: str = LIBRARY):
    """Force of the hip torque on the foot, $F_\\tau = (\\tau/l^2)(-r_{l,y}, r_{l,x})$."""
    r = leg_vector(x, params, trig)
    return tau / (r[0] ** 2 + r[1] ** 2) * jnp.stack([-r[1], r[0]])


def equations_of_motion(x, params: Params, tau, xi, stance, trig: str = LIBRARY):
    """$\\dot x$ for given controls $(\\tau, \\xi)$ (docs/model.md, equations of motion).

    - trunk: $m_c \\ddot r_c = F - F_\\tau + m_c g$
    - foot, flight: $m_f \\ddot r_f = -F + F_\\tau + m_f g$; stance: $\\dot r_f = 0$
    - rotation: $J\\ddot\\theta = -(r_d \\times (F - F_\\tau) + \\tau)$
    """
    F = spring_force(x, params, xi, stance, trig)
    Ft = torque_force(x, params, tau, trig)
    grav = jnp.stack([jnp.zeros_like(params.g), -params.g])
    acc_c = (F - Ft) / params.m_c + grav
    acc_f = jnp.where(stance, 0.0, (-F + Ft) / params.m_f + grav)
    vel_f = jnp.where(stance, 0.0, x[7:9])
    r_d = -params.d * trunk_axis(x[4], trig)
    thdd = -(cross(r_d, F - Ft) + tau) / params.J
    return jnp.concatenate([x[5:7], vel_f, x[9:10], acc_c, acc_f, thdd[None]])


def trunk_force(x, params: Params, tau, xi, stance):
    """Total non-gravitational force on the trunk, $F - F_\\tau$."""
    return spring_force(x, params, xi, stance) - torque_force(x, params, tau)


def energy(x, params: Params, xi=0.0):
    """Kinetic + leg-spring + gravitational energy (foot included)."""
    l = leg_length(x, params)
    ke = 0.5 * params.m_c * (x[5] ** 2 + x[6] ** 2)
    ke += 0.5 * params.m_f * (x[7] ** 2 + x[8] ** 2) + 0.5 * params.J * x[9] ** 2
    pe = 0.5 * params.k * (l - params.l0 - xi) ** 2
    pe += params.g * (params.m_c * x[1] + params.m_f * x[3])
    return ke + pe


def linear_momentum(x, params: Params):
    return params.m_c * x[5:7] + params.m_f * x[7:9]


def angular_momentum(x, params: Params):
    """Total angular momentum about the origin, counter-clockwise positive.

    The trunk spins counter-clockwise at $-\\dot\\theta$ (theta is clockwise).
    """
    return (params.m_c * cross(x[0:2], x[5:7]) + params.m_f * cross(x[2:4], x[7:9])
            - params.J * x[9])
