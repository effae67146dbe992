"""A derivative-free global screen of the controller gains, run on the sweep engine.

Gradient tuning (`tuning.tune_gains`) follows one cycle family from where it starts.
From the paper's cycle at (5.0, 0.087) that family folds (a multiplier reaches +1)
before it is stable (docs/tuning.md). The screen looks elsewhere:

1. `screen_gains` draws `n_samples` gain sets from a box (a Latin hypercube, log scale
   for the positive gains) and simulates each from a few upright starts
   (`starts.upright_state` at fractions of the desired speed) for `n_steps` steps, all in
   the lane-refill engine of the sweeps (`engine.run_pool`, every local device). A gain
   set survives when one of its starts completes all `n_steps` steps: it has an
   attractor that catches that start.
2. `screen_cycles` runs Newton from each survivor's last apex state and returns the
   cycles it converges to, with their multipliers, mean speeds and postures, best
   first. Given a posture band, it first drops the survivors whose trunk inclination
   over one return from that apex state (`posture.cycle_posture`) lies outside the
   band widened by `posture_slack`, before Newton runs for them.

Gradient tuning then starts from these cycles (`ultmodel tune --screen N`). Every claim
about a screened or tuned cycle is checked by simulation
(`perturbation.perturbed_survival`).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .cycles import CycleResult, LimitCycle, _map_threads, _with_posture, find_limit_cycle
from .engine import Cells
from .params import (
    PARAM_NAMES,
    THRESHOLD_NAMES,
    Params,
    Setpoints,
    Thresholds,
    validate,
    with_values,
)
from .posture import POSTURE_SCALE, PostureBand, cycle_posture, violation
from .results import Result
from .return_maps import to_section
from .runner import DEFAULT_LANES
from .simulation import default_phi_d
from .solver import SolverOptions
from .starts import upright_state
from .terrain import for_cells as terrain_for_cells

#: the default search box: name -> (low, high, scale). `delta` (the VPP's offset angle
#: from the trunk axis, a controller parameter of Table I, 0 there) is searched over
#: 0 to 60 deg: a first screen at (5.0, 0.087) over -25 to 25 deg (5000 gain sets)
#: found no survivor, and the survivors of a 5 to 55 deg screen all had delta >= 25 deg.
DEFAULT_BOX = {
    "c": (300.0, 20000.0, "log"),  # Nm/rad
    "b": (10.0, 800.0, "log"),  # Nms/rad
    "K": (0.0, 0.6, "linear"),  # rad/(m/s)
    "phi0": (math.radians(55.0), math.radians(88.0), "linear"),
    "d_vpp": (-0.1, 0.7, "linear"),  # m
    "delta": (0.0, math.radians(60.0), "linear"),
    "b_leg": (1.0, 1500.0, "log"),  # N s/m
}
SCALES = ("log", "linear")


@dataclasses.dataclass
class Screen:
    """What `screen_gains` found: per gain set (rows) and start (columns)."""

    box: dict  # name -> (low, high, scale), as checked by `check_box`
    values: dict  # name -> (n_samples,) array
    start_speeds: tuple  # m/s, one per start
    steps: np.ndarray  # (n_samples, n_starts) steps completed
    result: np.ndarray  # (n_samples, n_starts) Result codes
    apex_x: np.ndarray  # (n_samples, n_starts, 10) last apex state
    apex_phi_d: np.ndarray  # (n_samples, n_starts)
    n_steps: int
    seconds: float
    jit_s: float

    @property
    def names(self) -> tuple:
        """The screened gains, in the box's order."""
        return tuple(self.box)

    @property
    def n_samples(self) -> int:
        return self.steps.shape[0]

    def survivors(self) -> np.ndarray:
        """Indices of the gain sets with a start that completed all `n_steps`."""
        return np.flatnonzero(np.any(self.result == Result.COMPLETED, axis=1))

    def gains(self, i: int) -> dict:
        return {n: float(self.values[n][i]) for n in self.names}


@dataclasses.dataclass
class Candidate:
    """A survivor's cycle: its gains, the cycle, its mean speed and the start it came
    from."""

    index: int
    gains: dict
    cycle: LimitCycle
    speed: float

    def as_json(self) -> dict:
        po = self.cycle.posture
        return {"index": self.index, "gains": self.gains,
                "spectral_radius": self.cycle.spectral_radius, "speed": self.speed,
                "z": [float(v) for v in self.cycle.z],
                "posture": None if po is None else po.as_json()}


