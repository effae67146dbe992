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

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import __version__, compile_cache, engine, rk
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
    validate,
    with_values,
)
from .results import RESULT_LABELS, Result
from .simulation import default_phi_d
from .solver import SolverOptions
from .starts import PAPER_STATES, START_NAMES, upright_state

OFFSET_NAMES = tuple(f"d_{n}" for n in STATE_NAMES)  # additive start offsets
SWEEPABLE = ALL_NAMES + OFFSET_NAMES + ("phi_d0",)
UNITS = {
    "m_c": "kg", "m_f": "kg", "J": "kg m^2", "d": "m", "l0": "m", "k": "N/m",
    "g": "m/s^2", "c": "Nm/rad", "b": "Nms/rad", "phi0": "rad", "K": "rad/(m/s)",
    "d_vpp": "m", "delta": "rad", "b_leg": "N s/m", "xd_c_des": "m/s", "l0_des": "m",
    "y_c_min": "m", "theta_max": "rad", "t_phase_max": "s", "t_phase_min": "s",
    "phi_d0": "rad",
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
        }

    def key(self) -> str:
        text = json.dumps(self.config(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


# The sweeps' solver: Dopri8 at the paper's tolerances (module docstring).
DEFAULT_OPTS = SolverOptions(solver=diffrax.Dopri8())


def make_spec(axes, params=None, setpoints=None, thresholds=None, start="upright",
              state=None, n_steps=100, opts=None, phi_d0=None) -> SweepSpec:
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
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
    return SweepSpec(tuple(parsed), params, setpoints, thresholds, start, state,
                     phi_d0, int(n_steps), opts)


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
        return dataclasses.replace(obj, **kw)

    p = build(spec.params, PARAM_NAMES)
    s = build(spec.setpoints, SETPOINT_NAMES)
    th = build(spec.thresholds, THRESHOLD_NAMES)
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


@dataclasses.dataclass
class SweepStats:
    jit_s: float = 0.0  # compilation (or loading it from the cache), all devices
    run_s: float = 0.0  # wall time of the runs, after compilation
    cells: int = 0  # cells run here (not resumed)
    lane_iterations: int = 0
    busy_lane_iterations: int = 0
    accepted_steps: int = 0
    hops: int = 0  # simulated hops: completed steps + the step each fall ended in
    cells_resumed: int = 0  # cells read back from an interrupted run's parts
    saves: int = 0  # progress files written
    programs_loaded: int = 0  # engine programs loaded from the program cache
    programs_compiled: int = 0  # engine programs traced and compiled
    devices: int = 1
    processes: int = 1

    @property
    def lane_efficiency(self):
        return self.busy_lane_iterations / max(self.lane_iterations, 1)

    def as_dict(self):
        d = dataclasses.asdict(self)
        d["lane_efficiency"] = self.lane_efficiency
        d["us_per_lane_hop"] = 1e6 * self.run_s / max(self.hops, 1)
        return d


TRACES = {"pool_init": 0, "pool_advance": 0}  # how often the engine was traced
_PROGRAMS = {}  # compiled engine programs of this process
_PROGRAMS_LOCK = threading.Lock()
RESULT_FIELDS = ("steps", "result", "apex_x", "apex_phi_d", "t_end")
DEFAULT_LANES = 512  # lanes per device
ITERATIONS_PER_CALL = 2048  # solver iterations per call of the compiled pool step


class SweepInterrupted(KeyboardInterrupt):
    """A sweep stopped by Ctrl-C (or a test's stop): what finished is saved. `saved`:
    cells finished (this run and resumed) in the progress folder `parts`, of `total`."""

    def __init__(self, saved: int, total: int, parts: str | None):
        super().__init__(f"sweep interrupted: {saved} of {total} cells saved"
                         + (f" in {parts}" if parts else " (no --out: nothing kept)"))
        self.saved, self.total, self.parts = saved, total, parts


class PoolRunner:
    """Runs cells on every local device, each device a persistent lane pool
    (`engine.pool_advance`) fed from one shared queue of pending cells.

    The compiled programs depend only on the lane count, the queue size (both fixed
    here, not by the grid), the solver options and the device: a sweep of any grid,
    any number of cells, any `n_steps` and any parameter values runs the same
    programs (and, with JAX's persistent cache on, loads them from disk). Each device
    is driven by a host thread: it tops its queue up from the pending cells, runs up to
    `iterations` solver iterations per call, and reports the runs that finished; the
    lanes never drain between queues, only at the end of all the work. (A `shard_map`
    over the devices would be the one-program way, but optimistix's root finder does
    not trace under it in this JAX version.) A cell's result does not depend on its
    lane, device or call: its bits are the same in any schedule (tests)."""

    def __init__(self, opts: SolverOptions, lanes: int = DEFAULT_LANES,
                 queue: int | None = None, devices=None,
                 iterations: int = ITERATIONS_PER_CALL):
        if not (isinstance(lanes, (int, np.integer)) and lanes >= 2):
            raise ValueError(f"lanes must be an int >= 2, got {lanes!r}")
        self.opts = opts
        self.devices = list(jax.local_devices() if devices is None else devices)
        self.nd = len(self.devices)
        self.lanes = int(lanes)
        self.queue = self.lanes if queue is None else int(queue)
        self.iterations = int(iterations)

        def init(c):
            TRACES["pool_init"] += 1
            return engine.pool_init(c, self.lanes, opts)

        def advance(pool, q, n, it):
            TRACES["pool_advance"] += 1
            return engine.pool_advance(pool, q, n, it, opts)

        self._init, self._advance = jax.jit(init), jax.jit(advance)
        self._lower_lock = threading.Lock()

    def programs(self, q, n, it, dev, stats: SweepStats | None = None):
        """The compiled `(init, advance)` programs for `dev`: from this process's
        memory, else from the program cache (`compile_cache`), else compiled."""
        key = (self.lanes, self.queue, self.opts, dev.id,
               str(jax.tree_util.tree_structure(q)))
        with _PROGRAMS_LOCK:
            if key in _PROGRAMS:
                return _PROGRAMS[key]
        extra = {"lanes": self.lanes, "queue": self.queue,
                 "opts": repr(self.opts.describe())}
        init, l1 = compile_cache.compile_program("pool_init", self._init, (q.cells,),
                                                 dev, extra, self._lower_lock)
        pool = init(q.cells)  # an example argument of the advance program
        adv, l2 = compile_cache.compile_program("pool_advance", self._advance,
                                                (pool, q, n, it), dev, extra,
                                                self._lower_lock)
        with _PROGRAMS_LOCK:
            _PROGRAMS[key] = (init, adv)
            if stats is not None:
                stats.programs_loaded += l1 + l2
                stats.programs_compiled += 2 - l1 - l2
        return init, adv

    def run(self, build, ids: np.ndarray, n_steps: int, report, stop, stats: SweepStats,
            on_compiled=None):
        """Run the cells `ids` (`build(ids)` gives their `Cells`, any length) for
        `n_steps` steps each. `report(ids, results)` is called (from the device threads,
        one at a time) with every batch of finished runs (`results`: numpy arrays of
        `RESULT_FIELDS`); `stop` (a `threading.Event`) ends the run after the calls in
        flight. `on_compiled()` is called once all devices have their programs."""
        import queue as queue_mod

        ids = np.asarray(ids, np.int64)
        # each device's share, cells interleaved (balanced), popped from the end; a
        # device whose share is used up takes cells from the largest other share
        pending = [list(ids[d::self.nd][::-1]) for d in range(self.nd)]
        lock = threading.Lock()
        compiled = threading.Barrier(self.nd, action=on_compiled)
        errors = queue_mod.Queue()
        Q = self.queue

        def build_queue(local):
            idx = np.zeros(Q, np.int64)
            idx[:len(local)] = local
            cells = build(idx)
            return engine.Queue(cells, jnp.asarray(idx, jnp.int32),
                                jnp.asarray(len(local), jnp.int32),
                                jnp.asarray(True))

        def worker(dev):
            own = pending[self.devices.index(dev)]
            try:
                t = time.perf_counter()
                q = jax.device_put(build_queue([]), dev)
                n = jax.device_put(jnp.asarray(n_steps, jnp.int32), dev)
                it = jax.device_put(jnp.asarray(self.iterations, jnp.int32), dev)
                init, adv = self.programs(q, n, it, dev, stats)
                pool = init(q.cells)
                with lock:
                    stats.jit_s = max(stats.jit_s, time.perf_counter() - t)
                compiled.wait()
                local, in_flight = [], 0
                while not stop.is_set():
                    with lock:
                        while len(local) < Q:
                            src = own if own else max(pending, key=len)
                            if not src:
                                break
                            local.append(src.pop())
                        more = any(pending)
                    if not local and in_flight == 0:
                        break
                    q = build_queue(local)
                    q = eqx.tree_at(lambda a: a.more, q, jnp.asarray(more))
                    pool, fin = adv(pool, jax.device_put(q, dev), n, it)
                    fin = jax.tree_util.tree_map(np.asarray, fin)
                    local = local[int(fin.taken):]
                    in_flight = int(fin.in_flight)
                    k = int(fin.n)
                    if k:
                        report(fin.ids[:k].astype(np.int64),
                               {f: getattr(fin.result, f)[:k] for f in RESULT_FIELDS})
                with lock:
                    for f, v in zip(("lane_iterations", "busy_lane_iterations",
                                     "accepted_steps"),
                                    (int(pool.stats.iterations) * self.lanes,
                                     int(pool.stats.busy_lane_iterations),
                                     int(pool.stats.accepted_steps)), strict=True):
                        setattr(stats, f, getattr(stats, f) + v)
            except BaseException as e:  # reported to the caller's thread
                errors.put(e)
                compiled.abort()

        threads = [threading.Thread(target=worker, args=(d,), daemon=True,
                                    name=f"ultmodel-pool-{d.id}") for d in self.devices]
        for th in threads:
            th.start()
        return threads, errors

    def drive(self, build, ids, n_steps, report, stats, tick=None, stop=None,
              on_compiled=None):
        """`run` to the end in the caller's thread, calling `tick()` about every 50 ms;
        an error in a device thread is raised here; Ctrl-C (or `stop.set()`) stops the
        device threads after their calls in flight (about a second) and raises
        `KeyboardInterrupt`."""
        stop = threading.Event() if stop is None else stop
        threads, errors = self.run(build, ids, n_steps, report, stop, stats,
                                   on_compiled=on_compiled)
        try:
            while any(th.is_alive() for th in threads):
                time.sleep(0.05)
                if not errors.empty():
                    raise errors.get()
                if stop.is_set():
                    raise KeyboardInterrupt
                if tick is not None:
                    tick()
            if not errors.empty():
                raise errors.get()
        except BaseException:
            stop.set()
            # a call in flight ends within `iterations` (about a second); a thread that
            # is still compiling cannot be stopped, and is not waited for
            deadline = time.monotonic() + 3.0
            for th in threads:
                th.join(timeout=max(0.0, deadline - time.monotonic()))
            raise
        if tick is not None:
            tick()


def _touch(path):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("done\n")
    os.replace(tmp, path)


def _wait_for(ready, what: str, poll: float = 0.2, say_every: float = 60.0):
    """Poll `ready()`; say on stderr what is awaited every `say_every` seconds."""
    t0 = last = time.monotonic()
    while not ready():
        time.sleep(poll)
        if time.monotonic() - last >= say_every:
            last = time.monotonic()
            print(f"waiting for {what} ({last - t0:.0f} s)", file=sys.stderr, flush=True)


def _save_npz(path, **arrays):
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


class _Progress:
    """The sweep's results and its progress folder `FILE.nc.parts` (if any): finished
    cells are kept in memory and written as `part_<process>_<n>.npz` files (cell ids
    and results) at most every `save_s` seconds or `save_cells` cells, atomically, so
    that a killed run loses at most what finished since."""

    def __init__(self, spec: SweepSpec, parts: str | None, pid: int, save_s: float,
                 save_cells: int):
        n = spec.n_cells
        self.results = {
            "steps": np.zeros(n, np.int32),
            "result": np.full(n, Result.NOT_RUN, np.int32),
            "apex_x": np.full((n, 10), np.nan),
            "apex_phi_d": np.full(n, np.nan),
            "t_end": np.full(n, np.nan),
        }
        self.done = np.zeros(n, bool)
        self.parts, self.pid = parts, pid
        self.save_s, self.save_cells = save_s, save_cells
        self.unsaved = []  # (ids, results) batches not yet written
        self.n_unsaved = 0
        self.last_save = time.monotonic()
        self.lock = threading.Lock()
        self.new = 0  # finished here since the last progress-bar update
        self.saves = 0

    def load_parts(self) -> int:
        """Read the finished cells of an interrupted run; returns how many. Files that
        cannot be read (a crash while one was written) are skipped: their cells run
        again."""
        count = 0
        for name in sorted(os.listdir(self.parts)):
            if not (name.startswith("part_") and name.endswith(".npz")):
                continue
            try:
                with np.load(os.path.join(self.parts, name)) as z:
                    ids = z["ids"]
                    res = {k: z[k] for k in self.results}
            except Exception:  # noqa: BLE001  (a partial file: its cells run again)
                continue
            new = ~self.done[ids]
            for k, v in res.items():
                self.results[k][ids[new]] = v[new]
            self.done[ids[new]] = True
            count += int(new.sum())
        self.saves = sum(n.startswith(f"part_{self.pid}_") for n in os.listdir(self.parts))
        return count

    def report(self, ids, res):
        with self.lock:
            for k, v in res.items():
                self.results[k][ids] = v
            self.done[ids] = True
            self.unsaved.append((ids, res))
            self.n_unsaved += len(ids)
            self.new += len(ids)

    def maybe_save(self, force=False):
        with self.lock:
            due = (self.n_unsaved >= self.save_cells
                   or time.monotonic() - self.last_save >= self.save_s)
            if self.parts is None or not self.unsaved or not (force or due):
                return
            batches, self.unsaved, self.n_unsaved = self.unsaved, [], 0
            self.last_save = time.monotonic()
            k = self.saves
            self.saves += 1
        ids = np.concatenate([b[0] for b in batches])
        res = {f: np.concatenate([b[1][f] for b in batches]) for f in self.results}
        _save_npz(os.path.join(self.parts, f"part_{self.pid}_{k:06d}.npz"), ids=ids,
                  **res)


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
):
    """Steps-to-fall map over the grid `axes` (`{name: values or "START:STOP:NUM"}`;
    names: any parameter, set-point or threshold, `d_<state>` start offsets, `phi_d0`).

    Returns `(xarray.Dataset, SweepStats)`. With `out`, finished cells are saved to
    `out + ".parts"` every `save_every` seconds and every `chunk_per_device` cells per
    device (default: 2 % of the grid), and the run is resumable (see module docstring).
    `lanes` per device (the compiled program depends on it, not on the grid).
    `opts`: the solver (default `DEFAULT_OPTS`: Dopri8, rtol 1e-9, atol 1e-10). `stop`:
    a `threading.Event` that interrupts the run like Ctrl-C (`SweepInterrupted`, what
    finished is saved). Ctrl-C raises `SweepInterrupted` the same way."""
    spec = make_spec(axes, params, setpoints, thresholds, start, state, n_steps, opts,
                     phi_d0)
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
        stats.run_s = time.perf_counter() - t_run[0]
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
    if out is not None and pid == 0:
        write_dataset(ds, out)
        shutil.rmtree(parts, ignore_errors=True)
    return ds, stats


# ------------------------------------------------------------------ output


def versions() -> dict:
    import diffrax
    import equinox
    import optimistix

    return {"ultmodel_jax": __version__, "jax": jax.__version__,
            "diffrax": diffrax.__version__, "equinox": equinox.__version__,
            "optimistix": optimistix.__version__, "numpy": np.__version__}


def to_dataset(spec: SweepSpec, results: dict):
    import xarray as xr

    dims = tuple(n for n, _ in spec.axes)
    shape = spec.shape
    coords = {n: (n, v, {"units": UNITS.get(n, "")}) for n, v in spec.axes}
    coords["state"] = ("state", list(STATE_NAMES))
    codes = sorted(RESULT_LABELS)
    ds = xr.Dataset(
        {
            "steps_to_fall": (dims, results["steps"].reshape(shape).astype(np.int32),
                              {"long_name": f"steps completed before a fall (max "
                                            f"{spec.n_steps})"}),
            "result": (dims, results["result"].reshape(shape).astype(np.int32),
                       {"long_name": "why the run stopped",
                        "flag_values": np.array(codes, np.int32),
                        "flag_meanings": " ".join(RESULT_LABELS[c] for c in codes)}),
            "apex_state": (dims + ("state",), results["apex_x"].reshape(shape + (10,)),
                           {"long_name": "last apex state of a step (NaN: none)"}),
            "apex_phi_d": (dims, results["apex_phi_d"].reshape(shape),
                           {"long_name": "phi_d at the last apex", "units": "rad"}),
            "t_end": (dims, results["t_end"].reshape(shape),
                      {"long_name": "time at which the run ended", "units": "s"}),
        },
        coords=coords,
    )
    attrs = {"title": "ULT-model steps-to-fall map", "complete": 1,
             "n_steps": spec.n_steps, "start": spec.start,
             "start_state": json.dumps(None if spec.state is None else
                                       [float(x) for x in spec.state]),
             "axes": " ".join(dims), "config": json.dumps(spec.config(), sort_keys=True),
             "versions": json.dumps(versions(), sort_keys=True),
             "result_codes": json.dumps({RESULT_LABELS[c]: c for c in codes})}
    for k, v in as_dict(spec.params, spec.setpoints, spec.thresholds).items():
        attrs[f"param_{k}"] = v
    for k, v in spec.opts.describe().items():
        attrs[f"solver_{k}"] = v
    for k, v in versions().items():
        attrs[f"version_{k}"] = v
    ds.attrs.update(attrs)
    return ds


def write_dataset(ds, out: str):
    """Write atomically (temporary file, then rename): `out` exists only when whole.
    netCDF3 through SciPy, which writes byte-identical files for identical data."""
    tmp = out + ".tmp"
    ds.to_netcdf(tmp, engine="scipy", format="NETCDF3_64BIT")
    os.replace(tmp, out)


def open_sweep(path: str):
    """Open a finished sweep file (refuses a partial one)."""
    import xarray as xr

    if not os.path.exists(path):
        if os.path.isdir(path + ".parts"):
            raise ValueError(f"{path} is not complete (partial results in {path}.parts); "
                             "rerun the same sweep command to finish it")
        raise ValueError(f"no such sweep file: {path}")
    if os.path.isdir(path):
        raise ValueError(f"{path} is a directory, not a sweep file")
    try:
        ds = xr.open_dataset(path, engine="scipy").load()
    except Exception as e:  # noqa: BLE001  (xarray/SciPy raise many kinds)
        raise ValueError(f"{path} is not a netCDF sweep file written by `ultmodel sweep` "
                         f"(unreadable: truncated, or another format; "
                         f"{type(e).__name__})") from None
    if int(ds.attrs.get("complete", 0)) != 1 or "steps_to_fall" not in ds:
        raise ValueError(f"{path} is not a complete ultmodel sweep")
    return ds
