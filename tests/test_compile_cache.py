"""The compilation caches (`ultmodel_jax.compile_cache`): where they live, that the
engine's serialized programs load back and run, that a broken entry is compiled anew,
and that they can be turned off (option and environment variable). The sweep engine's
no-recompilation property is tested in `test_sweep.py`."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ultmodel_jax as u
from ultmodel_jax import compile_cache as cc
from ultmodel_jax.cli import main


@pytest.fixture
def restore_cache():
    yield
    cc.configure(os.environ["ULTMODEL_CACHE_DIR"])  # the test session's cache
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("ULTMODEL_CACHE_DIR")
    monkeypatch.delenv("ULTMODEL_NO_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cc.default_dir() == str(tmp_path / "xdg" / "ultmodel_jax")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cc.default_dir() == str(tmp_path / "home" / ".cache" / "ultmodel_jax")
    monkeypatch.setenv("ULTMODEL_CACHE_DIR", str(tmp_path / "mine"))
    assert cc.default_dir() == str(tmp_path / "mine")
    for off in ("1", "true", "yes"):
        monkeypatch.setenv("ULTMODEL_NO_CACHE", off)
        assert cc.default_dir() is None
    monkeypatch.setenv("ULTMODEL_NO_CACHE", "0")
    assert cc.default_dir() == str(tmp_path / "mine")


def _program():
    # a function of an equinox module (treedefs of modules do not pickle: the cache
    # stores example trees instead)
    return jax.jit(lambda p, x: {"y": p.c * jnp.sin(x), "p": p})


def test_programs_load_back_run_and_survive_a_broken_entry(tmp_path, restore_cache):
    cc.configure(str(tmp_path))
    dev = jax.devices()[0]
    args = (jax.device_put(u.Params(c=3.0), dev), jax.device_put(jnp.arange(4.0), dev))
    first, loaded = cc.compile_program("test", _program(), args, dev, {"k": 1})
    assert not loaded
    files = os.listdir(tmp_path / "programs")
    assert len(files) == 1 and files[0].endswith(".pkl")
    again, loaded = cc.compile_program("test", _program(), args, dev, {"k": 1})
    assert loaded
    other = (jax.device_put(u.Params(c=5.0), dev), args[1])  # new values: same program
    for a, b in zip(jax.tree_util.tree_leaves(first(*other)),
                    jax.tree_util.tree_leaves(again(*other)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(again(*other)["y"][1]) == pytest.approx(5.0 * np.sin(1.0))
    # other static options: another entry
    _, loaded = cc.compile_program("test", _program(), args, dev, {"k": 2})
    assert not loaded and len(os.listdir(tmp_path / "programs")) == 2
    # a broken entry is compiled anew and rewritten
    path = tmp_path / "programs" / files[0]
    path.write_bytes(b"not a program")
    _, loaded = cc.compile_program("test", _program(), args, dev, {"k": 1})
    assert not loaded and path.stat().st_size > 100


def test_cache_can_be_turned_off(tmp_path, restore_cache):
    assert cc.configure(None) is None
    assert jax.config.jax_compilation_cache_dir is None
    dev = jax.devices()[0]
    args = (u.Params(), jnp.arange(3.0))
    _, loaded = cc.compile_program("test-off", _program(), args, dev)
    assert not loaded
    # the command line's option (it configures before any work: here the output check
    # fails after that)
    cc.configure(str(tmp_path / "on"))
    assert main(["sweep", "--no-cache", "--out", "/proc/x.nc"]) == 2
    assert cc.current_dir() is None and jax.config.jax_compilation_cache_dir is None
    assert main(["sweep", "--cache-dir", str(tmp_path / "c"), "--out", "/proc/x.nc"]) == 2
    assert cc.current_dir() == str(tmp_path / "c")
    assert os.path.isdir(tmp_path / "c" / "programs")


def test_unusable_cache_dir_is_a_clear_error(capsys, restore_cache):
    assert main(["sweep", "--cache-dir", "/proc/nope", "--out", "s.nc"]) == 2
    err = capsys.readouterr().err
    assert "cache directory '/proc/nope' cannot be created" in err and "--no-cache" in err


_LOAD_RUN = """
import sys
import jax.numpy as jnp
import ultmodel_jax as u
from ultmodel_jax import compile_cache as cc
cc.configure(sys.argv[1])
import jax
f = jax.jit(lambda p, x: {"y": p.c * jnp.sin(x), "p": p})  # as _program()
compiled, loaded = cc.compile_program("from-xla", f, (u.Params(c=7.0), jnp.arange(5.0)),
                                      jax.devices()[0])
