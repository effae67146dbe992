"""Hybrid transitions (docs/model.md): event functions, resets and discrete checks.

Every event function reads the phase from `args` so that a single `diffrax.Event`
serves lanes in flight and in stance alike; a function that does not apply in the
current phase returns a constant of the sign that never crosses.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import controller as ctl
from . import dynamics as dyn
from . import terrain
from .controller import SegmentArgs
from .dynamics import IX, LIBRARY
from .results import Result

# Indices of the segment-ending events, in the priority order of `EVENT_FNS`.
EV_NONE = -1
EV_LIFTOFF, EV_TOUCHDOWN, EV_APEX, EV_TRUNK_LOW, EV_HIP, EV_TILT, EV_EDGE = range(7)


def segment_args(params, setpoints, phi_d, stance, apex_enabled, thresholds,
                 trig: str = LIBRARY, ground=None, edge_only=None) -> SegmentArgs:
    """The `args` of a segment solve (vector field and event functions); `ground`: the
    piece of the terrain under the foot (`terrain.index`), on flat ground unused;
    `edge_only`: where True, every event function but the edge's is off."""
    return SegmentArgs(params=params, setpoints=setpoints, phi_d=phi_d, stance=stance,
                       apex_enabled=apex_enabled, thresholds=thresholds, trig=trig,
                       ground=ground, edge_only=edge_only)


def _off(args: SegmentArgs, value, never):
    """`value`, or the constant `never` where `args.edge_only` (uneven ground)."""
    if args.edge_only is None:
        return value
    return jnp.where(args.edge_only, never, value)


def _terrain(args: SegmentArgs):
    """The terrain of a segment, or None on flat ground (static: by shape)."""
    th = args.thresholds
    if th is None or th.terrain.is_flat:
        return None
    return th.terrain


def liftoff_fn(t, y, args: SegmentArgs, **kw):
    """Lift-off: in stance, $l - l_0$ crosses 0 upwards."""
    p = args.params
    return _off(args, jnp.where(args.stance, dyn.leg_length(y, p, args.trig) - p.l0,
                                -1.0), -1.0)


def touchdown_fn(t, y, args: SegmentArgs, **kw):
    """Touchdown: in flight, $y_f - h$ crosses 0 downwards, `h` the height of the
    ground piece under the foot (0 on flat ground)."""
    tr = _terrain(args)
    if tr is None:
        return jnp.where(args.stance, 1.0, y[IX["y_f"]])
    return _off(args, jnp.where(args.stance, 1.0,
                                y[IX["y_f"]] - terrain.height_of(tr, args.ground)), 1.0)


def apex_fn(t, y, args: SegmentArgs, **kw):
    """Apex: in flight (before this flight's apex), $\\dot y_c$ crosses 0 downwards."""
    return _off(args, jnp.where(jnp.logical_and(~args.stance, args.apex_enabled),
                                y[IX["yd_c"]], 1.0), 1.0)


def trunk_low_fn(t, y, args: SegmentArgs, **kw):
    """Trunk low: $y_c - h(x_c)$ crosses `y_c_min` downwards (on uneven ground a jump
    where `x_c` passes a step up; see docs/model.md)."""
    tr = _terrain(args)
    if tr is None:
        return y[IX["y_c"]] - args.thresholds.y_c_min
    return _off(args, y[IX["y_c"]] - terrain.height(tr, y[IX["x_c"]])
                - args.thresholds.y_c_min, 1.0)


def hip_fn(t, y, args: SegmentArgs, **kw):
    """Hip below the ground: $y_h - h(x_h)$ crosses 0 downwards."""
    tr = _terrain(args)
    r = dyn.hip(y, args.params, args.trig)
    if tr is None:
        return r[1]
    return _off(args, r[1] - terrain.height(tr, r[0]), 1.0)


def tilt_fn(t, y, args: SegmentArgs, **kw):
    return _off(args, args.thresholds.theta_max - jnp.abs(y[IX["theta"]]), 1.0)


def edge_fn(t, y, args: SegmentArgs, **kw):
    """Edge: in flight, the foot passes a breakpoint of the terrain (its distance to
    the nearer edge of its ground piece crosses 0 downwards); never on flat ground.
    No reset: the foot's ground piece changes (`hybrid.apply_transition`)."""
    tr = _terrain(args)
    if tr is None:
        return jnp.ones_like(y[IX["y_f"]])
    return jnp.where(args.stance, 1.0, terrain.edge_distance(tr, args.ground,
                                                             y[IX["x_f"]]))


EVENT_FNS = [liftoff_fn, touchdown_fn, apex_fn, trunk_low_fn, hip_fn, tilt_fn, edge_fn]
# True: up-crossing, False: down-crossing.
EVENT_DIRECTIONS = [True, False, False, False, False, False, False]


def fall_code(x, params, thresholds, trig: str = LIBRARY):
    """Discrete check of the state-based fall conditions (0 where none holds); heights
    from the ground under the point concerned."""
    tr = None if thresholds.terrain.is_flat else thresholds.terrain
    r = dyn.hip(x, params, trig)
    y_c = x[IX["y_c"]]
    if tr is not None:
        r = r.at[1].add(-terrain.height(tr, r[0]))
        y_c = y_c - terrain.height(tr, x[IX["x_c"]])
    code = jnp.where(jnp.abs(x[IX["theta"]]) > thresholds.theta_max, Result.TRUNK_TILT, 0)
    code = jnp.where(r[1] < 0.0, Result.HIP_BELOW_GROUND, code)
    code = jnp.where(y_c < thresholds.y_c_min, Result.TRUNK_LOW, code)
    return jnp.asarray(code, jnp.int32)


def touchdown_reset(x):
    """Plastic impact: the foot's velocity becomes 0, the trunk's is unchanged."""
    return x.at[7:9].set(0.0)


def foot_lift_acceleration(x, params, setpoints, phi_d, trig: str = LIBRARY):
    """Upward foot acceleration just after lift-off under the swing controller."""
    f = ctl.vector_field(0.0, x, segment_args(params, setpoints, phi_d, jnp.asarray(False),
                                              jnp.asarray(False), None, trig))
    return f[IX["yd_f"]]
