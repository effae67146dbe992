"""Hybrid transitions (docs/model.md): event functions, resets and discrete checks.

Every event function reads the phase from `args` so that a single `diffrax.Event`
serves lanes in flight and in stance alike; a function that does not apply in the
current phase returns a constant of the sign that never crosses.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import controller as ctl
from . import dynamics as dyn
from .results import Result

# Indices of the segment-ending events, in the priority order of `EVENT_FNS`.
EV_NONE = -1
EV_LIFTOFF, EV_TOUCHDOWN, EV_APEX, EV_TRUNK_LOW, EV_HIP, EV_TILT = range(6)


def segment_args(params, setpoints, phi_d, stance, apex_enabled, thresholds):
    """The `args` of a segment solve (vector field and event functions): the one place
    that fixes their order; `controller.vector_field` reads the first four."""
    return (params, setpoints, phi_d, stance, apex_enabled, thresholds)


def _unpack(args):
    params, setpoints, phi_d, stance, apex_enabled, thresholds = args
    return params, setpoints, phi_d, stance, apex_enabled, thresholds


def liftoff_fn(t, y, args, **kw):
    """Lift-off: in stance, $l - l_0$ crosses 0 upwards."""
    params, _, _, stance, _, _ = _unpack(args)
    return jnp.where(stance, dyn.leg_length(y, params) - params.l0, -1.0)


def touchdown_fn(t, y, args, **kw):
    """Touchdown: in flight, $y_f$ crosses 0 downwards."""
    _, _, _, stance, _, _ = _unpack(args)
    return jnp.where(stance, 1.0, y[3])


def apex_fn(t, y, args, **kw):
    """Apex: in flight (before this flight's apex), $\\dot y_c$ crosses 0 downwards."""
    _, _, _, stance, apex_enabled, _ = _unpack(args)
    return jnp.where(jnp.logical_and(~stance, apex_enabled), y[6], 1.0)


def trunk_low_fn(t, y, args, **kw):
    thresholds = _unpack(args)[5]
    return y[1] - thresholds.y_c_min


def hip_fn(t, y, args, **kw):
    params = _unpack(args)[0]
    return dyn.hip(y, params)[1]


def tilt_fn(t, y, args, **kw):
    thresholds = _unpack(args)[5]
    return thresholds.theta_max - jnp.abs(y[4])


EVENT_FNS = [liftoff_fn, touchdown_fn, apex_fn, trunk_low_fn, hip_fn, tilt_fn]
# True: up-crossing, False: down-crossing.
EVENT_DIRECTIONS = [True, False, False, False, False, False]


def fall_code(x, params, thresholds):
    """Discrete check of the state-based fall conditions (0 where none holds)."""
    code = jnp.where(jnp.abs(x[4]) > thresholds.theta_max, Result.TRUNK_TILT, 0)
    code = jnp.where(dyn.hip(x, params)[1] < 0.0, Result.HIP_BELOW_GROUND, code)
    code = jnp.where(x[1] < thresholds.y_c_min, Result.TRUNK_LOW, code)
    return jnp.asarray(code, jnp.int32)


def touchdown_reset(x):
    """Plastic impact: the foot's velocity becomes 0, the trunk's is unchanged."""
    return x.at[7:9].set(0.0)


def foot_lift_acceleration(x, params, setpoints, phi_d):
    """Upward foot acceleration just after lift-off under the swing controller."""
    f = ctl.vector_field(0.0, x, (params, setpoints, phi_d, jnp.asarray(False)))
    return f[8]
