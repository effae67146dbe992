"""Gradient-based gain tuning through the limit cycle (implicit function theorem).

`tune_gains` optimises a subset of controller gains (and optionally set-points) with
optax. Every iteration

1. finds the cycle `z*(u)` by Newton, started at the IFT prediction from the previous
   cycle; its derivative `dz*/du = (I - DP)^{-1} dP/du` is the implicit function
   theorem at the fixed point, with the map's Jacobians in `z` and `u` from Newton's
   last step (never unrolled hops; see `_Problem.fixed_point` and `_Problem._newton`);
2. evaluates the objective on that cycle and its gradient by forward-mode autodiff
   (`jax.jacfwd` over the few tuned values; the Jacobian `DP(z*)` inside is itself a
   `jacfwd` through the event-handled solves, so the gradient is forward-over-forward);
3. takes an optax step — or rejects it: when Newton does not converge, the map falls,
   the objective is not finite, or the cycle is not where the IFT predictor put it
   (`|z*_new - (z*_old + dz*/du du)|_inf > max_jump`: Newton landed on another cycle),
   the gains go back to the last accepted ones, the step size is halved, and the
   optimiser state is kept. The run never continues on a
   lost or wrong cycle; `TuneResult.history` records every attempt.

Reparametrisation (optimisation variable `u`, one per tuned name, `u = 0` at the start):

- positive gains `c, b, K, d_vpp, b_leg` and `xd_c_des`:
  `v = v_ref * exp(u)` (log scale: steps are relative changes; `v_ref` is the starting
  value, or `ZERO_START` where the start is 0, e.g. `b_leg` starts at 1 N s/m);
- `phi0` in `(0, pi/2)` rad: `v = (pi/2) * sigmoid(u + logit(2 phi0_start / pi))`;
- `delta` (the VPP's offset angle from the trunk axis) in `(-pi/2, pi/2)` rad:
  `v = pi * (sigmoid(u + logit(delta_start / pi + 1/2)) - 1/2)`;
- `l0_des` in `(0, l0)`: `v = l0 * sigmoid(u + logit(l0_des_start / l0))`.

Objective terms (weights in `Objective`; a weight of 0 turns a term off: it adds 0
and its part reads NaN in `TuneAux`. One compiled program holds every term, each
in a `lax.cond` on its weight, so no choice of terms, weights, band, perturbation or
ground settings compiles again, and a term that is off costs nothing when it runs;
`robustness` and `step_down` share one branch, which hops both perturbed starts
when either is on):

- `stability`: a smooth upper bound of the spectral radius, Gelfand's
  `rho_k = ||DP^k||_F^(1/k)` with `k = 2^gelfand_squarings` (default 32). It is smooth
  where the largest modulus switches between eigenvalues or belongs to a complex pair,
  needs no eigenvectors, and `rho(DP) <= rho_k` always, so `rho_k <= 0.9` guarantees
  `max |lambda| <= 0.9`; it converges to `rho` as `k` grows (the gap is at most the
  `1/k`-th power of the eigenvector condition number).
- `speed`: `((v_mean - xd_c_des) / xd_c_des)^2`, `v_mean` = forward CoM travel over one
  cycle / period.
- `robustness` (apex section): the mean log-contraction of the distance to the cycle over
  `robustness_hops` hops of the nonlinear map, started from the cycle's apex with `y_c`
  lowered by `perturbation` (the paper's test, 7.5 %: docs/model.md):
  `(1/m) log(|P^m(z_p) - z*| / |z_p - z*|)`. Negative when the perturbation shrinks; a
  fall within the hops makes it infinite (the step is rejected). It is a differentiable
  stand-in for "the largest perturbation the cycle survives", which is a step function of
  the gains; that survival itself is checked by simulation (`perturbed_survival`).
- `margin`: a barrier keeping the cycle away from the `foot_stuck` fall, where the
  swing torque at lift-off pushes the foot into the ground (tuning for stability walks
  into it: a stiffer swing `c` pushes harder): `-log(a / (a + g))`, `a` = the foot's
  upward acceleration just after the cycle's lift-off (infinite for `a <= 0`, about
  `g / a` when `a >> g`).
- `fold`: `-log |det(I - DP)| = -sum log |1 - lambda_i|`, a barrier against a multiplier
  reaching +1, where the cycle family folds in gain space and Newton loses it (seen
  when tuning the paper's cycle at (5.0, 0.087): a real multiplier at 0.997 stops it).
- `posture`: keeps the trunk upright: the squared violations of the posture band
  (`posture.PostureBand`: the time-weighted mean inclination in `[mean_min, mean_max]`,
  the smooth extremes over the cycle in `[theta_min, theta_max]`) in units of
  `POSTURE_SCALE` (0.05 rad, about 3 deg): 0 inside the band, `(v / 0.05)^2` for a
  violation of `v` rad (`posture.map_posture`: exact quadrature along the cycle).
- `step_down` (apex section): the robustness term's contraction for a step down of
  `step_height` m (default 0.10) instead of the lowered apex. On flat ground beyond
  the step, a step down met anywhere in the flight before touchdown is the same as an
  apex `step_height` higher (the flight's forces are internal and the ground matters
  only at touchdown), so the start is the cycle's apex with `y_c` and `y_f` raised by
  `step_height`; infinite when it falls within the hops (a step is then rejected, so
  the tuned cycle survives the raised apex for `robustness_hops` hops at least). Over
  a few hops the distance may grow before it shrinks (at the upright preset of
  docs/tuning.md, +0.20 for 10 cm although 38 cm is survived for 100 steps), so the
  term only pushes; the survived step itself is measured on the terrain by
  `uneven.max_step`.
- `rough`: the expected number of edges the swinging foot hits over `rough_steps`
  steps (default 100) on rough ground of roughness `rough_sigma` (m, default 0.02) and
  piece length `rough_length` (m, default 0.3): `rough_steps * N`, with `N` the
  per-step prediction of `uneven.map_rough_hits`, so that `exp(-term)` is the predicted
  survival; the measured survival is `uneven.rough_survival`'s.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .cycles import (
    STRUCTURAL_ZEROS,
    CycleResult,
    LimitCycle,
    _to_cycle,
    _with_posture,
    fixed_point_record,
)
from .dynamics import IX
from .events import foot_lift_acceleration
from .params import (
    PARAM_NAMES,
    SETPOINT_NAMES,
    Params,
    Setpoints,
    Thresholds,
    validate,
    with_values,
)
from .perturbation import (
    perturb_apex,
    perturbed_start,
    perturbed_survival,
    raise_apex,
    survival_check,
)
from .posture import POSTURE_SCALE, Posture, PostureBand, map_posture
from .posture import violation as band_violation
from .results import Result
from .return_maps import SECTIONS, from_section, return_map
from .solver import SolverOptions
from .uneven import map_rough_hits

#: the controller gains of the paper (docs/model.md), the VPP offset angle `delta`
#: (Table I, 0 there) and the optional leg damper
GAIN_NAMES = ("c", "b", "K", "phi0", "d_vpp", "delta", "b_leg")
TUNABLE = GAIN_NAMES + SETPOINT_NAMES
_LOGISTIC = ("phi0", "delta", "l0_des")
#: where a log-scaled value starts at 0 (the log needs > 0), tuning starts it here
#: (b_leg: 0.2 % of the leg's critical damping 2 sqrt(k m_f) = 534 N s/m, so the
#: cycle barely moves; the log scale lets it grow by the step size per step)
ZERO_START = {"b_leg": 1.0, "c": 1.0, "b": 1.0, "K": 0.01, "d_vpp": 0.01}


WEIGHTS = ("stability", "speed", "robustness", "margin", "fold", "posture", "step_down",
           "rough")


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights and settings of the tuning objective (see the module docstring)."""

    stability: float = 1.0
    speed: float = 0.0
    robustness: float = 0.0
    margin: float = 0.0
    fold: float = 0.0
    posture: float = 0.0
    step_down: float = 0.0
    rough: float = 0.0
    perturbation: float = 0.075  # relative lowering of the apex height y_c
    step_height: float = 0.10  # m, the step_down term's step
    rough_sigma: float = 0.02  # m, the rough term's roughness
    rough_length: float = 0.3  # m, the rough term's piece length
    rough_steps: int = 100  # steps the rough term's expected hits are counted over
    rough_target: float = 0.9  # the rough term's convergence test: predicted survival
    robustness_hops: int = 3
    gelfand_squarings: int = 5  # k = 2**5 = 32
    posture_band: PostureBand = PostureBand()  # the posture term's bounds (rad)

    def __post_init__(self):
        for name in WEIGHTS:
            w = getattr(self, name)
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"objective weight {name} must be finite and >= 0, "
                                 f"got {w!r}")
        if all(getattr(self, n) == 0 for n in WEIGHTS):
            raise ValueError(f"the objective needs at least one weight > 0 "
                             f"({', '.join(WEIGHTS)})")
        if not 0 < self.perturbation < 1:
            raise ValueError(f"perturbation must be in (0, 1), got {self.perturbation!r}")
        if not (isinstance(self.robustness_hops, int) and self.robustness_hops >= 1):
            raise ValueError(f"robustness_hops must be an int >= 1, got "
                             f"{self.robustness_hops!r}")
        for name in ("step_height", "rough_sigma", "rough_length"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0 (m), got {v!r}")
        if not 0 < self.rough_target < 1:
            raise ValueError(f"rough_target must be in (0, 1), got {self.rough_target!r}")
        if not (isinstance(self.rough_steps, int) and self.rough_steps >= 1):
            raise ValueError(f"rough_steps must be an int >= 1, got {self.rough_steps!r}")
        if not isinstance(self.posture_band, PostureBand):
            raise ValueError(f"posture_band must be a posture.PostureBand, got "
                             f"{self.posture_band!r}")
        if not (isinstance(self.gelfand_squarings, int) and 1 <= self.gelfand_squarings
                <= 8):
            raise ValueError(f"gelfand_squarings must be an int in [1, 8], got "
                             f"{self.gelfand_squarings!r}")

    @classmethod
    def parse(cls, text: str, **kw) -> Objective:
        """`"stability,speed"` or `"stability=1,speed=10"` (unnamed terms weigh 1)."""
        weights = dict.fromkeys(WEIGHTS, 0.0)
        for item in [t.strip() for t in text.split(",") if t.strip()]:
            name, _, w = item.partition("=")
            name = name.strip()
            if name not in weights:
                raise ValueError(f"unknown objective term {name!r}; allowed: "
                                 f"{', '.join(weights)}")
            try:
                weights[name] = float(w) if w else 1.0
            except ValueError:
                raise ValueError(f"objective weight for {name} must be a number, got "
                                 f"{w!r}") from None
        return cls(**weights, **kw)


# ----------------------------------------------------------------- reparametrisation


def _logit(p):
    return math.log(p / (1.0 - p))


def _ref_values(names, params, setpoints):
    """Per name: the reference `v_ref` (log names) or the logit offset (logistic)."""
    ref = []
    for n in names:
        v = float(getattr(params if n in PARAM_NAMES else setpoints, n))
        if n == "phi0":
            ref.append(_logit(v / (math.pi / 2)))
        elif n == "delta":
            ref.append(_logit(v / math.pi + 0.5))
        elif n == "l0_des":
            ref.append(_logit(v / float(params.l0)))
        else:
            ref.append(v if v > 0 else ZERO_START.get(n, 1.0))
    return tuple(ref)


def _value_of(name, u, ref, params):
    """The value of tunable `name` at variable `u` (`ref`: its `v_ref` or logit
    offset, `_ref_values`)."""
    if name == "phi0":
        return (math.pi / 2) * jax.nn.sigmoid(u + ref)
    if name == "delta":
        return math.pi * (jax.nn.sigmoid(u + ref) - 0.5)
    if name == "l0_des":
        return params.l0 * jax.nn.sigmoid(u + ref)
    return ref * jnp.exp(u)


def _values(u, names, ref, params):
    return {n: _value_of(n, u[i], ref[i], params) for i, n in enumerate(names)}


def _selection(names):
    """`(len(names), len(TUNABLE))` one-hot: row `i` marks where gain `i` stands in
    `TUNABLE` (an array, so that the tuning program does not depend on which gains
    are tuned, only on how many)."""
    sel = np.zeros((len(names), len(TUNABLE)))
    for i, n in enumerate(names):
        sel[i, TUNABLE.index(n)] = 1.0
    return sel


def _apply(values, params, setpoints):
    """`(params, setpoints)` with the tuned values (names checked by
    `check_gain_names`) replaced."""
    return with_values(params, setpoints, **values)[:2]


# ----------------------------------------------------------------- objective


def gelfand_radius(J, squarings: int = 5):
    """`||J^k||_F^(1/k)`, `k = 2**squarings`, by normalised repeated squaring (an upper
    bound of the spectral radius, smooth in `J`)."""
    A = J
    n = jnp.linalg.norm(A)
    A, c = A / n, jnp.log(n)
    for _ in range(squarings):
        A = A @ A
        n = jnp.linalg.norm(A)
        A, c = A / n, 2 * c + jnp.log(n)
    return jnp.exp(c / 2**squarings)


def mean_speed(section, z, r, params, setpoints):
    """Forward CoM travel over one return of the map divided by its period."""
    x0 = from_section(section, z, params, setpoints)[0]
    return (r.x[IX["x_c"]] - x0[IX["x_c"]]) / r.period


def cycle_speed(z, params, setpoints, thresholds=None, opts=None, section="apex"):
    """The mean forward speed (m/s) of the cycle through the section point `z`: one
    return of the map, then `mean_speed`. One compiled program per (section, options)
    (`cycles._program`, `cycles.TRACES["speed"]`): run eagerly, the map's scan compiled
    anew on every call, and a long run of calls (an atlas) ran out of memory for the
    compiled code."""
    from .cycles import _program

    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts

    def speed(zz, p, s, t):
        r = return_map(section)(zz, p, s, t, opts)
        return mean_speed(section, zz, r, p, s)

    return float(_program("speed", (section, opts), speed,
                          (jnp.asarray(z, jnp.float64), params, setpoints, thresholds)))


class TuneAux(eqx.Module):
    """The tuning objective's value and parts at one evaluation (`evaluate`)."""

    total: jnp.ndarray  # the weighted objective
    z: jnp.ndarray  # the cycle (section coordinates)
    residual: jnp.ndarray  # max |P(z) - z|
    iterations: jnp.ndarray  # Newton steps
    map_result: jnp.ndarray  # Result code of the map at z
    jacobian: jnp.ndarray  # DP(z)
    period: jnp.ndarray  # s
    speed: jnp.ndarray  # mean forward speed, m/s
    speed_error: jnp.ndarray  # (speed - xd_c_des) / xd_c_des
    gelfand: jnp.ndarray  # the stability bound ||DP^k||_F^(1/k)
    contraction: jnp.ndarray  # robustness term (NaN when not weighted)
    liftoff_acceleration: jnp.ndarray  # margin term's foot acceleration (NaN: off)
    fold: jnp.ndarray  # -log |det(I - DP)|
    posture: Posture  # the cycle's posture (NaN when the posture term is off)
    posture_violation: jnp.ndarray  # the posture term before weighting (NaN: off)
    step_contraction: jnp.ndarray  # step_down term before weighting (NaN: off)
    rough_hits: jnp.ndarray  # rough term's expected edges hit per step (NaN: off)


class _Problem(eqx.Module):
    # which gains are tuned, and their references, are arrays: one program for every
    # choice of the same number of gains
    select: jnp.ndarray  # (gains, len(TUNABLE)) one-hot (`_selection`)
    ref: jnp.ndarray  # per TUNABLE name: v_ref or the logit offset (1.0 where untuned)
    section: str = eqx.field(static=True)
    objective: Objective = eqx.field(static=True)
    opts: SolverOptions
    tol: float = eqx.field(static=True)
    max_newton: int = eqx.field(static=True)
    params: Params
    setpoints: Setpoints
    thresholds: Thresholds
    weights: jnp.ndarray  # the objective's weights in WEIGHTS order (no recompile)
    perturbation: jnp.ndarray  # the robustness term's relative lowering of y_c
    band: jnp.ndarray  # the posture band (mean_min, mean_max, theta_min, theta_max)
    ground: jnp.ndarray  # (step_height, rough_sigma, rough_length, rough_steps)

    def models(self, u):
        """`(params, setpoints)` at the gain variables `u`: each tuned name's value
        (`_value_of`), every other name's as it is."""
        u_all = u @ self.select  # (exact: one 1 per column at most, 0 elsewhere)
        tuned = jnp.sum(self.select, axis=0) > 0
        values = {}
        for j, n in enumerate(TUNABLE):
            own = getattr(self.params if n in PARAM_NAMES else self.setpoints, n)
            values[n] = jnp.where(tuned[j], _value_of(n, u_all[j], self.ref[j],
                                                      self.params), own)
        return _apply(values, self.params, self.setpoints)

    def map(self, z, u):
        p, s = self.models(u)
        return return_map(self.section)(z, p, s, self.thresholds, self.opts)

    def fixed_point(self, u, z0):
        """The cycle near `z0`; its derivative in `u` is the IFT tangent.

        Newton (`_newton`) runs on stop-gradient values and returns the root `z_s`
        with the map's Jacobians in `z` and in `u` there, `J_s` and `D_s`; the
        returned `z` equals `z_s` and carries the tangent `(I - J_s)^{-1} D_s du`
        through `z = z_s + (I - J_s)^{-1} D_s (u - u_s)` (`u_s = u` with its tangent
        stopped: the primal difference is 0 exactly). optimistix's `ImplicitAdjoint`
        computes the same tangent but raises inside jit when the cycle is lost (a
        singular or NaN operator), and a lost cycle must be a rejected step, not a
        crash."""
        u_s = jax.lax.stop_gradient(u)
        z_s, iters, J_s, D_s = jax.lax.stop_gradient(self._newton(u_s, z0))
        dz = jnp.linalg.solve(jnp.eye(z_s.shape[0]) - J_s, D_s @ (u - u_s))
        return z_s + dz, iters, J_s

    def _newton(self, u, z0):
        """`(z, iterations, J, D)`: Newton on `P(z, u) = z` from `z0`, and the map's
        Jacobians `J = dP/dz` and `D = dP/du` at the root.

        Every step evaluates the map with its Jacobian in `z` and in `u` in one
        forward pass (`jax.jacfwd` over `(z, u)` together), so that the program holds
        one copy of that pass: the loop's. The Jacobians returned are those of the
        last step, at `z_k`, the root's `z_{k+1}` being within the step's tolerance of
        it (`|z_{k+1} - z_k| <= tol (1 + |z|)` in every component: the tangent they
        give is off by that relatively). (optimistix's `Newton`, with the Jacobians for
        the tangent in separate passes, held three copies of the map's forward pass:
        the objective's program was 1.2-1.5x as large and compiled 1.4-1.6x as long,
        docs/developer.md.) Stops once a step is that small, after
        `max_newton` steps, or at a NaN (a fall: the map did not complete); the
        driver's convergence test is the residual of the objective's own map."""
        nz = z0.shape[0]

        def jets(z):
            def f(w):
                m = self.map(w[:nz], u + w[nz:])
                return m.z, (m.z, m.result)

            w = jnp.concatenate([z, jnp.zeros_like(u)])
            D, (pz, res) = jax.jacfwd(f, has_aux=True)(w)
            F = jnp.where(res == Result.COMPLETED, pz - z, jnp.nan)
            return F, D[:, :nz], D[:, nz:]

        def cond(c):
            _, k, small, *_ = c
            return (k < self.max_newton) & ~small

        def body(c):
            z, k, _, _, _ = c
            F, J, D = jets(z)
            step = jnp.linalg.solve(J - jnp.eye(nz), -F)
            z_new = z + step
            small = jnp.all(jnp.abs(step) <= self.tol * (1.0 + jnp.abs(z_new)))
            bad = ~jnp.all(jnp.isfinite(z_new))
            return z_new, k + 1, small | bad, J, D

        n_u = u.shape[0]
        z, k, _, J, D = jax.lax.while_loop(
            cond, body, (z0, jnp.asarray(0, jnp.int32), jnp.asarray(False),
                         jnp.zeros((nz, nz), z0.dtype), jnp.zeros((nz, n_u), z0.dtype)))
        return z, k, J, D

    def terms(self, u, z0):
        """Objective and its parts at the cycle found from `z0` (differentiable in
        `u` through the fixed point)."""
        z, iters, _ = self.fixed_point(u, z0)
        p, s = self.models(u)

        def zmap(zz):  # the map and its Jacobian from one forward pass
            m = self.map(zz, u)
            return m.z, m

        J, r = jax.jacfwd(zmap, has_aux=True)(z)
        ob = self.objective
        w = dict(zip(WEIGHTS, self.weights, strict=True))
        nan = jnp.asarray(jnp.nan, jnp.float64)
        rho_s = gelfand_radius(J, ob.gelfand_squarings)
        v = mean_speed(self.section, z, r, p, s)
        speed_err = (v - s.xd_c_des) / s.xd_c_des
        total = w["stability"] * rho_s + w["speed"] * speed_err**2
        fold = -jnp.linalg.slogdet(jnp.eye(J.shape[0]) - J)[1]
        total = total + w["fold"] * fold
        # the optional terms: each in a `cond` on its weight (an array leaf), so that
        # one program serves every objective and a term that is off costs nothing
        # when it runs (the weight does not depend on `u`: under `jacfwd` the `cond`
        # stays a `cond`); a term that is off adds 0 and reads NaN in `TuneAux`

        def weighted(name, value, scale=1.0):  # the term's share of the total (0: off)
            return jnp.where(w[name] > 0, w[name] * scale * value, 0.0)

        def margin(_):  # the foot's upward acceleration just after the lift-off
            lift = foot_lift_acceleration(r.x_liftoff, p, s, r.phi_d_liftoff)
            return lift, jnp.where(lift > 0, -jnp.log(lift / (lift + p.g)), jnp.inf)

        lift, barrier = jax.lax.cond(w["margin"] > 0, margin, lambda _: (nan, nan), None)
        total = total + weighted("margin", barrier)

        def contractions(_):  # the perturbed starts: the lowered and the raised apex
            return self._contractions(jnp.stack([perturb_apex(z, self.perturbation),
                                                 raise_apex(z, self.ground[0])]), z, u)

        if self.section == "apex":  # (they perturb the apex: `tune_gains` checks it)
            c = jax.lax.cond((w["robustness"] > 0) | (w["step_down"] > 0), contractions,
                             lambda _: jnp.full((2,), jnp.nan), None)
        else:
            c = jnp.full((2,), jnp.nan)
        contraction = jnp.where(w["robustness"] > 0, c[0], nan)
        total = total + weighted("robustness", c[0])
        step = jnp.where(w["step_down"] > 0, c[1], nan)
        total = total + weighted("step_down", c[1])

        hits = jax.lax.cond(
            w["rough"] > 0,
            lambda _: map_rough_hits(r, p, s, self.opts, self.ground[1], self.ground[2]),
            lambda _: nan, None)
        total = total + weighted("rough", hits, self.ground[3])

        def posture(_):
            pst = map_posture(r, p, s, self.opts)
            return pst, band_violation(self.band, pst) / POSTURE_SCALE**2

        posture, violation = jax.lax.cond(
            w["posture"] > 0, posture,
            lambda _: (Posture(nan, nan, nan, nan, nan, nan), nan), None)
        total = total + weighted("posture", violation)
        residual = jnp.max(jnp.abs(jax.lax.stop_gradient(r.z - z)))
        aux = TuneAux(total=total, z=z, residual=residual, iterations=iters,
                      map_result=r.result, jacobian=J, period=r.period, speed=v,
                      speed_error=speed_err, gelfand=rho_s,
                      contraction=jnp.asarray(contraction, jnp.float64),
                      liftoff_acceleration=jnp.asarray(lift, jnp.float64), fold=fold,
                      posture=posture, posture_violation=violation,
                      step_contraction=jnp.asarray(step, jnp.float64),
                      rough_hits=jnp.asarray(hits, jnp.float64))
        return (total, z), jax.tree_util.tree_map(jax.lax.stop_gradient, aux)

    def _contractions(self, starts, z, u):
        """`(1/m) log(|P^m(z_p) - z| / |z_p - z|)` for each row `z_p` of `starts`
        (m = `robustness_hops`; infinite where a hop falls): one scan over the hops,
        the map batched over the starts (one copy of the map in the program)."""
        m = self.objective.robustness_hops
        d0 = jnp.linalg.norm(starts - z, axis=1)

        def hop(carry, _):
            zk, ok = carry
            rk = jax.vmap(lambda zz: self.map(zz, u))(zk)
            return (rk.z, ok & (rk.result == Result.COMPLETED)), None

        (zk, ok), _ = jax.lax.scan(hop, (starts, jnp.ones(starts.shape[0], bool)), None,
                                   length=m)
        return jnp.where(ok, jnp.log(jnp.linalg.norm(zk - z, axis=1) / d0) / m, jnp.inf)

    def value_and_grad(self, u, z0):
        """`(aux, d objective/du, dz*/du)`."""
        (grad, dz), aux = jax.jacfwd(lambda uu: self.terms(uu, z0), has_aux=True)(u)
        return aux, grad, dz


def _value_and_grad(problem, u, z0):
    """`problem.value_and_grad(u, z0)`, one compiled program per problem structure
    (its array leaves are arguments), through `cycles._program`
    (`cycles.TRACES["tune_objective"]`): loaded from the program cache in a new
    process, it is not traced again (about a minute on this project's machine)."""
    from .cycles import _program

    dyn, static = eqx.partition(problem, eqx.is_array)
    return _program("tune_objective", static,
                    lambda d, uu, zz: eqx.combine(d, static).value_and_grad(uu, zz),
                    (dyn, u, z0))


def evaluate(problem: _Problem, u, z0):
    """`(aux, gradient, dz*/du)` of the tuning objective at `u` for the cycle near
    `z0` (compiled once per problem structure); `aux` holds the objective (`total`),
    its parts and the cycle."""
    return _value_and_grad(problem, jnp.asarray(u, jnp.float64),
                           jnp.asarray(z0, jnp.float64))


# ----------------------------------------------------------------- driver


@dataclasses.dataclass
class TuneStep:
    iteration: int
    accepted: bool
    reason: str  # "accepted", or why the step was rejected
    objective: float
    spectral_radius: float
    speed: float
    values: dict
    learning_rate: float
    # the trial cycle's exact posture (rad: mean_theta, min_theta, max_theta) when the
    # posture term is on, else None
    posture: dict | None = None
    # the uneven-ground terms (`ground_terms`) when one of them is on, else None
    ground: dict | None = None


def ground_terms(aux: TuneAux, objective: Objective) -> dict | None:
    """The step_down and rough terms' values at one evaluation (None when both are
    off): `step_contraction` (the raised apex's mean log-contraction per hop),
    `rough_hits_per_step` and `rough_predicted_survival` over `rough_steps` steps."""
    out = {}
    if objective.step_down > 0:
        out["step_height"] = objective.step_height
        out["step_contraction"] = float(aux.step_contraction)
    if objective.rough > 0:
        n = float(aux.rough_hits)
        out.update(rough_sigma=objective.rough_sigma, rough_length=objective.rough_length,
                   rough_hits_per_step=n, rough_steps=objective.rough_steps,
                   rough_predicted_survival=math.exp(-objective.rough_steps * n))
    return out or None


@dataclasses.dataclass
class TuneResult:
    """What `tune_gains` returns (`params`/`setpoints` carry the tuned values)."""

    section: str
    names: tuple
    values_before: dict
    values_after: dict
    cycle_before: LimitCycle
    cycle_after: LimitCycle
    speed_before: float
    speed_after: float
    params: Params
    setpoints: Setpoints
    history: list
    converged: bool
    reason: str
    seconds: float

    objective_before: float = math.nan
    ground_before: dict | None = None  # `ground_terms` at the start cycle
    ground_after: dict | None = None  # and at the tuned one

    @property
    def posture_before(self) -> Posture | None:
        """Trunk inclination over the cycle before (`cycle_before.posture`, rad)."""
        return self.cycle_before.posture

    @property
    def posture_after(self) -> Posture | None:
        """Trunk inclination over the cycle after (`cycle_after.posture`, rad)."""
        return self.cycle_after.posture

    @property
    def objective_history(self) -> list:
        """The objective at the start and after every accepted step."""
        return [self.objective_before] + [h.objective for h in self.history if h.accepted]

    def as_json(self) -> dict:
        def mult(c):
            return [[float(m.real), float(m.imag)] for m in c.multipliers]

        return {
            "section": self.section,
            "coordinates": list(SECTIONS[self.section]),
            "gains_before": self.values_before,
            "gains_after": self.values_after,
            "objective_history": self.objective_history,
            "multipliers_before": mult(self.cycle_before),
            "multipliers_after": mult(self.cycle_after),
            "spectral_radius_before": self.cycle_before.spectral_radius,
            "spectral_radius_after": self.cycle_after.spectral_radius,
            "z_before": [float(v) for v in self.cycle_before.z],
            "z_after": [float(v) for v in self.cycle_after.z],
            "speed_before": self.speed_before,
            "speed_after": self.speed_after,
            "period_after": self.cycle_after.period,
            "iterations": len(self.history),
            "rejected_steps": sum(not h.accepted for h in self.history),
            "converged": self.converged,
            "stop_reason": self.reason,
            "seconds": self.seconds,
            "result": self.cycle_after.result.label,
            "posture_before": (None if self.posture_before is None
                               else self.posture_before.as_json()),
            "posture_after": (None if self.posture_after is None
                              else self.posture_after.as_json()),
            "ground_before": self.ground_before,
            "ground_after": self.ground_after,
            # every parameter and set-point after tuning (to rebuild the model)
            "values_after": {n: float(np.asarray(getattr(o, n)))
                             for o, names in ((self.params, PARAM_NAMES),
                                              (self.setpoints, SETPOINT_NAMES))
                             for n in names},
        }


def _cycle_from_aux(aux, section, tol) -> LimitCycle:
    fp = fixed_point_record(aux.z, aux.residual, aux.iterations,
                            aux.jacobian, aux.map_result, aux.period, tol)
    return _to_cycle(fp, section, tol)


def _float_values(names, ref, params, u):
    vals = _values(jnp.asarray(u), names, ref, params)
    return {n: float(vals[n]) for n in names}


def check_gain_names(gains) -> tuple:
    """`gains` as a tuple of tunable names; raises `ValueError` naming the first bad
    one (unknown or a body parameter, listed twice, or none at all)."""
    names = tuple(gains)
    if not names:
        raise ValueError(f"gains must name at least one of {', '.join(TUNABLE)}")
    for n in names:
        if n not in TUNABLE:
            raise ValueError(f"cannot tune {n!r}; allowed: {', '.join(TUNABLE)} (the "
                             f"body parameters stay fixed)")
    if len(set(names)) != len(names):
        raise ValueError(f"gains lists a name twice: {', '.join(names)}")
    return names


def tune_gains(params: Params | None = None, setpoints: Setpoints | None = None,
               thresholds: Thresholds | None = None, *, z0, gains=("c", "b", "K",
               "phi0", "d_vpp"), objective: Objective | None = None,
               section: str = "apex", iterations: int | None = None,
               max_iterations: int = 300, learning_rate: float = 0.05,
               target_radius: float = 0.9, speed_tol: float = 0.02,
               max_jump: float = 0.1, tol: float = 1e-11, max_newton: int = 30,
               keep_certified: bool = False, opts: SolverOptions | None = None,
               progress=None) -> TuneResult:
    """Tune `gains` (names of `GAIN_NAMES` or set-points) from the cycle near `z0`.

    Optimiser: `optax.adam(learning_rate)` on the reparametrised variables (module
    docstring); a rejected step halves the step size (down to `learning_rate / 1024`,
    then the run stops), an accepted one lets it grow back by 1.25x up to
    `learning_rate`.

    Each trial step starts Newton at the IFT prediction `z* + (dz*/du) du`.

    `keep_certified`: the start cycle must meet the convergence test's gait
    conditions (converged, `max |lambda| <= target_radius`, `|speed error| <=
    speed_tol`, and the posture inside the band when that term is on), and every step
    whose cycle leaves them is rejected like a lost cycle: the run improves the other
    terms (e.g. `rough`) of a certified gait without leaving the certified set.

    Stops after `iterations` steps if given; otherwise at its own convergence test —
    the cycle converged with `max |lambda| <= target_radius` and, when the speed term is
    on, `|speed error| <= speed_tol`, and when the posture term is on, the cycle's
    exact posture inside the band (`PostureBand.contains`), when the rough term is
    on, the predicted survival `exp(-rough_steps N) >= rough_target` — or when
    `max_iterations` is reached, or the step size collapses. `progress(step:
    TuneStep)` is called after every attempt."""
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts
    objective = Objective() if objective is None else objective
    validate(params, setpoints, thresholds)
    if section not in SECTIONS:
        raise ValueError(f"unknown section {section!r}; allowed: {', '.join(SECTIONS)}")
    names = check_gain_names(gains)
    for n, (lo, hi, what) in (("phi0", (0.0, math.pi / 2, "(0, pi/2) rad")),
                              ("delta", (-math.pi / 2, math.pi / 2, "(-pi/2, pi/2) rad")),
                              ("l0_des", (0.0, float(params.l0), "(0, l0) m"))):
        v = float(getattr(params if n in PARAM_NAMES else setpoints, n))
        if n in names and not lo < v < hi:
            raise ValueError(f"tuning {n} needs a start value in {what}, got {v!r}")
    for term in ("robustness", "step_down"):
        if getattr(objective, term) > 0 and section != "apex":
            raise ValueError(f"the {term} term perturbs the apex height; use "
                             f"section='apex' with it")
    if not thresholds.terrain.is_flat:
        raise ValueError("tune_gains: thresholds.terrain must be flat (the cycle is a "
                         "flat-ground cycle; the step_down and rough terms model the "
                         "uneven ground)")
    if iterations is not None and not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")
    if not (learning_rate > 0 and math.isfinite(learning_rate)):
        raise ValueError(f"learning_rate must be > 0, got {learning_rate!r}")
    z0 = np.asarray(z0, float)
    if z0.shape != (len(SECTIONS[section]),) or not np.all(np.isfinite(z0)):
        raise ValueError(f"z0 must be {len(SECTIONS[section])} finite numbers for the "
                         f"{section} section, got {z0.tolist()}")

    t_start = time.perf_counter()
    u = np.zeros(len(names))  # u = 0 is the start; a value of 0 starts at ZERO_START
    zero_start = {n: jnp.asarray(ZERO_START.get(n, 1.0), jnp.float64) for n in names
                  if float(getattr(params if n in PARAM_NAMES else setpoints, n)) == 0
                  and n not in _LOGISTIC}
    params, setpoints = _apply(zero_start, params, setpoints)
    problem = make_problem(params, setpoints, thresholds, gains=names,
                           objective=objective, section=section, opts=opts, tol=tol,
                           max_newton=max_newton)
    ref = _ref_values(names, params, setpoints)
    aux, grad, dz = _value_and_grad(problem, jnp.asarray(u), jnp.asarray(z0))
    cycle0 = _cycle_from_aux(aux, section, tol)
    if cycle0.result != CycleResult.CONVERGED:
        raise ValueError(f"no cycle to tune from z0: Newton gave {cycle0.result.label} "
                         f"(residual {cycle0.residual:.3g})")
    if not np.isfinite(float(aux.total)):
        raise ValueError(
            "the objective is not finite at the start cycle (residual "
            f"{cycle0.residual:.3g}): the perturbed start of the robustness term falls "
            "within its hops, or the lift-off margin is violated (foot_stuck); lower "
            "the perturbation or drop that term")
    values0 = _float_values(names, ref, params, u)
    speed0 = float(aux.speed)

    opt = optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate)
    state = opt.init(jnp.asarray(u))
    lr = learning_rate
    best = dict(u=u, aux=aux, grad=grad, dz=dz)
    history: list[TuneStep] = []
    limit = iterations if iterations is not None else max_iterations
    converged, reason = False, "max_iterations"

    def certified(a, c):
        """Why the cycle fails the convergence test's gait conditions, or ''."""
        if c.result != CycleResult.CONVERGED:
            return f"Newton {c.result.label}"
        if c.spectral_radius > target_radius:
            return f"max|lambda| {c.spectral_radius:.4f} > {target_radius}"
        track = objective.speed > 0 or keep_certified
        if track and abs(float(a.speed_error)) > speed_tol:
            return f"speed error {float(a.speed_error):+.4f}"
        if objective.posture > 0 and not objective.posture_band.contains(a.posture):
            return "posture outside the band"
        return ""

    def done(a, c):
        ok = not certified(a, c)
        if objective.rough > 0:  # the predicted survival reaches the target
            ok = ok and (math.exp(-objective.rough_steps * float(a.rough_hits))
                         >= objective.rough_target)
        return ok

    if keep_certified and certified(aux, cycle0):
        raise ValueError(f"keep_certified needs a start cycle that meets the convergence "
                         f"test's gait conditions; it does not: {certified(aux, cycle0)}")
    if iterations is None and done(aux, cycle0):
        converged, reason = True, "converged"
        limit = 0
    for it in range(1, limit + 1):
        state.hyperparams["learning_rate"] = jnp.asarray(lr)
        updates, new_state = opt.update(best["grad"], state, jnp.asarray(best["u"]))
        u_new = np.asarray(optax.apply_updates(jnp.asarray(best["u"]), updates))
        # predictor: the IFT tangent of the accepted cycle; Newton corrects from there
        z_pred = np.asarray(best["aux"].z) + np.asarray(best["dz"]) @ (u_new - best["u"])
        a_new, g_new, dz_new = _value_and_grad(problem, jnp.asarray(u_new),
                                               jnp.asarray(z_pred))
        c_new = _cycle_from_aux(a_new, section, tol)
        jump = float(np.max(np.abs(np.asarray(a_new.z) - z_pred)))
        if c_new.result != CycleResult.CONVERGED:
            why = f"rejected: Newton {c_new.result.label}"
        elif not np.isfinite(float(a_new.total)) or not np.all(np.isfinite(g_new)):
            why = "rejected: objective not finite (a fall in the robustness hops?)"
        elif jump > max_jump:
            why = f"rejected: cycle {jump:.3g} away from the prediction"
        elif keep_certified and certified(a_new, c_new):
            why = f"rejected: {certified(a_new, c_new)}"
        else:
            why = "accepted"
        accepted = why == "accepted"
        step = TuneStep(iteration=it, accepted=accepted, reason=why,
                        objective=float(a_new.total),
                        spectral_radius=(c_new.spectral_radius
                                         if c_new.result == CycleResult.CONVERGED
                                         else math.nan),
                        speed=float(a_new.speed),
                        values=_float_values(names, ref, params, u_new),
                        learning_rate=lr,
                        posture=(a_new.posture.as_json() if objective.posture > 0
                                 else None),
                        ground=ground_terms(a_new, objective))
        history.append(step)
        if progress is not None:
            progress(step)
        if accepted:
            best = dict(u=u_new, aux=a_new, grad=g_new, dz=dz_new)
            state = new_state
            lr = min(learning_rate, lr * 1.25)
            if iterations is None and done(a_new, c_new):
                converged, reason = True, "converged"
                break
        else:
            lr *= 0.5
            if lr < learning_rate / 1024:
                reason = "step size collapsed (the cycle is lost in every direction)"
                break
    cycle1 = _cycle_from_aux(best["aux"], section, tol)
    if iterations is not None:
        converged = done(best["aux"], cycle1)
        reason = "iterations"
    values1 = _float_values(names, ref, params, best["u"])
    p1, s1 = _apply({k: jnp.asarray(v) for k, v in values1.items()}, params, setpoints)
    # both cycles carry their posture (`TuneResult.posture_before/after`)
    cycle0 = _with_posture(cycle0, params, setpoints, thresholds, opts, True)
    cycle1 = _with_posture(cycle1, p1, s1, thresholds, opts, True)
    return TuneResult(section=section, names=names, values_before=values0,
                      values_after=values1, cycle_before=cycle0, cycle_after=cycle1,
                      speed_before=speed0, speed_after=float(best["aux"].speed),
                      params=p1, setpoints=s1, history=history, converged=converged,
                      reason=reason, seconds=time.perf_counter() - t_start,
                      objective_before=float(aux.total),
                      ground_before=ground_terms(aux, objective),
                      ground_after=ground_terms(best["aux"], objective))


