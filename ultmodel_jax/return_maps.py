"""Return (Poincare) maps on the apex, touchdown and lift-off sections (docs/model.md).

Each map is a pure JAX function `P(z, params, setpoints, thresholds, opts) -> MapResult`
(no `jit` inside: wrap, `vmap` or `jacfwd` it as needed; `jax.jacfwd` works because the
solves use `diffrax.ForwardMode`, and event times are differentiated through the root
finder by the implicit function theorem).

Sections and coordinates:

- apex: `z = [y_c, x_f - x_c, y_f, theta, xd_c, xd_f, yd_f, thetad, phi_d]`
  (`x_c` dropped by translation invariance, `yd_c = 0`), `R^9`;
- touchdown, just after the impact: `z = [x_c - x_f, y_c, theta, xd_c, yd_c, thetad]`
  (foot at rest on the ground; `phi_d` follows from the law), `R^6`;
- lift-off: `z = [y_c, theta, xd_c, yd_c, thetad, phi_d]` (foot at rest on the ground,
  `l = l0` fixes `x_c - x_f`), `R^6`.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from . import controller as ctl
from . import events as ev
from .hybrid import (
    KIND_APEX,
    HybridState,
    advance,
    flight_start,
    liftoff_start,
    stance_start,
)
from .params import Params, Setpoints
from .results import Result
from .solver import with_defaults

SECTIONS = {
    "apex": ("y_c", "x_f - x_c", "y_f", "theta", "xd_c", "xd_f", "yd_f", "thetad", "phi_d"),
    "touchdown": ("x_c - x_f", "y_c", "theta", "xd_c", "yd_c", "thetad"),
    "liftoff": ("y_c", "theta", "xd_c", "yd_c", "thetad", "phi_d"),
}


class SegmentLog(eqx.Module):
    """The segments of one return of a map, stacked (one row per segment, in order):
    where and when each started, when it ended, and its phase and controller memory.
    A segment that did not run (a flight without an apex, or after a fall) has
    `t1 == t0`. Read by `posture.map_posture` to integrate along the cycle."""

    x0: jnp.ndarray  # (n, 10) state at the segment's start (after any reset)
    t0: jnp.ndarray  # (n,) s
    t1: jnp.ndarray  # (n,) s
    phi_d: jnp.ndarray  # (n,) rad
    stance: jnp.ndarray  # (n,) bool


class MapResult(eqx.Module):
    z: jnp.ndarray  # coordinates on the section after one cycle
    result: jnp.ndarray  # int32 Result: COMPLETED if the cycle returned to the section
    period: jnp.ndarray  # s, time of flight from section to section
    x: jnp.ndarray  # (10,) full state at the return (x_c absolute, from x_c = 0)
    phi_d: jnp.ndarray  # rad, controller memory at the return
    x_liftoff: jnp.ndarray  # (10,) state at the cycle's lift-off (its first one)
    phi_d_liftoff: jnp.ndarray  # rad, phi_d of the swing after that lift-off
    segments: SegmentLog  # the return's segments (posture integrals, figures)


def resolve_segment(x0, tau, phi_d, stance, params: Params, setpoints: Setpoints, opts,
                    n_nodes: int, rates):
    """Solve one logged segment again from its start `x0` over its duration `tau`, in
    the scaled time `s = (t - t0) / tau` in `[0, 1]`, with the integrals of
    `rates(x) -> (m,)` along it in the state. No event is located again, so the result
    is a smooth function of `x0`, `tau` and the parameters (exact under `jax.jacfwd`).

    Returns `(xs, integrals)`: the states at `n_nodes` equally spaced times (ends
    included), shape `(n_nodes, 10)`, and the `m` integrals over the segment; NaN
    where the solve failed. Shared by `posture.map_posture` and `effort.map_effort`."""
    args = ev.segment_args(params, setpoints, phi_d, stance, jnp.asarray(False), None)

    def f(s, y, a):
        x = y[:10]
        return jnp.concatenate([tau * ctl.vector_field(s, x, a), tau * rates(x)])

    m = jax.eval_shape(rates, x0).shape[0]
    y0 = jnp.concatenate([x0, jnp.zeros(m, x0.dtype)])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f), opts.solver, t0=0.0, t1=1.0, dt0=None, y0=y0, args=args,
        saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, 1.0, n_nodes)),
        stepsize_controller=diffrax.PIDController(rtol=opts.rtol, atol=opts.atol),
        max_steps=opts.max_solver_steps, throw=False, adjoint=opts.adjoint)
    ok = sol.result == diffrax.RESULTS.successful
    ys = jnp.where(ok, sol.ys, jnp.nan)
    return ys[:, :10], ys[-1, 10:]


# ----------------------------------------------------------------- coordinates


def apex_to_state(z):
    """`(x, phi_d)` of an apex point, with `x_c = 0`, `yd_c = 0`."""
    z = jnp.asarray(z, jnp.float64)
    x = jnp.stack([0.0 * z[0], z[0], z[1], z[2], z[3], z[4], 0.0 * z[0], z[5], z[6], z[7]])
    return x, z[8]


def state_to_apex(x, phi_d):
    return jnp.stack([x[1], x[2] - x[0], x[3], x[4], x[5], x[7], x[8], x[9], phi_d])


def touchdown_to_state(z, params: Params, setpoints: Setpoints):
    """`(x, phi_d)` just after a touchdown, foot at the origin; `phi_d` from the law."""
    z = jnp.asarray(z, jnp.float64)
    zero = 0.0 * z[0]
    x = jnp.stack([z[0], z[1], zero, zero, z[2], z[3], z[4], zero, zero, z[5]])
    return x, ctl.angle_of_attack(z[3], params, setpoints)


def state_to_touchdown(x):
    return jnp.stack([x[0] - x[2], x[1], x[4], x[5], x[6], x[9]])


def liftoff_to_state(z, params: Params):
    """`(x, phi_d)` at lift-off: foot at the origin at rest, hip `l0` from it, behind."""
    z = jnp.asarray(z, jnp.float64)
    y_c, th = z[0], z[1]
    y_h = y_c - params.d * jnp.cos(th)
    x_h = jnp.sqrt(params.l0**2 - y_h**2)
    x_c = x_h + params.d * jnp.sin(th)
    zero = 0.0 * y_c
    x = jnp.stack([x_c, y_c, zero, zero, th, z[2], z[3], zero, zero, z[4]])
    return x, z[5]


def state_to_liftoff(x, phi_d):
    return jnp.stack([x[1], x[4], x[5], x[6], x[9], phi_d])


# ----------------------------------------------------------------- maps


def _advance_if(hs: HybridState, do, params, setpoints, thresholds, opts):
    """`advance` only where `do` (elsewhere a zero-length no-op)."""
    held = eqx.tree_at(lambda h: h.done, hs, hs.done | ~do)
    new, kind = advance(held, params, setpoints, thresholds, opts)
    new = eqx.tree_at(lambda h: h.done, new, new.done & (hs.done | do))
    return new, jnp.where(do, kind, -1)


def _segments(hs: HybridState, if_apex, liftoff_after, params, setpoints, thresholds,
              opts):
    """`len(if_apex)` segments in one `lax.scan` (one copy of the segment solve in the
    compiled program, not one per segment: a third of the map's trace and compile
    time). Segment `i` runs only where `if_apex[i]` is False or the segment before it
    ended at an apex; `advance` is `_advance_if` with `do` True, bit for bit.
    Returns `(state, kind of the last segment, state after segment liftoff_after,
    SegmentLog)` (`liftoff_after = -1`: the start state)."""
    flags = jnp.asarray(if_apex)
    idx = jnp.arange(len(if_apex))

    def body(carry, xs):
        hs, lo, kind = carry
        cond, i = xs
        do = jnp.where(cond, kind == KIND_APEX, True)
        new, k = _advance_if(hs, do, params, setpoints, thresholds, opts)
        lo = jax.tree_util.tree_map(lambda a, b: jnp.where(i == liftoff_after, a, b),
                                    new, lo)
        return (new, lo, k), (hs.x, hs.t, new.t, hs.phi_d, hs.stance)

    (hs, lo, kind), (x0, t0, t1, phi_d, stance) = jax.lax.scan(
        body, (hs, hs, jnp.asarray(-1, jnp.int32)), (flags, idx))
    return hs, kind, lo, SegmentLog(x0=x0, t0=t0, t1=t1, phi_d=phi_d, stance=stance)


def _finish(hs: HybridState, ok, z, lo: HybridState, log: SegmentLog):
    result = jnp.where(hs.done, hs.code, jnp.where(ok, Result.COMPLETED, Result.NO_APEX))
    return MapResult(z=z, result=result.astype(jnp.int32), period=hs.t, x=hs.x,
                     phi_d=hs.phi_d, x_liftoff=lo.x, phi_d_liftoff=lo.phi_d,
                     segments=log)


def apex_map(z, params=None, setpoints=None, thresholds=None, opts=None) -> MapResult:
    """Apex to apex: flight down to touchdown, stance, flight up to the next apex."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    x, phi_d = apex_to_state(z)
    hs = flight_start(x, 0.0, phi_d, thresholds)
    # touchdown, lift-off, apex (or touchdown)
    hs, kind, lo, log = _segments(hs, (False, False, False), 1, params, setpoints,
                             thresholds, opts)
    return _finish(hs, kind == KIND_APEX, state_to_apex(hs.x, hs.phi_d), lo, log)


