"""Steps-to-fall maps (docs/model.md) over grids of parameters, set-points and start
offsets: the project's main job.

`steps_to_fall(axes, ...)` builds one cell per grid point and runs all cells through
the lane-refill engine (`engine.pool_advance`): one persistent lane pool per local
device, fed from one queue (`PoolRunner`), and across processes/hosts when
`jax.distributed` is initialised (each process takes every `process_count`-th cell;
process 0 writes the dataset). The compiled programs depend on the lane count and the
solver only, never on the grid, `n_steps` or parameter values. With `out=FILE.nc`
finished cells are saved to `FILE.nc.parts/` as they finish (every `save_every`
seconds and every 2 % of the grid at least), so a rerun after an interruption
continues where it stopped; `FILE.nc` appears only when complete (atomic rename,
attribute `complete = 1`).

Solver: `opts.solver` may be any of diffrax's first-same-as-last explicit RK solvers
(`engine`); the default (`DEFAULT_OPTS`) is Dopri8 at the paper's tolerances (rtol
1e-9, atol 1e-10). It takes about 6x fewer steps per hop than Tsit5 and runs the
benchmark's sweep about 2x faster; with the engine's event polish (`engine`), its last
apex states on the benchmark's basin map track SciPy's DOP853 at rtol 1e-12 to 4.3e-8
after 100 steps (Tsit5 at the same tolerances: 1.5e-7; docs/solvers.md).
`simulate` keeps Tsit5 (there diffrax locates events on the dense interpolant, which
for Dopri8 is the less accurate choice).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import rk
from .dynamics import STATE_NAMES
from .engine import Cells
from .params import (
    ALL_NAMES,
    PARAM_NAMES,
    SETPOINT_NAMES,
    THRESHOLD_NAMES,
    Params,
    Setpoints,
    Thresholds,
    as_dict,
    take_cells,
    validate,
    with_values,
)
from .results import Result
from .runner import (  # noqa: E402, F401  (the runner, re-exported)
    DEFAULT_LANES,
    DEFAULT_OPTS,
    ITERATIONS_PER_CALL,
    RESULT_FIELDS,
    TRACES,
    PoolRunner,
    SweepStats,
)
from .simulation import default_phi_d
from .solver import SolverOptions
from .starts import PAPER_STATES, START_NAMES, upright_state
from .sweep_io import open_sweep, to_dataset, versions, write_dataset  # noqa: E402, F401
from .sweep_store import _Progress, _touch, _wait_for  # noqa: E402
from .terrain import AXES as TERRAIN_AXES
from .terrain import for_cells as terrain_for_cells

OFFSET_NAMES = tuple(f"d_{n}" for n in STATE_NAMES)  # additive start offsets
SWEEPABLE = ALL_NAMES + OFFSET_NAMES + ("phi_d0",) + tuple(TERRAIN_AXES)
UNITS = {
    "m_c": "kg", "m_f": "kg", "J": "kg m^2", "d": "m", "l0": "m", "k": "N/m",
    "g": "m/s^2", "c": "Nm/rad", "b": "Nms/rad", "phi0": "rad", "K": "rad/(m/s)",
    "d_vpp": "m", "delta": "rad", "b_leg": "N s/m", "xd_c_des": "m/s", "l0_des": "m",
    "y_c_min": "m", "theta_max": "rad", "t_phase_max": "s", "t_phase_min": "s",
    "phi_d0": "rad", "step_x": "m", "step_dh": "m", "rough_sigma": "m",
    "rough_seed": "1",
    **{f"d_{n}": u for n, u in zip(STATE_NAMES, ["m", "m", "m", "m", "rad", "m/s", "m/s",
                                                 "m/s", "m/s", "rad/s"], strict=True)},
}


# ------------------------------------------------------------------ grid spec


def parse_axis(name: str, spec) -> np.ndarray:
    """Values of one axis: `"START:STOP:NUM"` (inclusive linspace), `"v1,v2,..."`, or
    a sequence of numbers. Raises `ValueError` naming the axis."""
    if name not in SWEEPABLE:
        raise ValueError(f"unknown sweep axis {name!r}; allowed: {', '.join(SWEEPABLE)}")
    if isinstance(spec, str):
        s = spec.strip()
        if ":" in s:
            parts = s.split(":")
            if len(parts) != 3:
                raise ValueError(f"axis {name!r}: expected START:STOP:NUM, got {spec!r}")
            try:
                a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            except ValueError:
                raise ValueError(
                    f"axis {name!r}: START and STOP must be numbers and NUM an integer, "
                    f"got {spec!r}") from None
            if n < 1:
                raise ValueError(f"axis {name!r}: NUM must be >= 1, got {n} (empty axis)")
            if n > 1 and not b > a:
                raise ValueError(f"axis {name!r}: STOP must be > START (got {a} to {b}); "
                                 "reversed or empty ranges are not allowed")
            values = np.linspace(a, b, n)
        else:
            try:
                values = np.array([float(v) for v in s.split(",") if v.strip()])
            except ValueError:
                raise ValueError(
                    f"axis {name!r}: not a list of numbers: {spec!r}") from None
    else:
        values = np.asarray(spec, dtype=float).reshape(-1)
    if values.size == 0:
        raise ValueError(f"axis {name!r} is empty")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"axis {name!r} has non-finite values")
    if values.size > 1 and not np.all(np.diff(values) > 0):
        raise ValueError(f"axis {name!r} must be strictly increasing")
    return values


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """Everything that defines a sweep (and so its result)."""

    axes: tuple  # ((name, np.ndarray), ...)
    params: Params
    setpoints: Setpoints
    thresholds: Thresholds
    start: str  # a start name, or "state"
    state: np.ndarray | None  # the explicit start state if start == "state"
    phi_d0: float | None  # first swing's phi_d (None: the law at the start state)
    n_steps: int
    opts: SolverOptions
    # a gain schedule: (atlas file, gains per cell (n_cells, 7) in schedule.GAINS
    # order, NaN where the cell's set-point is outside the certified region)
    schedule: tuple | None = None
    # the terrain family of the terrain axes (`terrain.family`, as sorted items)
    terrain_family: tuple | None = None

    @property
    def shape(self):
        return tuple(len(v) for _, v in self.axes)

    @property
    def n_cells(self):
        return int(np.prod(self.shape))

    def config(self) -> dict:
        """JSON-able description (written to the dataset and used to match resumes)."""
        return {
            "axes": {n: [float(x) for x in v] for n, v in self.axes},
            "base": as_dict(self.params, self.setpoints, self.thresholds),
            "start": self.start,
            "start_state": None if self.state is None else [float(x) for x in self.state],
            "phi_d0": self.phi_d0,
            "n_steps": self.n_steps,
            "solver": self.opts.describe(),
        } | ({} if self.thresholds.terrain.is_flat else {
            "terrain": self.thresholds.terrain.as_json()}
        ) | ({} if self.terrain_family is None else {
            "terrain_family": dict(self.terrain_family)}
        ) | ({} if self.schedule is None else {"schedule": {
            "atlas": self.schedule[0], "gains_sha256": hashlib.sha256(
                np.ascontiguousarray(self.schedule[1]).tobytes()).hexdigest()}})

    def key(self) -> str:
        text = json.dumps(self.config(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


# The sweeps' solver: Dopri8 at the paper's tolerances (module docstring).


def make_spec(axes, params=None, setpoints=None, thresholds=None, start="upright",
              state=None, n_steps=100, opts=None, phi_d0=None,
              schedule=None, terrain=None) -> SweepSpec:
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
    fam = None
    if terrain is not None:  # a terrain's text form (or `terrain.family` dict)
        from .terrain import build, family

        fam = family(terrain) if isinstance(terrain, str) else dict(terrain)
        thresholds = dataclasses.replace(thresholds, terrain=build(fam))
    opts = DEFAULT_OPTS if opts is None else opts
    if not isinstance(opts, SolverOptions):
        raise ValueError(f"opts must be a SolverOptions, got {type(opts).__name__}")
    rk.tableau(opts.solver)  # a clear error for a solver the engine cannot run
    validate(params, setpoints, thresholds)
    if isinstance(axes, dict):
        axes = list(axes.items())
    if not axes:
        raise ValueError("a sweep needs at least one axis")
    parsed, seen = [], set()
    for name, spec in axes:
        if name in seen:
            raise ValueError(f"axis {name!r} given twice")
        seen.add(name)
        parsed.append((name, parse_axis(name, spec)))
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    if state is not None:
        state = np.asarray(state, float)
        if state.shape != (10,) or not np.all(np.isfinite(state)):
            raise ValueError("state must be 10 finite numbers")
        start = "state"
    elif start not in START_NAMES:
        raise ValueError(f"unknown start {start!r}; allowed: {', '.join(START_NAMES)}")
    # every cell's values must be valid too (e.g. l0_des < l0 over the whole axis)
    for name, values in parsed:
        if name in ALL_NAMES:
            for v in (values[0], values[-1]):
                p, s, t = with_values(params, setpoints, thresholds, **{name: float(v)})
                validate(p, s, t)
    if phi_d0 is not None:
        phi_d0 = float(phi_d0)
        if not np.isfinite(phi_d0):
            raise ValueError("phi_d0 must be finite")
    t_axes = [(n, v) for n, v in parsed if n in TERRAIN_AXES]
    if t_axes:
        from .terrain import build

        for name, values in t_axes:
            kind, key = TERRAIN_AXES[name]
            if fam is None or fam["kind"] != kind:
                example = ("step:x=1.5,dh=0" if kind == "step"
                           else "rough:sigma=0.02,length=0.3")
                raise ValueError(f"axis {name!r} needs a {kind} terrain for its other "
                                 f"values (terrain={example!r}, --terrain {example})")
            if name == "rough_seed" and not np.all((values == np.round(values))
                                                   & (values >= 0)):
                raise ValueError(f"axis 'rough_seed' must hold integers >= 0, got "
                                 f"{values.tolist()}")
            for v in (values[0], values[-1]):
                build(fam | {key: float(v)})  # a clear error for a bad value
    spec = SweepSpec(tuple(parsed), params, setpoints, thresholds, start, state,
                     phi_d0, int(n_steps), opts,
                     terrain_family=None if fam is None or not t_axes
                     else tuple(sorted(fam.items())))
    if schedule is not None:
        spec = dataclasses.replace(spec, schedule=_schedule_gains(spec, schedule))
    return spec


def _schedule_gains(spec: SweepSpec, schedule) -> tuple:
    """`(source, gains per cell)` of a `schedule.GainSchedule` at every cell's
    set-point (NaN rows outside its certified region)."""
    from .schedule import GAINS

    swept = [n for n, _ in spec.axes if n in GAINS]
    if swept:
        raise ValueError(f"a gain schedule sets the gains; do not also sweep "
                         f"{', '.join(swept)}")
    idx = np.unravel_index(np.arange(spec.n_cells), spec.shape)
    axes = {n: v[m] for (n, v), m in zip(spec.axes, idx, strict=True)}
    xd = axes.get("xd_c_des", np.full(spec.n_cells, float(spec.setpoints.xd_c_des)))
    l0 = axes.get("l0_des", np.full(spec.n_cells, float(spec.setpoints.l0_des)))
    table = np.full((spec.n_cells, len(GAINS)), np.nan)
    cache: dict = {}
    for k, key in enumerate(zip(xd.tolist(), l0.tolist(), strict=True)):
        if key not in cache:
            try:
                g = schedule.gains_at(*key)
                cache[key] = [g[n] for n in GAINS]
            except ValueError:
                cache[key] = None
        if cache[key] is not None:
            table[k] = cache[key]
    if np.isnan(table[:, 0]).all():
        raise ValueError(f"no cell of the sweep lies in the certified region of the "
                         f"schedule {schedule.source}")
    return (schedule.source, table)


def make_cells(spec: SweepSpec, flat_idx: np.ndarray) -> Cells:
    """Per-cell inputs for the cells with flat (C-order) indices `flat_idx`."""
    n = len(flat_idx)
    multi = np.unravel_index(flat_idx, spec.shape)
    values = {name: vals[m] for (name, vals), m in zip(spec.axes, multi, strict=True)}

    def build(obj, names):
        kw = {}
        for f in names:
            base = np.broadcast_to(np.asarray(getattr(obj, f), np.float64), (n,))
            kw[f] = np.asarray(values.get(f, base), np.float64)
        if isinstance(obj, Thresholds):
            kw["terrain"] = terrain_for_cells(obj.terrain, n)
        return dataclasses.replace(obj, **kw)

    p = build(spec.params, PARAM_NAMES)
    if spec.schedule is not None:  # cells outside the region never run (any value)
        from .schedule import GAINS

        g = spec.schedule[1][flat_idx]
        g = np.where(np.isnan(g), np.nanmax(spec.schedule[1], axis=0), g)
        p = dataclasses.replace(p, **{n: g[:, i] for i, n in enumerate(GAINS)})
    s = build(spec.setpoints, SETPOINT_NAMES)
    th = build(spec.thresholds, THRESHOLD_NAMES)
    t_names = [name for name in values if name in TERRAIN_AXES]
    if t_names:  # one terrain per cell, from the family and the cell's axis values
        from .terrain import build as build_terrain
        from .terrain import stack as stack_terrains

        fam = dict(spec.terrain_family)
        built = {}  # each distinct ground once: a rough one takes about 0.34 ms to
        # build, and the runner builds a queue of 256 cells (its padding all cell 0's)
        # for every call of the engine, also while the pools drain: the 64-seed sweep
        # of docs/benchmarks.md ran 1.49-1.55 s with every cell's built, 0.24-0.26 s
        # with each distinct one built once

        names = [TERRAIN_AXES[a][1] for a in t_names]

        def ground(i):
            key = tuple(float(values[a][i]) for a in t_names)
            if key not in built:
                built[key] = build_terrain(fam | dict(zip(names, key, strict=True)))
            return built[key]

        th = dataclasses.replace(th, terrain=stack_terrains([ground(i) for i in range(n)]))
    if spec.start == "upright":
        x0 = np.zeros((n, 10))
    else:
        base = spec.state if spec.start == "state" else PAPER_STATES[spec.start][0]
        x0 = np.broadcast_to(np.asarray(base, np.float64), (n, 10))
    off = np.zeros((n, 10))
    for i, sn in enumerate(STATE_NAMES):
        if f"d_{sn}" in values:
            off[:, i] = values[f"d_{sn}"]
    if "phi_d0" in values:
        phi, law = np.asarray(values["phi_d0"], np.float64), False
    elif spec.phi_d0 is not None:
        phi, law = np.full((n,), spec.phi_d0), False
    else:
        phi, law = np.zeros(n), True
    return _cells(p, s, th, x0, off, phi, upright=spec.start == "upright", law=law)


@functools.partial(jax.jit, static_argnames=("upright", "law"))
def _cells(p, s, th, x0, off, phi, *, upright, law) -> Cells:
    """`Cells` from per-cell values (one program per cell count: the sweeps give it
    queues of one fixed size). `upright`: start states from `upright_state`; `law`:
    the first swing's phi_d from the touchdown law at the start state."""
    if upright:
        x0 = jax.vmap(upright_state)(p, s)
    x0 = x0 + off
    if law:
        phi = jax.vmap(lambda x, pp, ss: default_phi_d(x, pp, ss))(x0, p, s)
    return Cells(p, s, th, x0, phi, jnp.ones(phi.shape, bool))