def check_box(box: dict) -> dict:
    """The box with every entry checked; raises `ValueError` naming the bad entry."""
    from .tuning import TUNABLE

    out = {}
    for name, spec in box.items():
        if name not in PARAM_NAMES or name not in TUNABLE:
            raise ValueError(f"cannot screen {name!r}; allowed: "
                             f"{', '.join(n for n in TUNABLE if n in PARAM_NAMES)}")
        try:
            lo, hi, scale = spec
            lo, hi = float(lo), float(hi)
        except (TypeError, ValueError):
            raise ValueError(f"box entry {name!r} must be (low, high, scale), got "
                             f"{spec!r}") from None
        if scale not in SCALES:
            raise ValueError(f"box entry {name!r}: scale must be one of "
                             f"{', '.join(SCALES)}, got {scale!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"box entry {name!r} needs finite low < high, got "
                             f"({lo}, {hi})")
        if scale == "log" and lo <= 0:
            raise ValueError(f"box entry {name!r}: a log scale needs low > 0, got {lo}")
        for v in (lo, hi):  # both ends must be valid parameter values
            validate(dataclasses.replace(Params(), **{name: jnp.asarray(v)}), Setpoints(),
                     Thresholds())
        out[name] = (lo, hi, scale)
    return out


def sample_box(box: dict, n: int, seed: int = 0) -> dict:
    """A Latin hypercube of `n` points in `box` (each axis cut into `n` strata, one
    point per stratum, strata shuffled independently per axis)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (lo, hi, scale) in box.items():
        q = (rng.permutation(n) + rng.uniform(size=n)) / n
        if scale == "log":
            out[name] = np.exp(np.log(lo) + q * (np.log(hi) - np.log(lo)))
        else:
            out[name] = lo + q * (hi - lo)
    return out


def screen_gains(params: Params | None = None, setpoints: Setpoints | None = None,
                 thresholds: Thresholds | None = None, *,
                 names: Sequence[str] | None = None,
                 box: dict | None = None, n_samples: int = 12000,
                 start_speeds: Sequence[float] = (0.7, 0.85, 1.0, 1.15), seed: int = 0,
                 n_steps: int = 100, lanes: int = DEFAULT_LANES,
                 opts: SolverOptions | None = None,
                 devices=None, progress: bool = False) -> Screen:
    """Screen `n_samples` gain sets of `box` (default `DEFAULT_BOX` restricted to
    `names`, default all of it) at the set-points, `len(start_speeds)` upright starts
    each (at those fractions of `xd_c_des`), `n_steps` steps. The other parameters
    stay at `params`. Runs on every local device, `lanes` lanes each (the compiled
    program depends on the lane count and the solver only)."""
    from .runner import PoolRunner, SweepStats

    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts
    validate(params, setpoints, thresholds)
    if box is None:
        box = {n: DEFAULT_BOX[n] for n in (DEFAULT_BOX if names is None else names)
               if n in DEFAULT_BOX}
        if names is not None and set(names) - set(box):
            raise ValueError(f"no default range to screen {sorted(set(names) - set(box))}; "
                             f"give box=")
    box = check_box(box)
    if not box:
        raise ValueError("the screen needs at least one gain to vary")
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValueError(f"n_samples must be an int >= 1, got {n_samples!r}")
    fr = np.asarray(start_speeds, float)
    if fr.ndim != 1 or fr.size == 0 or not np.all(np.isfinite(fr) & (fr > 0)):
        raise ValueError(f"start_speeds must be fractions > 0 of xd_c_des, got "
                         f"{list(start_speeds)!r}")
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    values = sample_box(box, int(n_samples), seed)
    n_starts = fr.size
    n_cells = int(n_samples) * n_starts
    xd = float(setpoints.xd_c_des)

    def build(idx):  # cell i: gain set i // n_starts, start i % n_starts
        g, k = idx // n_starts, idx % n_starts
        m = len(idx)
        p = dataclasses.replace(params, **{
            f: jnp.asarray(values[f][g]) if f in values
            else jnp.full((m,), float(getattr(params, f))) for f in PARAM_NAMES})
        s = Setpoints(jnp.full((m,), xd), jnp.full((m,), float(setpoints.l0_des)))
        s_start = Setpoints(jnp.asarray(fr[k] * xd), s.l0_des)
        th = Thresholds(**{f: jnp.full((m,), float(getattr(thresholds, f)))
                           for f in THRESHOLD_NAMES},
                        terrain=terrain_for_cells(thresholds.terrain, m))
        x0 = jax.vmap(upright_state)(p, s_start)
        phi = jax.vmap(default_phi_d)(x0, p, s)
        return Cells(p, s, th, x0, phi, jnp.ones((m,), bool))

    runner = PoolRunner(opts, max(2, int(lanes)), devices=devices)
    stats = SweepStats(devices=runner.nd)
    steps = np.zeros(n_cells, np.int32)
    result = np.zeros(n_cells, np.int32)
    apex_x = np.zeros((n_cells, 10))
    apex_phi = np.zeros(n_cells)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_cells, unit="cell", desc="gain screen")
    lock = threading.Lock()
    new = [0]

    def report(ids, res):
        with lock:
            steps[ids], result[ids] = res["steps"], res["result"]
            apex_x[ids], apex_phi[ids] = res["apex_x"], res["apex_phi_d"]
            new[0] += len(ids)

    def tick():
        if bar is not None and new[0]:
            with lock:
                k, new[0] = new[0], 0
                won = np.flatnonzero(result == Result.COMPLETED) // n_starts
            bar.update(k)
            bar.set_postfix(surviving_sets=len(np.unique(won)))

    t = time.perf_counter()
    runner.drive(build, np.arange(n_cells), n_steps, report, stats, tick=tick)
    stats.run_s = time.perf_counter() - t - stats.jit_s - stats.drain_jit_s
    if bar is not None:
        bar.close()
    shape = (int(n_samples), n_starts)
    return Screen(box=box, values=values, start_speeds=tuple(fr * xd),
                  steps=steps.reshape(shape), result=result.reshape(shape),
                  apex_x=apex_x.reshape(shape + (10,)), apex_phi_d=apex_phi.reshape(shape),
                  n_steps=int(n_steps),
                  seconds=stats.jit_s + stats.run_s + stats.drain_jit_s,
                  jit_s=stats.jit_s)


#: rad: how far outside the posture band a survivor may lean and still go on to Newton
#: and the gradient steps (which move the posture by degrees)
POSTURE_SLACK = 0.1


def _widened(band: PostureBand, slack: float) -> PostureBand:
    lim = math.pi / 2 - 1e-9
    return PostureBand(max(band.mean_min - slack, -lim), min(band.mean_max + slack, lim),
                       max(band.theta_min - slack, -lim), min(band.theta_max + slack, lim))


def screen_cycles(screen: Screen, params: Params | None = None,
                  setpoints: Setpoints | None = None, thresholds: Thresholds | None = None,
                  *, max_survivors: int = 64, opts: SolverOptions | None = None,
                  posture: PostureBand | None = None,
                  posture_slack: float = POSTURE_SLACK, threads: int | None = None) -> list:
    """Newton (apex section) from the last apex state of each survivor (at most
    `max_survivors`, those of the slowest start first: a survivor may have several);
    the converged cycles as `Candidate`s, sorted by spectral radius. `posture`: only
    the survivors whose posture over one return from that state lies in the band
    widened by `posture_slack` rad on every side go on to Newton. The survivors run
    side by side in `threads` threads (default: one per CPU core; 1: one after the
    other; the same bits)."""
    from .tuning import cycle_speed

    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts

    def candidate(i):
        k = int(np.flatnonzero(screen.result[i] == Result.COMPLETED)[0])
        gains = screen.gains(int(i))
        p = dataclasses.replace(params, **{n: jnp.asarray(v) for n, v in gains.items()})
        z0 = np.asarray(to_section("apex", jnp.asarray(screen.apex_x[i, k]),
                                   jnp.asarray(screen.apex_phi_d[i, k])))
        if not np.all(np.isfinite(z0)):
            return None
        if posture is not None and not _widened(posture, posture_slack).contains(
                cycle_posture(z0, p, setpoints, thresholds, opts=opts)):
            return None
        cyc = find_limit_cycle(p, setpoints, thresholds, z0=z0, opts=opts)
        if cyc.result != CycleResult.CONVERGED:
            return None
        speed = cycle_speed(cyc.z, p, setpoints, thresholds, opts)
        return Candidate(index=int(i), gains=gains, cycle=cyc, speed=speed)

    # (the survivors side by side, one thread per CPU core: the same bits)
    found = _map_threads(candidate, screen.survivors()[:max_survivors], threads)
    return sorted((c for c in found if c is not None),
                  key=lambda c: c.cycle.spectral_radius)


def screen_and_tune(params: Params, setpoints: Setpoints, thresholds: Thresholds | None
                    = None, *, gains: Sequence[str], objective=None, before=None,
                    n_samples: int = 12000, box: dict | None = None, seed: int = 0,
                    candidates: int = 5, check_steps: int = 100,
                    perturbation: float = 0.075, target_radius: float = 0.9,
                    progress: bool = False, tune_progress=None, log=None,
                    lanes: int = DEFAULT_LANES,
                    posture_slack: float = POSTURE_SLACK, **tune_kw):
    """Screen the gains (`screen_gains` over `box`, default `DEFAULT_BOX` for the
    screenable names in `gains`), find the survivors' cycles (`screen_cycles`), rank
    them (stable first, then the smallest speed error), and tune `gains` by gradient
    (`tuning.tune_gains`) from the best `candidates` of them in turn until one
    converges and survives `check_steps` steps from its apex lowered by
    `perturbation` (`perturbation.perturbed_survival`).

    Returns `(TuneResult or None, summary)`: the first tuned cycle that passed, else
    the best tried (converged first, then the smallest spectral radius); None when no
    survivor had a cycle. `before=(LimitCycle, speed)`, the cycle of `params` itself,
    becomes the result's "before" (default: the screened start's). `summary` (JSON-able)
    holds the screen's counts, the candidates, every tuning tried and its check.
    `progress`: a tqdm bar for the screen; `log(message)`: called with a line per
    tried candidate (the command line passes `print`);
    `tune_progress(TuneStep)`: called after every tuning step. With a posture term in
    the objective, the survivors are filtered by its band (`screen_cycles`,
    `posture_slack`) and the posture's violation joins the ranking."""
    from .perturbation import survival_check
    from .tuning import tune_gains

    thresholds = Thresholds() if thresholds is None else thresholds
    names = [g for g in gains if g in (DEFAULT_BOX if box is None else box)]
    if not names:
        raise ValueError(f"the screen varies gains of {', '.join(DEFAULT_BOX)}; gains "
                         f"names none of them")
    if not (isinstance(candidates, (int, np.integer)) and candidates >= 1):
        raise ValueError(f"candidates must be an int >= 1, got {candidates!r}")
    if box is None:
        box = {n: DEFAULT_BOX[n] for n in names}
    sc = screen_gains(params, setpoints, thresholds, box=box, n_samples=n_samples,
                      seed=seed, progress=progress, lanes=lanes)
    band = None
    if objective is not None and getattr(objective, "posture", 0) > 0:
        band = objective.posture_band
    cands = screen_cycles(sc, params, setpoints, thresholds, posture=band,
                          posture_slack=posture_slack)
    xd = float(setpoints.xd_c_des)

    def rank(c):
        r = max(c.cycle.spectral_radius, target_radius) + abs(c.speed / xd - 1)
        if band is not None and c.cycle.posture is not None:
            r += float(violation(band.as_array(), c.cycle.posture,
                                 smooth=False)) / POSTURE_SCALE**2
        return r

    cands.sort(key=rank)
    summary = {"n_samples": int(n_samples), "names": names, "seed": seed,
               "box": {n: list(v) for n, v in sc.box.items()},
               "start_speeds": list(sc.start_speeds), "seconds": sc.seconds,
               "survivors": len(sc.survivors()), "cycles": len(cands),
               "posture_filter": None if band is None else {
                   **band.as_json(), "slack": posture_slack},
               "candidates": [c.as_json() for c in cands[:candidates]], "tried": []}
    best = None
    for c in cands[:candidates]:
        pc, _, _ = with_values(params, setpoints,
                               **{n: jnp.asarray(v) for n, v in c.gains.items()})
        if log is not None:
            log(f"tuning from screened gain set {c.index}: max|lambda| "
                f"{c.cycle.spectral_radius:.4f}, speed {c.speed:.3f}")
        res = tune_gains(pc, setpoints, thresholds, z0=c.cycle.z, gains=gains,
                         objective=objective, section="apex",
                         target_radius=target_radius, progress=tune_progress, **tune_kw)
        check = None
        if check_steps > 0:
            check = survival_check(res.cycle_after.z, res.params, res.setpoints,
                                   thresholds, fraction=perturbation, n_steps=check_steps)
        ok = res.converged and (check is None or check["steps"] == check_steps)
        summary["tried"].append({"index": c.index, "converged": res.converged,
                                 "stop_reason": res.reason,
                                 "spectral_radius": res.cycle_after.spectral_radius,
                                 "speed": res.speed_after, "check": check,
                                 "seconds": res.seconds})
        key = (ok, res.converged, -res.cycle_after.spectral_radius)
        if best is None or key > best[0]:
            best = (key, res, c)
        if ok:
            break
    if best is None:
        return None, summary
    _, res, c = best
    summary["start"] = c.as_json()
    summary["passed"] = bool(best[0][0])
    if before is not None:
        res = dataclasses.replace(
            res, values_before={n: float(getattr(params if n in PARAM_NAMES
                                                 else setpoints, n)) for n in gains},
            cycle_before=(before[0] if before[0].posture is not None else
                          _with_posture(before[0], params, setpoints, thresholds, None,
                                        True)),
            speed_before=float(before[1]), objective_before=math.nan)
    return res, summary


__all__ = ["DEFAULT_BOX", "POSTURE_SLACK", "Candidate", "Screen", "check_box", "sample_box",
           "screen_and_tune", "screen_cycles", "screen_gains"]
