"""The sweep engine: many independent hopper runs in one vmapped stepping loop, with
lane refill.

`simulate` solves each segment with `diffrax.diffeqsolve`; under `vmap` every lane then
waits for the slowest lane of every segment, and for the slowest run of the batch. The
engine instead runs a single `lax.while_loop` whose body is *one solver step for every
lane*: an explicit RK step (its stages in a loop) on the tableau of the chosen diffrax
solver (`rk.step`; sweeps default to Dopri8, or e.g. Tsit5, Dopri5), diffrax's
`PIDController.adapt_step_size`, and event detection by sign change, computed for all
lanes at once in struct-of-arrays layout (`_soa_step`). A lane whose step crossed an
event (1-4 % per iteration) waits, state frozen, until enough lanes wait (part of the
event buffer, or a quarter of the running lanes); then they are gathered into the small
buffer, where `optimistix.Newton` locates each event on the solver's dense interpolant,
the event time and state are polished on a fresh step to it (`_polish_event`), the
transition is applied, and a lane whose run finished (fall or N steps) writes its result
and takes the next cell of the queue. The pool is carried packed (`_Packed`: a few
`(rows, lanes)` matrices, the fields the plain step moves apart from the rest), so that
gathering and scattering the event lanes are a few operations, not one per field. So no
lane idles while work is left (lane-use efficiency is reported; waiting lane-steps count
as idle), and the costly event work is paid neither by every lane nor in every
iteration. A waiting lane re-evaluates the same step (same inputs, same result).

Transitions use `hybrid.apply_transition`, the same code as `simulate`. Every lane's
arithmetic depends only on its own cell: steps to fall and result codes do not depend
on the batch a cell runs in (lane count, chunk size, devices), and the states agree
closely but not bitwise (8.4e-12 measured on the last apex after 20 steps, alone vs in
a 16-lane pool; 3.3e-12 for the previous engine: the rounding can depend on the lane
count and on which lane of the vectorised program a cell runs in). The same
configuration is deterministic, so a rerun, a resumed run or a multi-process run gives
a byte-identical file. Sweeps use at
least 2 lanes (a one-lane program is compiled differently). Results agree with
`simulate` to solver tolerance, not bitwise: the engine carries the step size across a
transition, where `diffeqsolve` re-selects it.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import controller as ctl
from . import dynamics as dyn
from . import events as ev
from . import hybrid, rk, terrain
from .dynamics import IX
from .hybrid import (
    KIND_APEX,
    KIND_TOUCHDOWN,
    HybridState,
    apply_transition,
    flight_start,
    start_check,
)
from .params import Params, Setpoints, Thresholds, take_cells
from .results import Result
from .solver import SolverOptions

_TERM = diffrax.ODETerm(ctl.vector_field)
_DIRS = np.asarray(ev.EVENT_DIRECTIONS)  # numpy: importing must not start a backend
INITIAL_DT = 1e-4  # s, first step of every run


class Cells(eqx.Module):
    """Per-cell inputs, each leaf with a leading cell axis; except an uneven ground
    that every cell shares (`terrain.for_cells`): `thresholds.terrain` with its
    `(k,)` arrays as they are (`shared_ground`)."""

    params: Params
    setpoints: Setpoints
    thresholds: Thresholds
    x0: jnp.ndarray  # (n, 10) start state (flight)
    phi_d0: jnp.ndarray  # (n,) first swing's phi_d
    real: jnp.ndarray  # (n,) bool, False for padding


class CellResult(eqx.Module):
    steps: jnp.ndarray  # int32, steps completed (steps to fall)
    result: jnp.ndarray  # int32 Result
    apex_x: jnp.ndarray  # (10,) last apex state of a step (NaN if none)
    apex_phi_d: jnp.ndarray
    t_end: jnp.ndarray  # s, time at which the run ended


class Lane(eqx.Module):
    hs: HybridState
    n_td: jnp.ndarray
    dt: jnp.ndarray
    f0: jnp.ndarray  # (10,) vector field at the current point (FSAL)
    pid_state: tuple
    ev_prev: jnp.ndarray  # (7,) event function values at the current point
    seg_steps: jnp.ndarray  # solver steps in the current segment
    cell: jnp.ndarray  # int32 cell index, -1 when idle
    params: Params
    setpoints: Setpoints
    thresholds: Thresholds
    apex_x: jnp.ndarray
    apex_phi_d: jnp.ndarray


#: the engine's sin/cos/atan2: the polynomials vectorise (see `dynamics.POLYNOMIAL`)
TRIG = dyn.POLYNOMIAL


def _args(hs: HybridState, p, s, th):
    return ev.segment_args(p, s, hs.phi_d, hs.stance, hs.apex_enabled, th, TRIG,
                           hs.ground)


def _event_values(t, x, args):
    return jnp.stack([jnp.asarray(f(t, x, args), jnp.float64) for f in ev.EVENT_FNS])


def _rms_norm(x):
    """RMS norm with a fixed (sequential) summation order; see `dynamics.dot`."""
    acc = x[0] * x[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i] * x[i]
    return jnp.sqrt(acc / x.shape[0])


def shared_ground(cells: Cells) -> bool:
    """Whether every cell of `cells` runs on one ground (static: the terrain's arrays
    have no cell axis). The pool then reads that one copy in every step, not a copy
    carried by each lane: on the default rough ground (665 breakpoints) the lanes'
    copies took 1.6-1.7x the time per busy lane-hop (docs/benchmarks.md)."""
    return terrain.one_ground(cells.thresholds.terrain)


def _init_lane(cells: Cells, i, opts: SolverOptions, n_valid=None) -> Lane:
    """A lane loaded with cell `i` (`cell = -1`, idle, if `i` is out of range, or not
    below `n_valid`, which may be traced)."""
    n = cells.x0.shape[0]
    j = jnp.clip(i, 0, n - 1)
    take = lambda tree: jax.tree_util.tree_map(lambda a: a[j], tree)  # noqa: E731
    p, s = take(cells.params), take(cells.setpoints)
    th = take_cells(cells.thresholds, lambda a: a[j])  # (a shared ground as it is)
    x0, phi0 = cells.x0[j], cells.phi_d0[j]
    hs = start_check(flight_start(x0, 0.0, phi0, th), p, th, TRIG)
    args = _args(hs, p, s, th)
    # A fixed small first step (the controller grows it by up to 10x per step); cheaper
    # than diffrax's initial-step selection.
    dt0 = jnp.asarray(INITIAL_DT, jnp.float64)
    # (with a given first step, `init` only builds the controller's state)
    _, pid_state = _prescaled_pid().init(_TERM, 0.0, th.t_phase_max, x0, dt0, args,
                                         opts.solver.func,
                                         rk.tableau(opts.solver).error_order)
    in_range = (i >= 0) & (i < (n if n_valid is None else n_valid))
    return Lane(
        hs=hs,
        n_td=jnp.asarray(0, jnp.int32),
        dt=dt0,
        f0=ctl.vector_field(0.0, x0, args),
        pid_state=pid_state,
        ev_prev=_event_values(0.0, x0, args),
        seg_steps=jnp.asarray(0, jnp.int32),
        cell=jnp.where(in_range & cells.real[j], i, -1).astype(jnp.int32),
        params=p,
        setpoints=s,
        thresholds=th,
        apex_x=jnp.full((10,), jnp.nan),
        apex_phi_d=jnp.asarray(jnp.nan),
    )


class StepRecord(eqx.Module):
    """One solver step of every lane before its transition (`_soa_step`): the
    candidate, the controller's verdict and the event detection. Fields in
    alphabetical order (the order of a dict's leaves, so that `_Packed` lays the record
    out as it did the dict this replaced); `k` and `valid` are filled in on the event
    path only."""

    dt_next: jnp.ndarray  # the controller's next step
    ev_new: jnp.ndarray  # event function values at the candidate
    f1: jnp.ndarray  # vector field at the candidate (first-same-as-last)
    failure: jnp.ndarray  # int32 Result of a solver failure, 0 if none
    idx: jnp.ndarray  # which event crossed (the first in priority order)
    keep: jnp.ndarray  # the controller accepts the step
    need: jnp.ndarray  # the lane needs the event path (an event, a limit, a failure)
    pid_state: object  # the controller's state after the step
    running: jnp.ndarray  # the lane runs a cell
    seg_steps: jnp.ndarray  # steps in the current segment
    t0: jnp.ndarray  # the step's start
    t1: jnp.ndarray  # the step's end
    t_guess: jnp.ndarray  # the event time guess (linear in the event values)
    trig: jnp.ndarray  # an event crossed in this step
    y1: jnp.ndarray  # the candidate state
    k: jnp.ndarray | None = None  # stage increments (event path)
    valid: jnp.ndarray | None = None  # a real lane (event path)


def _soa_step(lanes: Lane, opts: SolverOptions, buffer=None):
    """One solver step of every lane, with event detection (no transition yet),
    computed in struct-of-arrays layout.

    `lanes` is in struct-of-arrays layout (`_Packed.unpack_soa`): every leaf has the
    lane axis last, so the state is `(10, lanes)`, each component a contiguous row, and
    the RK step, the vector field and the event functions (elementwise in the model)
    run on rows; the returned step record is in the same layout. XLA:CPU handles a
    transpose inside a fused loop badly (it indexes element by element): with the
    controller and the plain update vmapped over `(lanes, 10)` views, step, controller,
    events and update measured 702-749 ns per lane in isolation, against 342 ns so
    (512 lanes, one CPU device). The error norm of the step-size
    controller is computed here on the rows, with diffrax's formula (`_scaled_norm`),
    and diffrax's `PIDController.adapt_step_size` then runs per lane on that norm.
    Returns `(step record, buffer)`: the stages' vector-field values stay in the
    stages' buffer (`(stages, 10, lanes)`), from which the event path gathers its few
    lanes' stages (stacking them for all lanes and gathering from the stack cost about
    10 % of a Dopri8 iteration, measured under the profiler)."""
    hs = lanes.hs
    running = (lanes.cell >= 0) & ~hs.done
    args = _args(hs, lanes.params, lanes.setpoints, lanes.thresholds)
    t0 = hs.t
    t_lim = hs.t_phase_start + lanes.thresholds.t_phase_max
    t1 = jnp.minimum(t0 + lanes.dt, t_lim)
    t1 = jnp.where(running, t1, t0 + INITIAL_DT)  # idle lanes: any harmless step
    x = hs.x
    tab = rk.tableau(opts.solver)
    # (`rk.step_in`: the pool carries the stages' buffer; None: a fresh one)
    y1, y_err, f1, _, buffer = jax.lax.optimization_barrier(
        rk.step_in(tab, ctl.vector_field, t0, x, t1 - t0, lanes.f0, args, buffer))
    err = _scaled_norm(x, y1, y_err, opts)
    pid = _prescaled_pid()
    keep, next_t0, next_t1, _, pid_state, _ = jax.vmap(
        lambda a, b, e, ps: pid.adapt_step_size(a, b, _ZERO1, _ZERO1, None, e[None],
                                                tab.error_order, ps))(
        t0, t1, err, lanes.pid_state)
    finite = jnp.all(jnp.isfinite(y1), axis=0)
    keep = keep & finite
    ev_new = _event_values(t1, y1, args)  # (7, lanes)
    ev_prev = lanes.ev_prev
    up = (ev_new > 0) & (ev_prev <= 0)
    down = (ev_new <= 0) & (ev_prev > 0)
    trig = jnp.where(_DIRS[:, None], up, down) & keep[None, :]
    any_trig = jnp.any(trig, axis=0)
    frac = jnp.where(trig, ev_prev / (ev_prev - ev_new), jnp.inf)
    first, idx = _first_min(frac)
    t_guess = t0 + jnp.clip(first, 0.0, 1.0) * (t1 - t0)
    at_limit = keep & ~any_trig & (t1 >= t_lim)
    seg_steps = lanes.seg_steps + 1
    dt_next = next_t1 - next_t0
    failure = jnp.where(~finite & (lanes.dt < 1e-14), Result.SOLVER_FAILED, 0)
    failure = jnp.where(seg_steps > opts.max_solver_steps, Result.SOLVER_MAX_STEPS,
                        failure)
    need = running & (any_trig | at_limit | (failure != 0))
    st = StepRecord(y1=y1, f1=f1, keep=keep, dt_next=dt_next, pid_state=pid_state,
                    ev_new=ev_new, trig=any_trig, idx=idx, t_guess=t_guess,
                    seg_steps=seg_steps, failure=jnp.asarray(failure, jnp.int32),
                    running=running, need=need, t0=t0, t1=t1)
    return st, buffer


_ZERO1 = np.zeros((1,))


def _first_min(v):
    """`(jnp.min(v, axis=0), jnp.argmin(v, axis=0))` for a few rows `v`, as a chain of
    compares and selects (the same values: the first row of the minimum, a NaN counting
    as the minimum). XLA:CPU runs `argmin`'s reduction with an index as a scalar loop,
    a few percent of an iteration of the pool under the profiler; this is a few vector
    operations (docs/benchmarks.md)."""
    best, idx = v[0], jnp.zeros(v.shape[1:], jnp.int32)
    for i in range(1, v.shape[0]):
        better = (v[i] < best) | (jnp.isnan(v[i]) & ~jnp.isnan(best))
        best = jnp.where(better, v[i], best)
        idx = jnp.where(better, i, idx)
    return best, idx


def _scaled_norm(y0, y1, y_err, opts: SolverOptions):
    """The error norm of `PIDController(rtol, atol, norm=_rms_norm)`, for states in
    row layout `(10, lanes)`: diffrax's `_scale` (a candidate with a NaN is replaced by
    `y0`; `y_err / (atol + max(|y0|, |y1|) rtol)`) and `_rms_norm`, per lane, with the
    same operations in the same order."""
    nan = jnp.any(jnp.isnan(y1), axis=0)
    y1 = jnp.where(nan[None, :], y0, y1)
    scaled = y_err / (opts.atol + jnp.maximum(jnp.abs(y0), jnp.abs(y1)) * opts.rtol)
    return _rms_norm(scaled)


def _prescaled_pid():
    """diffrax's `PIDController` (its default coefficients) applied to an
    error norm computed beforehand (`_scaled_norm`): given `y0 = y1 = 0` and the
    1-vector `y_error = [norm]`, its scaling `norm / (1 + 0 * 0)` returns the norm
    exactly. Its step-size logic is diffrax's; its `rtol`/`atol` are only that
    identity."""
    return diffrax.PIDController(rtol=0.0, atol=1.0, norm=lambda v: v[0])


def _plain_update(L: Lane, st) -> Lane:
    """Accept or reject a step that crossed no event (all lanes, elementwise; `L` and
    `st` in struct-of-arrays layout, a lane's mask broadcasts over its rows)."""
    running = st.running
    accept = running & st.keep & ~st.need
    hs = eqx.tree_at(lambda h: (h.x, h.t), L.hs,
                     (jnp.where(accept, st.y1, L.hs.x),
                      jnp.where(accept, st.t1, L.hs.t)))
    dt = jnp.where(jnp.isfinite(st.dt_next) & (st.dt_next > 0), st.dt_next,
                   0.25 * L.dt)  # a NaN step shrinks the next one
    move = running & ~st.need
    return eqx.tree_at(
        lambda l: (l.hs, l.dt, l.f0, l.pid_state, l.ev_prev, l.seg_steps),
        L,
        (hs,
         jnp.where(move, dt, L.dt),
         jnp.where(accept, st.f1, L.f0),
         jax.tree_util.tree_map(lambda a, b: jnp.where(move, a, b), st.pid_state,
                                L.pid_state),
         jnp.where(accept, st.ev_new, L.ev_prev),
         jnp.where(move, st.seg_steps, L.seg_steps).astype(jnp.int32)),
    )


def _event_time(L: Lane, st, idx, t_guess, on, opts: SolverOptions):
    """One lane's event time: the root of event function `idx` on the solver's dense
    interpolant of the step (`optimistix.Newton` from `t_guess`); a lane with `on`
    False solves a trivial problem (converged at once)."""
    hs = L.hs
    args = _args(hs, L.params, L.setpoints, L.thresholds)
    interp = rk.tableau(opts.solver).interpolation(t0=st.t0, t1=st.t1, y0=hs.x,
                                                   y1=st.y1, k=st.k)

    def g(t, _):
        val = _event_values(t, interp.evaluate(t), args)[idx]
        return jnp.where(on, val, t - t_guess)

    sol = optx.root_find(g, optx.Newton(rtol=opts.event_tol, atol=opts.event_tol),
                         t_guess, options=dict(lower=st.t0, upper=st.t1),
                         throw=False, max_steps=64)
    return jnp.clip(sol.value, st.t0, st.t1)


def _event_update(L: Lane, st, soa, n_steps, opts: SolverOptions):
    """For the lanes of the event path (`L` and `st` with a leading lane axis; `soa`:
    the same lanes and steps in struct-of-arrays view, `(L, st)`), whose step crossed
    an event (or hit a limit): locate the event on the dense interpolant
    (`_event_time`, per lane), polish it on a fresh step (`_polish_event`, on the
    struct-of-arrays view, the layout of the pool's own step), apply the transition,
    restart the solver. Returns the lanes and whether their runs finished."""
    L_s, st_s = soa
    args_s = _args(L_s.hs, L_s.params, L_s.setpoints, L_s.thresholds)
    tab = rk.tableau(opts.solver)

    def locate(idx, t_guess, on):
        t_ev = jax.vmap(lambda l, s, i, g, o: _event_time(l, s, i, g, o, opts))(
            L, st, idx, t_guess, on)
        t_ev, x_ev = _polish_event(tab, st_s.t0, L_s.hs.x, L_s.f0, args_s, t_ev, idx,
                                   st_s.t1)
        return t_ev, x_ev.T

    idx = st.idx
    t_ev, x_ev = locate(idx, st.t_guess, st.trig)
    if not L.thresholds.terrain.is_flat:
        # An event found with the foot beyond its ground piece's edge came after the
        # foot passed the edge (the linear estimates ordered them wrongly): locate
        # the edge instead (as `hybrid.advance` does for `simulate`).
        def edge_guess(L1, st1, idx1, x1):
            hs = L1.hs
            beyond = (st1.trig & ~hs.stance & (idx1 != ev.EV_EDGE)
                      & (terrain.edge_distance(L1.thresholds.terrain, hs.ground,
                                               x1[IX["x_f"]]) < -hybrid.EDGE_TOL))
            e0, e1 = L1.ev_prev[ev.EV_EDGE], st1.ev_new[ev.EV_EDGE]
            guess = st1.t0 + jnp.clip(e0 / (e0 - e1), 0.0, 1.0) * (st1.t1 - st1.t0)
            return beyond, jnp.where(beyond, guess, st1.t_guess)

        beyond, guess = jax.vmap(edge_guess)(L, st, idx, x_ev)
        t_e, x_e = locate(jnp.full_like(idx, ev.EV_EDGE), guess, beyond)
        idx = jnp.where(beyond, ev.EV_EDGE, idx).astype(jnp.int32)
        t_ev = jnp.where(beyond, t_e, t_ev)
        x_ev = jnp.where(beyond[:, None], x_e, x_ev)
    return jax.vmap(lambda l, s, i, te, xe: _apply_event(l, s, i, te, xe, n_steps))(
        L, st, idx, t_ev, x_ev)


def _apply_event(L: Lane, st, idx, t_ev, x_ev, n_steps):
    """One lane: the transition at the located event `(t_ev, x_ev)` (or, without a
    crossing, at the step's end), and the solver restarted after it."""
    hs = L.hs
    trig = st.trig
    event = jnp.where(trig, idx, ev.EV_NONE)
    t_tr = jnp.where(trig, t_ev, st.t1)
    x_tr = jnp.where(trig, x_ev, st.y1)
    new_hs, kind = apply_transition(hs, x_tr, t_tr, event, st.failure, L.params,
                                    L.setpoints, L.thresholds, TRIG)
    n_td = L.n_td + (kind == KIND_TOUCHDOWN).astype(jnp.int32)
    new_hs = eqx.tree_at(lambda h: h.done, new_hs, new_hs.done | (n_td == n_steps + 1))
    is_apex = (kind == KIND_APEX) & (L.n_td >= 1)
    args_new = _args(new_hs, L.params, L.setpoints, L.thresholds)
    new = eqx.tree_at(
        lambda l: (l.hs, l.n_td, l.dt, l.f0, l.pid_state, l.ev_prev, l.seg_steps,
                   l.apex_x, l.apex_phi_d),
        L,
        (new_hs, n_td,
         jnp.where(jnp.isfinite(st.dt_next) & (st.dt_next > 0), st.dt_next,
                   L.dt),
         ctl.vector_field(new_hs.t, new_hs.x, args_new),
         st.pid_state,
         _event_values(new_hs.t, new_hs.x, args_new),
         jnp.asarray(0, jnp.int32),
         jnp.where(is_apex, new_hs.x, L.apex_x),
         jnp.where(is_apex, new_hs.phi_d, L.apex_phi_d)),
    )
    return new, new.hs.done


def _polish_event(tab, t0, x0, f0, args, t_ev, idx, t1):
    """The event time and state, polished on a fresh solver step from `(t0, x0)`, for
    lanes in struct-of-arrays layout (states `(10, lanes)`, the rest `(lanes,)`).

    The root on the dense interpolant is only as good as the interpolant, and
    diffrax's `Dopri8` interpolant is far less accurate inside a step than the step's
    solution (measured on an oscillator at rtol 1e-9: 2.9e-8 at 0.3 of a step against
    1.2e-9 at the steps' ends). So the state at the interpolant's root comes from a
    step from `t0` to it (shorter than the accepted step, so at least as accurate),
    and one Newton correction of the time on that state (the event function's rate by
    `jax.jvp` along the vector field, which the step returns at its end, FSAL) moves
    time and state to the root to first order: the correction is of the size of the
    interpolant's error, so the neglected term (half its square times the state's
    second derivative) is far below the step's own error."""
    y, _, f, _ = rk.step(tab, ctl.vector_field, t0, x0, t_ev - t0, f0, args)

    def value(t, x):  # event function `idx` of each lane
        v = _event_values(t, x, args)
        out = v[0]
        for i in range(1, v.shape[0]):
            out = jnp.where(idx == i, v[i], out)
        return out

    g, dg = jax.jvp(value, (t_ev, y), (jnp.ones_like(t_ev), f))
    dt = -g / dg
    dt = jnp.clip(t_ev + jnp.where(jnp.isfinite(dt), dt, 0.0), t0, t1) - t_ev
    return t_ev + dt, y + dt * f


def _result_of(L: Lane) -> CellResult:
    steps = jnp.maximum(L.n_td - 1, 0).astype(jnp.int32)
    return CellResult(steps=steps, result=L.hs.code, apex_x=L.apex_x,
                      apex_phi_d=L.apex_phi_d, t_end=L.hs.t)


class PoolStats(eqx.Module):
    iterations: jnp.ndarray
    busy_lane_iterations: jnp.ndarray  # lane-iterations that advanced a running cell
    accepted_steps: jnp.ndarray
    deferred: jnp.ndarray  # lane-iterations spent waiting for the event path


def run_pool(cells: Cells, n_steps, n_lanes: int, opts: SolverOptions,
             event_slots: int | None = None, event_batch: int | None = None):
    """Run every cell of `cells` (leading axis) with `n_lanes` lanes and lane refill.

    A lane whose step crossed an event (about 1 % of lanes per iteration with Tsit5,
    4 % with Dopri8) waits, with its state frozen, until `event_batch` lanes wait or
    a quarter of the running lanes (`EVENT_SHARE`; defaults: `default_event_slots`);
    then up to
    `event_slots` of them get event handling at once. Waiting never changes a lane's
    arithmetic, only when its event is handled; a waiting lane
    re-evaluates its (identical) step, and those lane-steps count as idle.
    Returns `(CellResult with a leading cell axis, PoolStats)`. Pure JAX: one
    `pool_advance` over all cells as one queue (`n_steps` may be traced)."""
    n = cells.x0.shape[0]
    pool = pool_init(cells, n_lanes, opts, event_slots, event_batch)
    queue = Queue(cells, jnp.arange(n, dtype=jnp.int32), jnp.asarray(n, jnp.int32),
                  jnp.asarray(False))
    pool, fin = pool_advance(pool, queue, n_steps, jnp.iinfo(jnp.int32).max, opts,
                             event_slots, event_batch)
    dest = jnp.where(fin.ids >= 0, fin.ids, n)  # (a negative index would wrap)
    out = jax.tree_util.tree_map(
        lambda r: jnp.zeros((n,) + r.shape[1:], r.dtype).at[dest].set(r, mode="drop"),
        fin.result)
    return out, pool.stats


class Queue(eqx.Module):
    """Cells waiting for a lane: `cells` (a leading axis of a fixed size `Q`), of which
    the first `n` are real, with their ids `ids` (`(Q,)` int32, reported with their
    results); `more`: the host has more cells after these, so that `pool_advance`
    returns as soon as this queue is used up (to be refilled) instead of running its
    lanes dry."""

    cells: Cells
    ids: jnp.ndarray
    n: jnp.ndarray
    more: jnp.ndarray


class Finished(eqx.Module):
    """The runs that finished during one `pool_advance`: `result` (a leading axis of a
    fixed size, lanes + queue size), `ids` of those cells (-1: unused), `n` of them, and
    `taken`, how many cells of the queue were loaded into lanes."""

    ids: jnp.ndarray
    result: CellResult
    n: jnp.ndarray
    taken: jnp.ndarray
    in_flight: jnp.ndarray  # lanes still holding a run


class Pool(eqx.Module):
    """A lane pool between calls of `pool_advance`: its lanes, packed (`_Packed`), and
    its counters since `pool_init`."""

    packed: dict
    stats: PoolStats


def _lane_shapes(cells: Cells, n_lanes: int, opts: SolverOptions):
    return jax.eval_shape(lambda c: jax.vmap(lambda i: _init_lane(c, i, opts))(
        jnp.arange(n_lanes, dtype=jnp.int32)), cells)


def _ground(cells: Cells):
    """Which lane fields go into the packed group `"fg"`: an uneven ground's arrays
    (none on flat ground, whose layout stays as it was). The event path reads them
    and writes them back only for the lanes that took a new cell: they change only
    then, and on a ground of many breakpoints they are most of a lane's data (665
    breakpoints: the write-back of every event call's lanes cost 1.4 MB of selects)."""
    if cells.thresholds.terrain.is_flat:
        return lambda path: False
    return lambda path: path.startswith(".thresholds.terrain.")


def _lane_packing(lanes, cells: Cells) -> _Packed:
    return _Packed(lanes, lambda path: path.split("[")[0] in _MOVING,
                   ground=_ground(cells))


def lane_layout(cells: Cells, n_lanes: int, opts: SolverOptions) -> _Packed:
    """The packed layout of a pool's lanes (`Pool.packed`), for cells shaped like
    `cells`: `lane_layout(...).unpack(pool.packed)` gives the lanes (e.g. `.cell`, the
    cell each lane runs, -1 when idle)."""
    return _lane_packing(_lane_shapes(cells, n_lanes, opts), cells)


def _layouts(cells: Cells, n_lanes: int, opts: SolverOptions):
    lanes = _lane_shapes(cells, n_lanes, opts)
    lane_layout = _lane_packing(lanes, cells)
    st_layout = _Packed(jax.eval_shape(
        lambda L: _soa_step(lane_layout.unpack_soa(lane_layout.pack(L)), opts)[0], lanes),
        lane_axis=-1)
    return lane_layout, st_layout


def pool_init(cells: Cells, n_lanes: int, opts: SolverOptions, event_slots=None,
              event_batch=None) -> Pool:
    """A pool of `n_lanes` idle lanes for cells shaped like `cells`."""
    lane_layout, _ = _layouts(cells, n_lanes, opts)
    lanes = jax.vmap(lambda i: _init_lane(cells, i, opts))(
        jnp.full((n_lanes,), -1, jnp.int32))
    zero = jnp.asarray(0, jnp.int64)
    return Pool(lane_layout.pack(lanes), PoolStats(zero, zero, zero, zero))


def pool_advance(pool: Pool, queue: Queue, n_steps, max_iterations, opts: SolverOptions,
                 event_slots=None, event_batch=None):
    """Advance the pool's runs: idle lanes take cells of `queue` in order, and lanes
    whose run finished take the next; stops when every lane is idle and the queue is
    used up, when the queue is used up and `queue.more`, or after `max_iterations`
    solver iterations (a traced count: the program does not depend on it). Runs in
    flight stay in the returned pool, unchanged, for the next call. Returns
    `(pool, Finished)`. `n_steps` (steps per run) may be traced. A run's arithmetic
    does not depend on its lane, on when its events are handled, or on where the calls
    stop: the same cell gives the same bits (`tests/test_sweep.py`). The model's
    sin/cos/atan2 are `TRIG`'s."""
    return _pool_advance(pool, queue, n_steps, max_iterations, opts, event_slots,
                         event_batch)


MIN_EVENT_SLOTS = 16  # (see `default_event_slots`)


def default_event_slots(n_lanes: int, opts: SolverOptions, event_slots=None,
                        event_batch=None) -> tuple[int, int]:
    """`(event_slots, event_batch)` for `n_lanes` lanes, defaults filled in.

    A high-order solver takes longer steps, so more lanes cross an event per
    iteration: with `Dopri8` (14 stages) the slots default to half the lanes up to
    128, a quarter from 512 lanes up, and the batch to three quarters of the slots
    (half under 64 slots: the drained pools); with `Tsit5`-sized tableaus (7 stages)
    to `n_lanes // 32` and three quarters. Measured on the
    benchmark's basin map (2048 cells, 512 lanes, one CPU device): Dopri8 258-269 us
    per lane-hop with 128 or 256 slots, 292 with 64, 439 with 16; Tsit5 587 with 16
    slots, 700 with 64. With 256 lanes (`sweeps/event_slots_ab.py`: 4096 cells, 2000
    iterations, one device, alternating): 128 slots took 0.85-0.94 of the time per
    accepted step of 64 slots (the quarter; four runs), 256 slots 1.24, 32 slots
    1.03. Since the event path gathers its lanes inside its `cond` (each call's cost
    then hardly depends on how many lanes wait), a fuller batch pays: 128 slots with
    a batch of 96 took 0.940-0.947 of the time per accepted step of a batch of 64 at
    256 lanes (two runs), 0.915 at 512 lanes; 112 1.012, 128 1.053; with 32 lanes
    and 16 slots a batch of 12 took 1.049 of 8's (within the runs' spread), so the
    drained pools keep half.

    The slots are at least `MIN_EVENT_SLOTS` (16), so that a run's bits do not depend
    on the lane count (from 16 lanes up): on an AVX-512 CPU, 8 or 12 slots took other
    last bits than 16 to 128 (the event path's code differs when it handles fewer than
    16 lanes at once), and so did a pool of 8 lanes (measured on a 35-cell sweep of 30
    steps; with 16 slots 16, 32, 64 and 512 lanes gave the same bits)."""
    high = rk.tableau(opts.solver).stages > 7
    if event_slots is None:
        event_slots = max(MIN_EVENT_SLOTS, (max(min(128, n_lanes // 2), n_lanes // 4)
                                            if high else n_lanes // 32))
    e = max(1, min(n_lanes, int(event_slots)))
    if event_batch is None:
        event_batch = e // 2 if high and e < 64 else (3 * e) // 4
    return e, max(1, min(e, int(event_batch)))


# Lane fields that every iteration's plain step may change (`_plain_update`); the
# others change only in the event path.
_MOVING = (".hs.x", ".hs.t", ".dt", ".f0", ".pid_state", ".ev_prev", ".seg_steps")


class _Packed:
    """The layout of a pytree whose leaves share a leading lane axis, packed into a few
    matrices in struct-of-arrays layout: every float64 component a row of a
    `(rows, lanes)` float64 matrix, every int32 or bool component a row of an int32
    matrix, each split into the leaves `moving(path)` selects, those `ground(path)`
    selects (an uneven ground's arrays, `_ground`) and the rest. The pool
    carries its lanes packed: gathering the lanes of the event path and scattering
    them back are then a few operations, not one per leaf (about 40); the solver step
    reads its state rows without a transpose; and the plain step rewrites only the
    matrices of the fields it moves. Packing and unpacking are exact (bools as 0/1);
    `unpack` of numpy matrices runs on the host with numpy, no JAX operation (the
    runner's shrink: unpacking the device's pool eagerly cost about half a second of
    small compiles).
    `unpack_soa`/`pack_soa` are the same in struct-of-arrays view (each leaf with its
    lane axis last, as the solver step works on it; no transposes); `lane_axis=-1`
    builds the layout from a tree in that view. Keeping every field in one fused
    matrix per group matters: with the moving fields split into a matrix each, the pool
    measured 0.95x the speed of the previous engine, against 1.18x unsplit (two runs
    of the same A/B script)."""

    def __init__(self, tree, moving=lambda path: True, lane_axis=0,
                 ground=lambda path: False):
        leaves, self.treedef = jax.tree_util.tree_flatten_with_path(tree)
        self.meta, self.rows = [], {}  # (group, first row, rows, shape, dtype) per leaf
        for path, leaf in leaves:
            shape = leaf.shape[1:] if lane_axis == 0 else leaf.shape[:-1]
            kind = "f" if leaf.dtype == jnp.float64 else "i"
            if kind == "i" and leaf.dtype not in (jnp.int32, jnp.bool_):
                raise TypeError(f"cannot pack a leaf of dtype {leaf.dtype}")
            key = jax.tree_util.keystr(path)
            group = kind + ("m" if moving(key) else "g" if ground(key) else "s")
            w = int(np.prod(shape, dtype=int))
            self.meta.append((group, self.rows.get(group, 0), w, shape, leaf.dtype))
            self.rows[group] = self.rows.get(group, 0) + w

    def pack(self, tree, groups=None, soa=False) -> dict:
        """`{group: matrix}`, for `groups` (default all); `soa`: `tree` is in
        struct-of-arrays view (lane axis last, as `unpack_soa` returns it)."""
        leaves = jax.tree_util.tree_leaves(tree)
        groups = tuple(self.rows) if groups is None else groups
        parts = {g: [] for g in groups}
        for leaf, (g, _, w, _, _) in zip(leaves, self.meta, strict=True):
            if g in parts:
                m = (leaf.reshape(w, leaf.shape[-1]) if soa
                     else leaf.reshape(leaf.shape[0], w).T)
                parts[g].append(m if g[0] == "f" else m.astype(jnp.int32))
        return {g: jnp.concatenate(ms, axis=0) for g, ms in parts.items()}

    def pack_soa(self, tree, groups=None) -> dict:
        return self.pack(tree, groups, soa=True)

    def unpack_soa(self, packed: dict):
        """The tree in struct-of-arrays view: each leaf `shape + (lanes,)`."""
        return self.unpack(packed, soa=True)

    def moving_groups(self) -> tuple:
        return tuple(g for g in self.rows if g[1] == "m")

    def unpack(self, packed: dict, soa=False):
        n = next(iter(packed.values())).shape[1]
        leaves = []
        for g, a, w, shape, dtype in self.meta:
            rows = packed[g][a:a + w]
            v = rows.reshape(shape + (n,)) if soa else rows.T.reshape((n,) + shape)
            if g[0] == "i":
                v = (v != 0) if dtype == jnp.bool_ else v.astype(dtype)
            leaves.append(v)
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def _take_packed(packed, idx):
    return {g: m[:, idx] for g, m in packed.items()}


def _put_packed(packed, idx, sub):
    """Lane `idx[j]` takes column `j` of `sub` (an index out of range: none; the
    indices in range must be distinct, as `jnp.nonzero` gives them).

    A select of a gather, not a scatter: the pool's loop carries these matrices, and a
    scatter into them made XLA:CPU split the loop body into more kernels (about 10 %
    slower per lane-step, measured)."""
    n = next(iter(packed.values())).shape[1]
    e = idx.shape[0]
    slot = jnp.full((n,), e, jnp.int32).at[idx].set(jnp.arange(e, dtype=jnp.int32),
                                                    mode="drop")
    hit = slot < e
    slot = jnp.minimum(slot, e - 1)
    return {g: jnp.where(hit[None, :], sub[g][:, slot], m) for g, m in packed.items()}


# The event path runs once this share of the running lanes waits (a quarter), or the
# batch (`default_event_slots`), whichever is fewer. With 1 (every running lane, the
# rule before 2026-12-25) the lanes wait longer as a pool empties: on the benchmark's
# full preset 4.2-4.7 % of the lane-iterations waited, 2.6-2.7 % with a quarter, at
# 1.034 of the run time alone and 0.995 with the two-step drain (`runner.DRAIN_DIVISORS`;
# `sweeps/sweep_end_ab.py`, docs/benchmarks.md "The end of a sweep"). It changes when
# a lane's event is handled, never its arithmetic (the same bits).
EVENT_SHARE = 4


def _pool_advance(pool, queue, n_steps, max_iterations, opts, event_slots, event_batch):
    cells = queue.cells
    qn, ids = queue.n, queue.ids
    n_steps = jnp.asarray(n_steps, jnp.int32)
    n_lanes = next(iter(pool.packed.values())).shape[1]
    Q = cells.x0.shape[0]
    F = n_lanes + Q  # at most the runs in flight and the whole queue finish
    E, B = default_event_slots(n_lanes, opts, event_slots, event_batch)
    lane_layout, st_layout = _layouts(cells, n_lanes, opts)
    rest_groups = tuple(g for g in lane_layout.rows if g != "fg")
    has_ground = "fg" in lane_layout.rows
    # One ground for every cell (`shared_ground`): the lanes read it, not their
    # copies (group "fg", then neither read nor written back in the loop).
    one_ground = has_ground and shared_ground(cells)

    def own_ground(tree, soa=False):
        """`tree` (lanes) with the shared ground, broadcast over its lanes."""
        n = tree.cell.shape[-1 if soa else 0]
        return eqx.tree_at(lambda l: l.thresholds.terrain, tree, jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a[:, None] if soa else a[None],
                                       a.shape + (n,) if soa else (n,) + a.shape),
            cells.thresholds.terrain))

    def load(i):
        """Lane for queue entry `i` (idle if out of the queue), with its cell id."""
        L = _init_lane(cells, i, opts, qn)
        return eqx.tree_at(lambda l: l.cell, L, jnp.where(L.cell >= 0, ids[L.cell], -1))

    # idle lanes take the first cells of the queue
    lanes = lane_layout.unpack(pool.packed)
    idle = lanes.cell < 0
    rank = jnp.cumsum(idle.astype(jnp.int32)) - 1
    fresh = jax.vmap(load)(jnp.where(idle, rank, -1))
    lanes = jax.tree_util.tree_map(
        lambda a, b: jnp.where(idle.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
        fresh, lanes)
    head0 = jnp.minimum(jnp.sum(idle).astype(jnp.int32), qn)
    res0 = jax.eval_shape(_result_of, jax.tree_util.tree_map(lambda a: a[0], lanes))
    out0 = jax.tree_util.tree_map(lambda r: jnp.zeros((F,) + r.shape, r.dtype), res0)
    fin_ids0 = jnp.full((F,), -1, jnp.int32)
    zero = jnp.asarray(0, jnp.int32)

    def cond(c):
        packed, _, _, n_fin, head, _, it, _ = c
        active = jnp.any(lane_layout.unpack(packed).cell >= 0) | (head < qn)
        return active & (it < max_iterations) & ~(queue.more & (head >= qn))

    # The event path gathers its lanes itself, from the pool's packed matrices, the
    # step record and the stages' buffer passed in whole: gathered outside the `cond`,
    # the gathers, the step record's packing and their transposes ran in every
    # iteration, also in the five in six that handle no event (the pool program took
    # 0.88 of the time per iteration with them inside, the same bits;
    # `sweeps/engine_ab.py`, 12 pairs). Unpacked outside, the lanes' ~55 leaves would
    # cost a small kernel each, every iteration.
    def events(packed, st, ks, sel, valid, head, n_fin):
        sel_c = jnp.minimum(sel, n_lanes - 1)
        if one_ground:  # (the lanes' copies of the ground are not read)
            sub_packed = _take_packed({g: packed[g] for g in rest_groups}, sel_c)
            sub_packed["fg"] = jnp.zeros((packed["fg"].shape[0], E))
        else:
            sub_packed = _take_packed(packed, sel_c)
        st_packed = _take_packed(st_layout.pack_soa(st), sel_c)
        fs = tuple(ks[i][:, sel_c] for i in range(ks.shape[0]))
        sub = lane_layout.unpack(sub_packed)
        sub_st = st_layout.unpack(st_packed)
        soa = lane_layout.unpack_soa(sub_packed)
        if one_ground:
            sub, soa = own_ground(sub), own_ground(soa, soa=True)
        # the stage increments of the selected lanes only, `(lanes, stages, 10)`
        k = rk.increments(fs, sub_st.t1 - sub_st.t0)
        sub_st = dataclasses.replace(sub_st, k=jnp.moveaxis(k, -1, 0), valid=valid)
        soa = (soa, st_layout.unpack_soa(st_packed))
        sub_new, fin = _event_update(sub, sub_st, soa, n_steps, opts)
        # a lane that was already done only needs to be reported and refilled
        was_done = sub.hs.done
        sub_new = jax.tree_util.tree_map(
            lambda a, b: jnp.where(was_done.reshape((-1,) + (1,) * (a.ndim - 1)), b, a),
            sub_new, sub)
        fin = (fin | was_done) & valid & (sub.cell >= 0)
        res = jax.vmap(_result_of)(sub_new)
        rank = jnp.cumsum(fin.astype(jnp.int32)) - 1
        fresh = jax.vmap(load)(jnp.where(fin, head + rank, -1))
        sub_new = jax.tree_util.tree_map(
            lambda a, b: jnp.where(fin.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
            fresh, sub_new)
        dest = jnp.where(fin, n_fin + rank, F)
        # (not the ground: `put_ground` takes the new cells' own from the queue)
        return (lane_layout.pack(sub_new, rest_groups), fin, dest,
                jnp.where(fin, sub.cell, -1), res) + (
                    (jnp.where(fin, head + rank, -1),) if has_ground else ())

    def no_events(packed, st, ks, sel, valid, head, n_fin):
        # (`sub_new` is written back only where the event path ran)
        sub = {g: jnp.zeros((packed[g].shape[0], E), packed[g].dtype)
               for g in rest_groups}
        res = jax.tree_util.tree_map(lambda o: jnp.zeros((E,) + o.shape[1:], o.dtype),
                                     out0)
        return (sub, jnp.zeros((E,), bool), jnp.full((E,), F, jnp.int32),
                jnp.full((E,), -1, jnp.int32), res) + (
                    (jnp.full((E,), -1, jnp.int32),) if has_ground else ())

    def put_ground(ground, sel, fin, qi):
        """The pool's ground matrix with the lanes that took a new cell (`fin`; queue
        entry `qi`) given its ground, as `load` gives it."""
        j = jnp.clip(qi, 0, Q - 1)
        terrain = jax.tree_util.tree_map(lambda a: a[j], cells.thresholds.terrain)
        # (the pool's own packing of the ground's leaves, in their order)
        new = _Packed(terrain, moving=lambda _: False, ground=lambda _: True).pack(terrain)
        return _put_packed({"fg": ground}, jnp.where(fin, sel, n_lanes), new)["fg"]

    def body(c):
        packed, out, fin_ids, n_fin, head, stats, it, buffer = c
        lanes = lane_layout.unpack_soa(packed)
        if one_ground:
            lanes = own_ground(lanes, soa=True)
        # (the stages' buffer is carried: filling a fresh one with zeros in every
        # iteration cost a few percent of it)
        st, buffer = _soa_step(lanes, opts, buffer)
        # lanes loaded done (invalid start, padding) also need the finish path
        need = st.need | ((lanes.cell >= 0) & lanes.hs.done)
        lanes = _plain_update(lanes, st)
        n_need = jnp.sum(need)
        n_active = jnp.sum(lanes.cell >= 0)
        # the event path runs once `B` lanes wait, or a quarter of the running ones
        # (`EVENT_SHARE`: all of them once fewer than 4 run)
        go = (n_need > 0) & (n_need >= jnp.minimum(
            B, (n_active + EVENT_SHARE - 1) // EVENT_SHARE))
        # the lanes of the event path (out of range: an empty slot)
        (sel,) = jnp.nonzero(need, size=E, fill_value=n_lanes)
        valid = sel < n_lanes
        # the other fields are unchanged: their matrices are carried as they are
        packed = {**packed, **lane_layout.pack_soa(lanes, lane_layout.moving_groups())}
        sub_new, fin, dest, fid, res, *qi = jax.lax.cond(
            go, events, no_events, packed, st, buffer, sel, valid, head, n_fin)
        out = jax.tree_util.tree_map(lambda o, r: o.at[dest].set(r, mode="drop"), out,
                                     res)
        fin_ids = fin_ids.at[dest].set(fid, mode="drop")
        n_done = jnp.sum(fin).astype(jnp.int32)
        n_fin = n_fin + n_done
        head = jnp.minimum(head + n_done, qn)
        # (only where the event path ran: the write-back reads and writes every
        # matrix of the pool, and most iterations handle no event)
        rest = {g: packed[g] for g in rest_groups}
        packed_rest = jax.lax.cond(
            go, lambda pk, sn: _put_packed(pk, jnp.where(valid, sel, n_lanes), sn),
            lambda pk, sn: pk, rest, sub_new)
        if one_ground:
            packed = {**packed_rest, "fg": packed["fg"]}
        elif has_ground:  # a lane's ground changes only when it takes a new cell
            packed = {**packed_rest, "fg": jax.lax.cond(
                go & jnp.any(fin), put_ground, lambda g, *_: g, packed["fg"], sel,
                fin, *qi)}
        else:
            packed = packed_rest
        handled = jnp.where(go, jnp.sum(valid), 0).astype(jnp.int64)
        stats = PoolStats(
            stats.iterations + 1,
            stats.busy_lane_iterations + jnp.sum(st.running & ~st.need) + handled,
            stats.accepted_steps + jnp.sum(st.running & st.keep & ~st.need)
            + handled,
            stats.deferred + jnp.where(go, jnp.maximum(n_need - E, 0), n_need))
        return packed, out, fin_ids, n_fin, head, stats, it + 1, buffer

    buffer0 = jnp.zeros((rk.tableau(opts.solver).stages, 10, n_lanes), jnp.float64)
    packed, out, fin_ids, n_fin, head, stats, *_ = jax.lax.while_loop(
        cond, body, (lane_layout.pack(lanes), out0, fin_ids0, zero, head0, pool.stats,
                     zero, buffer0))
    in_flight = jnp.sum(lane_layout.unpack(packed).cell >= 0).astype(jnp.int32)
    return Pool(packed, stats), Finished(fin_ids, out, n_fin, head, in_flight)