def touchdown_map(z, params=None, setpoints=None, thresholds=None, opts=None) -> MapResult:
    """Touchdown to touchdown (post-impact states)."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    x, phi_d = touchdown_to_state(z, params, setpoints)
    hs = stance_start(x, 0.0, phi_d, thresholds)
    # lift-off, apex or touchdown, touchdown if the one before was an apex
    hs, _, lo, log = _segments(hs, (False, False, True), 0, params, setpoints, thresholds,
                          opts)
    return _finish(hs, jnp.asarray(True), state_to_touchdown(hs.x), lo, log)


def liftoff_map(z, params=None, setpoints=None, thresholds=None, opts=None) -> MapResult:
    """Lift-off to lift-off."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    x, phi_d = liftoff_to_state(z, params)
    hs = liftoff_start(x, 0.0, phi_d, thresholds)
    bad = ~jnp.isfinite(x[0])  # hip higher than l0 above the foot: no such lift-off
    hs = eqx.tree_at(lambda h: (h.done, h.code), hs,
                     (bad, jnp.where(bad, Result.INVALID_START, hs.code).astype(jnp.int32)))
    # apex or touchdown, touchdown if the one before was an apex, lift-off
    hs, _, lo, log = _segments(hs, (False, True, False), -1, params, setpoints, thresholds,
                          opts)
    return _finish(hs, jnp.asarray(True), state_to_liftoff(hs.x, hs.phi_d), lo, log)


MAPS = {"apex": apex_map, "touchdown": touchdown_map, "liftoff": liftoff_map}


def return_map(section: str):
    """The map function of a section name (`apex`, `touchdown`, `liftoff`)."""
    if section not in MAPS:
        raise ValueError(f"unknown section {section!r}; allowed: {', '.join(MAPS)}")
    return MAPS[section]


def from_section(section: str, z, params: Params, setpoints: Setpoints):
    """`(x, phi_d)` of section coordinates `z` (`x_c` as the section's map starts it)."""
    if section == "apex":
        return apex_to_state(z)
    if section == "touchdown":
        return touchdown_to_state(z, params, setpoints)
    if section == "liftoff":
        return liftoff_to_state(z, params)
    raise ValueError(f"unknown section {section!r}; allowed: {', '.join(MAPS)}")


def to_section(section: str, x, phi_d):
    """Section coordinates of a full state (the inverse of the `*_to_state` maps)."""
    if section == "apex":
        return state_to_apex(x, phi_d)
    if section == "touchdown":
        return state_to_touchdown(x)
    if section == "liftoff":
        return state_to_liftoff(x, phi_d)
    raise ValueError(f"unknown section {section!r}; allowed: {', '.join(MAPS)}")
