"""The hybrid gait cycle as a state machine: one call of `advance` = one segment.

Segments end in a transition, each followed by its reset and checks (docs/model.md):

- touchdown (flight): plastic impact (foot velocity -> 0), angle-of-attack law
  $\\varphi_d \\leftarrow \\varphi_0 + K(\\dot x_c^{des} - \\dot x_c)$, phase -> stance;
  falls: flight shorter than `t_phase_min`, `xd_c < 0`, leg at or beyond `l0`;
- lift-off (stance): phase -> flight; falls: stance shorter than `t_phase_min`, foot
  unable to leave the ground;
- apex (flight): recorded, the flight continues;
- edge (flight, uneven ground only): the foot passes a breakpoint of the terrain; no
  reset, the ground piece under the foot changes; fall: the foot is below the new
  piece's height (it hit a step up);
- the state-based falls (trunk low, hip below ground, tilt), the phase time limit and
  solver failures end the run with their result code.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import controller as ctl
from . import dynamics as dyn
from . import events as ev
from . import terrain
from .dynamics import IX, LIBRARY
from .params import Params, Setpoints, Thresholds
from .results import Result
from .solver import SolverOptions, solve_segment

# Kinds of a completed transition.
KIND_NONE, KIND_TOUCHDOWN, KIND_LIFTOFF, KIND_APEX, KIND_EDGE = 0, 1, 2, 3, 4


class HybridState(eqx.Module):
    """Everything the gait cycle carries from one segment to the next."""

    x: jnp.ndarray  # (10,) state, in STATE_NAMES order
    t: jnp.ndarray  # s, time since the start of the simulation
    phi_d: jnp.ndarray  # rad, desired angle of attack of the current/next swing
    stance: jnp.ndarray  # bool, True in stance
    apex_enabled: jnp.ndarray  # bool, this flight's apex is still ahead
    t_phase_start: jnp.ndarray  # s, start of the current phase
    check_min_duration: jnp.ndarray  # bool, False for the initial (partial) flight
    done: jnp.ndarray  # bool, the run has stopped
    code: jnp.ndarray  # int32 Result: COMPLETED while running, else why it stopped
    ground: jnp.ndarray  # int32, the terrain's piece under the foot (0 on flat ground)


def _ground(x, thresholds):
    """The terrain piece under the foot of `x` (0 without thresholds or on flat
    ground)."""
    if thresholds is None or thresholds.terrain.is_flat:
        return jnp.asarray(0, jnp.int32)
    return terrain.index(thresholds.terrain, x[IX["x_f"]])


def flight_start(x, t, phi_d, thresholds: Thresholds | None = None) -> HybridState:
    """A state in flight at time `t` (e.g. an apex), not right after a lift-off
    (`thresholds`: for the ground under the foot on uneven ground)."""
    x = jnp.asarray(x, jnp.float64)
    return HybridState(
        x=x,
        t=jnp.asarray(t, jnp.float64),
        phi_d=jnp.asarray(phi_d, jnp.float64),
        stance=jnp.asarray(False),
        apex_enabled=x[IX["yd_c"]] > 0.0,
        t_phase_start=jnp.asarray(t, jnp.float64),
        check_min_duration=jnp.asarray(False),
        done=jnp.asarray(False),
        code=jnp.asarray(Result.COMPLETED, jnp.int32),
        ground=_ground(x, thresholds),
    )


def stance_start(x, t, phi_d, thresholds: Thresholds | None = None) -> HybridState:
    """A state just after a touchdown impact (foot at rest on the ground)."""
    x = jnp.asarray(x, jnp.float64)
    return HybridState(
        x=x,
        t=jnp.asarray(t, jnp.float64),
        phi_d=jnp.asarray(phi_d, jnp.float64),
        stance=jnp.asarray(True),
        apex_enabled=jnp.asarray(False),
        t_phase_start=jnp.asarray(t, jnp.float64),
        check_min_duration=jnp.asarray(True),
        done=jnp.asarray(False),
        code=jnp.asarray(Result.COMPLETED, jnp.int32),
        ground=_ground(x, thresholds),
    )


def liftoff_start(x, t, phi_d, thresholds: Thresholds | None = None) -> HybridState:
    """A state right at lift-off (foot at rest, `l = l0`), entering flight."""
    hs = flight_start(x, t, phi_d, thresholds)
    return eqx.tree_at(lambda h: h.check_min_duration, hs, jnp.asarray(True))


def start_check(hs: HybridState, params: Params, thresholds: Thresholds,
                trig: str = LIBRARY) -> HybridState:
    """Stop at once (with its code) if the start state already meets a fall condition
    (and locate the ground piece under the foot)."""
    code = ev.fall_code(hs.x, params, thresholds, trig)
    ground = _ground(hs.x, thresholds)
    y_f = hs.x[IX["y_f"]]
    if not thresholds.terrain.is_flat:
        y_f = y_f - terrain.height_of(thresholds.terrain, ground)
    code = jnp.where((~hs.stance) & (y_f < 0.0), Result.INVALID_START, code)
    bad = code != 0
    return eqx.tree_at(
        lambda h: (h.done, h.code, h.ground),
        hs,
        (hs.done | bad, jnp.where(bad, code, hs.code).astype(jnp.int32), ground),
    )


#: m: a transition found with the foot this far beyond the edge of its ground piece
#: came after the foot passed the edge (see `advance`)
EDGE_TOL = 1e-9


def advance(hs: HybridState, params: Params, setpoints: Setpoints,
            thresholds: Thresholds, opts: SolverOptions):
    """Solve one segment and apply its transition.

    Returns `(new_state, kind)` with `kind` one of `KIND_*` (`KIND_NONE` if the run
    stopped in this segment, or had already stopped: then the state is unchanged).

    On uneven ground the segment goes on through the foot's edge events (no reset,
    the vector field does not see the ground) up to the next other transition, so a
    segment is the same on any ground: touchdown, lift-off or apex (`KIND_EDGE` only
    if `4 n + 4` solves in a row, `n` breakpoints, ended at an edge). diffrax reports
    the first event *in priority order* among those that fired in one solver step,
    and the edge comes last: a transition found with the foot more than `EDGE_TOL`
    beyond its piece's edge happened after the foot passed the edge, so the segment
    is solved again from its start, up to that time, for the edge alone, and goes on
    from the edge. All in one `lax.while_loop` around one segment solve.
    """
    if thresholds.terrain.is_flat:
        return _advance_one(hs, params, setpoints, thresholds, opts)
    tr = thresholds.terrain
    n_max = 4 * tr.breaks.shape[0] + 4

    def cond(c):
        _, kind, i, retry, _ = c
        return ((kind == KIND_EDGE) | retry) & (i < n_max)

    def body(c):
        h, _, i, retry, t_cap = c
        active = ~h.done
        t1 = _phase_end(h, thresholds)
        t1 = jnp.where(retry, jnp.minimum(t1, t_cap), t1)
        seg = solve_segment(h.x, h.t, t1, h.phi_d, h.stance, h.apex_enabled, params,
                            setpoints, thresholds, opts, ground=h.ground,
                            edge_only=retry)
        ok = seg.failure == 0
        beyond = (active & ~retry & ~h.stance & ok & (seg.event != ev.EV_EDGE)
                  & (seg.event != ev.EV_NONE)
                  & (terrain.edge_distance(tr, h.ground, seg.x[IX["x_f"]]) < -EDGE_TOL))
        # a solve for the edge alone ends on the edge (or, within tolerance, at t_cap)
        event = jnp.where(retry & ok, ev.EV_EDGE, seg.event)
        h2, k2 = apply_transition(h, seg.x, seg.t, event, seg.failure, params,
                                  setpoints, thresholds)
        h2 = jax.tree_util.tree_map(lambda a, b: jnp.where(beyond, a, b), h, h2)
        k2 = jnp.where(beyond, KIND_NONE, k2)
        return h2, k2, i + 1, beyond, seg.t

    new, kind, *_ = jax.lax.while_loop(
        cond, body, (hs, jnp.asarray(KIND_EDGE, jnp.int32), jnp.asarray(0, jnp.int32),
                     jnp.asarray(False), hs.t))
    return new, kind


def _phase_end(hs: HybridState, thresholds: Thresholds):
    """The end of a segment's time span: the phase's time limit (`t_phase_max` after
    the phase began), never before now; now where the run has stopped."""
    t1 = jnp.where(~hs.done, hs.t_phase_start + thresholds.t_phase_max, hs.t)
    return jnp.maximum(t1, hs.t)


def _advance_one(hs: HybridState, params: Params, setpoints: Setpoints,
                 thresholds: Thresholds, opts: SolverOptions):
    """One segment solve and its transition (flat ground)."""
    seg = solve_segment(hs.x, hs.t, _phase_end(hs, thresholds), hs.phi_d, hs.stance,
                        hs.apex_enabled, params, setpoints, thresholds, opts)
    return apply_transition(hs, seg.x, seg.t, seg.event, seg.failure, params, setpoints,
                            thresholds)


def apply_transition(hs: HybridState, x, t, event, failure, params: Params,
                     setpoints: Setpoints, thresholds: Thresholds, trig: str = LIBRARY):
    """The reset and checks after a segment that ended at `(t, x)` with `event` (an
    index into `events.EVENT_FNS`, or `EV_NONE` at the phase time limit) and `failure`
    (a solver-failure Result code, 0 if none). Shared by `advance` (diffrax
    `diffeqsolve` segments) and the sweep engine (its own stepping loop)."""
    active = ~hs.done
    dur = t - hs.t_phase_start
    too_short = hs.check_min_duration & (dur < thresholds.t_phase_min)
    is_td = event == ev.EV_TOUCHDOWN
    is_lo = event == ev.EV_LIFTOFF
    is_ap = event == ev.EV_APEX
    is_edge = event == ev.EV_EDGE
    flat = thresholds.terrain.is_flat
    # the foot's ground piece after an edge (unchanged otherwise)
    ground = hs.ground if flat else jnp.where(
        is_edge, terrain.crossed_index(thresholds.terrain, hs.ground, x[IX["x_f"]]),
        hs.ground).astype(jnp.int32)

    # Why the run stops here (0: it goes on). Later assignments take priority.
    code = jnp.where(event == ev.EV_NONE,
                     jnp.where(hs.stance, Result.STANCE_TOO_LONG, Result.FLIGHT_TOO_LONG),
                     0)
    code = jnp.where(is_td & (dyn.leg_length(x, params, trig) >= params.l0),
                     Result.TOUCHDOWN_LEG_EXTENDED, code)
    code = jnp.where(is_td & (x[IX["xd_c"]] < 0.0), Result.MOVING_BACKWARDS, code)
    code = jnp.where(is_td & too_short, Result.FLIGHT_TOO_SHORT, code)
    code = jnp.where(
        is_lo & (ev.foot_lift_acceleration(x, params, setpoints, hs.phi_d, trig) <= 0.0),
        Result.FOOT_STUCK, code)
    code = jnp.where(is_lo & too_short, Result.STANCE_TOO_SHORT, code)
    if not flat:
        below = x[IX["y_f"]] - terrain.height_of(thresholds.terrain, ground) < 0.0
        code = jnp.where(is_edge & below, Result.FOOT_HIT_STEP, code)
    state_fall = ev.fall_code(x, params, thresholds, trig)
    code = jnp.where(state_fall != 0, state_fall, code)
    code = jnp.where(event == ev.EV_TRUNK_LOW, Result.TRUNK_LOW, code)
    code = jnp.where(event == ev.EV_HIP, Result.HIP_BELOW_GROUND, code)
    code = jnp.where(event == ev.EV_TILT, Result.TRUNK_TILT, code)
    code = jnp.where(failure != 0, failure, code)
    code = jnp.asarray(code, jnp.int32)
    stopped = code != 0

    kind = jnp.where(is_td, KIND_TOUCHDOWN,
                     jnp.where(is_lo, KIND_LIFTOFF,
                               jnp.where(is_ap, KIND_APEX,
                                         jnp.where(is_edge, KIND_EDGE, KIND_NONE))))
    kind = jnp.where(stopped | ~active, KIND_NONE, kind)

    x_new = jnp.where(kind == KIND_TOUCHDOWN, ev.touchdown_reset(x), x)
    phi_new = jnp.where(kind == KIND_TOUCHDOWN,
                        ctl.angle_of_attack(x[IX["xd_c"]], params, setpoints), hs.phi_d)
    new_phase = (kind == KIND_TOUCHDOWN) | (kind == KIND_LIFTOFF)
    new = HybridState(
        x=jnp.where(active, x_new, hs.x),
        t=jnp.where(active, t, hs.t),
        phi_d=phi_new,
        stance=jnp.where(kind == KIND_TOUCHDOWN, True,
                         jnp.where(kind == KIND_LIFTOFF, False, hs.stance)),
        apex_enabled=jnp.where(kind == KIND_LIFTOFF, x[IX["yd_c"]] > 0.0,
                               jnp.where(kind == KIND_APEX, False, hs.apex_enabled)),
        t_phase_start=jnp.where(new_phase, t, hs.t_phase_start),
        check_min_duration=hs.check_min_duration | new_phase,
        done=hs.done | (active & stopped),
        code=jnp.where(active & stopped, code, hs.code).astype(jnp.int32),
        ground=jnp.where(active & ~stopped, ground, hs.ground).astype(jnp.int32),
    )
    return new, jnp.asarray(kind, jnp.int32)
