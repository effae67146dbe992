"""Steps-to-fall sweeps: the lane-refill engine against `simulate`, batch independence,
resume after interruption, bad grids, multiple devices and processes.

References: `simulate` (diffrax diffeqsolve per segment) cell by cell, with the same
solver (Tsit5 and Dopri5; for the sweeps' default Dopri8 steps and codes only, its
states against SciPy's DOP853 at rtol 1e-12, within 1e-7): same steps to fall and
result codes, last apex state within 1e-6 (both at rtol 1e-9; the engine keeps the
step size across a transition where diffeqsolve re-selects it, so they are not bitwise
equal).

Batch independence: a cell alone, in batches with other lane counts and chunk sizes,
or on two devices gives exactly the same steps to fall and result code, and states
equal to 1e-10 (measured up to 8.4e-12 after 20 steps: last bits that depend on which lane
of the vectorised program a cell runs in; from 16 lanes up the bits were measured equal,
the event path handling at least 16 lanes at once, and a pool that drains into fewer
lanes gives the same bits, tested). The same sweep run again, resumed, or split over
processes (same chunking) gives a byte-identical file.
"""

import os
import socket
import subprocess
import sys

import diffrax
import numpy as np
import pytest
from helpers import MULTI_STEP_START, devices_flags, strict_json

import ultmodel_jax as u
from ultmodel_jax.results import Result
from ultmodel_jax.sweep import DEFAULT_OPTS, open_sweep, parse_axis, steps_to_fall

P, S = u.Params(c=3800.0), u.Setpoints(2.5, 0.05)
AXES = {"d_y_c": "-0.02:0.02:3", "d_thetad": "-0.2:0.2:3"}
KW = dict(state=MULTI_STEP_START, n_steps=10, lanes=4, chunk_per_device=4)


@pytest.fixture(scope="module")
def small():
    ds, stats = steps_to_fall(AXES, P, S, **KW)
    return ds, stats


def _grid_starts(ds):
    """`(i, j, x0)` for every cell of a sweep over `AXES` from `MULTI_STEP_START`."""
    for i, dy in enumerate(ds.d_y_c.values):
        for j, dth in enumerate(ds.d_thetad.values):
            x0 = MULTI_STEP_START.copy()
            x0[1] += dy
            x0[9] += dth
            yield i, j, x0


def _check_against_simulate(ds, opts, states=True):
    """`ds` (run with `opts`) against `simulate` with the same solver, cell by cell:
    steps to fall, result codes and (`states`) the last apex state."""
    assert ds.steps_to_fall.dims == ("d_y_c", "d_thetad")
    assert int(ds.steps_to_fall.max()) >= 3  # several steps really happen
    assert ds.attrs["solver_solver"] == type(opts.solver).__name__
    for i, j, x0 in _grid_starts(ds):
        sim = u.simulate(x0, P, S, n_steps=10, opts=opts)
        assert int(ds.steps_to_fall[i, j]) == int(sim.steps_completed)
        assert int(ds.result[i, j]) == int(sim.result)
        k = int(sim.steps_completed) - (int(sim.result) == Result.COMPLETED)
        valid = np.asarray(sim.apex.valid)
        if valid.any() and states:
            last = np.flatnonzero(valid)[-1]
            np.testing.assert_allclose(ds.apex_state[i, j].values,
                                       np.asarray(sim.apex.state[last]), atol=1e-6)
        assert k >= 0


@pytest.mark.parametrize("solver", [diffrax.Tsit5(), diffrax.Dopri5()])
def test_sweep_equals_simulate_per_cell(solver):
    # the engine runs the tableau of `opts.solver` (and records it)
    opts = u.SolverOptions(solver=solver)
    ds, stats = steps_to_fall(AXES, P, S, opts=opts, **KW)
    _check_against_simulate(ds, opts)
    assert 0 < stats.lane_efficiency <= 1


