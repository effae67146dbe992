"""The stable-gait atlas: a certified gait, with its gains, for every set-point of a grid.

`atlas(AtlasSpec(...), out=...)` (command line: `ultmodel atlas`) walks a grid of
set-points `(xd_c_des, l0_des)` outward from seed cells by continuation:

1. Seeds: the gain presets (`presets.PRESETS`) whose certified set-point lies in the
   grid, each at its nearest cell.
2. Waves: a cell's wave is its grid distance (4-neighbour steps) from the nearest seed
   cell. Cells are solved wave by wave; a cell of wave `k` starts from the certified
   cells of wave `k - 1` next to it (their gains and cycles; the one with the smallest
   max |lambda| first, at most `max_starts` of them). Then passes: each retries every
   uncertified cell next to a certified cell it has not started from, from the records
   as they stood at the end of the pass before, until no such cell is left (a cell
   starts as soon as its neighbours have ended the wave or pass before). A cell
   depends only on earlier waves and passes, so a resumed run gives the same file.
3. From a start (gains `g`, cycle `z` at set-point `s0`) to the cell's set-point `s`:
   the path `s0 -> s` is cut into `n` equal steps (`n = 1`, then `subdivisions`); at
   each, Newton from the last cycle with the gains so far, then gradient steps on the
   gains (`tuning.tune_gains`: stability and speed terms, plus the posture term when a
   band is given) where the cycle is not stable or its speed misses `xd_c_des` (and,
   with a band, always at the end: the posture is tested at certification); where
   the end's gait is stable and on speed but falls from the -7.5 % start, gradient
   steps with the robustness term too (`Objective.robustness`; `_robust`: rounds of
   `ROBUST_ROUND` steps, certified after each, up to `max_tune` steps).
4. Certification, independent of the optimiser (`certify`): Newton anew from the found
   cycle with the found gains, residual <= 1e-9, max |lambda| <= 0.9, mean speed within
   2 % of `xd_c_des`, 100 steps survived from the apex lowered by 7.5 % in a separate
   simulation, and, when asked, the posture inside the band.

Each certified cell also carries its robustness (`perturbed_steps`, `max_drop`: the
largest apex-height drop survived for 100 steps, by a batched bisection up to 20 %
(`fill_drop`); `basin_fraction`: the fraction of the basin box of
`perturbation.basin_fraction` that survives 100 steps (`fill_basin`); both for all
certified cells together on the sweep engine) and effort
(`effort.Effort`). Progress: one JSON record per finished cell in `OUT.parts/`
(atomic writes); the same command resumes; the netCDF file is written atomically at
the end (docs/atlas.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys

import numpy as np

from .params import Params, Setpoints, Thresholds, as_dict, validate
from .perturbation import BASIN_BOX, BASIN_POINTS, DROP_POINTS, DROP_ROUNDS, MAX_DROP
from .posture import PostureBand
from .return_maps import SECTIONS
from .runner import DEFAULT_LANES
from .solver import SolverOptions

#: why a cell has no certified gait (CF flag_values / flag_meanings of `status`)
STATUS = {
    0: "certified",
    1: "no_cycle",  # Newton did not converge from any start
    2: "unstable",  # a cycle, max |lambda| > radius
    3: "speed_error",  # a stable cycle, mean speed off by more than speed_tol
    4: "falls",  # stable and on speed, but falls within 100 steps from -7.5 %
    5: "posture",  # certified otherwise, posture outside the band
    6: "no_start",  # no certified neighbour in the wave before (nor a seed)
    7: "error",  # an exception inside the cell's solve (message in the log)
    8: "not_run",
}
CODE = {v: k for k, v in STATUS.items()}

GAINS = ("c", "b", "K", "phi0", "d_vpp", "delta", "b_leg")
RESIDUAL_TOL = 1e-9
RADIUS = 0.9
SPEED_TOL = 0.02
FRACTION = 0.075
N_STEPS = 100
ROBUST_ROUND = 10  # robustness-stage gradient steps between certifications
#: screened gain sets tuned in turn per cell by the screen pass (`screen_cell`)
SCREEN_CANDIDATES = 3
#: `max_drop`'s bracket width at most (`perturbation.largest_survived`)
DROP_RESOLUTION = ((MAX_DROP - FRACTION) / DROP_POINTS
                   / (DROP_POINTS + 1) ** (DROP_ROUNDS - 1))


@dataclasses.dataclass(frozen=True)
class AtlasSpec:
    """Everything that defines an atlas (and so its file)."""

    xd_c_des: tuple
    l0_des: tuple
    # body (and the gains of the cells' starts); factories: no JAX array at import
    params: Params = dataclasses.field(default_factory=Params)
    thresholds: Thresholds = dataclasses.field(default_factory=Thresholds)
    gains: tuple = GAINS  # the gains tuned
    seeds: tuple = ()  # preset names (empty: every preset certified in the grid)
    posture: PostureBand | None = None  # certify the posture too (None: report only)
    max_tune: int = 60  # gradient steps per tuning run
    max_starts: int = 2  # neighbours tried per cell
    subdivisions: int = 3  # steps from a neighbour's set-point when one step fails
    basin_points: int = BASIN_POINTS  # per axis of the basin box (perturbation.BASIN_BOX)
    basin_lanes: int = DEFAULT_LANES  # sweep-engine lanes per device for the basin,
    # max_drop and the screen (the sweeps' default: their programs; results do not
    # depend on it)
    opts: SolverOptions = dataclasses.field(default_factory=SolverOptions)
    # uneven ground (docs/uneven.md) for the certified cells: max_step_down/up and
    # rough_survival at `rough_sigma` m over `rough_seeds` grounds (off by default)
    uneven: bool = False
    rough_sigma: float = 0.001
    rough_seeds: int = 50
    # the global gain screen where continuation failed (`screen_cell`): gain sets
    # screened per cell, 0: off
    screen: int = 0

    def __post_init__(self):
        from .tuning import check_gain_names

        for name in ("xd_c_des", "l0_des"):
            v = np.asarray(getattr(self, name), float)
            if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
                raise ValueError(f"atlas axis {name} must be a non-empty list of finite "
                                 f"numbers")
            if v.size > 1 and not np.all(np.diff(v) > 0):
                raise ValueError(f"atlas axis {name} must be strictly increasing")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        bad = [v for v in self.l0_des if not 0.0 <= v < float(self.params.l0)]
        if bad:
            raise ValueError(f"atlas axis l0_des must lie in [0, l0) = [0, "
                             f"{float(self.params.l0)}) m, got {bad}")
        names = check_gain_names(self.gains)
        if any(n not in GAINS for n in names):
            raise ValueError(f"atlas gains must be controller gains ({', '.join(GAINS)}), "
                             f"got {', '.join(names)}")
        object.__setattr__(self, "gains", names)
        from .presets import PRESETS, get

        for s in self.seeds:
            if get(s).setpoint is None:
                raise ValueError(f"preset {s!r} has no certified gait to start from; "
                                 f"seeds: " + ", ".join(
                                     n for n, p in PRESETS.items() if p.setpoint))
        if not self.seeds:
            object.__setattr__(self, "seeds", tuple(
                n for n, p in PRESETS.items() if p.setpoint is not None))
        for name in ("max_tune", "max_starts", "subdivisions", "basin_lanes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if not (isinstance(self.screen, int) and self.screen >= 0):
            raise ValueError(f"screen must be an int >= 0 (gain sets screened per cell; "
                             f"0: no screen), got {self.screen!r}")
        if not (isinstance(self.rough_seeds, int) and self.rough_seeds >= 1):
            raise ValueError(f"rough_seeds must be an int >= 1, got {self.rough_seeds!r}")
        if not (math.isfinite(self.rough_sigma) and self.rough_sigma > 0):
            raise ValueError(f"rough_sigma must be > 0 m, got {self.rough_sigma!r}")
        if not (isinstance(self.basin_points, int) and self.basin_points >= 2):
            raise ValueError(f"basin_points must be an int >= 2, got {self.basin_points!r}")
        validate(self.params, Setpoints(), self.thresholds)

    @property
    def shape(self):
        return (len(self.xd_c_des), len(self.l0_des))

    def config(self) -> dict:
        """What a resumed run must share with the run it resumes (JSON)."""
        p = as_dict(self.params, Setpoints(), self.thresholds)
        return {"xd_c_des": list(self.xd_c_des), "l0_des": list(self.l0_des),
                "params": {k: v for k, v in p.items() if k not in ("xd_c_des", "l0_des")},
                "gains": list(self.gains), "seeds": list(self.seeds),
                "posture": None if self.posture is None else dataclasses.asdict(
                    self.posture),
                "max_tune": self.max_tune, "max_starts": self.max_starts,
                "subdivisions": self.subdivisions, "basin_points": self.basin_points,
                "max_drop": {"max": MAX_DROP, "points": DROP_POINTS,
                             "rounds": DROP_ROUNDS},
                "opts": self.opts.describe(),
                # only when on: files written without it keep their configuration
                **({"uneven": {"rough_sigma": self.rough_sigma,
                               "rough_seeds": self.rough_seeds}} if self.uneven else {}),
                **({"screen": {"samples": self.screen, "candidates": SCREEN_CANDIDATES}}
                   if self.screen else {})}


# ---------------------------------------------------------------- one cell


def _params(base: Params, gains: dict) -> Params:
    return dataclasses.replace(base, **{k: float(v) for k, v in gains.items()})


def _survives(z, params, setpoints, thresholds, opts, fraction) -> int:
    from .perturbation import perturbed_survival

    sim = perturbed_survival(np.asarray(z), params, setpoints, thresholds,
                             fraction=fraction, n_steps=N_STEPS, opts=opts)
    return int(sim.steps_completed)


def certify(params: Params, setpoints: Setpoints, thresholds: Thresholds | None = None,
            *, z0, opts: SolverOptions | None = None, posture: PostureBand | None = None,
            robustness: bool = True, drop: bool = True) -> dict:
    """Verify a gait from scratch: Newton from `z0` with these gains, then the checks
    of the module docstring. Returns the cell's record (JSON-ready): `status`
    (a `STATUS` label), the cycle and, where certified and `robustness`, its effort
    and (with `drop`) `max_drop` (`perturbation.max_drop` on the sweep engine; the
    atlas computes it, and `basin_fraction`, for all its certified cells together:
    `fill_drop`, `fill_basin`)."""
    from .cycles import CycleResult, find_limit_cycle
    from .effort import cycle_effort
    from .perturbation import max_drops
    from .tuning import cycle_speed

    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts
    c = find_limit_cycle(params, setpoints, thresholds, z0=np.asarray(z0, float),
                         posture=True, opts=opts)
    rec = {"gains": {n: float(getattr(params, n)) for n in GAINS},
           "residual": c.residual, "z": [float(v) for v in c.z],
           "multipliers": [[float(m.real), float(m.imag)] for m in c.multipliers],
           "max_abs_multiplier": c.spectral_radius, "period": c.period}
    if c.result != CycleResult.CONVERGED or not c.residual <= RESIDUAL_TOL:
        rec["status"] = "no_cycle"
        return rec
    xd = float(setpoints.xd_c_des)
    speed = float(cycle_speed(c.z, params, setpoints, thresholds, opts))
    rec.update(mean_speed=speed, speed_error=(speed - xd) / xd,
               step_length=speed * c.period, **c.posture.as_json())
    rec["perturbed_steps"] = _survives(c.z, params, setpoints, thresholds, opts, FRACTION)
    in_band = posture is None or posture.contains(c.posture)
    if c.spectral_radius > RADIUS:
        rec["status"] = "unstable"
    elif abs(rec["speed_error"]) > SPEED_TOL:
        rec["status"] = "speed_error"
    elif rec["perturbed_steps"] < N_STEPS:
        rec["status"] = "falls"
    elif not in_band:
        rec["status"] = "posture"
    else:
        rec["status"] = "certified"
    if rec["status"] == "certified" and robustness:
        if drop:
            rec["max_drop"] = _drop_value(max_drops([(c.z, params, setpoints)],
                                                    thresholds, known=FRACTION)[0])
        rec.update(cycle_effort(c.z, params, setpoints, thresholds, opts=opts).as_json())
    return rec


def _objective(band, robustness=False):
    """Stability and speed terms; the posture term with a band; the robustness term
    (the apex lowered by 7.5 %, 3 hops) when asked."""
    from .tuning import Objective

    kw = {"robustness": 1.0} if robustness else {}
    if band is None:
        return Objective(stability=1.0, speed=1.0, **kw)
    return Objective(stability=1.0, speed=1.0, posture=1.0, posture_band=band, **kw)


def _missing(spec: AtlasSpec, records: dict, key: str):
    """`(keys, gaits)` of the certified records without `key`: their cells and
    `(z, params, setpoints)` each."""
    keys = [k for k, r in sorted(records.items())
            if r["status"] == "certified" and key not in r]
    gaits = [(np.asarray(records[k]["z"], float), _params(spec.params, records[k]["gains"]),
              Setpoints(spec.xd_c_des[k[0]], spec.l0_des[k[1]])) for k in keys]
    return keys, gaits


def _drop_value(d: dict) -> float:
    """`max_drop` of a record from `perturbation.max_drops`' answer: 0 where the
    engine's run from the 7.5 % drop fell (`base_falls`: the certifying simulation and
    the engine disagree at the boundary)."""
    return 0.0 if d["base_falls"] else float(d["drop"])


def _fill(spec: AtlasSpec, records: dict, key: str, log, what, compute) -> dict:
    """Add `compute(gaits)` (one dict of new fields per gait) to every certified record
    without `key` (`_missing`), logging `what(number of cells)` first; returns the
    records, updated."""
    keys, gaits = _missing(spec, records, key)
    if not keys:
        return records
    if log is not None:
        log(what(len(keys)))
    out = dict(records)
    for k, fields in zip(keys, compute(gaits), strict=True):
        out[k] = dict(records[k], **fields)
    return out


def fill_drop(spec: AtlasSpec, records: dict, log=None) -> dict:
    """`max_drop` for every certified record that lacks it: the batched bisection of
    `perturbation.max_drops` from the 7.5 % drop (known to be survived) up to
    `MAX_DROP`, every round for all cells in one run of the sweep engine; returns the
    records, updated."""
    from .perturbation import max_drops

    def compute(gaits):
        drops = max_drops(gaits, spec.thresholds, known=FRACTION, max_drop=MAX_DROP,
                          n_steps=N_STEPS, lanes=spec.basin_lanes)
        for d in drops:
            if d["base_falls"] and log is not None:
                log(f"max_drop: a cell fell on the engine from the 7.5 % drop "
                    f"({d['first_fall']}); max_drop 0")
        return [{"max_drop": _drop_value(d)} for d in drops]

    return _fill(spec, records, "max_drop", log, lambda n: (
        f"max_drop: {n} certified cells, {DROP_ROUNDS} rounds of {DROP_POINTS} drops "
        f"each, {N_STEPS} steps, on the sweep engine"), compute)


def fill_basin(spec: AtlasSpec, records: dict, log=None) -> dict:
    """`basin_fraction` for every certified record that lacks it, all in one run of
    the sweep engine (`perturbation.basin_fractions`); returns the records, updated."""
    from .perturbation import basin_fractions

    def compute(gaits):
        fr = basin_fractions(gaits, spec.thresholds, points=spec.basin_points,
                             n_steps=N_STEPS, lanes=spec.basin_lanes)
        return [{"basin_fraction": float(f)} for f in fr]

    return _fill(spec, records, "basin_fraction", log, lambda n: (
        f"basin: {n} certified cells, {spec.basin_points}**3 starts each, {N_STEPS} "
        f"steps, one run of the sweep engine"), compute)


def fill_uneven(spec: AtlasSpec, records: dict, log=None, *, n_steps: int = N_STEPS,
                points: int = 15, rounds: int = 2, lanes: int = 64) -> dict:
    """`max_step_down`, `max_step_up` (m, `uneven.max_steps`, up to
    `uneven.STEP_MAX`) and `rough_survival` (`uneven.rough_survivals` at
    `spec.rough_sigma` over `spec.rough_seeds` grounds of 0.3 m pieces) for every
    certified record that lacks them, all cells in the same runs of the sweep engine;
    returns the records, updated."""
    from .uneven import max_steps, rough_survivals

    def compute(gaits):
        kw = dict(n_steps=n_steps, points=points, rounds=rounds, lanes=lanes)
        down = max_steps(gaits, spec.thresholds, up=False, **kw)
        up = max_steps(gaits, spec.thresholds, up=True, **kw)
        rough = rough_survivals(gaits, spec.rough_sigma, seeds=spec.rough_seeds,
                                n_steps=n_steps, thresholds=spec.thresholds, lanes=lanes)
        return [{"max_step_down": d["height"], "max_step_up": u["height"],
                 "rough_survival": r["probability"]}
                for d, u, r in zip(down, up, rough, strict=True)]

    return _fill(spec, records, "rough_survival", log, lambda n: (
        f"uneven ground: {n} certified cells, steps down and up and {spec.rough_seeds} "
        f"rough grounds of {spec.rough_sigma} m, {n_steps} steps"), compute)


def _reach(spec: AtlasSpec, start: dict, setpoint, log) -> dict:
    """From a certified start (`gains`, `z`, `setpoint`) to `setpoint` (module
    docstring, step 3); returns the certified record of the end, or the last failure."""
    from .cycles import CycleResult, find_limit_cycle
    from .tuning import cycle_speed, tune_gains

    s0 = np.asarray(start["setpoint"], float)
    s1 = np.asarray(setpoint, float)
    last = None
    tune_steps = 0
    for n in (1, spec.subdivisions) if spec.subdivisions > 1 else (1,):
        gains, z = dict(start["gains"]), np.asarray(start["z"], float)
        ok = True
        for k in range(1, n + 1):
            s = Setpoints(*(s0 + (s1 - s0) * k / n))
            p = _params(spec.params, gains)
            c = find_limit_cycle(p, s, spec.thresholds, z0=z, posture=False,
                                 opts=spec.opts)
            if c.result != CycleResult.CONVERGED:
                ok = False
                break
            z = c.z
            speed_err = abs(float(cycle_speed(z, p, s, spec.thresholds, spec.opts))
                            / float(s.xd_c_des) - 1.0)
            if c.spectral_radius <= RADIUS and speed_err <= SPEED_TOL and (
                    k < n or spec.posture is None):
                # stable and on speed: an intermediate step needs no tuning, nor the
                # end without a posture band (`tune_gains` would stop at its start,
                # after one evaluation of its objective and gradient)
                continue
            try:
                r = tune_gains(p, s, spec.thresholds, z0=z, gains=spec.gains,
                               objective=_objective(spec.posture if k == n else None),
                               max_iterations=spec.max_tune, target_radius=RADIUS,
                               speed_tol=SPEED_TOL, opts=spec.opts)
            except ValueError as e:  # no cycle to tune from, objective not finite
                at = s0 + (s1 - s0) * k / n
                log(f"  tuning at ({at[0]:g}, {at[1]:g}): {e}")
                ok = False
                break
            tune_steps += len(r.history)
            if r.cycle_after.result == CycleResult.CONVERGED:
                gains.update(_tuned(spec, r))
                z = r.cycle_after.z
        if not ok:
            continue
        rec = certify(_params(spec.params, gains), Setpoints(*s1), spec.thresholds, z0=z,
                      opts=spec.opts, posture=spec.posture, drop=False)
        if rec["status"] == "falls":
            rec, steps = _robust(spec, gains, rec, Setpoints(*s1), log)
            tune_steps += steps
        rec["tune_steps"] = tune_steps
        rec["path_steps"] = n
        if rec["status"] == "certified":
            return rec
        last = rec
    if last is None:
        return {"status": "no_cycle", "tune_steps": tune_steps}
    return last


def _robust(spec: AtlasSpec, gains: dict, rec: dict, setpoints: Setpoints,
            log) -> tuple:
    """The robustness stage of step 3 for a gait that is stable and on speed but falls
    from the -7.5 % start (`rec`): gradient steps on the gains with the robustness
    term too, in rounds of `ROBUST_ROUND` steps (`tune_gains(iterations=...)`: its own
    convergence test is met at the start, so it would take none), the gait certified
    anew after each round, until it certifies, a round accepts no step, or `max_tune`
    steps were taken. Without a posture band every step must keep the gait stable and
    on speed (`keep_certified`); with one, the steps may also bring the posture into
    the band. Returns `(record, steps)`: the certified record, else `rec`."""
    from .cycles import CycleResult
    from .tuning import tune_gains

    steps = 0
    z = np.asarray(rec["z"], float)
    while steps < spec.max_tune:
        try:
            r = tune_gains(_params(spec.params, gains), setpoints, spec.thresholds, z0=z,
                           gains=spec.gains, objective=_objective(spec.posture, True),
                           iterations=min(ROBUST_ROUND, spec.max_tune - steps),
                           target_radius=RADIUS, speed_tol=SPEED_TOL,
                           keep_certified=spec.posture is None, opts=spec.opts)
        except ValueError as e:  # the perturbed start falls within the term's hops
            log(f"  robustness tuning at ({float(setpoints.xd_c_des):g}, "
                f"{float(setpoints.l0_des):g}): {e}")
            break
        steps += len(r.history)
        if (not any(h.accepted for h in r.history)
                or r.cycle_after.result != CycleResult.CONVERGED):
            break
        gains = dict(gains, **_tuned(spec, r))
        z = np.asarray(r.cycle_after.z, float)
        again = certify(_params(spec.params, gains), setpoints, spec.thresholds, z0=z,
                        opts=spec.opts, posture=spec.posture, drop=False)
        if again["status"] == "certified":
            return again, steps
    return rec, steps


def _tuned(spec: AtlasSpec, r) -> dict:
    """The tuned gains of a tuning result `r` (`tune_gains`, `screen_and_tune`):
    `{name: value}` of `spec.gains` in its parameters."""
    return {n: float(getattr(r.params, n)) for n in spec.gains}


def screen_cell(spec: AtlasSpec, setpoint, log=None) -> dict:
    """A cell where continuation failed, from the global gain screen: `spec.screen`
    gain sets of `screen.DEFAULT_BOX` (for the tuned gains) simulated on the sweep
    engine, Newton from the survivors, gradient tuning from the best
    `SCREEN_CANDIDATES` (`screen.screen_and_tune`), then `certify` from scratch with
    the tuned gains. Returns the cell's record (`start` "screen")."""
    from .screen import screen_and_tune

    log = (lambda m: None) if log is None else log
    s = Setpoints(*(float(v) for v in setpoint))
    try:
        r, summary = screen_and_tune(spec.params, s, spec.thresholds, gains=spec.gains,
                                     objective=_objective(spec.posture),
                                     n_samples=spec.screen, candidates=SCREEN_CANDIDATES,
                                     target_radius=RADIUS, speed_tol=SPEED_TOL,
                                     max_iterations=spec.max_tune, opts=spec.opts,
                                     lanes=spec.basin_lanes)
    except ValueError as e:  # a screen with no gain to vary, an objective not finite
        log(f"  screen at ({s.xd_c_des:g}, {s.l0_des:g}): {e}")
        return {"status": "no_cycle", "tune_steps": 0, "start": "screen"}
    info = {"survivors": summary["survivors"], "cycles": summary["cycles"]}
    if r is None:
        rec = {"status": "no_cycle", "tune_steps": 0}
    else:
        gains = _tuned(spec, r)
        rec = certify(_params(spec.params, gains), s, spec.thresholds,
                      z0=r.cycle_after.z, opts=spec.opts, posture=spec.posture,
                      drop=False)
        rec["tune_steps"] = len(r.history)  # (the candidate kept)
    rec.update(start="screen", screen=info)
    return rec


