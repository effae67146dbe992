"""`simulate`: up to N steps of the hybrid gait cycle from a flight state.

A step runs from one touchdown to the next (docs/model.md): step `i` is touchdown `i`,
lift-off `i`, apex `i` (if the flight has one) and touchdown `i + 1`.
"""

from __future__ import annotations

import dataclasses
import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import controller as ctl
from .hybrid import (
    KIND_APEX,
    KIND_LIFTOFF,
    KIND_TOUCHDOWN,
    advance,
    flight_start,
    start_check,
)
from .params import Params, Setpoints, Thresholds, validate, validate_state
from .results import Result
from .solver import SolverOptions


class Events(eqx.Module):
    """A sequence of transitions of one kind: time, post-reset state, `phi_d`."""

    t: jnp.ndarray  # (n,) s; NaN where the event did not happen
    state: jnp.ndarray  # (n, 10)
    phi_d: jnp.ndarray  # (n,) rad, the desired angle of attack after the event
    valid: jnp.ndarray  # (n,) bool

    @classmethod
    def empty(cls, n):
        # (float64 given: filled from the Python NaN alone, the records were
        # weakly typed, and a jitted function of a recorded state compiled once for
        # it and again for a NumPy array or a strongly typed one of the same shape)
        return cls(
            t=jnp.full((n,), jnp.nan, jnp.float64),
            state=jnp.full((n, 10), jnp.nan, jnp.float64),
            phi_d=jnp.full((n,), jnp.nan, jnp.float64),
            valid=jnp.zeros((n,), bool),
        )

    def put(self, i, do, t, x, phi_d):
        i = jnp.clip(i, 0, self.t.shape[0] - 1)
        return Events(
            t=self.t.at[i].set(jnp.where(do, t, self.t[i])),
            state=self.state.at[i].set(jnp.where(do, x, self.state[i])),
            phi_d=self.phi_d.at[i].set(jnp.where(do, phi_d, self.phi_d[i])),
            valid=self.valid.at[i].set(do | self.valid[i]),
        )


class Simulation(eqx.Module):
    """What `simulate` returns.

    - `touchdown`: `N + 1` touchdowns (touchdown `i` starts step `i`);
    - `liftoff`, `apex`: `N` each, of step `i` (`apex.valid[i]` is False for a flight
      without apex);
    - `step_result[i]`: `Result.COMPLETED`, the code of the fall that ended the run
      during step `i` (for `i = 0` also before the first touchdown), else `NOT_RUN`;
    - `steps_completed`, `result` (COMPLETED if all N steps ran), and the start and
      end of the run (`t_end`, `x_end`: the last event, or where the run fell).
    """

    touchdown: Events
    liftoff: Events
    apex: Events
    step_result: jnp.ndarray
    steps_completed: jnp.ndarray
    result: jnp.ndarray
    x0: jnp.ndarray
    phi_d0: jnp.ndarray
    t_end: jnp.ndarray
    x_end: jnp.ndarray
    stance_end: jnp.ndarray  # bool, the run ended in stance
    num_segments: jnp.ndarray


def event_list(sim: Simulation):
    """The valid events of a simulation in time order, as host-side
    `(kind, t, state, phi_d)` tuples with kind "touchdown", "liftoff" or "apex"."""
    out = []
    for kind, ev in (("touchdown", sim.touchdown), ("liftoff", sim.liftoff),
                     ("apex", sim.apex)):
        for t, x, v, pd in zip(np.asarray(ev.t), np.asarray(ev.state),
                               np.asarray(ev.valid), np.asarray(ev.phi_d), strict=True):
            if v:
                out.append((kind, float(t), x, float(pd)))
    return sorted(out, key=lambda e: e[1])


def default_phi_d(x0, params: Params, setpoints: Setpoints):
    """The first flight's `phi_d`: the touchdown law applied at the initial state."""
    return ctl.angle_of_attack(jnp.asarray(x0)[5], params, setpoints)