def test_default_sweep_tracks_the_scipy_reference_and_simulate(small):
    """The sweeps' default, Dopri8, against SciPy's DOP853 at rtol 1e-12 (steps to fall,
    last apex states within 1e-7) and against `simulate` with Dopri8 (steps to fall and
    result codes; not the states: `simulate` locates events on diffrax's Dopri8
    interpolant alone, a degree-6 polynomial in the step fraction, and its states are
    2.7e-6 off the sweep's here). Located on that interpolant alone, the sweep's
    events put its apex states about 1e-6 off the reference too (measured before the
    engine polished each event on a fresh step, `engine._polish_event`)."""
    from reference_model import RefParams, simulate_ref

    ds, stats = small
    assert ds.attrs["solver_solver"] == "Dopri8" == type(DEFAULT_OPTS.solver).__name__
    assert 0 < stats.lane_efficiency <= 1
    # with 4 lanes per device no lane waits for the event path: it runs once a
    # quarter of the running lanes waits (`engine.EVENT_SHARE`), here one (the
    # counting of waiting lanes: `test_a_drained_pool_moves_into_fewer_lanes...`)
    assert stats.waiting_lane_iterations == 0 == stats.waiting_fraction
    assert stats.busy_lane_iterations <= stats.lane_iterations
    rp = RefParams(c=3800.0, xd_c_des=2.5, l0_des=0.05)
    worst = 0.0
    for i, j, x0 in _grid_starts(ds):
        events, res = simulate_ref(x0, rp, 10, rtol=1e-12, atol=1e-13)
        n_td = sum(e[0] == "touchdown" for e in events)
        assert int(ds.steps_to_fall[i, j]) == max(n_td - 1, 0)
        apex = [e[2] for e in events if e[0] == "apex"]
        if apex:
            worst = max(worst, float(np.max(np.abs(ds.apex_state[i, j].values
                                                   - apex[-1]))))
    assert worst < 1e-7, worst
    _check_against_simulate(ds, DEFAULT_OPTS, states=False)


@pytest.mark.parametrize("solver", [diffrax.Kvaerno5(), diffrax.Heun()])
def test_unsupported_solver_is_a_clear_error(solver):
    with pytest.raises(ValueError, match="solver option 'solver'"):
        steps_to_fall(AXES, P, S, opts=u.SolverOptions(solver=solver), **KW)


def _same_cells(a, b):
    for name in ("steps_to_fall", "result"):
        np.testing.assert_array_equal(a[name].values, b[name].values)
    for name in ("apex_state", "apex_phi_d", "t_end"):
        np.testing.assert_allclose(a[name].values, b[name].values, rtol=0, atol=1e-10)


def _identical(a, b):
    for name in ("steps_to_fall", "result", "apex_state", "apex_phi_d", "t_end"):
        np.testing.assert_array_equal(a[name].values, b[name].values)


def test_cell_alone_equals_cell_in_batch(small):
    # one compiled program (the lane count): a cell gives the same bits alone, in any
    # order of the queue and whatever lane it runs in; another lane count is another
    # program, equal to 1e-10 (64 lanes: the drained-pool test's pool, so that the suite
    # compiles that program once)
    ds, _ = small
    dy, dth = float(ds.d_y_c[2]), float(ds.d_thetad[0])
    alone, _ = steps_to_fall({"d_y_c": [dy], "d_thetad": [dth]}, P, S, **KW)
    _identical(alone, ds.isel(d_y_c=[2], d_thetad=[0]))
    sub, _ = steps_to_fall({"d_y_c": [0.0, 0.02],
                            "d_thetad": "-0.2:0.2:3"}, P, S, **KW)
    _identical(sub, ds.isel(d_y_c=[1, 2]))
    other, _ = steps_to_fall(AXES, P, S, state=MULTI_STEP_START, n_steps=10, lanes=64)
    _same_cells(ds, other)
    again, _ = steps_to_fall(AXES, P, S, **KW)
    _identical(ds, again)


def test_another_grid_and_other_values_do_not_recompile(small):
    # the engine's programs depend on the lane count and the solver, not on the grid's
    # shape, its cell count, n_steps or any parameter value
    from ultmodel_jax import sweep

    before = dict(sweep.TRACES)
    ds, stats = steps_to_fall({"xd_c_des": "2.4:2.6:3", "K": "0.1,0.15", "d_y_c": [0.01]},
                              u.Params(c=3500.0), S, state=MULTI_STEP_START, n_steps=4,
                              lanes=4)
    assert sweep.TRACES == before
    assert stats.programs_compiled == 0 and stats.jit_s < 5.0
    assert ds.steps_to_fall.shape == (3, 2, 1) and int(ds.steps_to_fall.max()) <= 4