# ---------------------------------------------------------------- the grid


def seed_cells(spec: AtlasSpec) -> dict:
    """`{(i, j): [preset names]}`: each seed preset at the grid cell nearest its
    certified set-point (grid spacings as the unit); presets outside the grid's box
    (by more than half a spacing) are left out."""
    from .presets import get

    xd, l0 = np.asarray(spec.xd_c_des), np.asarray(spec.l0_des)
    hx = np.min(np.diff(xd)) if xd.size > 1 else 1.0
    hl = np.min(np.diff(l0)) if l0.size > 1 else 1.0
    out: dict = {}
    for name in spec.seeds:
        sx, sl = get(name).setpoint
        if not (xd[0] - hx / 2 <= sx <= xd[-1] + hx / 2
                and l0[0] - hl / 2 <= sl <= l0[-1] + hl / 2):
            continue
        i, j = int(np.argmin(np.abs(xd - sx))), int(np.argmin(np.abs(l0 - sl)))
        out.setdefault((i, j), []).append(name)
    return out


def waves(shape, seeds) -> np.ndarray:
    """Grid distance (4-neighbour steps) of every cell from the nearest seed cell (-1:
    no seed)."""
    dist = np.full(shape, -1, int)
    front = sorted(seeds)
    for c in front:
        dist[c] = 0
    k = 0
    while front:
        k += 1
        nxt = []
        for i, j in front:
            for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
                if 0 <= a < shape[0] and 0 <= b < shape[1] and dist[a, b] < 0:
                    dist[a, b] = k
                    nxt.append((a, b))
        front = sorted(nxt)
    return dist


