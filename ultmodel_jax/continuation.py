"""Sensitivities and continuation of limit cycles, by the implicit function theorem.

- `cycle_sensitivity(cycle, name, ...)`: `dz*/dp = (I - DP)^{-1} dP/dp` and the
  multipliers' derivatives `dlambda = u^H (dDP) v / (u^H v)`, with
  `dDP = D^2P[dz*] + d(DP)/dp` by forward-over-forward autodiff (not by unrolling hops);
- `continue_cycle(cycle, name, values, ...)`: natural-parameter continuation (IFT
  tangent predictor, Newton corrector, step halving);
- `continue_grid(cycle, xd_values, l0_values, ...)`: continuation over the set-point
  plane.

Also reachable from `ultmodel_jax.cycles`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .cycles import (
    CycleResult,
    LimitCycle,
    _map_threads,
    _program,
    _solve_newton,
    _thread_count,
    _to_cycle,
)
from .params import (
    PARAM_NAMES,
    SETPOINT_NAMES,
    Params,
    Setpoints,
    Thresholds,
    with_values,
)
from .return_maps import SECTIONS, return_map
from .solver import SolverOptions, with_defaults


def _replace(params, setpoints, name, value):
    """`(params, setpoints)` with `name` (a parameter or set-point) set to `value`."""
    if name not in PARAM_NAMES + SETPOINT_NAMES:
        raise ValueError(f"unknown parameter {name!r}; allowed: "
                         f"{', '.join(PARAM_NAMES + SETPOINT_NAMES)}")
    return with_values(params, setpoints, **{name: value})[:2]


def _ift_tangent(Pz, z, value):
    """`(DP, dz*/dp)` with `dz*/dp = (I - DP)^{-1} dP/dp` (implicit function theorem).
    Both Jacobians from one forward pass over `(z, p)` together (one copy of the map's
    first-order pass in the program, not two)."""
    n = z.shape[0]
    D = jax.jacfwd(lambda w: Pz(w[:n], value + w[n]))(
        jnp.concatenate([z, jnp.zeros((1,), z.dtype)]))
    J, dPdp = D[:, :n], D[:, n]
    return J, jnp.linalg.solve(jnp.eye(n) - J, dPdp)


#: the names a sensitivity or a continuation can follow, in the order of the direction
#: vector of `_at_parameter`'s program
_NAMES = PARAM_NAMES + SETPOINT_NAMES


def _at_parameter(label, body, z, value, name, params, setpoints, thresholds, section,
                  opts):
    """`body(Pz, z, value)` with `Pz(z, v)` the map with parameter `name` at `v`: one
    program per `(label, section, opts)` through `cycles._program`
    (`cycles.TRACES[label]`), for every parameter and set-point: the name enters as a
    direction, a one-hot array argument `e`, and the map takes every parameter `q_i` as
    `q_i + (v - value) e_i` (equal to `q_i` at `v = value`, its derivative in `v` the
    chosen one's; `params` and `setpoints` hold `value` already). A new process loads
    the program whole from the program cache instead of tracing it (the sensitivity's
    about 15 s on this project's machine); names and values are its arguments."""
    def fn(zz, v, e, p, s, t):
        P = return_map(section)

        def Pz(w, vv):
            d = vv - v
            pp, ss = with_values(p, s, **{
                n: getattr(p if n in PARAM_NAMES else s, n) + d * e[i]
                for i, n in enumerate(_NAMES)})[:2]
            return P(w, pp, ss, t, opts).z

        return body(Pz, zz, v)

    e = jnp.asarray([n == name for n in _NAMES], jnp.float64)
    return _program(label, (section, opts), fn,
                    (jnp.asarray(z, jnp.float64), jnp.asarray(value, jnp.float64), e,
                     params, setpoints, thresholds))


def _sensitivity_body(Pz, z, value):
    """`(DP, dz*/dp, dDP/dp)` at the fixed point `z`."""
    J, dz = _ift_tangent(Pz, z, value)
    # total derivative of DP along the fixed point: d/dv DP(z*(v), v)
    dJ = jax.jvp(lambda w, u: jax.jacfwd(Pz, argnums=0)(w, u), (z, value),
                 (dz, jnp.ones_like(value)))[1]
    return J, dz, dJ


def _tangent_body(Pz, z, value):
    """The IFT tangent of the fixed point, `dz*/dp` (the continuation's predictor)."""
    return _ift_tangent(Pz, z, value)[1]


def cycle_sensitivity(cycle: LimitCycle, name: str, params: Params | None = None,
                      setpoints: Setpoints | None = None,
                      thresholds: Thresholds | None = None,
                      opts: SolverOptions | None = None) -> dict:
    """Derivatives of a converged cycle with respect to one parameter or set-point, by
    the implicit function theorem at the fixed point.

    Returns `{"dz": dz*/dp, "dmultipliers": dlambda/dp (complex, in the order of
    cycle.multipliers), "dspectral_radius": d max|lambda| / dp}`. Eigenvalue
    derivatives use `dlambda = u^H dDP v / (u^H v)` (left/right eigenvectors), valid for
    simple eigenvalues."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if cycle.result != CycleResult.CONVERGED:
        raise ValueError("cycle_sensitivity needs a converged cycle")
    p0 = {**{n: params for n in PARAM_NAMES}, **{n: setpoints for n in SETPOINT_NAMES}}
    if name not in p0:
        raise ValueError(f"unknown parameter {name!r}; allowed: {', '.join(p0)}")
    value = jnp.asarray(getattr(p0[name], name), jnp.float64)
    J, dz, dJ = _at_parameter("sensitivity", _sensitivity_body, cycle.z, value, name,
                              params, setpoints, thresholds, cycle.section, opts)
    J, dJ = np.asarray(J), np.asarray(dJ)
    lam, V = np.linalg.eig(J)
    lamL, U = np.linalg.eig(J.T)
    dlam = np.zeros(len(lam), complex)
    for i, li in enumerate(lam):
        j = int(np.argmin(np.abs(lamL - li)))
        u, v = U[:, j], V[:, i]
        dlam[i] = (u @ dJ @ v) / (u @ v)
    order = np.argsort(-np.abs(lam))
    lam, dlam = lam[order], dlam[order]
    # d|lambda_0|/dp for the largest multiplier (the spectral radius)
    drho = float(np.real(np.conj(lam[0]) * dlam[0]) / max(abs(lam[0]), 1e-300))
    return {"dz": np.asarray(dz), "multipliers": lam, "dmultipliers": dlam,
            "dspectral_radius": drho}


def continue_cycle(cycle: LimitCycle, name: str, values, params: Params | None = None,
                   setpoints: Setpoints | None = None,
                   thresholds: Thresholds | None = None,
                   opts: SolverOptions | None = None, tol: float = 1e-11,
                   max_halvings: int = 4) -> list:
    """Follow a converged cycle along `values` of one parameter or set-point (`values`
    in order, starting next to the value in `params`/`setpoints`). Predictor: the
    previous fixed point plus its IFT tangent `dz*/dp` times the step; corrector:
    Newton. A step whose Newton fails is halved (up to `max_halvings` times); the
    continuation stops at the first value it cannot reach. Returns one `LimitCycle`
    per value reached (the last one not converged if it stopped)."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if name not in PARAM_NAMES + SETPOINT_NAMES:
        raise ValueError(f"unknown parameter {name!r}; allowed: "
                         f"{', '.join(PARAM_NAMES + SETPOINT_NAMES)}")
    owner = params if name in PARAM_NAMES else setpoints
    v_prev = float(getattr(owner, name))
    z = jnp.asarray(cycle.z)
    out = []

    def solve(z, v_from, v_to):
        p0, s0 = _replace(params, setpoints, name, jnp.asarray(v_from, jnp.float64))
        dz = _at_parameter("tangent", _tangent_body, z, v_from, name, p0, s0, thresholds,
                           cycle.section, opts)
        p, s = _replace(params, setpoints, name, jnp.asarray(v_to, jnp.float64))
        fp = _solve_newton(z + dz * (v_to - v_from), p, s, thresholds, cycle.section,
                           opts, tol, 30)
        return _to_cycle(fp, cycle.section, tol)

    for v in np.asarray(values, float):
        target = float(v)
        for attempt in range(max_halvings + 1):
            # walk from v_prev to target in 2**attempt equal sub-steps
            n_sub = 2**attempt
            zz, vv, ok = z, v_prev, True
            for k in range(1, n_sub + 1):
                vk = v_prev + (target - v_prev) * k / n_sub
                c = solve(zz, vv, vk)
                if c.result != CycleResult.CONVERGED:
                    ok = False
                    break
                zz, vv = jnp.asarray(c.z), vk
            if ok:
                break
        out.append(c)
        if c.result != CycleResult.CONVERGED:
            break
        z, v_prev = jnp.asarray(c.z), target
    return out


def continue_grid(cycle: LimitCycle, xd_values, l0_values, params: Params | None = None,
                  setpoints: Setpoints | None = None,
                  thresholds: Thresholds | None = None,
                  opts: SolverOptions | None = None, tol: float = 1e-11,
                  threads: int | None = None):
    """Follow a converged cycle over the `(xd_c_des, l0_des)` grid.

    The cycle (computed at `setpoints`) is first continued to the nearest grid point,
    then along `l0_des` through that point's column (both ways), then from each column
    point along `xd_c_des` (both ways), each leg by `continue_cycle` (IFT predictor,
    Newton corrector, step halving); a leg stops where the family is lost (a fold, a
    fall in the cycle or a jump). The legs of each stage run side by side in `threads`
    threads (default: one per CPU core; the same bits as one after the other).
    Returns an `xarray.Dataset` over `(xd_c_des, l0_des)` with `spectral_radius` (NaN
    where no cycle was reached), `stable`, `converged`, `period` and the fixed point
    `z` (section coordinates)."""
    import xarray as xr

    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if cycle.result != CycleResult.CONVERGED:
        raise ValueError("continue_grid needs a converged cycle")
    threads = _thread_count(threads)  # (checked before the first leg runs)
    xs = np.asarray(xd_values, float)
    ls = np.asarray(l0_values, float)
    for name, a in (("xd_values", xs), ("l0_values", ls)):
        if a.ndim != 1 or a.size == 0 or not np.all(np.diff(a) > 0):
            raise ValueError(f"{name} must be a non-empty increasing 1-D sequence")
    n = len(cycle.z)
    Z = np.full((len(xs), len(ls), n), np.nan)
    R = np.full((len(xs), len(ls)), np.nan)
    T = np.full((len(xs), len(ls)), np.nan)

    def put(i, j, c):
        if c.result == CycleResult.CONVERGED:
            Z[i, j], R[i, j], T[i, j] = c.z, c.spectral_radius, c.period
            return True
        return False

    def sp(xd, l0):
        return with_values(params, setpoints, xd_c_des=jnp.asarray(xd, jnp.float64),
                           l0_des=jnp.asarray(l0, jnp.float64))[1]

    def leg(c, name, values, s):
        """Continue `c` (at set-points `s`) along `name` over `values`."""
        if len(values) == 0:
            return []
        return continue_cycle(c, name, values, params, s, thresholds, opts, tol=tol)

    i0 = int(np.argmin(np.abs(xs - float(setpoints.xd_c_des))))
    j0 = int(np.argmin(np.abs(ls - float(setpoints.l0_des))))
    c = cycle
    s = setpoints
    for name, target in (("xd_c_des", xs[i0]), ("l0_des", ls[j0])):
        if float(getattr(s, name)) != target:
            got = leg(c, name, [target], s)
            if not got or got[-1].result != CycleResult.CONVERGED:
                raise ValueError(f"the cycle could not be continued to the grid point "
                                 f"{name} = {target:g}")
            c = got[-1]
        s = sp(target if name == "xd_c_des" else s.xd_c_des,
               target if name == "l0_des" else s.l0_des)
    put(i0, j0, c)
    column = {j0: c}
    # the legs of each stage are independent: they run side by side (`threads`)
    legs = [list(js) for js in (range(j0 + 1, len(ls)), range(j0 - 1, -1, -1))]
    s0 = sp(xs[i0], ls[j0])
    got = _map_threads(lambda js: leg(c, "l0_des", ls[js], s0), legs, threads)
    for js, cs in zip(legs, got, strict=True):
        for j, cj in zip(js, cs, strict=False):
            if put(i0, j, cj):
                column[j] = cj
    rows = [(j, list(is_)) for j in column
            for is_ in (range(i0 + 1, len(xs)), range(i0 - 1, -1, -1))]
    got = _map_threads(lambda r: leg(column[r[0]], "xd_c_des", xs[r[1]],
                                     sp(xs[i0], ls[r[0]])), rows, threads)
    for (j, is_), cs in zip(rows, got, strict=True):
        for i, ci in zip(is_, cs, strict=False):
            put(i, j, ci)
    ok = np.isfinite(R)
    return xr.Dataset(
        {"spectral_radius": (("xd_c_des", "l0_des"), R),
         "converged": (("xd_c_des", "l0_des"), ok),
         "stable": (("xd_c_des", "l0_des"), ok & (np.nan_to_num(R, nan=np.inf) < 1)),
         "period": (("xd_c_des", "l0_des"), T),
         "z": (("xd_c_des", "l0_des", "coordinate"), Z)},
        coords={"xd_c_des": ("xd_c_des", xs, {"units": "m/s"}),
                "l0_des": ("l0_des", ls, {"units": "m"}),
                "coordinate": list(SECTIONS[cycle.section])},
        attrs={"section": cycle.section, "start_xd_c_des": float(setpoints.xd_c_des),
               "start_l0_des": float(setpoints.l0_des)})