# ------------------------------------------------------------------ running

class SweepInterrupted(KeyboardInterrupt):
    """A sweep stopped by Ctrl-C (or a test's stop): what finished is saved. `saved`:
    cells finished (this run and resumed) in the progress folder `parts`, of `total`."""

    def __init__(self, saved: int, total: int, parts: str | None):
        super().__init__(f"sweep interrupted: {saved} of {total} cells saved"
                         + (f" in {parts}" if parts else " (no --out: nothing kept)"))
        self.saved, self.total, self.parts = saved, total, parts


def run_starts(params: Params, setpoints: Setpoints, thresholds: Thresholds, x0, phi_d0,
               *, n_steps: int = 100, opts: SolverOptions | None = None,
               lanes: int = DEFAULT_LANES) -> tuple[dict, SweepStats]:
    """Run a list of starts (not a grid) on the sweep engine: row `i` is the start
    `x0[i]` (shape `(N, 10)`, flight) with first-swing `phi_d0[i]`, on the parameters,
    set-points and thresholds whose leaves are numbers (shared) or arrays of shape
    `(N,)` (row `i`'s). The programs are the sweeps' (the same cache; no compilation
    for another `N` or other values). Returns `({field: numpy array (N, ...)} of
    `RESULT_FIELDS`, SweepStats)`; `steps` is the steps completed before a fall."""
    x0 = np.asarray(x0, np.float64)
    if x0.ndim != 2 or x0.shape[1] != 10 or x0.shape[0] == 0:
        raise ValueError(f"x0 must have shape (N, 10) with N >= 1, got {x0.shape}")
    n = x0.shape[0]
    phi = np.broadcast_to(np.asarray(phi_d0, np.float64), (n,))
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")

    def rows(obj, names):
        kw = {}
        for f in names:
            v = np.asarray(getattr(obj, f), np.float64)
            if v.ndim and v.shape != (n,):
                raise ValueError(f"{f} must be a number or have shape ({n},), got "
                                 f"{v.shape}")
            kw[f] = np.broadcast_to(v, (n,))
        if isinstance(obj, Thresholds):
            kw["terrain"] = terrain_for_cells(obj.terrain, n)
        return dataclasses.replace(obj, **kw)

    p = rows(params, PARAM_NAMES)
    s = rows(setpoints, SETPOINT_NAMES)
    th = rows(thresholds, THRESHOLD_NAMES)

    def take(obj, idx):
        return jax.tree_util.tree_map(lambda v: np.asarray(v)[idx], obj)

    def build(idx):  # (a ground that every cell shares stays as it is)
        th_idx = take_cells(th, lambda v: np.asarray(v)[idx])
        return _cells(take(p, idx), take(s, idx), th_idx, x0[idx],
                      np.zeros((len(idx), 10)), phi[idx], upright=False, law=False)

    runner = PoolRunner(DEFAULT_OPTS if opts is None else opts, int(lanes))
    stats = SweepStats(devices=runner.nd, processes=1)
    out = {}
    lock = threading.Lock()

    def report(ids, res):
        with lock:
            for k, v in res.items():
                if k not in out:
                    out[k] = np.zeros((n,) + v.shape[1:], v.dtype)
                out[k][ids] = v

    t = time.perf_counter()
    runner.drive(build, np.arange(n), int(n_steps), report, stats)
    stats.run_s = time.perf_counter() - t - stats.jit_s - stats.drain_jit_s
    stats.cells = n
    stats.hops = int(out["steps"].sum() + (out["result"] != Result.COMPLETED).sum())
    return out, stats