def _write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, sort_keys=True)
    os.replace(tmp, path)


class AtlasInterrupted(KeyboardInterrupt):
    def __init__(self, saved, total, parts):
        super().__init__(f"{saved} of {total} cells saved in {parts}")
        self.saved, self.total, self.parts = saved, total, parts


def _neighbours(i, j):
    return ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))


def _starts_from(spec, cells) -> list:
    """Starts (module docstring) from certified records, smallest max |lambda| first."""
    cells = sorted(cells, key=lambda r: (r["max_abs_multiplier"], r["i"], r["j"]))
    return [{"gains": r["gains"], "z": r["z"],
             "setpoint": (spec.xd_c_des[r["i"]], spec.l0_des[r["j"]]),
             "from": f"cell {r['i']},{r['j']}"} for r in cells[:spec.max_starts]]


def atlas(spec: AtlasSpec, out: str | None = None, *, progress: bool = False,
          log=None, force: bool = False, max_passes: int | None = None,
          workers: int = 1):
    """Run the atlas (module docstring); returns its `xarray.Dataset`, written to
    `out` when given. `log(message)` gets a line per cell attempt.

    Pass 0 solves the cells wave by wave. Each later pass retries, from the records as
    they stood at the end of the pass before, every uncertified cell next to a
    certified one it has not started from yet; the passes end when none is left (or
    after `max_passes`). A cell of a wave starts as soon as its neighbours of the wave
    before have ended, a cell's task of a pass as soon as it and its neighbours have
    ended the pass before (`passes`). `workers > 1`: the cells of a
    wave (of a pass, of the screen) run in that many worker processes at once
    (`_worker_pool`); the file is the same (a cell depends only on its starts), the
    log lines of a cell come when it ends."""
    if isinstance(workers, bool) or not (isinstance(workers, (int, np.integer))
                                         and workers >= 1):
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    log = (lambda m: None) if log is None else log
    seeds = seed_cells(spec)
    if not seeds:
        from .presets import get

        raise ValueError("no seed: no preset is certified inside the grid (" + ", ".join(
            f"{n} at {get(n).setpoint}" for n in spec.seeds) + "); widen the grid to "
            "hold one of these set-points")
    dist = waves(spec.shape, seeds)
    done: dict = {}  # (i, j, pass) -> record, from an interrupted run
    parts = None
    if out is not None:
        parts = out + ".parts"
        os.makedirs(parts, exist_ok=True)
        meta = os.path.join(parts, "meta.json")
        cfg = spec.config()
        if os.path.exists(meta):
            with open(meta) as f:
                old = json.load(f)
            if old != json.loads(json.dumps(cfg)):
                if not force:
                    raise ValueError(f"{parts} holds partial results of a different atlas "
                                     f"(other grid, gains, seeds or options); rerun that "
                                     f"command, or pass --force to start anew")
                shutil.rmtree(parts)
                os.makedirs(parts)
        _write_json(meta, cfg)
        for name in sorted(os.listdir(parts)):
            if name.startswith("cell_") and name.endswith(".json"):
                try:
                    with open(os.path.join(parts, name)) as f:
                        r = json.load(f)
                    done[(int(r["i"]), int(r["j"]), int(r["pass"]))] = r
                except (OSError, ValueError, KeyError):
                    continue  # a partial file: the cell runs again
    n_total = spec.shape[0] * spec.shape[1]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, desc="atlas", unit="cell", file=sys.stderr)
    records: dict = {}
    saved = {(i, j) for i, j, _ in done}
    pool = [None]  # the worker processes, when `workers > 1`

    def finish(task, rec, new_tried, lines):
        i, j, q, _, tried = task
        for m in lines:
            log(m)
        rec.update(i=i, j=j, wave=int(dist[i, j]), tried=tried + new_tried)
        rec["pass"] = q
        if parts is not None:
            _write_json(os.path.join(parts, f"cell_{i:04d}_{j:04d}_{q:03d}.json"), rec)
            saved.add((i, j))
        return rec

    inflight: dict = {}  # on the workers: future -> (task, its `ended`)

    def launch(task, ended):
        """Start `task` `(i, j, pass, starts (None: the screen), tried)`: its record
        from the interrupted run, on a worker, or here; `ended(task, res)` when it
        ends (`res`: `_job`'s result; None: the saved record)."""
        if task[:3] in done:
            ended(task, None)
        elif pool[0] is not None:
            inflight[pool[0].submit(_job, spec, *task[:2], task[3])] = (task, ended)
        else:
            ended(task, _job(spec, *task[:2], task[3], log))

    def wait_some():
        """Wait until a task on the workers ends, and end every one that has (a worker
        that died: the tasks in flight run here, and the rest too)."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        fin, _ = wait(inflight, return_when=FIRST_COMPLETED)
        try:
            for f in fin:
                task, ended = inflight[f]
                try:
                    res = f.result()
                except BrokenProcessPool:
                    raise
                except Exception as e:  # noqa: BLE001  (one cell never takes the
                    # atlas down; e.g. a record that does not pickle)
                    res = _failed(spec, task, e)
                del inflight[f]
                ended(task, res)
        except BrokenProcessPool as e:
            log(f"atlas: a worker process died ({e}); the remaining cells run in "
                f"this process")
            pool[0].shutdown(wait=False, cancel_futures=True)
            pool[0] = None
            for task, ended in sorted(inflight.values(), key=lambda t: t[0][:3]):
                ended(task, _job(spec, *task[:2], task[3], log))
            inflight.clear()

    def run_all(tasks):
        """`{(i, j): record}` of the tasks, each saved as it ends; in parallel on the
        workers when there are some (a cell depends only on its task)."""
        out = {}

        def ended(task, res):
            out[task[:2]] = done[task[:3]] if res is None else finish(task, *res)

        for task in tasks:
            launch(task, ended)
        while inflight:
            wait_some()
        return out

    def tick(q):
        if bar is not None:
            bar.set_postfix({"pass": q, "certified": sum(
                r["status"] == "certified" for r in records.values())})

    try:
        if workers > 1:
            pool[0] = _worker_pool(workers)

        def passes(q0, waves=False):
            """Continuation passes after pass `q0` (`waves`: pass 0 first, the waves);
            returns the last pass's number.

            The tasks are those of passes run one after the other (pass `p` retries,
            from the records as they stood at the end of pass `p - 1`, every
            uncertified cell next to a certified one it has not started from), but a
            cell's task of pass `p` starts as soon as that cell and its neighbours
            have ended pass `p - 1`, not when the whole pass has: the same tasks with
            the same inputs (so the same file), without idle workers at the end of
            each pass. A cell gets a task in pass `p` only if it or a neighbour had one
            in pass `p - 1`, so no cell decides a pass beyond the last task's pass + 1,
            and when nothing runs and nothing can be decided the passes are over. So
            too the waves: a cell of wave `k` starts as soon as its neighbours of wave
            `k - 1` have ended."""
            last = None if max_passes is None else q0 + max_passes
            if waves:  # (every cell a seed reaches: a task in pass 0)
                hist = {(int(i), int(j)): [] for i, j in zip(*np.nonzero(dist >= 0),
                                                              strict=True)}
                through = dict.fromkeys(hist, q0 - 1)
            else:
                hist = {c: [(q0, r)] for c, r in records.items()}  # (pass, record)
                through = dict.fromkeys(records, q0)  # each cell's records known to here
            cells = sorted(through)
            top = [q0]  # the highest pass that holds a task
            busy: dict = {}  # cell -> its task in flight

            def at(c, q):
                return next(r for p, r in reversed(hist[c]) if p <= q)

            def ended(task, res):
                """A task's end (`res` None: its record from the interrupted run)."""
                c, q = task[:2], task[2]
                rec = done[task[:3]] if res is None else finish(task, *res)
                hist[c].append((q, rec))
                records[c] = rec
                through[c] = q
                del busy[c]
                if q == 0 and bar is not None:
                    bar.update(1)
                tick(top[0])

            def wave_task(c):
                """A cell's task of pass 0 once its neighbours of the wave before have
                ended (None: not yet)."""
                k = int(dist[c])
                if k == 0:
                    from .presets import get

                    return (*c, 0, [{"gains": get(n).gains, "z": get(n).z,
                                     "setpoint": get(n).setpoint, "from": n}
                                    for n in seeds[c]], [])
                before = [n for n in _neighbours(*c) if n in hist and dist[n] == k - 1]
                if any(through[n] < 0 for n in before):
                    return None
                return (*c, 0, _starts_from(spec, [
                    hist[n][0][1] for n in before
                    if hist[n][0][1]["status"] == "certified"]), [])

            def decide():
                """Decide every cell's next pass that can be decided; the new tasks."""
                new, moved = [], True
                while moved:
                    moved = False
                    for c in cells:
                        q = through[c] + 1
                        if q == 0 and c not in busy:
                            task = wave_task(c)
                            if task is not None:
                                busy[c] = task
                                new.append(task)
                                moved = True
                            continue
                        if (c in busy or q > top[0] + 1
                                or (last is not None and q > last)
                                or any(through.get(n, q) < q - 1 for n in _neighbours(*c))):
                            continue
                        r = at(c, q - 1)
                        cand = [] if r["status"] == "certified" else [
                            at(n, q - 1) for n in _neighbours(*c) if n in hist
                            and at(n, q - 1)["status"] == "certified"
                            and f"cell {n[0]},{n[1]}" not in r["tried"]]
                        if cand:
                            task = (*c, q, _starts_from(spec, cand), r["tried"])
                            busy[c] = task
                            top[0] = max(top[0], q)
                            new.append(task)
                        else:
                            through[c] = q
                        moved = True
                return new

            while True:
                new = decide()
                for task in new:
                    launch(task, ended)
                if not inflight:  # (the tasks ended here: decide again, until none)
                    if not new:
                        return top[0]
                    continue
                wait_some()

        q = passes(0, waves=True)
        while spec.screen > 0:  # the screen where continuation failed, then passes
            # from what it certified; each cell is screened once
            new = run_all([(i, j, q + 1, None, r["tried"])
                           for (i, j), r in sorted(records.items())
                           if r["status"] != "certified" and "screen" not in r["tried"]])
            if not new:
                break
            q += 1
            records.update(new)
            tick(q)
            if not any(r["status"] == "certified" for r in new.values()):
                break
            q = passes(q)
        if progress:
            n_c = sum(r["status"] == "certified" for r in records.values())
            print(f"atlas: max_drop and basin of the {n_c} certified cells on the sweep "
                  f"engine ...", file=sys.stderr, flush=True)
        records = fill_drop(spec, records, log)
        records = fill_basin(spec, records, log)
        if spec.uneven:
            if progress:
                print("atlas: uneven ground for the certified cells on the sweep "
                      "engine ...", file=sys.stderr, flush=True)
            records = fill_uneven(spec, records, log)
    except KeyboardInterrupt:
        if pool[0] is not None:
            _stop_pool(pool[0])
            pool[0] = None
        raise AtlasInterrupted(len(saved), n_total, parts) from None
    finally:
        if pool[0] is not None:  # (idle by now: every cell submitted has ended)
            pool[0].shutdown(cancel_futures=True)
        if bar is not None:
            bar.close()
    ds = to_dataset(spec, records)
    if out is not None:
        from .sweep_io import write_dataset

        write_dataset(ds, out)
        shutil.rmtree(parts, ignore_errors=True)
    return ds


