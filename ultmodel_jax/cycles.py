"""Limit cycles: fixed points `z* = P(z*)` of a return map by Newton's method with the
exact Jacobian (forward-mode autodiff through the event-handled solves), their Floquet
multipliers (eigenvalues of `DP(z*)`), and their sensitivities to parameters by the
implicit function theorem.

- `newton_fixed_point(z0, ...)`: `optimistix.Newton` (Jacobian by `jax.jacfwd`, LU
  solve by lineax) from one guess;
- `find_limit_cycle(params, setpoints, z0=... | x0=... | n_starts=...)`: from a guess,
  from the state after simulating some steps, or by a multi-start search (Newton's
  one program from each start);
- `find_cycles(params, setpoints, n_starts=...)`: every distinct cycle of a
  multi-start Newton (one sampler, `_wide_guesses`, serves both searches);
- `cycle_sensitivity`, `continue_cycle`, `continue_grid`: in `continuation` (the
  implicit function theorem), re-exported here.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .params import (
    Params,
    Setpoints,
    Thresholds,
)
from .results import Result
from .return_maps import SECTIONS, return_map, to_section
from .solver import SolverOptions, with_defaults

#: number of multipliers that are structurally zero on each section (the touchdown
#: impact forgets the foot's velocity and height: 3 on the apex section; the other two
#: sections carry no foot state).
STRUCTURAL_ZEROS = {"apex": 3, "touchdown": 0, "liftoff": 0}


class CycleResult(enum.IntEnum):
    CONVERGED = 0
    NOT_CONVERGED = 1  # Newton stopped with |P(z) - z| > tol
    MAP_FAILED = 2  # the return map itself fails at the last iterate (a fall)
    NO_CYCLE_FOUND = 3  # a multi-start search: no start converged (see `failures`)

    @property
    def label(self):
        return self.name.lower()


class FixedPoint(eqx.Module):
    z: jnp.ndarray
    residual: jnp.ndarray  # max |P(z) - z|
    iterations: jnp.ndarray
    jacobian: jnp.ndarray  # DP(z)
    multipliers: jnp.ndarray  # eigenvalues of DP(z), complex
    map_result: jnp.ndarray  # Result of the map at z
    converged: jnp.ndarray  # bool: residual <= tol and the map completed
    period: jnp.ndarray  # s, time from section to section


def _newton(z0, params, setpoints, thresholds, section, opts, tol, max_steps):
    P = return_map(section)

    def F(z, _):
        r = P(z, params, setpoints, thresholds, opts)
        return jnp.where(r.result == Result.COMPLETED, r.z - z, jnp.nan)

    sol = optx.root_find(F, optx.Newton(rtol=tol, atol=tol, linear_solver=lx.LU()),
                         jnp.asarray(z0, jnp.float64), throw=False, max_steps=max_steps)
    z = sol.value
    r = P(z, params, setpoints, thresholds, opts)
    J = jax.jacfwd(lambda zz: P(zz, params, setpoints, thresholds, opts).z)(z)
    return fixed_point_record(z, jnp.max(jnp.abs(r.z - z)), sol.stats["num_steps"], J,
                              r.result, r.period, tol)


def fixed_point_record(z, residual, iterations, J, map_result, period, tol):
    """A `FixedPoint` with its multipliers and the convergence verdict
    (`|P(z) - z| <= 10 tol` and the map completed)."""
    return FixedPoint(z=z, residual=residual, iterations=iterations, jacobian=J,
                      multipliers=jnp.linalg.eigvals(J), map_result=map_result,
                      converged=(residual <= 10 * tol) & (map_result == Result.COMPLETED),
                      period=period)


@eqx.filter_jit
def newton_fixed_point(z0, params: Params | None = None, setpoints: Setpoints | None = None,
                       thresholds: Thresholds | None = None, *, section: str = "apex",
                       opts: SolverOptions | None = None, tol: float = 1e-11,
                       max_steps: int = 30) -> FixedPoint:
    """Solve `P(z) = z` by Newton from `z0` (converged: `|P(z) - z| <= 10 tol`)."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    return _newton(z0, params, setpoints, thresholds, section, opts, tol, max_steps)