print(loaded, float(compiled(u.Params(c=7.0), jnp.arange(5.0))["y"][1]))
"""


def test_a_program_jaxs_cache_answered_is_compiled_fresh_and_stored(tmp_path,
                                                                    restore_cache):
    # serialized again, an executable that JAX's persistent cache returned lacks its
    # kernels (it loads in another process, then fails: "Function ... not found"), so
    # the program cache compiles such a program once more with JAX's cache off and
    # stores that; another process then loads it whole and runs it
    import subprocess
    import sys

    cc.configure(str(tmp_path), xla=True)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:
        dev = jax.devices()[0]
        args = (u.Params(c=7.0), jnp.arange(5.0))
        _program().lower(*args).compile()  # fresh: into JAX's cache
        compiled, loaded = cc.compile_program("from-xla", _program(), args, dev)
        assert not loaded and cc._tls.xla_hit  # JAX's cache answered ...
        assert len(os.listdir(tmp_path / "programs")) == 1  # ... and it is stored
        assert float(compiled(*args)["y"][1]) == pytest.approx(7.0 * np.sin(1.0))
        assert jax.config.jax_enable_compilation_cache  # JAX's cache on again
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", _LOAD_RUN, str(tmp_path)], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "True" and float(out[1]) == pytest.approx(7.0 * np.sin(1.0))


def test_equinox_checks_are_nan_so_derivative_programs_can_be_cached():
    # importing the package sets EQX_ON_ERROR=nan (unless the user set it): equinox's
    # runtime checks in the derivative of diffrax's event root finder are then no host
    # callbacks, which JAX's persistent cache cannot store
    import subprocess
    import sys

    import equinox._config

    from ultmodel_jax.return_maps import apex_map
    from ultmodel_jax.starts import STABLE_GUESS

    code = "import ultmodel_jax, equinox._config as c; print(c.EQX_ON_ERROR)"
    env = {k: v for k, v in os.environ.items() if k != "EQX_ON_ERROR"}
    run = lambda e: subprocess.run([sys.executable, "-c", code], env=e,  # noqa: E731
                                   capture_output=True, text=True, check=True).stdout
    assert run(env).split() == ["nan"]
    assert run({**env, "EQX_ON_ERROR": "raise"}).split() == ["raise"]
    assert equinox._config.EQX_ON_ERROR == "nan"  # this test process too
    p, s = u.Params(c=3800.0, d_vpp=0.1), u.Setpoints(2.5, 0.05)
    hlo = jax.jit(jax.jacfwd(lambda z: apex_map(z, p, s).z)).lower(
        jnp.asarray(STABLE_GUESS)).as_text()
    assert "callback" not in hlo.lower()


_NEWTON_RUN = """
import json, sys
import ultmodel_jax as u
from ultmodel_jax import compile_cache, cycles
from ultmodel_jax.starts import STABLE_GUESS, STABLE_PARAMS, STABLE_SETPOINT
compile_cache.configure(sys.argv[1])
opts = u.SolverOptions()
if sys.argv[2] == "pickled":  # as an atlas worker gets them
    import pickle
    opts = pickle.loads(pickle.dumps(opts))
import os, time  # both processes ask for the program at once
open(os.path.join(sys.argv[1], sys.argv[2]), "w").close()
t0 = time.time()
while not all(os.path.exists(os.path.join(sys.argv[1], h)) for h in ("plain", "pickled")):
    assert time.time() - t0 < 300
    time.sleep(0.01)
c = u.find_limit_cycle(u.Params(**STABLE_PARAMS), u.Setpoints(*STABLE_SETPOINT),
                       z0=STABLE_GUESS, posture=False, opts=opts)
print(json.dumps({"z": c.z.tolist(), "rho": c.spectral_radius,
                  "traces": cycles.TRACES["newton"], "loads": cycles.LOADS["newton"]}))
