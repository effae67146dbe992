"""Posture of a gait cycle: the trunk inclination `theta` (positive = forward lean)
over one period, exactly and differentiably.

`map_posture(r, params, setpoints, opts)` integrates along the return `r` of a map
(`return_maps.MapResult`): each of its segments (`r.segments`) is solved again from
its start state over its duration `tau` (known from the map, an event time with its
exact derivative), in the scaled time `s = (t - t0) / tau` in `[0, 1]`, with the state
augmented by the quadrature `q' = tau theta`. No event is located again, so every
value is a smooth function of the cycle and the parameters, and `jax.jacfwd` through
it is exact (forward mode through the solves, as for the maps).

- `mean_theta = (sum of q over the segments) / period`: the time-weighted mean over
  the period, to the solver's tolerance;
- `min_theta`, `max_theta`: the extremes of `N_NODES` samples per segment (equally
  spaced in time, segment ends included), each refined by one Newton step on
  `thetad = 0` with the exact `thetadd` of the vector field (error of order `h^3`,
  `h` the sample spacing; about 2e-3 s at the default gait);
- `soft_min_theta`, `soft_max_theta`: smooth, conservative versions for objectives,
  `-(1/k) logsumexp(-k theta_j)` and `(1/k) logsumexp(k theta_j)` over the samples,
  `k = SHARPNESS` per rad: always outside `[min, max]` of the samples, by at most
  `log(number of samples) / k` (0.026 rad = 1.5 deg with 3 segments).

`cycle_posture(z, ...)` is the same for section coordinates `z` (one return of the
map, then `map_posture`), in one compiled program per configuration.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp

from . import controller as ctl
from . import events as ev
from .cycles import _program
from .dynamics import IX
from .params import Params, Setpoints
from .results import Result
from .return_maps import MapResult, resolve_segment, return_map
from .solver import SolverOptions, with_defaults

#: samples per segment (segment ends included)
N_NODES = 65
#: sharpness of the smooth extremes, 1/rad
SHARPNESS = 200.0
#: rad: a band violation of this size costs 1 in the tuning objective's posture term
#: and the screen's ranking (`violation(...) / POSTURE_SCALE**2`)
POSTURE_SCALE = 0.05
_TH, _THD = IX["theta"], IX["thetad"]


class Posture(eqx.Module):
    """Trunk inclination over one period of a cycle (rad; NaN where the map did not
    complete)."""

    mean_theta: jnp.ndarray  # time-weighted mean
    min_theta: jnp.ndarray
    max_theta: jnp.ndarray
    soft_min_theta: jnp.ndarray  # smooth lower bound of min_theta (objectives)
    soft_max_theta: jnp.ndarray  # smooth upper bound of max_theta
    period: jnp.ndarray  # s, the period the mean is taken over

    def as_json(self) -> dict:
        """The three measures in rad (`mean_theta`, `min_theta`, `max_theta`)."""
        return {n: float(getattr(self, n)) for n in ("mean_theta", "min_theta",
                                                     "max_theta")}

    def degrees(self) -> dict:
        return {n: math.degrees(v) for n, v in self.as_json().items()}


def _samples(x0, tau, phi_d, stance, params, setpoints, opts, n_nodes):
    """`(states (n_nodes, 10), integral of theta)` of one segment."""
    xs, q = resolve_segment(x0, tau, phi_d, stance, params, setpoints, opts, n_nodes,
                            lambda x: x[_TH][None])
    return xs, q[0]


def _extreme(theta, xs, seg, h, params, setpoints, log, sign):
    """Largest `sign * theta` of the samples, refined by a Newton step on
    `thetad = 0` (kept only where it stays within one sample spacing)."""
    flat = (sign * theta).reshape(-1)
    j = jnp.argmax(flat)
    i = seg.reshape(-1)[j]
    x = xs.reshape(-1, xs.shape[-1])[j]
    args = ev.segment_args(params, setpoints, log.phi_d[i], log.stance[i],
                           jnp.asarray(False), None)
    thdd = sign * ctl.vector_field(0.0, x, args)[_THD]
    thd = sign * x[_THD]
    dt = -thd / jnp.where(thdd < 0, thdd, -1.0)
    ok = (thdd < 0) & (jnp.abs(dt) <= h[i])
    return sign * (flat[j] + jnp.where(ok, thd * dt + 0.5 * thdd * dt**2, 0.0))


def map_posture(r: MapResult, params: Params, setpoints: Setpoints,
                opts: SolverOptions, n_nodes: int = N_NODES,
                sharpness: float = SHARPNESS) -> Posture:
    """The posture over the return `r` of a map (module docstring); pure JAX."""
    log = r.segments
    tau = log.t1 - log.t0

    def body(_, seg):
        x0, ta, ph, st = seg
        return None, _samples(x0, ta, ph, st, params, setpoints, opts, n_nodes)

    # one copy of the solve in the program (a scan over the segments)
    _, (xs, q) = jax.lax.scan(body, None, (log.x0, tau, log.phi_d, log.stance))
    period = jnp.sum(tau)
    theta = xs[..., _TH]
    seg = jnp.broadcast_to(jnp.arange(tau.shape[0])[:, None], theta.shape)
    h = tau / (n_nodes - 1)
    # a segment that did not run has only its start state: leave it out of the extremes
    # (it repeats the next segment's first sample)
    ran = (tau > 0)[:, None]
    th_hi = jnp.where(ran, theta, -jnp.inf)
    th_lo = jnp.where(ran, theta, jnp.inf)
    mx = _extreme(th_hi, xs, seg, h, params, setpoints, log, 1.0)
    mn = _extreme(th_lo, xs, seg, h, params, setpoints, log, -1.0)
    k = sharpness
    soft_mx = jax.nn.logsumexp(k * th_hi) / k
    soft_mn = -jax.nn.logsumexp(-k * th_lo) / k
    done = r.result == Result.COMPLETED
    out = [jnp.sum(q) / period, mn, mx, soft_mn, soft_mx]
    out = [jnp.where(done, v, jnp.nan) for v in out]
    return Posture(*out, period=period)


def cycle_posture(z, params: Params | None = None, setpoints: Setpoints | None = None,
                  thresholds=None, *, section: str = "apex",
                  opts: SolverOptions | None = None, n_nodes: int = N_NODES,
                  sharpness: float = SHARPNESS) -> Posture:
    """The posture over one return of the `section` map from `z` (at a limit cycle:
    over its period). One compiled program per (section, options, n_nodes,
    sharpness), through `cycles._program` (counted in `cycles.TRACES["posture"]`): new
    values of `z` or the parameters do not recompile."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if not (isinstance(n_nodes, int) and n_nodes >= 3):
        raise ValueError(f"n_nodes must be an int >= 3, got {n_nodes!r}")
    if not (sharpness > 0 and math.isfinite(sharpness)):
        raise ValueError(f"sharpness must be a finite number > 0, got {sharpness!r}")
    static = (section, opts, int(n_nodes), float(sharpness))

    def fn(zz, p, s, t):
        return map_posture(return_map(section)(zz, p, s, t, opts), p, s, opts,
                           *static[2:])

    return _program("posture", static, fn,
                    (jnp.asarray(z, jnp.float64), params, setpoints, thresholds))