# The library's own Newton calls (`find_limit_cycle`, `find_cycles`, continuation) run
# one jitted program per static configuration (section, solver options, tolerance,
# step limit), counted in `TRACES` (tests: new values never retrace), and loaded
# whole from the program cache where it has them (`LOADS`). The caches can store them
# because the package runs equinox's checks as NaNs (`EQX_ON_ERROR=nan`, set on
# import): with equinox's default, the derivative of diffrax's event root finder holds
# two Python callbacks, and no cache stores a program with callbacks
# (docs/developer.md).
#: how often each program was traced (in this process)
TRACES = {"newton": 0, "posture": 0, "effort": 0, "speed": 0,
          "rough_hits": 0, "tune_objective": 0, "sensitivity": 0, "tangent": 0}
#: how often each program was loaded whole from the program cache (no tracing)
LOADS = {name: 0 for name in TRACES}
_JITTED = {}  # (name, static configuration) -> jitted function
_COMPILED = {}  # (name, static, argument tree and types) -> compiled program
_SIG_LOCKS = {}  # the same keys -> the lock its first compile holds
_LOCK = threading.Lock()


def _program(name, static, fn, args):
    """`fn(*args)` through one `jax.jit` per `(name, static)`, compiled once per
    argument structure and types, and through the program cache
    (`compile_cache.compile_program`) when it is on: a process that finds the program
    there loads it without tracing (tracing Newton takes about 10 s, more than the
    rest of a warm `ultmodel fixed-point`). Inside a transformation (tracer
    arguments) the jitted function is called as it is."""
    from . import compile_cache

    with _LOCK:
        jitted = _JITTED.get((name, static))
        if jitted is None:
            def traced(*a):
                TRACES[name] += 1
                return fn(*a)

            # (JAX's compile logs and profiles name the program after it)
            traced.__name__ = traced.__qualname__ = name
            jitted = _JITTED[(name, static)] = jax.jit(traced)
    leaves, tree = jax.tree_util.tree_flatten(args)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return jitted(*args)
    leaves = [jnp.asarray(leaf) for leaf in leaves]
    args = jax.tree_util.tree_unflatten(tree, leaves)
    devices = {d for leaf in leaves if leaf.committed for d in leaf.devices()}
    if len(devices) > 1:
        return jitted(*args)
    device = devices.pop() if devices else jax.devices()[0]
    sig = (name, static, tree, device.id,
           tuple((leaf.shape, str(leaf.dtype), leaf.weak_type) for leaf in leaves))
    compiled = _COMPILED.get(sig)
    if compiled is None:
        # (threads that ask for one program at once, the multi-start search's or the
        # continuation's: one compiles or loads it, the others wait for it)
        with _LOCK:
            sig_lock = _SIG_LOCKS.setdefault(sig, threading.Lock())
        with sig_lock:
            compiled = _COMPILED.get(sig)
            if compiled is None:
                # (a static part without a stable text, an object shown by its
                # address: no disk cache)
                compiled, loaded = compile_cache.compile_program(
                    f"cycles.{name}", jitted, args, device,
                    compile_cache.stable_text(static), disk=" at 0x" not in repr(static))
                with _LOCK:
                    LOADS[name] += loaded
                    _COMPILED[sig] = compiled
    return compiled(*args)


def _solve_newton(z0, params, setpoints, thresholds, section, opts, tol, max_steps):
    """`newton_fixed_point` for the library's calls (see `_program`)."""
    static = (section, opts, float(tol), int(max_steps))
    return _program("newton", static,
                    lambda z, p, s, t: _newton(z, p, s, t, *static),
                    (jnp.asarray(z0, jnp.float64), params, setpoints, thresholds))