def _simulate(x0, phi_d0, params, setpoints, thresholds, opts, n_steps, advance_k=None,
              limit=None):
    """The run; `advance_k(hs, touchdowns so far, thresholds, opts)` replaces
    `advance` with the models' values (`schedule`: values that change per step).
    `n_steps`: the records' size (a Python int); `limit`: the steps run (an integer
    array, at most `n_steps`; default `n_steps`), so that runs of other lengths share
    a program (`simulate`); the records past `limit` stay empty."""
    limit = n_steps if limit is None else limit
    if advance_k is None:
        def advance_k(hs, n_td, th, op):
            return advance(hs, params, setpoints, th, op)
    hs = start_check(flight_start(x0, 0.0, phi_d0, thresholds), params, thresholds)
    carry0 = (
        hs,
        jnp.asarray(0, jnp.int32),  # touchdowns so far
        Events.empty(n_steps + 1),
        Events.empty(n_steps),
        Events.empty(n_steps),
        jnp.asarray(0, jnp.int32),  # segments
    )
    max_segments = 3 * limit + 4

    def cond(carry):
        hs, n_td, *_, nseg = carry
        return (~hs.done) & (n_td <= limit) & (nseg < max_segments)

    def body(carry):
        hs, n_td, td, lo, ap, nseg = carry
        new, kind = advance_k(hs, n_td, thresholds, opts)
        is_td = kind == KIND_TOUCHDOWN
        td = td.put(n_td, is_td, new.t, new.x, new.phi_d)
        step = n_td - 1
        lo = lo.put(step, (kind == KIND_LIFTOFF) & (step >= 0), new.t, new.x, new.phi_d)
        ap = ap.put(step, (kind == KIND_APEX) & (step >= 0), new.t, new.x, new.phi_d)
        n_td = n_td + is_td.astype(jnp.int32)
        # The run is complete once touchdown N (ending step N - 1) happened.
        new = eqx.tree_at(lambda h: h.done, new, new.done | (n_td == limit + 1))
        return new, n_td, td, lo, ap, nseg + 1

    hs, n_td, td, lo, ap, nseg = jax.lax.while_loop(cond, body, carry0)
    steps_completed = jnp.maximum(n_td - 1, 0)
    fell = hs.code != Result.COMPLETED
    # A run that ran out of segments without reason counts as a solver step-budget hit.
    stuck = (~hs.done) & (n_td <= limit)
    result = jnp.where(stuck, Result.SOLVER_MAX_STEPS, hs.code).astype(jnp.int32)
    fell = fell | stuck
    idx = jnp.arange(n_steps)
    step_result = jnp.where(
        idx < steps_completed,
        Result.COMPLETED,
        jnp.where(fell & (idx == jnp.minimum(steps_completed, limit - 1)), result,
                  Result.NOT_RUN),
    ).astype(jnp.int32)
    return Simulation(
        touchdown=td,
        liftoff=lo,
        apex=ap,
        step_result=step_result,
        steps_completed=steps_completed,
        result=result,
        x0=jnp.asarray(x0, jnp.float64),
        phi_d0=jnp.asarray(phi_d0, jnp.float64),
        t_end=hs.t,
        x_end=hs.x,
        stance_end=hs.stance,
        num_segments=nseg,
    )


@functools.partial(jax.jit, static_argnames=("opts", "capacity"))
def _simulate_jit(x0, phi_d0, params, setpoints, thresholds, n_steps, opts, capacity):
    return _simulate(x0, phi_d0, params, setpoints, thresholds, opts, capacity,
                     limit=n_steps)


def _capacity(n_steps: int) -> int:
    """The records' size for a run of `n_steps`: 128, else the next power of two, so
    that runs of up to 128 steps share one program (the loop stops at `n_steps`; the
    unused records cost nothing measurable)."""
    return max(128, 1 << (int(n_steps) - 1).bit_length())


def _first_steps(sim: Simulation, n: int) -> Simulation:
    """`sim` with its records cut to a run of `n` steps."""
    cut = lambda ev, k: jax.tree_util.tree_map(lambda a: a[:k], ev)  # noqa: E731
    return dataclasses.replace(sim, touchdown=cut(sim.touchdown, n + 1),
                               liftoff=cut(sim.liftoff, n), apex=cut(sim.apex, n),
                               step_result=sim.step_result[:n])