def make_problem(params=None, setpoints=None, thresholds=None, *, gains, objective=None,
                 section="apex", opts=None, tol=1e-11, max_newton=30) -> _Problem:
    """The tuning problem object (`.terms(u, z0)`, `.value_and_grad(u, z0)`), for
    checks and notebooks."""
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    objective = Objective() if objective is None else objective
    # the compiled program holds every term, each switched by its weight (the weights,
    # the band, the perturbation and the ground's settings are array leaves): no
    # objective recompiles it, only the number of hops and of Gelfand squarings do
    structure = Objective(robustness_hops=objective.robustness_hops,
                          gelfand_squarings=objective.gelfand_squarings)
    names = tuple(gains)
    ref = dict(zip(names, _ref_values(names, params, setpoints), strict=True))
    return _Problem(select=jnp.asarray(_selection(names), jnp.float64),
                    ref=jnp.asarray([ref.get(n, 1.0) for n in TUNABLE], jnp.float64),
                    section=section, objective=structure,
                    opts=SolverOptions() if opts is None else opts, tol=tol,
                    max_newton=max_newton, params=params, setpoints=setpoints,
                    thresholds=Thresholds() if thresholds is None else thresholds,
                    weights=jnp.asarray([getattr(objective, n) for n in WEIGHTS],
                                        jnp.float64),
                    perturbation=jnp.asarray(objective.perturbation, jnp.float64),
                    band=objective.posture_band.as_array(),
                    ground=jnp.asarray([objective.step_height, objective.rough_sigma,
                                        objective.rough_length, objective.rough_steps],
                                       jnp.float64))


__all__ = ["GAIN_NAMES", "STRUCTURAL_ZEROS", "WEIGHTS", "Objective", "TuneAux",
           "TuneResult", "TuneStep", "check_gain_names", "cycle_speed", "evaluate",
           "gelfand_radius", "ground_terms", "make_problem", "mean_speed", "perturb_apex",
           "perturbed_start", "perturbed_survival", "survival_check", "tune_gains"]
