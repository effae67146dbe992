"""The device runner shared by sweeps and the gain screen: one persistent lane pool
per local device (`engine.pool_advance`), fed from one queue of pending cells by a
host thread per device (`PoolRunner`), with the engine's compiled programs kept in
memory and in the program cache (`compile_cache`). It owns the engine's default
solver (`DEFAULT_OPTS`) and lane count (`DEFAULT_LANES`)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import threading
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import compile_cache, engine
from .solver import SolverOptions

#: the engine's default solver: Dopri8 at the paper's tolerances (docs/solvers.md)
DEFAULT_OPTS = SolverOptions(solver=diffrax.Dopri8())
#: the sweep engine's solvers on offer (by diffrax name)
SWEEP_SOLVERS = ("Tsit5", "Dopri5", "Dopri8")


def solver_options(name: str, rtol: float = 1e-9, atol: float = 1e-10) -> SolverOptions:
    """`SolverOptions` for the diffrax solver `name` (one of `SWEEP_SOLVERS`)."""
    if name not in SWEEP_SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SWEEP_SOLVERS)}, got {name!r}")
    return SolverOptions(solver=getattr(diffrax, name)(), rtol=rtol, atol=atol)


def cpu_cores() -> int:
    """The CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def use_all_cpu_cores():
    """Split the host CPU into one JAX device per core (sweeps run one lane pool per
    device) unless the user set XLA_FLAGS' device count, and let XLA:CPU's vectoriser
    use 512-bit vectors unless the user chose a width (`prefer_vector_width` is a
    preference: on a CPU without AVX-512 LLVM keeps to the widths it has; the
    measurement is in docs/developer.md). Only effective before JAX starts its
    backends (a no-op after)."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():  # too late (e.g. main() called in-process)
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        flags += f" --xla_force_host_platform_device_count={cpu_cores()}"
    if "xla_cpu_prefer_vector_width" not in flags:
        flags += " --xla_cpu_prefer_vector_width=512"
    os.environ["XLA_FLAGS"] = flags.strip()


@dataclasses.dataclass
class SweepStats:
    jit_s: float = 0.0  # compilation (or loading it from the cache), all devices
    run_s: float = 0.0  # wall time of the runs, after compilation
    cells: int = 0  # cells run here (not resumed)
    lane_iterations: int = 0
    busy_lane_iterations: int = 0  # lane-iterations that advanced a running cell
    waiting_lane_iterations: int = 0  # lane-iterations a cell waited for the event path
    accepted_steps: int = 0
    hops: int = 0  # simulated hops: completed steps + the step each fall ended in
    cells_resumed: int = 0  # cells read back from an interrupted run's parts
    saves: int = 0  # progress files written
    programs_loaded: int = 0  # engine programs loaded from the program cache
    programs_compiled: int = 0  # engine programs traced and compiled
    shrinks: int = 0  # device pools that drained and moved into fewer lanes
    drain_jit_s: float = 0.0  # getting the drained pools' program (most of any device;
    # not in run_s)
    devices: int = 1
    processes: int = 1

    @property
    def lane_efficiency(self):
        return self.busy_lane_iterations / max(self.lane_iterations, 1)

    @property
    def waiting_fraction(self):
        """The lane-iterations cells waited for the event path, of all; the rest of
        the idle ones (`1 - lane_efficiency - waiting_fraction`) had no cell (the
        queue had run dry: the end of a sweep, or of a chunk's cells)."""
        return self.waiting_lane_iterations / max(self.lane_iterations, 1)

    def as_dict(self):
        d = dataclasses.asdict(self)
        d["lane_efficiency"] = self.lane_efficiency
        d["waiting_fraction"] = self.waiting_fraction
        d["us_per_lane_hop"] = 1e6 * self.run_s / max(self.hops, 1)
        return d


TRACES = {"pool_init": 0, "pool_advance": 0}  # how often the engine was traced
_PROGRAMS = {}  # compiled engine programs of this process
_PROGRAMS_LOCK = threading.Lock()
_LAYOUTS = {}  # packed lane layouts (`PoolRunner._layout`)
RESULT_FIELDS = ("steps", "result", "apex_x", "apex_phi_d", "t_end")
DEFAULT_LANES = 256  # lanes per device: on this 2-core CPU a lane-iteration costs about
# as much with 256 as with 512 (0-10 % more, sweeps/lane_cost.py), and half the lanes
# drain in half the time at the end of a sweep (the full preset: wall time 0.89x,
# lane efficiency 0.90-0.92 against 0.87, sweeps/drain_ab.py); a run's bits do not
# depend on it
ITERATIONS_PER_CALL = 2048  # solver iterations per call of the compiled pool step
DRAIN_DIVISORS = (2, 8)  # a drained pool moves into lanes // 2 lanes, then lanes // 8
# (128, then 32 of the default 256; straight into 32 where its runs fit): on the
# benchmark's full preset, with the event path's quarter (`engine.EVENT_SHARE`), lane
# efficiency 0.917-0.930 against 0.875-0.881 with one step into an eighth and every
# running lane, run time 0.995 (0.852-1.204) of it; the tuned preset's sweep 0.953
# (`sweeps/sweep_end_ab.py`; docs/benchmarks.md "The end of a sweep"); one more
# program per machine
DRAIN_AFTER_S = 2.0  # s a device's pool has drained (queue empty) before it shrinks
# where the smaller pool's program has to be compiled (about as long as the pool's own,
# once per machine: a short drain would not pay it back; the default sweep's drains in
# well under a second)
DRAIN_PREPARE_S = 0.25  # s of draining after which a helper thread gets that program
# where it is at hand (this process, the program cache: about 0.3 s to load) and the
# lane layout (about 0.5 s of tracing); the pool shrinks as soon as both are there
DRAIN_ITERATIONS = 256  # solver iterations per call while a pool drains, before it shrinks


def drain_lanes(lanes: int) -> tuple[int, ...]:
    """The lane counts a drained pool of `lanes` lanes moves into, one after the other
    (`lanes // d` for the `DRAIN_DIVISORS`), without those under
    `engine.MIN_EVENT_SLOTS` (16) lanes or that are not a multiple of 8 (from 16
    lanes up a run's bits were measured not to depend on the lane count, see
    `engine.default_event_slots`); empty: no shrink."""
    return tuple(lanes // d for d in DRAIN_DIVISORS
                 if lanes // d >= engine.MIN_EVENT_SLOTS and not lanes % (8 * d))


def fair_take(remaining: int, devices: int, queue: int) -> int:
    """How many of the `remaining` pending cells a device loads into its queue of
    `queue` cells before a call: a full queue while every device can have one, then
    a `devices`-th of what is left (at least one), so that the devices run out
    of cells at about the same time."""
    if remaining >= devices * queue:
        return queue
    return min(remaining, max(1, -(-remaining // devices)))


class PoolRunner:
    """Runs cells on every local device, each device a persistent lane pool
    (`engine.pool_advance`) fed from one shared queue of pending cells.

    The compiled programs depend only on the lane count, the queue size (both fixed
    here, not by the grid), the solver options and the device: a sweep of any grid,
    any number of cells, any `n_steps` and any parameter values runs the same
    programs (and, with JAX's persistent cache on, loads them from disk). Each device
    is driven by a host thread: it tops its queue up from the pending cells, runs up to
    `iterations` solver iterations per call, and reports the runs that finished; the
    lanes never drain between queues, only at the end of all the work. There, once the
    queue is empty and a device's runs in flight fit into the first of
    `drain_lanes(lanes)` (half the lanes), they move into the smallest of those pools
    they fit into (half or an eighth): as soon as the programs are loaded, got by a
    helper thread while the pool drains, where they are in the program cache; else
    compiling that one after `DRAIN_AFTER_S` of draining; then the same into the
    eighth. The last
    long runs no longer pay for a pool of idle lanes (a run's bits do not depend on
    the lane count from 16 lanes up; `stats.shrinks`). (A `shard_map`
    over the devices would be the one-program way, but optimistix's root finder does
    not trace under it in this JAX version.) A cell's result does not depend on its
    lane, device or call: its bits are the same in any schedule (tests)."""

    def __init__(self, opts: SolverOptions, lanes: int = DEFAULT_LANES,
                 queue: int | None = None, devices=None,
                 iterations: int | None = None):
        if not (isinstance(lanes, (int, np.integer)) and lanes >= 2):
            raise ValueError(f"lanes must be an int >= 2, got {lanes!r}")
        self.opts = opts
        self.devices = list(jax.local_devices() if devices is None else devices)
        self.nd = len(self.devices)
        self.lanes = int(lanes)
        self.queue = self.lanes if queue is None else int(queue)
        self.iterations = ITERATIONS_PER_CALL if iterations is None else int(iterations)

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
               str(jax.tree_util.tree_structure(q)),
               tuple(np.shape(a) for a in jax.tree_util.tree_leaves(q)))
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

    def _layout_key(self, q):
        return (self.lanes, self.opts, str(jax.tree_util.tree_structure(q)),
                tuple(np.shape(a) for a in jax.tree_util.tree_leaves(q)))

    def _layout(self, q) -> engine._Packed:
        """The packed layout of this runner's pools (`engine.lane_layout`; traced once
        per process and configuration, not at every shrink: about 0.5 s)."""
        key = self._layout_key(q)
        with _PROGRAMS_LOCK:
            layout = _LAYOUTS.get(key)
        if layout is None:
            layout = engine.lane_layout(q.cells, self.lanes, self.opts)
            with _PROGRAMS_LOCK:
                _LAYOUTS[key] = layout
        return layout

    def _drain_key(self, q, dev, small):
        # (with the layout's key: the queue's leaf shapes too, of which a terrain's
        # breakpoint count is one; without them a second sweep on another terrain in
        # the same process took the first one's small program and failed on its
        # argument shapes)
        return ("drain", small, self.queue, dev.id) + self._layout_key(q)

    def _drain_extra(self, small):
        return {"lanes": small, "queue": self.queue, "opts": repr(self.opts.describe())}

    def _in_memory(self, q, dev, small) -> bool:
        """Whether the small pool's program and the lane layout are in this process."""
        with _PROGRAMS_LOCK:
            return (self._drain_key(q, dev, small) in _PROGRAMS
                    and self._layout_key(q) in _LAYOUTS)

    def _drain_ready(self, pool, q, n, it, dev, small) -> bool:
        """Whether the program of a pool of `small` lanes is at hand without compiling:
        in this process, or in the program cache."""
        with _PROGRAMS_LOCK:
            if self._drain_key(q, dev, small) in _PROGRAMS:
                return True
        shapes = engine.Pool(
            {g: jax.ShapeDtypeStruct((m.shape[0], small), m.dtype)
             for g, m in pool.packed.items()},
            jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype),
                                   pool.stats))
        return compile_cache.stored("pool_advance", (shapes, q, n, it), dev,
                                    self._drain_extra(small))

    def _drain_program(self, pool, q, n, it, dev, stats, small):
        """The compiled advance program of a pool of `small` lanes (`pool`: one, or an
        example of its shapes on `dev`): from this process, the program cache, or
        compiled."""
        key = self._drain_key(q, dev, small)
        with _PROGRAMS_LOCK:
            adv = _PROGRAMS.get(key)
        if adv is None:
            adv, loaded = compile_cache.compile_program(
                "pool_advance", self._advance, (pool, q, n, it), dev,
                self._drain_extra(small), self._lower_lock)
            with _PROGRAMS_LOCK:
                _PROGRAMS[key] = adv
                stats.programs_loaded += loaded
                stats.programs_compiled += 1 - loaded
        return adv

    def _prepare_drain(self, pool, q, n, it, dev, stats, sizes):
        """What the shrinks into the lane counts `sizes` need, got ahead of them (in a
        helper thread, while the pool drains): the lane layout, and each small pool's
        program (`{lanes: program}`)."""
        self._layout(q)
        programs = {}
        for small in sizes:
            example = engine.Pool(
                {g: jax.device_put(np.zeros((m.shape[0], small), m.dtype), dev)
                 for g, m in pool.packed.items()}, pool.stats)
            programs[small] = self._drain_program(example, q, n, it, dev, stats, small)
        return programs

    def _shrink(self, pool, q, n, it, dev, stats, small, adv=None):
        """`(pool, advance)`: the runs in flight of `pool` (at most `small`) moved into
        a pool of `small` lanes (in lane order, then idle lanes), and its compiled
        advance program (`adv`, or from this process, the program cache, or
        compiled)."""
        host = {g: np.asarray(m) for g, m in pool.packed.items()}
        cell = self._layout(q).unpack(host).cell  # (numpy: nothing traced)
        order = np.argsort(cell < 0, kind="stable")[:small]
        if np.sum(cell >= 0) > small:
            raise AssertionError("a pool shrinks only when its runs fit")
        packed = {g: jax.device_put(m[:, order], dev) for g, m in host.items()}
        pool = engine.Pool(packed, pool.stats)
        if adv is None:
            adv = self._drain_program(pool, q, n, it, dev, stats, small)
        return pool, adv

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
        # device whose share is used up takes cells from the largest other share.
        # Before each call a device gives back the cells its queue did not load and
        # takes at most a fair share of what is left (`fair_take`), so that near the
        # end no device sits on cells another could run: the devices run out of cells
        # together (measured on the benchmark's full preset: one device ended up to
        # 2 s before the other when each kept a full queue)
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
            helper = None
            try:
                t = time.perf_counter()
                q = jax.device_put(build_queue([]), dev)
                n = jax.device_put(jnp.asarray(n_steps, jnp.int32), dev)
                it = jax.device_put(jnp.asarray(self.iterations, jnp.int32), dev)
                it_dry = jax.device_put(jnp.asarray(min(self.iterations, DRAIN_ITERATIONS),
                                                    jnp.int32), dev)
                init, adv = self.programs(q, n, it, dev, stats)
                pool = init(q.cells)
                with lock:
                    stats.jit_s = max(stats.jit_s, time.perf_counter() - t)
                compiled.wait()
                local, in_flight, prep, at_hand = [], 0, None, None
                lanes, lane_its, its0 = self.lanes, 0, 0  # (lane-iterations so far)
                sizes, dry_since = list(drain_lanes(self.lanes)), None
                while not stop.is_set():
                    with lock:
                        own.extend(local[::-1])  # (popped again in the same order)
                        local = []
                        take = fair_take(sum(map(len, pending)), self.nd, Q)
                        while len(local) < take:
                            src = own if own else max(pending, key=len)
                            local.append(src.pop())
                        more = any(pending)
                    if not local and in_flight == 0:
                        break
                    if not local and not more and sizes:
                        # the queue is empty: the pool drains. Its runs move into a
                        # pool of fewer lanes (a run's bits do not depend on it), the
                        # fewest of `sizes` they fit into whose program is at hand
                        # (got in a helper thread after DRAIN_PREPARE_S of draining,
                        # where it is in this process or the program cache), or after
                        # DRAIN_AFTER_S the fewest they fit into (compiled here if
                        # need be); and then again, while fewer lanes are left
                        now = time.perf_counter()
                        if dry_since is None:
                            dry_since = now
                        if at_hand is None:  # (the sizes got without compiling)
                            at_hand = tuple(m for m in sizes if self._drain_ready(
                                pool, q, n, it, dev, m))
                        if (at_hand and prep is None
                                and now - dry_since >= DRAIN_PREPARE_S):
                            if all(self._in_memory(q, dev, m) for m in at_hand):
                                prep = concurrent.futures.Future()  # (no wait)
                                try:
                                    prep.set_result(self._prepare_drain(
                                        pool, q, n, it, dev, stats, at_hand))
                                except Exception as e:  # noqa: BLE001 (no shrink)
                                    prep.set_exception(e)
                            else:
                                helper = helper or concurrent.futures.ThreadPoolExecutor(
                                    1, thread_name_prefix="ultmodel-drain")
                                prep = helper.submit(self._prepare_drain, pool, q, n,
                                                     it, dev, stats, at_hand)
                        fit = [m for m in sizes if in_flight <= m]
                        if (prep is not None and prep.done()
                                and prep.exception() is not None):
                            sizes = []  # (the pool drains unshrunk: no result lost)
                        elif fit and (prep is None or prep.done()):
                            got = {} if prep is None else prep.result()
                            small = (min(fit) if now - dry_since >= DRAIN_AFTER_S
                                     else min((m for m in fit if m in got), default=0))
                            if small:
                                t0 = time.perf_counter()
                                pool, adv = self._shrink(pool, q, n, it, dev, stats,
                                                         small, got.get(small))
                                with lock:
                                    stats.drain_jit_s = max(stats.drain_jit_s,
                                                            time.perf_counter() - t0)
                                    stats.shrinks += 1
                                lane_its += (int(pool.stats.iterations) - its0) * lanes
                                lanes, its0 = small, int(pool.stats.iterations)
                                sizes = [m for m in sizes if m < small]
                                prep, at_hand = None, None  # (for the sizes left)
                    q = build_queue(local)
                    q = eqx.tree_at(lambda a: a.more, q, jnp.asarray(more))
                    # (shorter calls while the pool drains, so that it shrinks soon)
                    its = it if dry_since is None or not sizes else it_dry
                    pool, fin = adv(pool, jax.device_put(q, dev), n, its)
                    fin = jax.tree_util.tree_map(np.asarray, fin)
                    local = local[int(fin.taken):]
                    in_flight = int(fin.in_flight)
                    k = int(fin.n)
                    if k:
                        report(fin.ids[:k].astype(np.int64),
                               {f: getattr(fin.result, f)[:k] for f in RESULT_FIELDS})
                with lock:
                    for f, v in zip(("lane_iterations", "busy_lane_iterations",
                                     "waiting_lane_iterations", "accepted_steps"),
                                    (lane_its + (int(pool.stats.iterations) - its0)
                                     * lanes,
                                     int(pool.stats.busy_lane_iterations),
                                     int(pool.stats.deferred),
                                     int(pool.stats.accepted_steps)), strict=True):
                        setattr(stats, f, getattr(stats, f) + v)
            except BaseException as e:  # reported to the caller's thread
                errors.put(e)
                compiled.abort()
            finally:
                if helper is not None:  # (a shrink not needed after all ends alone)
                    helper.shutdown(wait=False)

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
            if stop.is_set():  # the threads saw it and ended before the loop did
                raise KeyboardInterrupt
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