def simulate(
    x0,
    params: Params | None = None,
    setpoints: Setpoints | None = None,
    *,
    n_steps: int = 100,
    phi_d0=None,
    thresholds: Thresholds | None = None,
    opts: SolverOptions | None = None,
) -> Simulation:
    """Simulate up to `n_steps` steps of the ULT-model from the flight state `x0`.

    `x0` is the 10-vector in `STATE_NAMES` order (`[x_c, y_c, x_f, y_f, theta, xd_c, yd_c,
    xd_f, yd_f, thetad]`), in flight. `phi_d0` is the first swing's desired angle of
    attack (default: the touchdown law at `x0`, docs/model.md, controller). Falls and solver
    failures are returned as result codes, never raised. Traceable: under `jit` or
    `vmap` pass arrays; the checks of bad input run only on concrete values.
    """
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    validate(params, setpoints, thresholds)
    validate_state(x0, "x0")
    x0 = jnp.asarray(x0, jnp.float64)
    if phi_d0 is None:
        phi_d0 = default_phi_d(x0, params, setpoints)
    else:
        validate_state(jnp.reshape(jnp.asarray(phi_d0, jnp.float64), (1,)), "phi_d0", 1)
    sim = _simulate_jit(x0, jnp.asarray(phi_d0, jnp.float64), params, setpoints,
                        thresholds, jnp.asarray(n_steps, jnp.int32), opts,
                        _capacity(n_steps))
    return _first_steps(sim, int(n_steps))


# --------------------------------------------------------------------------- dense


class Trajectory(eqx.Module):
    """Dense samples for plotting: `t` (n,), `state` (n, 10), `stance` (n,) bool,
    `phi_d` (n,) and the controls `tau`, `xi` (n,)."""

    t: np.ndarray
    state: np.ndarray
    stance: np.ndarray
    phi_d: np.ndarray
    tau: np.ndarray
    xi: np.ndarray


def phases(sim: Simulation):
    """The phases of a simulation as `(t_start, t_end, x_start, phi_d, stance)` tuples
    (host-side numpy), in order, the last one ending where the run ended."""
    td_t = np.asarray(sim.touchdown.t)
    td_x = np.asarray(sim.touchdown.state)
    td_v = np.asarray(sim.touchdown.valid)
    td_p = np.asarray(sim.touchdown.phi_d)
    lo_t = np.asarray(sim.liftoff.t)
    lo_x = np.asarray(sim.liftoff.state)
    lo_v = np.asarray(sim.liftoff.valid)
    out = []
    # Initial flight.
    t_cur, x_cur, p_cur, stance = 0.0, np.asarray(sim.x0), float(sim.phi_d0), False
    i = 0
    while True:
        if not stance:
            if i < len(td_v) and td_v[i]:
                out.append((t_cur, float(td_t[i]), x_cur, p_cur, False))
                t_cur, x_cur, p_cur, stance = float(td_t[i]), td_x[i], float(td_p[i]), True
                continue
            break
        else:
            if i < len(lo_v) and lo_v[i]:
                out.append((t_cur, float(lo_t[i]), x_cur, p_cur, True))
                t_cur, x_cur, stance = float(lo_t[i]), lo_x[i], False
                i += 1
                continue
            break
    t_end = float(sim.t_end)
    if t_end > t_cur:
        out.append((t_cur, t_end, x_cur, p_cur, stance))
    return out


#: `dense_trajectory` re-integrates the phases in batches of this many (one program for
#: runs of any length) and samples each at a power of two of points, at least this many
DENSE_PHASE_BATCH = 8
DENSE_MIN_POINTS = 256