def _solve_multi_newton(Z0, params, setpoints, thresholds, section, opts, tol,
                        max_steps, threads=None):
    """Newton from every row of `Z0`, each through Newton's one program
    (`_solve_newton`); the results stacked row by row. One program for any number of
    starts, and the one a single solve uses, so a search compiles nothing that
    `find_limit_cycle` from a guess has not. The starts run in `threads` threads
    (`_map_threads`; default: one per CPU core this process may use; 1: one after the
    other; the first to ask for the program compiles or loads it, `_program`): JAX
    runs a compiled program without holding Python's lock, so the solves run side by
    side, with the same bits as one after the other (the 64 starts of `ultmodel
    fixed-point` in 0.51 of the time on 2 cores, `sweeps/threads_benchmark.py`).
    (It ran as a program of its own, the solves in a `lax.map`: as long to compile as
    Newton's, and compiled anew for each number of starts; `jax.vmap` is no option:
    batched, a `cond` inside the solves runs both of its branches for every start,
    and with the return maps' segments in a `lax.scan` a branch not taken handed
    non-finite values to a linear solve inside the derivative of diffrax's event root
    finder, whose check then raised.)"""
    def solve(z):
        return jax.block_until_ready(
            _solve_newton(z, params, setpoints, thresholds, section, opts, tol,
                          max_steps))

    fps = _map_threads(solve, np.asarray(Z0, np.float64), threads)
    return jax.tree_util.tree_map(lambda *a: np.stack(a), *fps)


def _thread_count(threads) -> int:
    """`threads` as a count (None: one per CPU core this process may use)."""
    from .runner import cpu_cores

    n = cpu_cores() if threads is None else int(threads)
    if n < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    return n


def _map_threads(fn, items, threads=None) -> list:
    """`[fn(item) for item in items]`, run in `threads` threads (default: one per CPU
    core this process may use; 1: in this thread, one after the other), the results
    in the order of `items`. For compiled programs (`_program`), which JAX runs
    without holding Python's lock. Interrupted, the items not yet begun are dropped,
    not waited for."""
    items = list(items)
    threads = _thread_count(threads)
    if threads == 1 or len(items) < 2:
        return [fn(a) for a in items]
    ex = concurrent.futures.ThreadPoolExecutor(min(threads, len(items)),
                                               thread_name_prefix="ultmodel")
    try:
        return list(ex.map(fn, items))
    finally:
        ex.shutdown(wait=False, cancel_futures=True)


@dataclasses.dataclass
class LimitCycle:
    """A limit cycle (or the best attempt) with its stability verdict."""

    section: str
    coordinates: tuple
    z: np.ndarray
    residual: float
    iterations: int
    multipliers: np.ndarray  # complex, sorted by decreasing modulus
    jacobian: np.ndarray
    period: float
    result: CycleResult
    structural_zeros: int  # multipliers that are 0 by construction on this section
    tol: float
    # a multi-start search's starts that did not converge, by why: the return map's
    # result label (a fall at the last iterate) or "newton_not_converged"
    failures: dict | None = None
    # trunk inclination over the period (`posture.Posture`), where computed
    posture: object | None = None

    @property
    def most_common_failure(self) -> tuple[str, int] | None:
        if not self.failures:
            return None
        return max(self.failures.items(), key=lambda kv: kv[1])

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(self.multipliers)))

    @property
    def stable(self) -> bool:
        return self.result == CycleResult.CONVERGED and self.spectral_radius < 1.0

    def as_json(self) -> dict:
        return {
            "section": self.section,
            "coordinates": list(self.coordinates),
            "z": [float(v) for v in self.z],
            "residual": self.residual,
            "iterations": self.iterations,
            "multipliers": [[float(m.real), float(m.imag)] for m in self.multipliers],
            "structural_zeros": self.structural_zeros,
            "spectral_radius": self.spectral_radius,
            "jacobian": np.asarray(self.jacobian).tolist(),
            "period": self.period,
            "stable": self.stable,
            "result": self.result.label,
            "failures": self.failures,
            "posture": None if self.posture is None else self.posture.as_json(),
        }