class _StopAfterFirstResults:
    """A `stop` for `steps_to_fall` that is set once the first runs have finished (the
    device threads check it before each call)."""

    def __init__(self, parts):
        self.parts = parts
        self.flag = False

    def is_set(self):
        if not self.flag and os.path.isdir(self.parts):
            self.flag = any(n.startswith("part_") for n in os.listdir(self.parts))
        return self.flag

    def set(self):
        self.flag = True


# a grid that runs for a few seconds after compilation, so that the interruption lands
# while it runs
BIG_AXES = {"d_y_c": "-0.02:0.02:15", "d_thetad": "-0.2:0.2:15"}


def _interrupted(out):
    from ultmodel_jax.sweep import SweepInterrupted

    with pytest.raises(SweepInterrupted) as info:
        steps_to_fall(BIG_AXES, P, S, out=out, stop=_StopAfterFirstResults(out + ".parts"),
                      save_every=1e-3, **{**KW, "chunk_per_device": 1})
    return info.value


def test_resume_after_interruption_gives_identical_file(tmp_path):
    ref = str(tmp_path / "ref.nc")
    out = str(tmp_path / "run.nc")
    steps_to_fall(BIG_AXES, P, S, out=ref, **KW)
    err = _interrupted(out)
    assert 0 < err.saved < 225 and err.total == 225 and err.parts == out + ".parts"
    assert not os.path.exists(out)  # a partial run leaves no output file
    assert os.path.isdir(out + ".parts")
    with pytest.raises(ValueError, match="not complete"):
        open_sweep(out)
    _, stats = steps_to_fall(BIG_AXES, P, S, out=out, **KW)
    assert stats.cells_resumed == err.saved and stats.cells == 225 - err.saved
    assert not os.path.exists(out + ".parts")
    with open(ref, "rb") as f1, open(out, "rb") as f2:
        assert f1.read() == f2.read()
    ds = open_sweep(out)
    assert ds.attrs["complete"] == 1 and ds.attrs["param_c"] == 3800.0
    assert "solver_rtol" in ds.attrs and "version_jax" in ds.attrs
    assert ds.d_y_c.values[0] == -0.02 and ds.d_y_c.size == 15


def test_resume_refuses_a_different_sweep(tmp_path):
    out = str(tmp_path / "run.nc")
    _interrupted(out)
    with pytest.raises(ValueError, match="different sweep"):
        steps_to_fall(BIG_AXES, u.Params(c=3000.0), S, out=out, **KW)


@pytest.mark.parametrize("name,spec,words", [
    ("xd_c_des", "2:7:0", "empty"),
    ("xd_c_des", "7:2:5", "reversed"),
    ("xd_c_des", "2:7", "START:STOP:NUM"),
    ("xd_c_des", "a:b:3", "numbers"),
    ("foo", "1:2:3", "unknown sweep axis 'foo'"),
    ("l0_des", "0:1.5:4", "'l0_des' must be in [0, l0)"),
    ("xd_c_des", [3.0, 2.0], "strictly increasing"),
    ("xd_c_des", [], "empty"),
])
def test_bad_grids_are_clear_errors(name, spec, words):
    with pytest.raises(ValueError) as info:
        steps_to_fall({name: spec}, n_steps=1)
    assert words in str(info.value)


def test_parse_axis_forms():
    np.testing.assert_allclose(parse_axis("K", "0:1:3"), [0, 0.5, 1])
    np.testing.assert_allclose(parse_axis("K", "0.1,0.2"), [0.1, 0.2])
    np.testing.assert_allclose(parse_axis("d_y_c", [0.0]), [0.0])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SWEEP_ARGS = ["--xd-des", "2.45:2.55:6", "--l0-des", "0.045:0.055:2", "--set", "c=3800",
              "--state", "[" + ", ".join(repr(float(v)) for v in MULTI_STEP_START) + "]",
              "--steps", "6", "--lanes", "4", "--chunk", "2", "--json"]