@functools.partial(jax.jit, static_argnames=("opts", "n"))
def _dense_phases(t0s, t1s, x0s, phis, stances, params, setpoints, opts, n):
    def one(t0, t1, x0, phi, stance):
        ts = t0 + (t1 - t0) * jnp.linspace(0.0, 1.0, n)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(ctl.vector_field), opts.solver, t0=t0, t1=t1, dt0=None,
            y0=x0, args=ctl.SegmentArgs(params, setpoints, phi, stance, jnp.asarray(False)),
            saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=diffrax.PIDController(rtol=opts.rtol, atol=opts.atol),
            max_steps=opts.max_solver_steps, throw=False)
        taus, xis = jax.vmap(lambda x: ctl.controls(x, params, setpoints, phi, stance))(
            sol.ys)
        return ts, sol.ys, taus, xis

    return jax.vmap(one)(t0s, t1s, x0s, phis, stances)


def dense_trajectory(sim: Simulation, params: Params | None = None,
                     setpoints: Setpoints | None = None, *, dt: float = 1e-3,
                     opts: SolverOptions | None = None, per_step=None) -> Trajectory:
    """Re-integrate every phase of `sim` between its recorded events and sample it
    about every `dt` seconds (each phase's end points included).

    `per_step`: for a run whose parameters change at touchdowns (a gain schedule,
    `schedule.simulate_scheduled`), the list of `(Params, Setpoints)` per entry: entry
    `k` applies from touchdown `k` to touchdown `k + 1`, entry 0 also to the first
    flight (`params`, `setpoints` are then not used)."""
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    opts = SolverOptions() if opts is None else opts
    if not (dt > 0):
        raise ValueError(f"dt must be > 0, got {dt}")
    ph = phases(sim)
    if not ph:
        x = np.asarray(sim.x0)[None]
        return Trajectory(np.zeros(1), x, np.zeros(1, bool), np.full(1, float(sim.phi_d0)),
                          np.zeros(1), np.zeros(1))
    longest = max(p[1] - p[0] for p in ph)
    n = int(np.ceil(longest / dt)) + 1
    # few distinct shapes, few compiles: a power of two, at least DENSE_MIN_POINTS
    n = int(2 ** np.ceil(np.log2(max(n, DENSE_MIN_POINTS))))
    if per_step is None:
        groups = [(list(range(len(ph))), params, setpoints)]
    else:
        entry, k = [], 0  # the schedule entry of each phase: touchdowns before it
        for p in ph:
            if p[4]:
                k += 1
            entry.append(max(k - 1, 0))
        if max(entry) >= len(per_step):
            raise ValueError(f"per_step has {len(per_step)} entries, the run needs "
                             f"{max(entry) + 1}")
        groups = [([j for j, e in enumerate(entry) if e == g], *per_step[g])
                  for g in sorted(set(entry))]
    parts = [None] * len(ph)
    b = DENSE_PHASE_BATCH
    for idx, pp, ss in groups:
        # the phases in batches of `b`, the last padded with copies of its last phase
        # (their results dropped): runs of any length share one program per `n`
        for c in range(0, len(idx), b):
            part = idx[c:c + b]
            pad = part + [part[-1]] * (b - len(part))
            out = _dense_phases(jnp.asarray([ph[j][0] for j in pad]),
                                jnp.asarray([ph[j][1] for j in pad]),
                                jnp.asarray(np.stack([ph[j][2] for j in pad])),
                                jnp.asarray([ph[j][3] for j in pad]),
                                jnp.asarray([ph[j][4] for j in pad]), pp, ss, opts, n)
            for r, j in enumerate(part):
                parts[j] = [np.asarray(a[r]) for a in out]
    ts, ys, taus, xis = (np.stack([parts[j][q] for j in range(len(ph))])
                         for q in range(4))
    keep = []
    for j, p in enumerate(ph):
        m = max(2, int(np.ceil((p[1] - p[0]) / dt)) + 1)
        sel = np.unique(np.round(np.linspace(0, n - 1, m)).astype(int))
        keep.append((j, sel))
    cat = lambda a: np.concatenate([np.asarray(a[j])[sel] for j, sel in keep])  # noqa: E731
    stance = np.concatenate([np.full(len(sel), ph[j][4]) for j, sel in keep])
    phi = np.concatenate([np.full(len(sel), ph[j][3]) for j, sel in keep])
    return Trajectory(t=cat(ts), state=cat(ys), stance=stance, phi_d=phi, tau=cat(taus),
                      xi=cat(xis))
