"""Steps-to-fall maps (spec section 6) over grids of parameters, set-points and start
offsets: the project's main job.

`steps_to_fall(axes, ...)` builds one cell per grid point, runs all cells through the
lane-refill engine (`engine.run_pool`) in chunks, sharded over all local devices
(`jax.sharding`), and across processes/hosts when `jax.distributed` is initialised
(each process takes every `process_count`-th chunk; process 0 writes the dataset).
With `out=FILE.nc` every finished chunk is saved to `FILE.nc.parts/`, so a rerun after
an interruption continues where it stopped; `FILE.nc` appears only when complete
(atomic rename, attribute `complete = 1`).

Solver: `opts.solver` may be any of diffrax's first-same-as-last explicit RK solvers
(`engine`); the default (`DEFAULT_OPTS`) is Dopri8 at the paper's tolerances (rtol
1e-9, atol 1e-10). It takes about 6x fewer steps per hop than Tsit5 and runs the
benchmark's sweep about 2x faster; with the engine's event polish (`engine`), its last
apex states on the benchmark's basin map track SciPy's DOP853 at rtol 1e-12 to 4.3e-8
after 100 steps (Tsit5 at the same tolerances: 1.5e-7; README, "Solver choice").
`simulate` keeps Tsit5 (there diffrax locates events on the dense interpolant, which
for Dopri8 is the less accurate choice).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections.abc import Sequence

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from . import __version__, rk
from .dynamics import STATE_NAMES
from .engine import Cells, run_pool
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
            base = np.broadcast_to(np.asarray(getattr(obj, f)), (n,))
            kw[f] = jnp.asarray(values.get(f, base), jnp.float64)
        return dataclasses.replace(obj, **kw)

    p = build(spec.params, PARAM_NAMES)
    s = build(spec.setpoints, SETPOINT_NAMES)
    th = build(spec.thresholds, THRESHOLD_NAMES)
    if spec.start == "upright":
        x0 = jax.vmap(upright_state)(p, s)
    else:
        base = spec.state if spec.start == "state" else PAPER_STATES[spec.start][0]
        x0 = jnp.broadcast_to(jnp.asarray(base, jnp.float64), (n, 10))
    off = np.zeros((n, 10))
    for i, sn in enumerate(STATE_NAMES):
        if f"d_{sn}" in values:
            off[:, i] = values[f"d_{sn}"]
    x0 = x0 + jnp.asarray(off)
    if "phi_d0" in values:
        phi = jnp.asarray(values["phi_d0"], jnp.float64)
    elif spec.phi_d0 is not None:
        phi = jnp.full((n,), spec.phi_d0, jnp.float64)
    else:
        phi = jax.vmap(lambda x, pp, ss: default_phi_d(x, pp, ss))(x0, p, s)
    return Cells(p, s, th, x0, phi, jnp.ones((n,), bool))


# ------------------------------------------------------------------ running


@dataclasses.dataclass
class SweepStats:
    jit_s: float = 0.0
    run_s: float = 0.0
    cells: int = 0
    lane_iterations: int = 0
    busy_lane_iterations: int = 0
    accepted_steps: int = 0
    hops: int = 0  # simulated hops: completed steps + the step each fall ended in
    chunks_run: int = 0
    chunks_resumed: int = 0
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


class _Runner:
    """Runs chunks of cells on all local devices.

    Each device gets its own share of a chunk (cells interleaved over devices for load
    balance) and runs its own lane-refill loop: the per-device programs are dispatched
    asynchronously and run concurrently, with no collectives between them. (A
    `shard_map` over the devices would be the one-program way, but optimistix's root
    finder does not trace under it in this JAX version.)"""

    def __init__(self, n_steps: int, opts: SolverOptions, lanes: int,
                 chunk_per_device: int, devices=None):
        self.devices = list(jax.local_devices() if devices is None else devices)
        self.nd = len(self.devices)
        self.lanes = lanes
        self.per_dev = chunk_per_device
        self.chunk = chunk_per_device * self.nd

        def per_device(cells):
            out, st = run_pool(cells, n_steps, lanes, opts)
            return out, jnp.stack([st.iterations, st.busy_lane_iterations,
                                   st.accepted_steps])

        self.fn = jax.jit(per_device)
        self.compiled = {}

    def run(self, build, flat_idx: np.ndarray, stats: SweepStats):
        """Results of the cells `build(indices)` (a `Cells`) for `flat_idx`."""
        n = len(flat_idx)
        pad = np.full(self.chunk, -1, np.int64)
        pad[:n] = flat_idx
        shares = [pad[d::self.nd] for d in range(self.nd)]  # interleaved
        placed = []
        for dev, share in zip(self.devices, shares, strict=True):
            real = share >= 0
            cells = build(np.where(real, share, 0))
            cells = dataclasses.replace(cells, real=jnp.asarray(real))
            placed.append(jax.device_put(cells, dev))
        if not self.compiled:
            from concurrent.futures import ThreadPoolExecutor

            t = time.perf_counter()
            with ThreadPoolExecutor(self.nd) as pool:  # XLA compiles in parallel
                exes = list(pool.map(lambda c: self.fn.lower(c).compile(), placed))
            self.compiled = dict(zip(self.devices, exes, strict=True))
            stats.jit_s += time.perf_counter() - t
        t = time.perf_counter()
        outs = [self.compiled[dev](cells)
                for dev, cells in zip(self.devices, placed, strict=True)]
        outs = jax.tree_util.tree_map(np.asarray, outs)  # waits for all devices
        stats.run_s += time.perf_counter() - t
        res = {}
        for k in ("steps", "result", "apex_x", "apex_phi_d", "t_end"):
            full = np.empty((self.chunk,) + getattr(outs[0][0], k).shape[1:],
                            getattr(outs[0][0], k).dtype)
            for d, (o, _) in enumerate(outs):
                full[d::self.nd] = getattr(o, k)
            res[k] = full[:n]
        for _, st in outs:
            stats.lane_iterations += int(st[0]) * self.lanes
            stats.busy_lane_iterations += int(st[1])
            stats.accepted_steps += int(st[2])
        fell = res["result"] != Result.COMPLETED
        stats.hops += int(res["steps"].sum() + fell.sum())
        stats.cells += n
        return res


def _save_npz(path, **arrays):
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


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
    lanes: int = 512,
    chunk_per_device: int | None = None,
    progress: bool = False,
    devices: Sequence | None = None,
    _stop_after_chunks: int | None = None,
):
    """Steps-to-fall map over the grid `axes` (`{name: values or "START:STOP:NUM"}`;
    names: any parameter, set-point or threshold, `d_<state>` start offsets, `phi_d0`).

    Returns `(xarray.Dataset, SweepStats)`. With `out`, results are saved per chunk
    and the run is resumable (see module docstring). `lanes` per device; a chunk is
    `chunk_per_device` cells per device (default `4 * lanes`). `opts`: the solver
    (default `DEFAULT_OPTS`: Dopri8, rtol 1e-9, atol 1e-10)."""
    spec = make_spec(axes, params, setpoints, thresholds, start, state, n_steps, opts,
                     phi_d0)
    if not (isinstance(lanes, int) and lanes >= 1):
        raise ValueError(f"lanes must be an int >= 1, got {lanes!r}")
    per_dev = 4 * lanes if chunk_per_device is None else int(chunk_per_device)
    if per_dev < 1:
        raise ValueError(f"chunk_per_device must be >= 1, got {chunk_per_device!r}")
    nd = len(jax.local_devices() if devices is None else devices)
    share = -(-spec.n_cells // nd)  # cells per device in all
    per_dev = min(per_dev, share)
    # No more lanes than cells to give them, but at least 2: XLA compiles a one-lane
    # program differently (last-bit differences); from 2 lanes on a cell's result is
    # bitwise the same in any batch.
    lanes = max(2, min(lanes, per_dev))
    runner = _Runner(spec.n_steps, spec.opts, lanes, per_dev, devices)
    n_chunks = -(-spec.n_cells // runner.chunk)
    pid, nproc = jax.process_index(), jax.process_count()
    stats = SweepStats(devices=runner.nd, processes=nproc)

    if nproc > 1 and out is None:
        raise ValueError("a multi-process sweep needs out=FILE (chunks are shared "
                         "through FILE.parts on a shared file system)")
    parts = None
    if out is not None:
        parts = out + ".parts"
        os.makedirs(parts, exist_ok=True)
        meta_path = os.path.join(parts, "meta.json")
        meta = {"key": spec.key(), "chunk": runner.chunk, "n_chunks": n_chunks}
        if os.path.exists(meta_path):
            with open(meta_path) as f:
                old = json.load(f)
            if old != meta:
                raise ValueError(
                    f"{parts} holds partial results of a different sweep (other grid, "
                    "parameters, options or chunking); remove it or choose another --out")
        elif pid == 0:
            tmp = meta_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(meta, f)
            os.replace(tmp, meta_path)

    results = {
        "steps": np.zeros(spec.n_cells, np.int32),
        "result": np.full(spec.n_cells, Result.NOT_RUN, np.int32),
        "apex_x": np.full((spec.n_cells, 10), np.nan),
        "apex_phi_d": np.full(spec.n_cells, np.nan),
        "t_end": np.full(spec.n_cells, np.nan),
    }
    bar = None
    if progress and pid == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=spec.n_cells, unit="cell", desc="steps-to-fall", smoothing=0.1)
    falls = 0
    done_here = 0
    mine = [c for c in range(n_chunks) if c % nproc == pid]
    for c in range(n_chunks):
        idx = np.arange(c * runner.chunk, min((c + 1) * runner.chunk, spec.n_cells))
        path = None if parts is None else os.path.join(parts, f"chunk_{c:06d}.npz")
        if path is not None and os.path.exists(path):
            with np.load(path) as z:
                res = {k: z[k] for k in results}
            stats.chunks_resumed += c in mine
        elif c in mine:
            res = runner.run(lambda i: make_cells(spec, i), idx, stats)
            stats.chunks_run += 1
            if path is not None:
                _save_npz(path, **res)
            done_here += 1
        else:
            continue  # another process's chunk
        for k in results:
            results[k][idx] = res[k]
        falls += int(np.sum(res["result"] != Result.COMPLETED))
        if bar is not None:
            bar.update(len(idx))
            bar.set_postfix(falls=falls, jit_s=f"{stats.jit_s:.1f}",
                            run_s=f"{stats.run_s:.1f}")
        if _stop_after_chunks is not None and done_here >= _stop_after_chunks:
            if bar is not None:
                bar.close()
            raise KeyboardInterrupt("stopped on request (test hook)")
    if bar is not None:
        bar.close()

    if nproc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("ultmodel_sweep_chunks_written")
        for c in range(n_chunks):
            idx = np.arange(c * runner.chunk, min((c + 1) * runner.chunk, spec.n_cells))
            with np.load(os.path.join(parts, f"chunk_{c:06d}.npz")) as z:
                for k in results:
                    results[k][idx] = z[k]

    ds = to_dataset(spec, results)
    if out is not None and pid == 0:
        write_dataset(ds, out)
        shutil.rmtree(parts, ignore_errors=True)
    if nproc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("ultmodel_sweep_file_written")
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
    ds = xr.open_dataset(path, engine="scipy").load()
    if int(ds.attrs.get("complete", 0)) != 1:
        raise ValueError(f"{path} is not a complete ultmodel sweep")
    return ds