def steps_to_fall(
    axes,
    params: Params | None = None,
    setpoints: Setpoints | None = None,
    thresholds: Thresholds | None = None,
    *,
    start: str = "upright",
    state=None,
    phi_d0=None,
    n_steps: int = 100,
    opts: SolverOptions | None = None,
    out: str | None = None,
    lanes: int = DEFAULT_LANES,
    chunk_per_device: int | None = None,
    save_every: float = 10.0,
    progress: bool = False,
    devices: Sequence | None = None,
    stop=None,
    schedule=None,
    terrain=None,
):
    """Steps-to-fall map over the grid `axes` (`{name: values or "START:STOP:NUM"}`;
    names: any parameter, set-point or threshold, `d_<state>` start offsets, `phi_d0`,
    and the terrain axes `step_x`, `step_dh` (with `terrain="step:x=..,dh=.."`, the
    other value) and `rough_sigma`, `rough_seed` (with `terrain="rough:..."`).
    `terrain`: the ground of every cell (its text form, `terrain.parse`; replaces
    `thresholds.terrain`), the family the terrain axes vary.

    Returns `(xarray.Dataset, SweepStats)`. With `out`, finished cells are saved to
    `out + ".parts"` every `save_every` seconds and every `chunk_per_device` cells per
    device (default: 2 % of the grid), and the run is resumable (see module docstring).
    `lanes` per device (the compiled program depends on it, not on the grid).
    `opts`: the solver (default `DEFAULT_OPTS`: Dopri8, rtol 1e-9, atol 1e-10). `stop`:
    a `threading.Event` that interrupts the run like Ctrl-C (`SweepInterrupted`, what
    finished is saved). Ctrl-C raises `SweepInterrupted` the same way. `schedule`: a
    `schedule.GainSchedule`; every cell runs on the gains it gives at the cell's
    set-point, and cells outside its certified region are not run (`not_run`)."""
    spec = make_spec(axes, params, setpoints, thresholds, start, state, n_steps, opts,
                     phi_d0, schedule, terrain)
    if not (isinstance(lanes, (int, np.integer)) and lanes >= 2):
        raise ValueError(f"lanes must be an int >= 2, got {lanes!r}")
    if chunk_per_device is not None and not (
            isinstance(chunk_per_device, (int, np.integer)) and chunk_per_device >= 1):
        raise ValueError(f"chunk_per_device must be an int >= 1, got {chunk_per_device!r}")
    if not save_every > 0:
        raise ValueError(f"save_every must be > 0 seconds, got {save_every!r}")
    runner = PoolRunner(spec.opts, int(lanes), devices=devices)
    pid, nproc = jax.process_index(), jax.process_count()
    stats = SweepStats(devices=runner.nd, processes=nproc)
    save_cells = (max(1, spec.n_cells // 50) if chunk_per_device is None
                  else int(chunk_per_device) * runner.nd)

    if nproc > 1 and out is None:
        raise ValueError("a multi-process sweep needs out=FILE (results are shared "
                         "through FILE.parts on a shared file system)")
    parts = None
    if out is not None:
        parts = out + ".parts"
        os.makedirs(parts, exist_ok=True)
        meta_path = os.path.join(parts, "meta.json")
        meta = {"key": spec.key(), "layout": 2}
        if os.path.exists(meta_path):
            try:
                with open(meta_path) as f:
                    old = json.load(f)
            except (OSError, json.JSONDecodeError):
                old = None
            if old != meta:
                raise ValueError(
                    f"{parts} holds partial results of a different sweep (other grid, "
                    "parameters or options); remove it or choose another --out")
        elif pid == 0:
            tmp = meta_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(meta, f)
            os.replace(tmp, meta_path)

    prog = _Progress(spec, parts, pid, float(save_every), save_cells)
    if parts is not None:
        stats.cells_resumed = prog.load_parts()
    saves0 = prog.saves
    outside = np.zeros(spec.n_cells, bool)
    if spec.schedule is not None:
        outside = np.isnan(spec.schedule[1][:, 0])
        prog.done |= outside  # no gains there: results stay NOT_RUN
    todo = np.flatnonzero(~prog.done)
    todo = todo[todo % nproc == pid]  # this process's cells
    show = progress and pid == 0
    holder = [None]  # the progress bar, made once the engine is ready
    if show:
        print(f"preparing the sweep engine for {runner.nd} device(s), {runner.lanes} "
              f"lanes each (compiled once per machine, then loaded from the cache) ...",
              file=sys.stderr, flush=True)
    stop = threading.Event() if stop is None else stop
    t_run = [None]

    def compiled():
        t_run[0] = time.perf_counter()
        if show:
            from tqdm.auto import tqdm

            how = ("loaded from the cache" if stats.programs_compiled == 0
                   else "compiled")
            print(f"engine ready in {stats.jit_s:.1f} s ({how})", file=sys.stderr,
                  flush=True)
            holder[0] = tqdm(total=spec.n_cells, unit="cell", desc="steps-to-fall",
                             smoothing=0.1, initial=int(prog.done.sum()))

    def tick():
        prog.maybe_save()
        bar = holder[0]
        if bar is not None and prog.new:
            with prog.lock:
                new, prog.new = prog.new, 0
            bar.update(new)
            falls = int(np.sum(prog.done & (prog.results["result"] != Result.COMPLETED)))
            bar.set_postfix(falls=falls, saved=prog.saves)

    try:
        if todo.size:
            runner.drive(lambda i: make_cells(spec, i), todo, spec.n_steps, prog.report,
                         stats, tick=tick, stop=stop, on_compiled=compiled)
    except KeyboardInterrupt:
        prog.maybe_save(force=True)
        if holder[0] is not None:
            holder[0].close()
        raise SweepInterrupted(int(prog.done.sum()) if parts else 0, spec.n_cells,
                               parts) from None
    prog.maybe_save(force=True)
    if holder[0] is not None:
        holder[0].update(prog.new)
        holder[0].close()
    if t_run[0] is not None:
        stats.run_s = time.perf_counter() - t_run[0] - stats.drain_jit_s
    ran = np.zeros(spec.n_cells, bool)
    ran[todo] = True
    r = prog.results
    stats.cells = int(ran.sum())
    stats.hops = int(r["steps"][ran].sum() + (r["result"][ran] != Result.COMPLETED).sum())
    stats.saves = prog.saves - saves0

    if nproc > 1:
        # Processes meet through the shared folder, not a collective: their shares may
        # take very different times (one compiles, another loads its programs), longer
        # than a collective's time-out.
        _touch(os.path.join(parts, f"done_{pid}"))
        if pid != 0:  # process 0 gathers and writes the file
            _wait_for(lambda: os.path.exists(out), f"{out} (written by process 0)")
            return open_sweep(out), stats
        _wait_for(lambda: all(os.path.exists(os.path.join(parts, f"done_{k}"))
                              for k in range(nproc)),
                  f"every process's results in {parts}")
        prog.load_parts()
    if not prog.done.all():
        missing = int((~prog.done).sum())
        raise RuntimeError(f"{missing} cells have no result (a process's parts are "
                           f"missing in {parts})")

    ds = to_dataset(spec, prog.results)
    if spec.schedule is not None:
        ds.attrs["schedule"] = spec.schedule[0]
        ds.attrs["schedule_cells_outside"] = int(outside.sum())
    if out is not None and pid == 0:
        write_dataset(ds, out)
        shutil.rmtree(parts, ignore_errors=True)
    return ds, stats


