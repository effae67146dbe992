"""Compile once per machine: the on-disk caches of compiled programs.

Two caches share one directory, `cache_dir()`:

- `<dir>/xla`: JAX's persistent compilation cache (`jax_compilation_cache_dir`), for
  every jitted program (Newton, Jacobians, tuning, figures). It skips XLA's compile,
  not the tracing and lowering before it.
- `<dir>/programs`: the sweep engine's executables, serialized whole
  (`jax.experimental.serialize_executable`): loading one skips tracing, lowering and
  compiling (the engine's pool program traces for about 13 s and lowers for 5 s on this
  project's 2-core machine, which the XLA cache alone cannot save).
- `<dir>/locks`: one empty file per program of `programs`, locked by the process
  that compiles it, so that processes that need it at once compile it once.

The directory is `$ULTMODEL_CACHE_DIR`, else `$XDG_CACHE_HOME/ultmodel_jax`, else
`~/.cache/ultmodel_jax`; `ULTMODEL_NO_CACHE=1` turns both caches off. The command line
and the scripts under `sweeps/` turn the caches on (`configure()`; `--no-cache` and
`--cache-dir` there); in Python, call `ultmodel_jax.compile_cache.configure()` yourself.
Entries are written to a temporary file and renamed, so processes can share the
directory. A program's key holds everything its binary depends on: the package's
source (a hash of its files), the JAX, jaxlib and XLA versions, `XLA_FLAGS`, the
device's platform and kind (and, except on CPU, its id and the number of devices: a
CPU program is loaded onto any CPU device), the argument shapes and dtypes, and the
static options. Only load a cache directory you wrote yourself: loading a serialized
executable can run its code.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import pickle
import re
import threading

import jax

ENV_DIR = "ULTMODEL_CACHE_DIR"
ENV_OFF = "ULTMODEL_NO_CACHE"

_state = {"dir": None}  # set by `configure` (before any program is traced)
_tls = threading.local()  # per thread: did the last compile come from JAX's cache?


def _on_event(event, **_):
    # JAX records its events in the thread that compiles
    if event == "/jax/compilation_cache/cache_hits":
        _tls.xla_hit = True


jax.monitoring.register_event_listener(_on_event)


def default_dir() -> str | None:
    """The cache directory the environment asks for (None when turned off)."""
    if os.environ.get(ENV_OFF, "").strip().lower() not in ("", "0", "false", "no"):
        return None
    if os.environ.get(ENV_DIR):
        return os.path.abspath(os.path.expanduser(os.environ[ENV_DIR]))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"),
                                                            ".cache")
    return os.path.join(base, "ultmodel_jax")


def configure(path: str | None | bool = True, xla: bool = True) -> str | None:
    """Turn the caches on at `path` (`True`: `default_dir()`, which honours
    `ULTMODEL_NO_CACHE`), or off (`None`/`False`); `xla=False` keeps JAX's persistent
    cache off (the sweeps: see `compile_program`). Returns the directory in use.
    A directory that cannot be created is a `ValueError` naming it."""
    d = default_dir() if path is True else (None if path in (None, False) else
                                            os.path.abspath(os.path.expanduser(path)))
    if d is not None:
        try:
            os.makedirs(os.path.join(d, "xla"), exist_ok=True)
            os.makedirs(os.path.join(d, "programs"), exist_ok=True)
            os.makedirs(os.path.join(d, "locks"), exist_ok=True)
        except OSError as e:
            raise ValueError(f"cache directory {d!r} cannot be created ({e.strerror}); "
                             f"give another with --cache-dir or {ENV_DIR}, or turn the "
                             f"cache off with --no-cache or {ENV_OFF}=1") from None
    if d is not None and xla:
        jax.config.update("jax_compilation_cache_dir", os.path.join(d, "xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    else:  # off means off, also where JAX_COMPILATION_CACHE_DIR named a directory
        jax.config.update("jax_compilation_cache_dir", None)
    _state["dir"] = d
    return d


def current_dir() -> str | None:
    return _state["dir"]


@functools.cache
def _source_hash() -> str:
    h = hashlib.sha256()
    pkg = os.path.dirname(__file__)
    for name in sorted(os.listdir(pkg)):
        if name.endswith(".py"):
            with open(os.path.join(pkg, name), "rb") as f:
                h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()


_DEVICE_COUNT_FLAG = re.compile(r"--xla_force_host_platform_device_count=\S*")


def _key(name: str, args, device, extra) -> str:
    """The program's key. On CPU it names no device and no device count (the flag
    that sets it is left out): a program compiled for one CPU device is loaded onto
    the others (`_load`), so a sweep on several devices, or in several processes,
    compiles once. On other platforms the device's id and the local device count are
    part of the key."""
    import jaxlib

    leaves, tree = jax.tree_util.tree_flatten(args)
    avals = [(tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False)))
             for a in leaves]
    flags = os.environ.get("XLA_FLAGS", "")
    cpu = device.platform == "cpu"
    if cpu:
        flags = " ".join(_DEVICE_COUNT_FLAG.sub("", flags).split())
    material = {
        "name": name, "source": _source_hash(), "jax": jax.__version__,
        "jaxlib": jaxlib.__version__, "platform": device.platform,
        "device_kind": device.device_kind, "device_id": None if cpu else device.id,
        "devices": None if cpu else jax.local_device_count(), "xla_flags": flags,
        "tree": str(tree), "avals": avals, "extra": extra,
    }
    return hashlib.sha256(json.dumps(material, sort_keys=True, default=str).encode()
                          ).hexdigest()


def stable_text(obj) -> str:
    """A text of static options (a key's `extra`) that is the same in every process:
    every field shown. (`repr` of an equinox module hides the fields that hold their
    default object, so the same options unpickled in another process, an atlas
    worker's, printed differently and their programs were never found there.)"""
    import wadler_lindig

    return wadler_lindig.pformat(obj, hide_defaults=False, width=10**9)


def _initialize_kernels():
    """Make the LAPACK kernels that a program may call (linear solves, eigenvalues)
    ready, as lowering a program that uses them does: a loaded program that calls one
    before this crashed the process (measured with jax 0.10.2 on CPU: Newton's program,
    loaded in a fresh process, died with a segmentation fault). `jax.export` does the
    same when it loads a program."""
    try:
        from jax._src.lax import linalg

        linalg.initialize_lapack()
    except Exception:  # noqa: BLE001  (another JAX: its loader is then on its own)
        pass


_FRESH_LOCK = threading.Lock()


def _compile_fresh(lowered):
    """`lowered.compile()` with JAX's persistent cache off (and then on again). The
    switch is process-wide: a program another thread compiles meanwhile compiles
    without that cache too (the same program, only not looked up or written there)."""
    from jax.experimental.compilation_cache import compilation_cache as jcc

    with _FRESH_LOCK:
        was = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        jcc.reset_cache()
        try:
            # compiler options other than the first compile's: JAX keeps compiled
            # programs in memory by their lowering and options, and would hand back
            # the executable its persistent cache gave (the option only names a dump
            # format; nothing is dumped without a dump folder)
            return lowered.compile(compiler_options={"xla_dump_hlo_as_text": False})
        finally:
            jax.config.update("jax_enable_compilation_cache", was)
            jcc.reset_cache()


def compile_program(name: str, jitted, args: tuple, device, extra=None, lower_lock=None,
                    disk: bool = True):
    """`jitted.lower(*args).compile()` (`args` placed on `device`), through the program
    cache when it is on. Returns `(compiled, loaded)`; `loaded`: it came from disk (no
    tracing, no compiling). A cache entry that does not load is compiled anew.
    `lower_lock`: a lock held while tracing and lowering, so that threads compiling one
    function for several devices trace it once (jit's trace cache serves the others).
    With the cache on, threads and processes that ask for one program (one key: on
    CPU, whatever the device) wait for the first, which compiles and stores it, and
    load it (a lock per thread and a file lock per key, `_file_lock`): a sweep on
    several CPU devices compiles once, not once per device, and so do the worker
    processes of an atlas or of a `--num-processes` sweep. `disk=False`: this process
    only (for a program whose static options have no stable text to key it by).

    An executable that JAX's persistent cache returned is not stored: serialized
    again, it lacks the kernels' code (measured with jax 0.10.2 on CPU: such a file
    loads and then fails with "Function ... not found"). Only fresh compiles are
    stored: where JAX's cache answered, the program is compiled once more with that
    cache off (`_compile_fresh`), so that a program the XLA cache already holds (from
    an earlier version of the package, whose programs have other keys here) is still
    stored once and loaded whole from then on. The sweep command runs with JAX's cache
    off (`configure(xla=False)`), so its compiles are fresh at once."""
    from jax.experimental import serialize_executable as se

    d = current_dir() if disk else None
    if d is None:
        return _compile(jitted, args, lower_lock, fresh=False), False
    key = _key(name, args, device, extra)
    path = os.path.join(d, "programs", key + ".pkl")
    compiled = _try_load(path, device)  # (threads load in parallel)
    if compiled is not None:
        return compiled, True
    # threads that need one program for several devices: the first compiles and
    # stores it, the others wait here and load it onto their devices
    with _KEY_LOCKS_LOCK:
        key_lock = _KEY_LOCKS.setdefault(key, threading.Lock())
    with key_lock, _file_lock(os.path.join(d, "locks", key + ".lock")):
        # stored meanwhile by another thread, or by another process (which held the
        # file lock while it compiled)?
        compiled = _try_load(path, device)
        if compiled is not None:
            return compiled, True
        compiled = _compile(jitted, args, lower_lock, fresh=True)
        try:
            blob, in_tree, out_tree = se.serialize(compiled)
            # treedefs of equinox modules do not pickle; example trees do
            in_ex = jax.tree_util.tree_unflatten(in_tree, [0] * in_tree.num_leaves)
            out_ex = jax.tree_util.tree_unflatten(out_tree, [0] * out_tree.num_leaves)
            tmp = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
            with open(tmp, "wb") as f:
                pickle.dump((blob, in_ex, out_ex), f)
            os.replace(tmp, path)
        except Exception:  # noqa: BLE001  (a cache that cannot be written: run on)
            pass
        return compiled, False


def stored(name: str, args: tuple, device, extra=None) -> bool:
    """Whether the program cache holds this program (`compile_program`'s key; `args`
    may be shapes, `jax.ShapeDtypeStruct`s): `compile_program` would load it rather
    than compile it (unless the entry is stale)."""
    d = current_dir()
    return d is not None and os.path.exists(
        os.path.join(d, "programs", _key(name, args, device, extra) + ".pkl"))


_KEY_LOCKS: dict[str, threading.Lock] = {}
_KEY_LOCKS_LOCK = threading.Lock()


@contextlib.contextmanager
def _file_lock(path: str):
    """An exclusive lock on the file `path` across processes (`fcntl.flock`: the
    system releases it when its holder ends, however it ends), so that processes
    that need one program at once compile it once: the first compiles and stores it,
    the others wait and load it. Where no such lock can be had (no `fcntl`, a file
    system without locks), no lock: each process compiles, as before."""
    try:
        import fcntl

        f = open(path, "a")  # noqa: SIM115  (held until the lock is released)
    except (ImportError, OSError):
        yield
        return
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX)
        except OSError:
            pass
        yield
    finally:
        f.close()  # (releases the lock)


def _compile(jitted, args, lower_lock, fresh: bool):
    """Lower (holding `lower_lock`) and compile; `fresh`: not an executable that JAX's
    persistent cache returned (see `compile_program`)."""
    if lower_lock is None:
        lowered = jitted.lower(*args)
    else:
        with lower_lock:
            lowered = jitted.lower(*args)
    _tls.xla_hit = False
    compiled = lowered.compile()
    if fresh and _tls.xla_hit:
        compiled = _compile_fresh(lowered)
    return compiled


def _try_load(path: str, device):
    """`_load(path, device)`, or None where there is no entry or it does not load
    (a stale or broken entry: the caller compiles anew)."""
    if not os.path.exists(path):
        return None
    try:
        return _load(path, device)
    except Exception:  # noqa: BLE001
        return None


def _load(path: str, device):
    """The serialized program at `path`, loaded onto `device`. On CPU it may have
    been compiled for another device: the device it names, and the executable's
    device assignment, are replaced by `device` (with jax 0.10.2 on CPU this runs the
    same code on the other device, bit for bit: tests)."""
    from jax.experimental import serialize_executable as se

    _initialize_kernels()
    with open(path, "rb") as f:
        blob, in_ex, out_ex = pickle.load(f)
    in_tree = jax.tree_util.tree_structure(in_ex)
    out_tree = jax.tree_util.tree_structure(out_ex)
    if device.platform != "cpu":
        return se.deserialize_and_load(blob, in_tree, out_tree,
                                       execution_devices=[device])
    unloaded, args_info, no_kwargs = _on_device_unpickler()(
        io.BytesIO(blob), device.client, [device]).load()
    return jax.stages.Compiled(unloaded.load(), [], in_tree.unflatten(args_info),
                               out_tree, no_kwargs=no_kwargs)


@functools.cache
def _on_device_unpickler():
    """JAX's unpickler of serialized executables (`serialize_executable`), with every
    device it names, and the executable's device assignment, set to the one
    execution device it is given."""
    import numpy as np
    from jax._src.lib import xla_client as xc
    from jax.experimental import serialize_executable as se

    class OnDevice(se._JaxPjrtUnpickler):
        def persistent_load(self, pid):
            dev = self.execution_devices[0]
            if pid[0] == "device":
                return dev
            if pid[0] == "exec":
                opts = xc.CompileOptions()
                opts.device_assignment = xc.DeviceAssignment.create(np.array([[dev.id]]))
                return self.backend.deserialize_executable(
                    pid[1], executable_devices=self.execution_devices,
                    compile_options=opts)
            return super().persistent_load(pid)

    return OnDevice