def _cli(args, env_extra, **kw):
    env = dict(os.environ, **env_extra)
    return subprocess.Popen([sys.executable, "-m", "ultmodel_jax", "sweep", *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


def _stats(p):
    out = p.stdout.read()
    assert p.wait(timeout=600) == 0, out
    return strict_json(out.strip().splitlines()[-1])["stats"]


@pytest.mark.slow
def test_two_devices_and_two_processes_equal_one(tmp_path):
    # 12 cells on 4 lanes per device: each device refills its lanes. The engine's
    # program is compiled (or loaded) once, by the first run: the second loads it onto
    # both its devices, and each of the two processes onto its own device
    one = str(tmp_path / "one.nc")
    first = _stats(_cli(SWEEP_ARGS + ["--out", one], devices_flags(1)))
    assert first["programs_compiled"] + first["programs_loaded"] == 2
    two_dev = str(tmp_path / "two_dev.nc")
    st = _stats(_cli(SWEEP_ARGS + ["--out", two_dev], devices_flags(2)))
    assert (st["devices"], st["programs_compiled"], st["programs_loaded"]) == (2, 0, 4)
    multi = str(tmp_path / "multi.nc")
    port = _free_port()
    procs = [_cli(SWEEP_ARGS + ["--out", multi, "--coordinator", f"127.0.0.1:{port}",
                                "--num-processes", "2", "--process-id", str(i)],
                  devices_flags(1))
             for i in range(2)]
    for pr in procs:
        st = _stats(pr)
        assert (st["programs_compiled"], st["programs_loaded"]) == (0, 2)
    a, b, c = open_sweep(one), open_sweep(two_dev), open_sweep(multi)
    _identical(a, b)
    _identical(a, c)
    with open(one, "rb") as f1, open(multi, "rb") as f2:
        assert f1.read() == f2.read()


def test_packed_lane_layout_round_trips_exactly():
    # the engine carries its lanes packed into a few (rows, lanes) matrices; unpacking
    # must give every leaf back bit for bit, with its dtype, whichever group it is in
    import jax
    import jax.numpy as jnp

    from ultmodel_jax.engine import _Packed

    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3))
    x[1, 2] = np.nan
    tree = {"x": jnp.asarray(x), "t": jnp.asarray(rng.normal(size=5)),
            "on": jnp.asarray([True, False, True, True, False]),
            "code": jnp.asarray([0, -1, 7, 2**30, 3], jnp.int32),
            "pair": (jnp.asarray(rng.normal(size=(5, 2, 2))), jnp.zeros(5, bool))}
    lay = _Packed(tree, lambda path: path in ("['x']", "['on']"))
    assert lay.rows == {"fm": 3, "fs": 5, "im": 1, "is": 2}
    packed = lay.pack(tree)
    assert {g: m.shape for g, m in packed.items()} == {
        "fm": (3, 5), "fs": (5, 5), "im": (1, 5), "is": (2, 5)}
    back = lay.unpack(packed)
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back),
                    strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # numpy matrices unpack on the host into numpy leaves (the runner's shrink)
    host = lay.unpack({g: np.asarray(m) for g, m in packed.items()})
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(host),
                    strict=True):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), b)
    # packing only the moving groups gives the same matrices for them
    moving = lay.pack(tree, lay.moving_groups())
    assert set(moving) == {"fm", "im"}
    np.testing.assert_array_equal(np.asarray(moving["fm"]), np.asarray(packed["fm"]))
    # struct-of-arrays views: every leaf with the lane axis last, bit for bit, and back
    soa = lay.unpack_soa(packed)
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(soa),
                    strict=True):
        assert a.dtype == b.dtype and b.shape == a.shape[1:] + (5,)
        np.testing.assert_array_equal(np.moveaxis(np.asarray(a), 0, -1), np.asarray(b))
    again = lay.pack_soa(soa)
    for g in packed:
        np.testing.assert_array_equal(np.asarray(again[g]), np.asarray(packed[g]))
    # a layout built from a struct-of-arrays tree (the engine's step record)
    lay2 = _Packed(soa, lambda path: path in ("['x']", "['on']"), lane_axis=-1)
    assert lay2.rows == lay.rows
    back2 = lay2.unpack(lay2.pack_soa(soa))
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back2),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_an_uneven_grounds_arrays_are_a_group_of_their_own():
    # the event path writes a lane's ground back only when the lane takes a new cell,
    # so the ground's arrays are packed apart ("fg"); flat ground keeps its layout
    from ultmodel_jax import engine
    from ultmodel_jax.sweep import make_cells, make_spec

    def rows(terrain):
        cells = make_cells(make_spec({"d_y_c": [0.0]}, P, S, terrain=terrain),
                           np.zeros(4, np.int64))
        return engine.lane_layout(cells, 4, DEFAULT_OPTS).rows

    flat = rows(None)
    rough = rows("rough:sigma=0.003,length=0.3,seed=1,end=20")
    assert "fg" not in flat
    assert rough["fg"] == 65 + 66  # the breakpoints and the heights
    # flat ground's one height is its only ground field in the float group
    assert {g: n for g, n in rough.items() if g != "fg"} == {**flat, "fs": flat["fs"] - 1}