@dataclasses.dataclass(frozen=True)
class PostureBand:
    """Bounds on the posture (rad): the mean inclination in `[mean_min, mean_max]`,
    the inclination over the whole cycle in `[theta_min, theta_max]`. The default
    is the upright-trunk band of docs/tuning.md: mean 0 to 15 deg (forward), range
    -10 to 30 deg."""

    mean_min: float = 0.0
    mean_max: float = math.radians(15.0)
    theta_min: float = math.radians(-10.0)
    theta_max: float = math.radians(30.0)

    def __post_init__(self):
        for n in ("mean_min", "mean_max", "theta_min", "theta_max"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v)
                    and abs(v) < math.pi / 2):
                raise ValueError(f"posture bound {n} must be a finite angle in "
                                 f"(-pi/2, pi/2) rad, got {v!r}")
        if not self.mean_min <= self.mean_max:
            raise ValueError(f"posture band: mean_min {self.mean_min} > mean_max "
                             f"{self.mean_max}")
        if not self.theta_min <= self.theta_max:
            raise ValueError(f"posture band: theta_min {self.theta_min} > theta_max "
                             f"{self.theta_max}")

    @classmethod
    def parse(cls, mean: str | None = None, theta_range: str | None = None) -> PostureBand:
        """From `"MIN:MAX"` strings in rad (the mean; the range over the cycle)."""
        kw = {}
        for text, names, what in ((mean, ("mean_min", "mean_max"), "--posture"),
                                  (theta_range, ("theta_min", "theta_max"),
                                   "--posture-range")):
            if text is None:
                continue
            parts = text.split(":")
            try:
                lo, hi = (float(p) for p in parts)
            except ValueError:
                raise ValueError(f"{what} must be MIN:MAX in rad, got {text!r}") from None
            kw.update(zip(names, (lo, hi), strict=True))
        return cls(**kw)

    def as_array(self):
        """`(mean_min, mean_max, theta_min, theta_max)`, for `violation`."""
        return jnp.asarray([self.mean_min, self.mean_max, self.theta_min,
                            self.theta_max], jnp.float64)

    def contains(self, p: Posture) -> bool:
        """The exact measures inside the band (no violation; NaN measures are not)."""
        return float(violation(self.as_array(), p, smooth=False)) == 0.0

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


def violation(bounds, p: Posture, smooth: bool = True):
    """Sum of squared violations (rad^2, 0 inside) of `bounds` = `(mean_min,
    mean_max, theta_min, theta_max)` (an array: new bounds do not recompile);
    `smooth`: the soft extremes (conservative), else the exact ones."""
    b = bounds
    lo = p.soft_min_theta if smooth else p.min_theta
    hi = p.soft_max_theta if smooth else p.max_theta
    r = jax.nn.relu
    return (r(b[0] - p.mean_theta) ** 2 + r(p.mean_theta - b[1]) ** 2
            + r(b[2] - lo) ** 2 + r(hi - b[3]) ** 2)


__all__ = ["N_NODES", "POSTURE_SCALE", "SHARPNESS", "Posture", "PostureBand",
           "cycle_posture", "map_posture", "violation"]
