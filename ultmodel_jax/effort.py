"""Effort of a limit cycle: leg force, hip torque, impact loss, hip work, cost of transport.

Measured over one return of a map from `z` (at a limit cycle: one period), from the
segments the map logs (`MapResult.segments`), each solved again from its start over its
event-determined duration in a scaled time `s in [0, 1]` (as `posture` does), with two
integrals in the state: the hip actuator's power `P` and its positive part.

- `P` is the power of the hip torque `tau`: with `a(x, tau)` the accelerations of the
  equations of motion, `P = m_c v_c . (a_c(tau) - a_c(0)) + m_f v_f . (a_f(tau) - a_f(0))
  + J thetad (thetadd(tau) - thetadd(0))` (the rate of change of kinetic energy that the
  torque causes; exact, whatever the sign conventions of the angles). In stance the leg
  spring is the only other force besides gravity, so there `int P dt` equals the change of
  the total energy (tests/test_atlas.py checks it).
- `hip_work`: `int max(P, 0) dt` over the period (J per step);
- `hip_work_net`: `int P dt` (J per step; at a cycle it balances the losses);
- `impact_loss`: the foot's kinetic energy `m_f |v_f|^2 / 2` just before each touchdown,
  which the impact removes (J per step);
- `peak_leg_force`: the largest leg spring force `k |l0 - l|` in stance (N);
- `peak_hip_torque`: the largest `|tau|` over the period (N m);
  both over `N_NODES` samples per segment (not refined);
- `cost_of_transport`: `hip_work / ((m_c + m_f) g step_length)`, with `step_length` the
  distance the trunk travels in one period (the leg's retraction in flight, a set
  kinematic input, and the leg damper's losses are not counted as actuator work).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import controller as ctl
from . import dynamics as dyn
from .cycles import _program
from .dynamics import IX
from .params import Params, Setpoints
from .results import Result
from .return_maps import resolve_segment, return_map
from .solver import SolverOptions, with_defaults

N_NODES = 129  # samples per segment for the peaks

_VC = slice(IX["xd_c"], IX["yd_c"] + 1)
_VF = slice(IX["xd_f"], IX["yd_f"] + 1)
_THD = IX["thetad"]


class Effort(eqx.Module):
    """What one period costs (module docstring); NaN where the map did not complete."""

    peak_leg_force: jnp.ndarray  # N
    peak_hip_torque: jnp.ndarray  # N m
    impact_loss: jnp.ndarray  # J per step
    hip_work: jnp.ndarray  # J per step, positive work of the hip torque
    hip_work_net: jnp.ndarray  # J per step
    step_length: jnp.ndarray  # m, trunk travel in one period
    cost_of_transport: jnp.ndarray  # dimensionless

    def as_json(self) -> dict:
        return {n: float(getattr(self, n)) for n in (
            "peak_leg_force", "peak_hip_torque", "impact_loss", "hip_work",
            "hip_work_net", "step_length", "cost_of_transport")}


def hip_power(x, params: Params, setpoints: Setpoints, phi_d, stance):
    """Power of the hip torque at state `x` (module docstring)."""
    tau, xi = ctl.controls(x, params, setpoints, phi_d, stance)
    da = (dyn.equations_of_motion(x, params, tau, xi, stance)
          - dyn.equations_of_motion(x, params, jnp.zeros_like(tau), xi, stance))
    return (params.m_c * dyn.dot(x[_VC], da[_VC]) + params.m_f * dyn.dot(x[_VF], da[_VF])
            + params.J * x[_THD] * da[_THD])


def _segment(x0, tau, phi_d, stance, params, setpoints, opts, n_nodes):
    def rates(x):
        p = hip_power(x, params, setpoints, phi_d, stance)
        return jnp.stack([p, jnp.maximum(p, 0.0)])

    xs, w = resolve_segment(x0, tau, phi_d, stance, params, setpoints, opts, n_nodes, rates)
    taus, _ = jax.vmap(lambda x: ctl.controls(x, params, setpoints, phi_d, stance))(xs)
    force = jax.vmap(lambda x: params.k * jnp.abs(params.l0 - dyn.leg_length(x, params)))(
        xs)
    return xs, w[0], w[1], taus, force


def map_effort(z, params, setpoints, thresholds, section, opts, n_nodes=N_NODES):
    """The effort of one return of the `section` map from `z`; pure JAX."""
    r = return_map(section)(z, params, setpoints, thresholds, opts)
    log = r.segments
    dur = log.t1 - log.t0

    def body(_, seg):
        x0, ta, ph, st = seg
        return None, _segment(x0, ta, ph, st, params, setpoints, opts, n_nodes)

    _, (xs, w_net, w_pos, taus, force) = jax.lax.scan(
        body, None, (log.x0, dur, log.phi_d, log.stance))
    ran = dur > 0
    peak_force = jnp.max(jnp.where((ran & log.stance)[:, None], force, 0.0))
    peak_tau = jnp.max(jnp.where(ran[:, None], jnp.abs(taus), 0.0))
    # a touchdown ends flight segment i when segment i + 1 is a stance that ran
    vf_end = xs[:-1, -1, _VF]
    td = ran[:-1] & ~log.stance[:-1] & log.stance[1:] & ran[1:]
    loss = jnp.sum(jnp.where(td, 0.5 * params.m_f * jnp.sum(vf_end**2, axis=-1), 0.0))
    work = jnp.sum(jnp.where(ran, w_pos, 0.0))
    net = jnp.sum(jnp.where(ran, w_net, 0.0))
    # trunk travel over the period: last sample of the last segment that ran minus start
    last = jnp.max(jnp.where(ran, jnp.arange(dur.shape[0]), 0))
    length = xs[last, -1, IX["x_c"]] - log.x0[0, IX["x_c"]]
    cot = work / ((params.m_c + params.m_f) * params.g * length)
    done = r.result == Result.COMPLETED
    out = [peak_force, peak_tau, loss, work, net, length, cot]
    return Effort(*[jnp.where(done, v, jnp.nan) for v in out])


def cycle_effort(z, params: Params | None = None, setpoints: Setpoints | None = None,
                 thresholds=None, *, section: str = "apex",
                 opts: SolverOptions | None = None, n_nodes: int = N_NODES) -> Effort:
    """The effort over one return of the `section` map from `z` (at a limit cycle: one
    period); one compiled program per (section, options, n_nodes) through
    `cycles._program` (`cycles.TRACES["effort"]`)."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if not (isinstance(n_nodes, int) and n_nodes >= 3):
        raise ValueError(f"n_nodes must be an int >= 3, got {n_nodes!r}")
    static = (section, opts, n_nodes)
    return _program("effort", static,
                    lambda zz, p, s, t: map_effort(zz, p, s, t, *static),
                    (jnp.asarray(z, jnp.float64), params, setpoints, thresholds))


__all__ = ["N_NODES", "Effort", "cycle_effort", "hip_power", "map_effort"]