def test_put_packed_writes_the_selected_lanes_only():
    # the event lanes are written back by a select of a gather: lane idx[j] takes
    # column j of the update, an index out of range writes nothing
    import jax.numpy as jnp

    from ultmodel_jax.engine import _put_packed

    rng = np.random.default_rng(1)
    m = rng.normal(size=(4, 9))
    k = rng.integers(-5, 5, size=(2, 9)).astype(np.int32)
    sub_m = rng.normal(size=(4, 3))
    sub_k = rng.integers(10, 20, size=(2, 3)).astype(np.int32)
    idx = np.array([7, 9, 2], np.int32)  # 9: out of range (a slot without a lane)
    out = _put_packed({"f": jnp.asarray(m), "i": jnp.asarray(k)}, jnp.asarray(idx),
                      {"f": jnp.asarray(sub_m), "i": jnp.asarray(sub_k)})
    want_m, want_k = m.copy(), k.copy()
    for j, i in enumerate(idx):
        if i < 9:
            want_m[:, i], want_k[:, i] = sub_m[:, j], sub_k[:, j]
    np.testing.assert_array_equal(np.asarray(out["f"]), want_m)
    np.testing.assert_array_equal(np.asarray(out["i"]), want_k)
    assert out["i"].dtype == jnp.int32


SIGNAL_ARGS = ["--xd-des", "2.5", "--l0-des", "0.05", "--set", "c=3800",
               "--axis", "d_y_c=-0.02:0.02:15", "--axis", "d_thetad=-0.2:0.2:15",
               "--state", "[" + ", ".join(repr(float(v)) for v in MULTI_STEP_START) + "]",
               "--steps", "10", "--lanes", "4", "--chunk", "1", "--save-every", "0.001",
               "--no-progress"]


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_interrupted_cli_sweep_resumes_to_an_identical_file(tmp_path, sig):
    # a grid far smaller than the old chunk (4096 cells): progress is saved as cells
    # finish; the signal lands at a random point after the first save; the same
    # command then finishes the file, byte for byte the uninterrupted one
    import signal
    import time

    ref = str(tmp_path / "ref.nc")
    p = _cli(SIGNAL_ARGS + ["--out", ref], {})
    assert p.wait(timeout=600) == 0, p.stdout.read()
    out = str(tmp_path / "run.nc")
    p = _cli(SIGNAL_ARGS + ["--out", out], {})
    parts = out + ".parts"
    t0 = time.monotonic()
    while not (os.path.isdir(parts) and any(n.startswith("part_")
                                            for n in os.listdir(parts))):
        assert p.poll() is None, p.stdout.read()
        assert time.monotonic() - t0 < 600
        time.sleep(0.005)
    time.sleep(np.random.default_rng(sig == "SIGINT").uniform(0.0, 0.5))
    p.send_signal(getattr(signal, sig))
    t_sig = time.monotonic()
    rc = p.wait(timeout=60)
    text = p.stdout.read()
    if rc == 0:
        pytest.fail(f"the sweep finished before the signal; enlarge the grid\n{text}")
    if sig == "SIGINT":
        assert rc == 130, text
        assert time.monotonic() - t_sig < 5.0
        assert "cells are saved in" in text and "The same command resumes" in text
        assert "Traceback" not in text
    else:
        assert rc == -signal.SIGKILL
    assert not os.path.exists(out)
    p = _cli(SIGNAL_ARGS + ["--out", out, "--json"], {})
    assert p.wait(timeout=600) == 0
    info = strict_json(p.stdout.read().strip().splitlines()[-1])
    assert 0 < info["stats"]["cells_resumed"] < 225
    with open(ref, "rb") as f1, open(out, "rb") as f2:
        assert f1.read() == f2.read()


