"""Hybrid transitions (docs/model.md): event functions, resets and discrete checks.

Every event function reads the phase from `args` so that a single `diffrax.Event`
serves lanes in flight and in stance alike; a function that does not apply in the
current phase returns a constant of the sign that never crosses.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import controller as ctl
from . import dynamics as dyn
from .controller import SegmentArgs
from .dynamics import IX, LIBRARY
from .results import Result

# Indices of the segment-ending events, in the priority order of `EVENT_FNS`.
EV_NONE = -1
EV_LIFTOFF, EV_TOUCHDOWN, EV_APEX, EV_TRUNK_LOW, EV_HIP, EV_TILT = range(6)


def segment_args(params, setpoints, phi_d, stance, apex_enabled, thresholds,
                 trig: str = LIBRARY) -> SegmentArgs:
    """The `args` of a segment solve (vector field and event functions)."""
    return SegmentArgs(params=params, setpoints=setpoints, phi_d=phi_d, stance=stance,
                       apex_enabled=apex_enabled, thresholds=thresholds, trig=trig)


def liftoff_fn(t, y, args: SegmentArgs, **kw):
    """Lift-off: in stance, $l - l_0$ crosses 0 upwards."""
    p = args.params
    return jnp.where(args.stance, dyn.leg_length(y, p, args.trig) - p.l0, -1.0)


def touchdown_fn(t, y, args: SegmentArgs, **kw):
    """Touchdown: in flight, $y_f$ crosses 0 downwards."""
    return jnp.where(args.stance, 1.0, y[IX["y_f"]])


def apex_fn(t, y, args: SegmentArgs, **kw):
    """Apex: in flight (before this flight's apex), $\\dot y_c$ crosses 0 downwards."""
    return jnp.where(jnp.logical_and(~args.stance, args.apex_enabled), y[IX["yd_c"]], 1.0)


def trunk_low_fn(t, y, args: SegmentArgs, **kw):
    return y[IX["y_c"]] - args.thresholds.y_c_min


def hip_fn(t, y, args: SegmentArgs, **kw):
    return dyn.hip(y, args.params, args.trig)[1]


def tilt_fn(t, y, args: SegmentArgs, **kw):
    return args.thresholds.theta_max - jnp.abs(y[IX["theta"]])


EVENT_FNS = [liftoff_fn, touchdown_fn, apex_fn, trunk_low_fn, hip_fn, tilt_fn]
# True: up-crossing, False: down-crossing.
EVENT_DIRECTIONS = [True, False, False, False, False, False]


def fall_code(x, params, thresholds, trig: str = LIBRARY):
    """Discrete check of the state-based fall conditions (0 where none holds)."""
    code = jnp.where(jnp.abs(x[IX["theta"]]) > thresholds.theta_max, Result.TRUNK_TILT, 0)
    code = jnp.where(dyn.hip(x, params, trig)[1] < 0.0, Result.HIP_BELOW_GROUND, code)
    code = jnp.where(x[IX["y_c"]] < thresholds.y_c_min, Result.TRUNK_LOW, code)
    return jnp.asarray(code, jnp.int32)


def touchdown_reset(x):
    """Plastic impact: the foot's velocity becomes 0, the trunk's is unchanged."""
    return x.at[7:9].set(0.0)


def foot_lift_acceleration(x, params, setpoints, phi_d, trig: str = LIBRARY):
    """Upward foot acceleration just after lift-off under the swing controller."""
    f = ctl.vector_field(0.0, x, segment_args(params, setpoints, phi_d, jnp.asarray(False),
                                              jnp.asarray(False), None, trig))
    return f[IX["yd_f"]]