def _to_cycle(fp: FixedPoint, section: str, tol: float) -> LimitCycle:
    mult = np.asarray(fp.multipliers)
    mult = mult[np.argsort(-np.abs(mult))]
    if bool(fp.converged):
        res = CycleResult.CONVERGED
    elif int(fp.map_result) != Result.COMPLETED:
        res = CycleResult.MAP_FAILED
    else:
        res = CycleResult.NOT_CONVERGED
    return LimitCycle(section=section, coordinates=SECTIONS[section],
                      z=np.asarray(fp.z), residual=float(fp.residual),
                      iterations=int(fp.iterations), multipliers=mult,
                      jacobian=np.asarray(fp.jacobian), period=float(fp.period),
                      result=res, structural_zeros=STRUCTURAL_ZEROS[section], tol=tol)


def find_limit_cycle(params: Params | None = None, setpoints: Setpoints | None = None,
                     thresholds: Thresholds | None = None, *, section: str = "apex",
                     z0=None, x0=None, phi_d0=None, warmup_steps: int = 3,
                     n_starts: int = 32, seed: int = 0, tol: float = 1e-11,
                     max_steps: int = 30, opts: SolverOptions | None = None,
                     posture: bool = True) -> LimitCycle:
    """A limit cycle of the return map on `section`.

    Starts: `z0` (section coordinates); else `x0` (a flight state), simulated for
    `warmup_steps` steps and taken at its last section crossing; else a
    multi-start Newton from `n_starts` wide random apex guesses (`find_cycles`),
    the converged cycle with the smallest spectral radius (on another section: that
    cycle carried there by one step, then Newton there); when no start converged, a
    result `NO_CYCLE_FOUND` with NaN numbers and `failures` (why the starts failed).
    Converged means `|P(z) - z| <= 10 tol` (default 1e-10). `posture`: a converged
    cycle carries its trunk inclination over the period (`LimitCycle.posture`,
    `posture.cycle_posture`; one more compiled program)."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if section not in SECTIONS:
        raise ValueError(f"unknown section {section!r}; allowed: {', '.join(SECTIONS)}")
    if z0 is not None:
        z0 = np.asarray(z0, float)
        if z0.shape != (len(SECTIONS[section]),) or not np.all(np.isfinite(z0)):
            raise ValueError(f"z0 must be {len(SECTIONS[section])} finite numbers for "
                             f"the {section} section, got {z0.tolist()}")
    elif x0 is not None:
        from .simulation import simulate

        sim = simulate(x0, params, setpoints, n_steps=warmup_steps, phi_d0=phi_d0,
                       thresholds=thresholds, opts=opts)
        ev = {"apex": sim.apex, "touchdown": sim.touchdown, "liftoff": sim.liftoff}[
            section]
        valid = np.flatnonzero(np.asarray(ev.valid))
        if valid.size == 0:
            raise ValueError(f"the warm-up simulation never reached the {section} "
                             f"section ({Result(int(sim.result)).label})")
        k = valid[-1]
        z0 = np.asarray(to_section(section, jnp.asarray(ev.state[k]), ev.phi_d[k]))
    else:
        # the multi-start search (`find_cycles`: wide guesses) runs on the apex section;
        # for another section, its best apex cycle is carried to that section and
        # Newton runs there
        found, failures = _search(params, setpoints, thresholds, n_starts, seed, (), tol,
                                  max_steps, opts)
        if not found:
            n = len(SECTIONS[section])
            nan = np.full(n, np.nan)
            return LimitCycle(section=section, coordinates=SECTIONS[section], z=nan,
                              residual=float("nan"), iterations=0,
                              multipliers=nan.astype(complex),
                              jacobian=np.full((n, n), np.nan), period=float("nan"),
                              result=CycleResult.NO_CYCLE_FOUND,
                              structural_zeros=STRUCTURAL_ZEROS[section], tol=tol,
                              failures=failures)
        best = found[0]
        if section == "apex":
            return _with_posture(best, params, setpoints, thresholds, opts, posture)
        from .return_maps import apex_to_state

        x, phi_d = apex_to_state(jnp.asarray(best.z))
        return find_limit_cycle(params, setpoints, thresholds, section=section,
                                x0=np.asarray(x), phi_d0=float(phi_d), warmup_steps=1,
                                tol=tol, max_steps=max_steps, opts=opts,
                                posture=posture)
    fp = _solve_newton(z0, params, setpoints, thresholds, section, opts, tol, max_steps)
    return _with_posture(_to_cycle(fp, section, tol), params, setpoints, thresholds, opts,
                         posture)


def _with_posture(c: LimitCycle, params, setpoints, thresholds, opts, posture):
    """`c` with its posture (`posture.cycle_posture`) where it converged and
    `posture` is True."""
    if not posture or c.result != CycleResult.CONVERGED:
        return c
    from .posture import cycle_posture

    return dataclasses.replace(c, posture=cycle_posture(
        c.z, params, setpoints, thresholds, section=c.section, opts=opts))


def _wide_guesses(n, params, setpoints, rng):
    """Apex-like guesses over a wide range of speeds (1 m/s to 1.1 xd_c_des), leg
    lengths near the swing rest length `l0 - l0_des`, foot heights and rates."""
    xd_des, l0d = float(setpoints.xd_c_des), float(setpoints.l0_des)
    out = []
    for _ in range(n):
        v = rng.uniform(1.0, max(1.1 * xd_des, 1.5))
        l = float(params.l0) - l0d + rng.uniform(-0.04, 0.03)
        phi = rng.uniform(1.1, 1.5)
        y_f = rng.uniform(0.0, 0.15)
        phi_d = float(params.phi0) + float(params.K) * (xd_des - v)
        out.append([l * np.sin(phi) + y_f + float(params.d) + rng.uniform(-0.02, 0.05),
                    0.9 * l * np.cos(phi), y_f, rng.uniform(-0.2, 0.2), v,
                    v + rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-2, 2),
                    phi_d])
    return np.asarray(out)


def find_cycles(params: Params | None = None, setpoints: Setpoints | None = None,
                thresholds: Thresholds | None = None, *, n_starts: int = 64,
                seed: int = 0, guesses=(), tol: float = 1e-11, max_steps: int = 30,
                opts: SolverOptions | None = None) -> list:
    """All distinct converged apex cycles a multi-start Newton finds from
    `n_starts` wide random guesses (plus any given `guesses`), sorted by spectral
    radius (may be empty)."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    return _search(params, setpoints, thresholds, n_starts, seed, guesses, tol, max_steps,
                   opts)[0]