def test_a_pool_drains_only_into_lane_counts_whose_bits_match():
    # from 16 lanes up (at least 16 event slots) a run's bits do not depend on the
    # lane count; a pool never drains below that
    from ultmodel_jax import engine, runner

    assert engine.default_event_slots(16, DEFAULT_OPTS)[0] == engine.MIN_EVENT_SLOTS == 16
    assert engine.default_event_slots(512, DEFAULT_OPTS)[0] == 128
    assert engine.default_event_slots(256, DEFAULT_OPTS)[0] == 128
    assert engine.default_event_slots(8192, DEFAULT_OPTS)[0] == 2048
    # half the lanes, then an eighth: each at least 16 lanes and a multiple of 8
    assert runner.DRAIN_DIVISORS == (2, 8)
    assert runner.drain_lanes(512) == (256, 64) and runner.drain_lanes(256) == (128, 32)
    assert runner.drain_lanes(128) == (64, 16)
    assert runner.drain_lanes(64) == (32,) and runner.drain_lanes(96) == (48,)
    for lanes in (100, 24, 8):  # not a multiple of 16, or fewer than 32 lanes
        assert runner.drain_lanes(lanes) == ()


def test_the_small_pools_program_is_kept_per_terrain_shape():
    # a terrain's breakpoint count is a shape of the engine's programs: two sweeps on
    # grounds of other lengths in one process must not share the drained pool's
    # program (they did: the second one's shrink called the first one's program and
    # failed on its argument shapes; `sweeps/terrain_cost.py` ran into it)
    import jax

    from ultmodel_jax import engine, runner
    from ultmodel_jax.sweep import make_cells, make_spec

    r = runner.PoolRunner(DEFAULT_OPTS, lanes=4)
    dev = jax.local_devices()[0]

    def queue(terrain):
        cells = make_cells(make_spec({"d_y_c": [0.0]}, P, S, terrain=terrain),
                           np.zeros(r.queue, np.int64))
        return engine.Queue(cells, np.zeros(r.queue, np.int32), np.int32(1), True)

    short = queue("rough:sigma=0.003,length=0.3,seed=1,end=20")
    longer = queue("rough:sigma=0.003,length=0.3,seed=1,end=60")
    other_seed = queue("rough:sigma=0.003,length=0.3,seed=2,end=60")
    assert r._drain_key(short, dev, 2) != r._drain_key(longer, dev, 2)
    assert r._drain_key(longer, dev, 2) == r._drain_key(other_seed, dev, 2)
    assert r._layout_key(short) != r._layout_key(longer)


