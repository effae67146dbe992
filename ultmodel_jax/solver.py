"""Event-handled diffrax solve of one segment of the gait cycle.

A *segment* runs from one transition to the next (touchdown, lift-off, apex or a fall);
flight is one or two segments (before and after its apex), stance one.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import optimistix as optx

from . import controller as ctl
from . import events as ev
from .params import Params, Setpoints, Thresholds
from .results import Result


class SolverOptions(eqx.Module):
    """Solver choices (Python values: changing one recompiles).

    Defaults are the paper's tolerances, relative 1e-9 and absolute 1e-10, with Tsit5
    (5th order, 4th-order dense output; at these tolerances `simulate` tracks the SciPy
    DOP853 reference to ~3e-8 over five steps, Dopri5 to ~1e-7, Dopri8 to ~3e-6); event
    times are located by Newton on the dense interpolant to `event_tol` (<= 1e-10 s).
    Dopri8 is poor here only because diffrax's Dopri8 interpolant is a degree-6
    polynomial, far less accurate inside a step than the step itself; the sweep engine
    polishes each event on a fresh step and defaults to Dopri8 (`sweep.DEFAULT_OPTS`).
    `adjoint` is `diffrax.ForwardMode()` so that `jax.jvp`/`jax.jacfwd` work through
    whole simulations and return maps (reverse mode is not used by this package).
    """

    rtol: float = eqx.field(static=True, default=1e-9)
    atol: float = eqx.field(static=True, default=1e-10)
    event_tol: float = eqx.field(static=True, default=1e-12)
    max_solver_steps: int = eqx.field(static=True, default=4096)
    solver: diffrax.AbstractSolver = eqx.field(static=True, default=diffrax.Tsit5())
    adjoint: diffrax.AbstractAdjoint = eqx.field(
        static=True, default=diffrax.ForwardMode()
    )

    def __check_init__(self):
        for name in ("rtol", "atol", "event_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"solver option {name!r} must be a float > 0, got {v!r}")
        if not (isinstance(self.max_solver_steps, int) and self.max_solver_steps > 0):
            raise ValueError(
                "solver option 'max_solver_steps' must be an int > 0, got "
                f"{self.max_solver_steps!r}"
            )

    def describe(self) -> dict:
        return {
            "solver": type(self.solver).__name__,
            "rtol": self.rtol,
            "atol": self.atol,
            "event_tol": self.event_tol,
            "max_solver_steps": self.max_solver_steps,
        }


class Segment(eqx.Module):
    """Outcome of one segment solve."""

    t: jnp.ndarray  # s, time at the end (event time, or t1)
    x: jnp.ndarray  # state at the end (before any reset)
    event: jnp.ndarray  # int, index into `events.EVENT_FNS`, or EV_NONE
    failure: jnp.ndarray  # int Result code of a solver failure, 0 if none
    num_steps: jnp.ndarray  # solver steps taken


def with_defaults(params=None, setpoints=None, thresholds=None, opts=None):
    """`(params, setpoints, thresholds, opts)` with each `None` replaced by its default
    (Table I, the paper's set-point, the default thresholds and solver options)."""
    return (Params() if params is None else params,
            Setpoints() if setpoints is None else setpoints,
            Thresholds() if thresholds is None else thresholds,
            SolverOptions() if opts is None else opts)


def solve_segment(x0, t0, t1, phi_d, stance, apex_enabled, params, setpoints,
                  thresholds, opts: SolverOptions, saveat=None, ground=None,
                  edge_only=None):
    """Integrate the closed-loop vector field from `(t0, x0)` until an event or `t1`
    (`ground`: the terrain piece under the foot, on uneven ground; `edge_only`: a
    boolean array, where True only the edge event is on; see `hybrid.advance`)."""
    event = diffrax.Event(
        cond_fn=ev.EVENT_FNS,
        root_finder=optx.Newton(rtol=opts.event_tol, atol=opts.event_tol),
        direction=ev.EVENT_DIRECTIONS,
    )
    args = ev.segment_args(params, setpoints, phi_d, jnp.asarray(stance),
                           jnp.asarray(apex_enabled), thresholds, ground=ground,
                           edge_only=edge_only)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(ctl.vector_field),
        opts.solver,
        t0=t0,
        t1=t1,
        dt0=None,
        y0=x0,
        args=args,
        saveat=diffrax.SaveAt(t1=True) if saveat is None else saveat,
        stepsize_controller=diffrax.PIDController(rtol=opts.rtol, atol=opts.atol),
        event=event,
        max_steps=opts.max_solver_steps,
        throw=False,
        adjoint=opts.adjoint,
    )
    mask = jnp.stack(sol.event_mask)
    fired = jnp.any(mask)
    event_idx = jnp.where(fired, jnp.argmax(mask), ev.EV_NONE)
    ok = (sol.result == diffrax.RESULTS.successful) | (
        sol.result == diffrax.RESULTS.event_occurred
    )
    failure = jnp.where(
        ok,
        0,
        jnp.where(sol.result == diffrax.RESULTS.max_steps_reached,
                  Result.SOLVER_MAX_STEPS, Result.SOLVER_FAILED),
    )
    return Segment(
        t=sol.ts[-1],
        x=sol.ys[-1],
        event=jnp.asarray(event_idx, jnp.int32),
        failure=jnp.asarray(failure, jnp.int32),
        num_steps=sol.stats["num_steps"],
    )