def _search(params, setpoints, thresholds, n_starts, seed, guesses, tol, max_steps, opts):
    """`(cycles, failures)`: `find_cycles`' list, and the starts that did not converge
    counted by why (the map's result label at the last iterate, or
    "newton_not_converged")."""
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds, opts)
    if int(n_starts) < 0 or (int(n_starts) == 0 and not len(guesses)):
        raise ValueError(f"n_starts must be at least 1 (or 0 with guesses), got {n_starts}")
    Z0 = _wide_guesses(n_starts, params, setpoints, np.random.default_rng(seed)).reshape(
        -1, 9)
    if len(guesses):
        Z0 = np.concatenate([np.asarray(guesses, float).reshape(-1, 9), Z0])
    fps = _solve_multi_newton(Z0, params, setpoints, thresholds, "apex", opts, tol,
                              max_steps)
    out = []
    conv = np.asarray(fps.converged)
    for i in np.flatnonzero(conv):
        c = _to_cycle(jax.tree_util.tree_map(lambda a, i=i: a[i], fps), "apex", tol)
        if all(np.max(np.abs(c.z - o.z)) > 1e-6 for o in out):
            out.append(c)
    failures = {}
    for code in np.asarray(fps.map_result)[~conv]:
        why = ("newton_not_converged" if int(code) == Result.COMPLETED
               else Result(int(code)).label)
        failures[why] = failures.get(why, 0) + 1
    return sorted(out, key=lambda c: c.spectral_radius), failures


# sensitivities and continuation live in their own module; re-exported here
from .continuation import (  # noqa: E402
    continue_cycle as continue_cycle,
)
from .continuation import (  # noqa: E402
    continue_grid as continue_grid,
)
from .continuation import (  # noqa: E402
    cycle_sensitivity as cycle_sensitivity,
)