def test_a_drained_pool_moves_into_fewer_lanes_with_the_same_bits(monkeypatch):
    # once the queue is empty and the runs in flight fit, a device's pool moves them
    # into fewer lanes (another program): the same bits, and fewer idle lane-steps
    from ultmodel_jax import runner

    monkeypatch.setattr(runner, "ITERATIONS_PER_CALL", 64)  # the host looks often
    monkeypatch.setattr(runner, "DRAIN_DIVISORS", (2,))  # 64 lanes drain into 32
    axes = {"xd_c_des": "3.6:6:7", "l0_des": "0.06:0.1:5"}  # 35 cells
    p = u.Params.preset("tuned_5.0_0.087")
    for name in ("DRAIN_AFTER_S", "DRAIN_PREPARE_S"):  # never
        monkeypatch.setattr(runner, name, float("inf"))
    plain, st0 = steps_to_fall(axes, p, S, n_steps=30, lanes=64)
    # lanes that advanced, waited for the event path, or had no cell: the first two
    # are counted, and cells do wait (an event crossed in 1-4 % of the lane-steps;
    # up to 35 lanes run, so the event path waits for 9 of them, or the batch)
    assert 0 < st0.waiting_lane_iterations
    used = st0.busy_lane_iterations + st0.waiting_lane_iterations
    assert used <= st0.lane_iterations
    assert st0.as_dict()["waiting_fraction"] == st0.waiting_fraction < 1
    for name in ("DRAIN_AFTER_S", "DRAIN_PREPARE_S"):  # at once
        monkeypatch.setattr(runner, name, 0.0)
    shrunk, st1 = steps_to_fall(axes, p, S, n_steps=30, lanes=64)
    sf = plain.steps_to_fall.values
    assert (sf == 30).any() and (sf < 30).any()  # a drain: some run on, most fell
    assert st0.shrinks == 0 and st1.shrinks == 1
    assert st1.programs_compiled == 1 and st1.drain_jit_s > 0  # (the 32-lane program)
    _identical(plain, shrunk)
    assert st1.busy_lane_iterations == st0.busy_lane_iterations
    assert st1.lane_iterations < st0.lane_iterations
    assert st1.lane_efficiency > st0.lane_efficiency
    # and the 32-lane program, now in this process, is at hand: the next drain takes
    # it at once (never compiling it)
    monkeypatch.setattr(runner, "DRAIN_AFTER_S", float("inf"))
    again, st2 = steps_to_fall(axes, p, S, n_steps=30, lanes=64)
    assert st2.shrinks == 1 and st2.programs_compiled == 0
    _identical(plain, again)
    # in two steps (into 32, then 16 lanes): the same bits, fewer idle lane-steps
    # again; the 32-lane program at hand, the 16-lane one compiled
    monkeypatch.setattr(runner, "DRAIN_DIVISORS", (2, 4))
    monkeypatch.setattr(runner, "DRAIN_AFTER_S", 0.0)
    two, st4 = steps_to_fall(axes, p, S, n_steps=30, lanes=64)
    assert st4.shrinks == 2 and st4.programs_compiled == 1
    _identical(plain, two)
    assert st4.busy_lane_iterations == st0.busy_lane_iterations
    assert st4.lane_iterations < st1.lane_iterations
    # runs that fit into the smallest pool at once go there in one step (both
    # programs at hand now): 10 cells, all in flight at the first look
    few_axes = {"xd_c_des": "3.6:6:5", "l0_des": "0.06:0.1:2"}
    few, st5 = steps_to_fall(few_axes, p, S, n_steps=30, lanes=64)
    assert st5.shrinks == 1 and st5.programs_compiled == 0
    monkeypatch.setattr(runner, "DRAIN_AFTER_S", float("inf"))
    monkeypatch.setattr(runner, "DRAIN_PREPARE_S", float("inf"))
    few_plain, st6 = steps_to_fall(few_axes, p, S, n_steps=30, lanes=64)
    assert st6.shrinks == 0 and (few_plain.steps_to_fall.values == 30).any()
    _identical(few_plain, few)
    for name in ("DRAIN_AFTER_S", "DRAIN_PREPARE_S"):  # at once again
        monkeypatch.setattr(runner, name, 0.0)
    # a shrink that cannot be prepared is skipped: the pool drains unshrunk

    def broken(*_):
        raise RuntimeError("no program")

    monkeypatch.setattr(runner.PoolRunner, "_prepare_drain", broken)
    unshrunk, st3 = steps_to_fall(axes, p, S, n_steps=30, lanes=64)
    assert st3.shrinks == 0
    _identical(plain, unshrunk)


def test_fair_take_splits_the_last_cells_between_the_devices():
    # a full queue while every device can have one; then a devices-th of what is left
    # (rounded up), so that the devices run out of cells together
    from ultmodel_jax.runner import fair_take

    assert fair_take(4096, 2, 512) == fair_take(1024, 2, 512) == 512
    assert fair_take(1023, 2, 512) == 512 and fair_take(1000, 2, 512) == 500
    assert fair_take(7, 2, 512) == 4 and fair_take(1, 2, 512) == 1
    assert fair_take(0, 2, 512) == 0 and fair_take(300, 1, 512) == 300
    assert fair_take(100, 4, 16) == 16 and fair_take(50, 4, 16) == 13
    # taking in turn empties the cells with every take at most a fair share
    left, takes = 900, []
    while left:
        takes.append(fair_take(left, 2, 512))
        left -= takes[-1]
    assert takes[0] == 450 and takes == sorted(takes, reverse=True)