"""


def test_newton_program_loads_in_a_fresh_process_without_tracing(tmp_path):
    # the library's Newton program (`cycles._program`) goes through the program cache:
    # of two processes that ask for it at once, one compiles it and the other waits
    # (the file lock) and loads it whole (no tracing: the warm `ultmodel
    # fixed-point`), and gets the same cycle (without the lock both compiled it). A
    # loaded program that calls LAPACK (Newton's LU solve, the multipliers) crashed
    # the process before its kernels were initialised. One process's options came
    # through pickle, as an atlas worker's do: their repr differs (equinox hides
    # fields holding the default object), their key must not (it did: every worker
    # compiled its own programs).
    import json
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    procs = [subprocess.Popen([sys.executable, "-c", _NEWTON_RUN, str(tmp_path), how],
                              env=env, stdout=subprocess.PIPE, text=True)
             for how in ("plain", "pickled")]
    run = [json.loads(p.communicate(timeout=600)[0].splitlines()[-1]) for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert sorted((r["traces"], r["loads"]) for r in run) == [(0, 1), (1, 0)]
    assert run[1]["z"] == run[0]["z"] and run[1]["rho"] == run[0]["rho"] < 1.0
    assert len([f for f in os.listdir(tmp_path / "programs") if f.endswith(".pkl")]) == 1


def test_static_options_have_one_text_in_every_process():
    import pickle

    a = ("apex", u.SolverOptions(), 1e-11, 30)
    b = pickle.loads(pickle.dumps(a))
    assert repr(a) != repr(b)  # the trap: repr hides fields that hold a default object
    assert cc.stable_text(a) == cc.stable_text(b)
    assert cc.stable_text(a) != cc.stable_text(("apex", u.SolverOptions(rtol=1e-8),
                                                1e-11, 30))


_DEVICES_RUN = """
import sys, threading
import jax, jax.numpy as jnp, numpy as np
import ultmodel_jax as u
from ultmodel_jax import compile_cache as cc
cc.configure(sys.argv[1])
f = jax.jit(lambda p, x: {"y": p.c * jnp.sin(x) + jnp.linalg.solve(
    jnp.eye(3) + x[:3, None], x[:3]).sum(), "p": p})
d0, d1 = jax.devices()
on = lambda d, c: jax.device_put((u.Params(c=c), jnp.arange(5.0)), d)
if sys.argv[2] == "threads":  # both devices at once: one compiles, the other loads
    res = {}
    def get(d):
        res[d.id] = cc.compile_program("devices", f, on(d, 2.0), d)
    ts = [threading.Thread(target=get, args=(d,)) for d in (d0, d1)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    print(sorted(res[d.id][1] for d in (d0, d1)))
    sys.exit()
a, loaded_a = cc.compile_program("devices", f, on(d0, 2.0), d0)
b, loaded_b = cc.compile_program("devices", f, on(d1, 2.0), d1)
ya, yb = a(*on(d0, 3.0))["y"], b(*on(d1, 3.0))["y"]
try:
    b(*on(d0, 3.0))
    wrong = "ran"
except ValueError:
    wrong = "refused"
same = bool((np.asarray(ya) == np.asarray(yb)).all())
print(loaded_a, loaded_b, yb.devices() == {d1}, same, wrong)
"""


@pytest.mark.parametrize("how", ["one after the other", "threads"])
def test_a_cpu_program_compiled_for_one_device_loads_onto_another(tmp_path, how):
    # a sweep on several CPU devices (or processes) compiles its programs once: the
    # key names no CPU device, and the program loads onto the other device, runs
    # there, gives the same bits and refuses arguments on the first device
    import subprocess
    import sys

    from helpers import devices_flags

    env = dict(os.environ, **devices_flags(2))
    env.pop("JAX_COMPILATION_CACHE_DIR")
    out = subprocess.run([sys.executable, "-c", _DEVICES_RUN, str(tmp_path),
                          how.split()[0]], env=env, capture_output=True, text=True,
                         check=True).stdout.split("\n")[-2]
    assert out == ("[False, True]" if how == "threads" else
                   "False True True True refused")
    assert len(os.listdir(tmp_path / "programs")) == 1