def _failed(spec, task, e) -> tuple:
    """`_job`'s result for a cell whose worker raised `e` (one cell never takes the
    atlas down): an `error` record, no start tried, one log line."""
    msg = f"{type(e).__name__}: {e}"
    return ({"status": "error", "message": msg, "start": ""}, [],
            [f"cell ({spec.xd_c_des[task[0]]:g}, {spec.l0_des[task[1]]:g}): error {msg}"])


def _job(spec, i, j, starts, log=None):
    """One cell's solve (`starts` None: the screen): `(record, tried, log lines)`; the
    lines are returned (a worker process's `log` is the caller's list), or passed to
    `log` as they come when given."""
    lines = []
    say = lines.append if log is None else log
    if starts is None:
        try:
            rec = screen_cell(spec, (spec.xd_c_des[i], spec.l0_des[j]), say)
        except Exception as e:  # noqa: BLE001  (one cell never takes the atlas down)
            rec = {"status": "error", "message": f"{type(e).__name__}: {e}",
                   "tune_steps": 0, "start": "screen"}
        say(f"cell ({spec.xd_c_des[i]:g}, {spec.l0_des[j]:g}) from the screen: "
            f"{rec['status']}")
        return rec, ["screen"], lines
    return _cell(spec, i, j, starts, say), [s["from"] for s in starts], lines


def _worker_init(cache_dir, xla_dir):
    """A worker process: the parent's caches (the environment, equinox's error mode
    and `XLA_FLAGS` included, it inherits). Ctrl-C is the parent's to handle (it saves
    what finished and stops the workers)."""
    import signal

    import jax

    from . import compile_cache

    signal.signal(signal.SIGINT, signal.SIG_IGN)

    compile_cache.configure(cache_dir, xla=xla_dir is not None)
    if xla_dir is not None:
        jax.config.update("jax_compilation_cache_dir", xla_dir)


def _worker_pool(n: int):
    """`n` worker processes (spawned: a forked JAX process is not safe) that share
    this process's caches (`compile_cache`) and device setup (`XLA_FLAGS`, inherited):
    they load the programs this process or an earlier run stored, or compile and store
    them."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import jax

    from . import compile_cache

    return ProcessPoolExecutor(
        n, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
        initargs=(compile_cache.current_dir(), jax.config.jax_compilation_cache_dir))


def _stop_pool(pool):
    """Stop the workers now (an interrupted atlas: the cells they were solving are
    lost, the ones they finished are saved)."""
    # (Python 3.11 has no public way: `terminate_workers` came in 3.14)
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.terminate()


def _cell(spec, i, j, starts, log) -> dict:
    sp = (spec.xd_c_des[i], spec.l0_des[j])
    if not starts:
        log(f"cell ({sp[0]:g}, {sp[1]:g}): no certified neighbour")
        return {"status": "no_start", "start": ""}
    rec = None
    for st in starts:
        try:
            rec = _reach(spec, st, sp, log)
        except Exception as e:  # noqa: BLE001  (one cell never takes the atlas down)
            log(f"cell ({sp[0]:g}, {sp[1]:g}) from {st['from']}: error "
                f"{type(e).__name__}: {e}")
            rec = {"status": "error", "message": f"{type(e).__name__}: {e}"}
        rec["start"] = st["from"]
        if rec["status"] == "certified":
            break
    log(f"cell ({sp[0]:g}, {sp[1]:g}) from {rec['start']}: {rec['status']}"
        + (f", max|lambda| {rec['max_abs_multiplier']:.3f}"
           if rec.get("max_abs_multiplier") is not None else ""))
    return rec


# ---------------------------------------------------------------- the file

_FLOATS = {
    "max_abs_multiplier": ("largest multiplier modulus (structural zeros included)", ""),
    "residual": ("Newton residual max |P(z) - z| of the re-verification", ""),
    "mean_speed": ("mean forward trunk speed over the period", "m s-1"),
    "speed_error": ("(mean_speed - xd_c_des) / xd_c_des", "1"),
    "period": ("apex-to-apex period", "s"),
    "step_length": ("trunk travel per period", "m"),
    "mean_theta": ("time-weighted mean trunk inclination", "rad"),
    "min_theta": ("least trunk inclination over the period", "rad"),
    "max_theta": ("largest trunk inclination over the period", "rad"),
    "max_drop": (f"largest relative apex-height drop survived for {N_STEPS} steps, "
                 f"it and every smaller drop tried (batched bisection from {FRACTION} "
                 f"up to {MAX_DROP}, to within "
                 f"{DROP_RESOLUTION:.4f}; 0: the engine's run from {FRACTION} fell)", "1"),
    "basin_fraction": ("fraction of the basin box's starts that survive "
                       f"{N_STEPS} steps (attribute basin_box)", "1"),
    "max_step_down": (f"largest step down survived for {N_STEPS} steps (uneven; NaN: "
                      "not computed)", "m"),
    "max_step_up": (f"largest step up survived for {N_STEPS} steps (uneven)", "m"),
    "rough_survival": (f"fraction of rough grounds survived for {N_STEPS} steps "
                       "(attribute rough_ground)", "1"),
    "peak_leg_force": ("largest leg spring force in stance", "N"),
    "peak_hip_torque": ("largest |hip torque| over the period", "N m"),
    "impact_loss": ("foot kinetic energy lost at touchdown, per step", "J"),
    "hip_work": ("positive work of the hip torque per step", "J"),
    "hip_work_net": ("net work of the hip torque per step", "J"),
    "cost_of_transport": ("hip_work / ((m_c + m_f) g step_length)", "1"),
}


def to_dataset(spec: AtlasSpec, records: dict):
    """The atlas as an `xarray.Dataset` (schema: docs/atlas.md); cells without a
    record are `not_run`."""
    import xarray as xr

    from .sweep_io import versions

    shape = spec.shape
    nz = len(SECTIONS["apex"])
    dims = ("xd_c_des", "l0_des")

    def grid(key, fill=np.nan, dtype=float):
        a = np.full(shape, fill, dtype)
        for (i, j), r in records.items():
            v = r.get(key)
            if v is not None:
                a[i, j] = v
        return a

    status = np.full(shape, CODE["not_run"], np.int32)
    for (i, j), r in records.items():
        status[i, j] = CODE[r["status"]]
    certified = status == CODE["certified"]
    z = np.full(shape + (nz,), np.nan)
    mre = np.full(shape + (nz,), np.nan)
    mim = np.full(shape + (nz,), np.nan)
    for (i, j), r in records.items():
        if r.get("z") is not None and "residual" in r:
            z[i, j] = r["z"]
            m = np.asarray(r["multipliers"], float)
            mre[i, j], mim[i, j] = m[:, 0], m[:, 1]
    codes = sorted(STATUS)
    data = {
        "certified": (dims, certified.astype(np.int8),
                      {"long_name": "a certified stable gait (1) or none (0)",
                       "flag_values": np.array([0, 1], np.int8),
                       "flag_meanings": "not_certified certified"}),
        "status": (dims, status, {"long_name": "why the cell is or is not certified",
                                  "flag_values": np.array(codes, np.int32),
                                  "flag_meanings": " ".join(STATUS[c] for c in codes)}),
        "z": (dims + ("apex_coordinate",), z,
              {"long_name": "the cycle's apex point (re-verified)"}),
        "multipliers_re": (dims + ("multiplier",), mre,
                           {"long_name": "Floquet multipliers, real part, by decreasing "
                                         "modulus"}),
        "multipliers_im": (dims + ("multiplier",), mim,
                           {"long_name": "Floquet multipliers, imaginary part"}),
        "perturbed_steps": (dims, grid("perturbed_steps", -1, np.int32),
                            {"long_name": f"steps survived (of {N_STEPS}) from the apex "
                                          f"lowered by {FRACTION} (-1: no cycle)"}),
        "wave": (dims, grid("wave", -1, np.int32),
                 {"long_name": "grid distance from the nearest seed cell"}),
        "tune_steps": (dims, grid("tune_steps", 0, np.int32),
                       {"long_name": "gradient steps taken for this cell"}),
    }
    for n in GAINS:
        data[f"gain_{n}"] = (dims, np.where(certified, grid_gain(records, shape, n),
                                            np.nan),
                             {"long_name": f"controller gain {n} of the certified gait"
                                           + (" (tuned)" if n in spec.gains else
                                              " (not tuned: the start's value)")})
    for name, (long, units) in _FLOATS.items():
        data[name] = (dims, grid(name), {"long_name": long, "units": units})
    coords = {"xd_c_des": ("xd_c_des", np.asarray(spec.xd_c_des), {"units": "m s-1"}),
              "l0_des": ("l0_des", np.asarray(spec.l0_des), {"units": "m"}),
              "apex_coordinate": ("apex_coordinate", list(SECTIONS["apex"])),
              "multiplier": ("multiplier", np.arange(nz, dtype=np.int32))}
    ds = xr.Dataset(data, coords=coords)
    starts = {f"{i},{j}": r.get("start", "") for (i, j), r in sorted(records.items())}
    attrs = {"title": "ULT-model stable-gait atlas", "complete": int(
        len(records) == shape[0] * shape[1]),
        "config": json.dumps(spec.config(), sort_keys=True),
        "tuned_gains": " ".join(spec.gains), "seeds": " ".join(spec.seeds),
        "starts": json.dumps(starts, sort_keys=True),
        "certified_when": (f"Newton residual <= {RESIDUAL_TOL}, max|lambda| <= {RADIUS}, "
                           f"|speed_error| <= {SPEED_TOL}, {N_STEPS} steps from the apex "
                           f"lowered by {FRACTION}"
                           + ("" if spec.posture is None else ", posture in band")),
        "status_codes": json.dumps({STATUS[c]: c for c in codes}),
        "basin_box": basin_box_text(spec.basin_points),
        "rough_ground": (f"{spec.rough_seeds} grounds of 0.3 m pieces at N(0, "
                         f"{spec.rough_sigma:g}^2 m^2) heights from the cycle's edge "
                         f"position (uneven.rough_survivals)" if spec.uneven
                         else "not computed")}
    pd = as_dict(spec.params, Setpoints(), spec.thresholds)
    for k, v in pd.items():
        if k not in ("xd_c_des", "l0_des") and k not in GAINS:
            attrs[f"param_{k}"] = v
    if spec.posture is not None:
        for k, v in dataclasses.asdict(spec.posture).items():
            attrs[f"posture_{k}"] = v
    for k, v in spec.opts.describe().items():
        attrs[f"solver_{k}"] = v
    for k, v in versions().items():
        attrs[f"version_{k}"] = v
    ds.attrs.update(attrs)
    return ds


def basin_box_text(points: int) -> str:
    """The basin box in words (the atlas file's attribute `basin_box`)."""
    parts = [f"{n} x (1 + a), a in [-{h:g}, {h:g}]" if how == "relative" else
             f"{n} + a, a in [-{h:g}, {h:g}]" for n, (how, h) in BASIN_BOX.items()]
    n = len(BASIN_BOX)
    return (f"{points}**{n} = {points**n} starts from the cycle's apex: " + "; ".join(parts)
            + f" ({points} equally spaced values each, ends included); "
            "the rest at the cycle's values; sweep engine, Dopri8 rtol 1e-9 atol 1e-10")


def grid_gain(records, shape, name):
    a = np.full(shape, np.nan)
    for (i, j), r in records.items():
        if "gains" in r:
            a[i, j] = r["gains"][name]
    return a


def open_atlas(path: str):
    """Open a finished atlas file (refuses a partial or foreign one)."""
    from .sweep_io import open_result

    return open_result(path, kind="atlas", command="atlas",
                       title="ULT-model stable-gait atlas", variable="certified")


def file_thresholds(ds) -> Thresholds:
    """The thresholds an atlas file was made with (its `param_*` attributes)."""
    from .params import THRESHOLD_NAMES

    return Thresholds(**{n: float(ds.attrs[f"param_{n}"]) for n in THRESHOLD_NAMES})


def cell_gait(ds, i: int, j: int):
    """`(z, params, setpoints)` of cell `(i, j)` of an atlas file: its cycle, its gains
    on the file's body (`param_*` attributes) and its set-point."""
    from .params import PARAM_NAMES

    cell = ds.isel(xd_c_des=int(i), l0_des=int(j))
    body = {n: float(ds.attrs[f"param_{n}"]) for n in PARAM_NAMES if n not in GAINS}
    gains = {n: float(cell[f"gain_{n}"]) for n in GAINS}
    return (np.asarray(cell["z"].values, float), Params(**body, **gains),
            Setpoints(float(cell["xd_c_des"]), float(cell["l0_des"])))


def certified_gaits(ds):
    """`(cells, gaits)` of an atlas file's certified cells: `(i, j)` each and
    `cell_gait` of each."""
    cert = ds["certified"].values.astype(bool)
    cells = [(int(i), int(j)) for i, j in zip(*np.nonzero(cert), strict=True)]
    return cells, [cell_gait(ds, i, j) for i, j in cells]


__all__ = ["CODE", "STATUS", "AtlasInterrupted", "AtlasSpec", "atlas", "cell_gait",
           "certified_gaits", "certify", "file_thresholds",
           "fill_basin", "fill_drop", "fill_uneven", "open_atlas", "seed_cells",
           "to_dataset", "waves"]

