"""Command line: `ultmodel` (also `python -m ultmodel_jax`).

Subcommands: `simulate`, `gait`, `animate`. Common options: `--xd-des`, `--l0-des`,
`--set NAME=VALUE` (any parameter, set-point or fall threshold; SI units, radians),
`--json` (one JSON object on stdout).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from . import __version__
from .params import ALL_NAMES, Params, Setpoints, Thresholds, as_dict, validate, with_values
from .results import Result
from .runner import SWEEP_SOLVERS, use_all_cpu_cores  # noqa: F401  (re-exported)
from .starts import START_NAMES, start_state


class CLIError(Exception):
    pass


# exit codes: 0 done, 2 a user error (the message names the option or file), 3 no
# result (no limit cycle found, an invalid start state), 130 interrupted (Ctrl-C)
EXIT_USAGE, EXIT_NO_RESULT, EXIT_INTERRUPTED = 2, 3, 130


def _finite(obj):
    """`obj` with every non-finite float as None (JSON has no NaN or Infinity) and
    numpy scalars and arrays as Python values."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def dumps(obj) -> str:
    """Strict JSON (non-finite numbers become null)."""
    return json.dumps(_finite(obj), allow_nan=False)


def check_out(path: str, what: str = "--out", directory: bool = False, exts=None):
    """Fail before any work when `path` cannot be written: its folder must exist and be
    writable (`directory`: `path` is a folder to create or reuse); `exts`: the file
    endings allowed ("image": the formats matplotlib writes)."""
    if exts == "image":
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        exts = tuple("." + e for e in FigureCanvasAgg(Figure()).get_supported_filetypes())
    if exts is not None and not path.lower().endswith(tuple(exts)):
        raise CLIError(f"{what} {path}: must end in one of {', '.join(exts)}")
    path = os.path.abspath(path)
    if directory:
        if os.path.exists(path) and not os.path.isdir(path):
            raise CLIError(f"{what} {path}: exists and is not a directory")
        parent = path if os.path.isdir(path) else os.path.dirname(path)
    else:
        if os.path.isdir(path):
            raise CLIError(f"{what} {path}: is a directory; give a file name")
        parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        raise CLIError(f"{what} {path}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CLIError(f"{what} {path}: cannot write in {parent} (permission denied)")
    try:  # some file systems (e.g. /proc) pass the access test and still refuse
        import tempfile

        fd, tmp = tempfile.mkstemp(dir=parent, prefix=".ultmodel-write-test-")
        os.close(fd)
        os.remove(tmp)
    except OSError as e:
        raise CLIError(f"{what} {path}: cannot write in {parent} ({e.strerror})") from None


def _common(p: argparse.ArgumentParser):
    p.add_argument("--xd-des", type=float, default=None,
                   help="desired forward speed xd_c_des (m/s), default 5.0")
    p.add_argument("--l0-des", type=float, default=None,
                   help="swing leg retraction l0_des (m), default 0.087")
    _preset_opt(p)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set any parameter (repeatable): " + ", ".join(ALL_NAMES))
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _preset_opt(p: argparse.ArgumentParser):
    from .presets import PRESETS

    p.add_argument("--preset", default=None, metavar="NAME",
                   help="controller gains of a named preset (before --set): "
                        + ", ".join(PRESETS) + " (docs/presets.md)")


def _schedule_opts(sp):
    sp.add_argument("--schedule", default=None, metavar="ATLAS.nc",
                    help="gains from an atlas (`ultmodel atlas`), interpolated at each "
                         "touchdown's set-point; without --start/--state the run starts "
                         "on the certified cycle nearest the first set-point")
    sp.add_argument("--xd-des-ramp", default=None, metavar="START:STOP:N[,...]",
                    help="with --schedule: xd_c_des per touchdown, legs of N linearly "
                         "spaced values (e.g. 3.6:5.6:60,5.6:3.6:60); the run lasts "
                         "max(--steps, values - 1) steps, holding the last value")


def _start_opts(p: argparse.ArgumentParser, default_steps: int):
    g = p.add_mutually_exclusive_group()
    g.add_argument("--start", choices=START_NAMES, default=None,
                   help="named start: the paper's apex states 'diamond', 'X', or "
                        "'upright' (default)")
    g.add_argument("--state", default=None,
                   help='explicit 10-vector flight state "[x_c, y_c, x_f, y_f, theta, '
                        'xd_c, yd_c, xd_f, yd_f, thetad]"')
    p.add_argument("--phi-d", type=float, default=None,
                   help="first swing's desired angle of attack (rad); default: the law")
    p.add_argument("--steps", type=int, default=default_steps,
                   help=f"steps to simulate (default {default_steps})")


def _model(args):
    values = {}
    if getattr(args, "preset", None) is not None:
        from .presets import get

        try:
            values.update(get(args.preset).gains)
        except ValueError as e:
            raise CLIError(f"--preset: {e}") from None
    for item in args.set:
        if "=" not in item:
            raise CLIError(f"--set expects NAME=VALUE, got {item!r}")
        name, val = item.split("=", 1)
        name = name.strip()
        if name not in ALL_NAMES:
            raise CLIError(f"--set: unknown parameter {name!r}; allowed: "
                           f"{', '.join(ALL_NAMES)}")
        try:
            values[name] = float(val)
        except ValueError:
            raise CLIError(f"--set {name}: value {val!r} is not a number") from None
    if args.xd_des is not None:
        values["xd_c_des"] = args.xd_des
    if args.l0_des is not None:
        values["l0_des"] = args.l0_des
    try:
        p, s, t = with_values(Params(), Setpoints(), Thresholds(), **values)
        validate(p, s, t)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if getattr(args, "terrain", None) is not None:
        from .terrain import parse

        try:
            t = dataclasses.replace(t, terrain=parse(args.terrain))
        except ValueError as e:
            raise CLIError(f"--terrain: {e}") from None
    return p, s, t


def _terrain_opt(p: argparse.ArgumentParser):
    p.add_argument("--terrain", default=None, metavar="SPEC",
                   help="uneven ground (default flat): step:x=1.5,dh=-0.1 (a step down "
                        "of 0.1 m at x = 1.5 m), rough:sigma=0.02,length=0.3,seed=3 "
                        "(pieces of 0.3 m at N(0, 0.02^2) heights from x = 1 to 200 m), "
                        "or a JSON file {\"breaks\": [...], \"heights\": [...]}; "
                        "x in the frame of a run that starts at x_c = 0 (docs/model.md)")


def _state(args, p, s):
    if args.state is not None:
        try:
            x = np.asarray(json.loads(args.state), dtype=float)
        except (json.JSONDecodeError, TypeError, ValueError):
            raise CLIError(f"--state must be a JSON list of 10 numbers, got "
                           f"{args.state!r}") from None
        if x.shape != (10,) or not np.all(np.isfinite(x)):
            raise CLIError(f"--state must be 10 finite numbers, got {args.state!r}")
        return x, "state"
    name = args.start or "upright"
    return start_state(name, p, s), name


@dataclasses.dataclass
class _Run:
    """The simulation a command asked for, with what it was run on."""

    params: Params
    setpoints: Setpoints
    thresholds: Thresholds
    x0: np.ndarray
    start: str  # the start's name ("state" for an explicit --state)
    sim: object  # simulation.Simulation
    schedule: dict | None = None  # --schedule: set-points and gains per touchdown


def _run(args) -> _Run:
    from .simulation import simulate

    p, s, t = _model(args)
    if args.steps < 1:
        raise CLIError(f"--steps must be >= 1, got {args.steps}")
    if getattr(args, "schedule", None) is not None:
        return _run_scheduled(args, p, s, t)
    if getattr(args, "xd_des_ramp", None) is not None:
        raise CLIError("--xd-des-ramp needs --schedule ATLAS.nc (the gains at each "
                       "set-point)")
    x0, start = _state(args, p, s)
    sim = simulate(x0, p, s, n_steps=args.steps, phi_d0=args.phi_d, thresholds=t)
    return _Run(p, s, t, x0, start, sim)


def _run_scheduled(args, p, s, t) -> _Run:
    """`--schedule`: the gains from an atlas at each step's set-point (`schedule`)."""
    from .schedule import GainSchedule, ramp, simulate_scheduled

    try:
        sch = GainSchedule.from_atlas(args.schedule)
        if args.xd_des_ramp is not None:
            xd = ramp(args.xd_des_ramp)
        else:
            xd = np.array([float(s.xd_c_des)])
        n = max(args.steps, len(xd) - 1)
        xd = np.concatenate([xd, np.full(n + 1 - len(xd), xd[-1])])
        sp = np.stack([xd, np.full(n + 1, float(s.l0_des))], 1)
        sch.gains_at(*sp[0])  # a set-point outside the region: the error names it
        if args.state is not None or args.start is not None:
            x0, start = _state(args, p, s)
            phi = args.phi_d
        else:
            x0, phi = sch.nearest_cycle(*sp[0])
            start = "atlas_cycle"
        sim, gains = simulate_scheduled(x0, p, sch, sp, phi_d0=phi, thresholds=t)
    except ValueError as e:
        raise CLIError(f"--schedule {args.schedule}: {e}") from None
    from .schedule import GAINS

    p0 = dataclasses.replace(p, **dict(zip(GAINS, gains[0], strict=True)))
    s0 = Setpoints(*sp[0])
    r = _Run(p0, s0, t, np.asarray(x0), start, sim)
    r.schedule = {"atlas": args.schedule, "xd_c_des": sp[:, 0].tolist(),
                  "l0_des": sp[:, 1].tolist(),
                  "gains": [dict(zip(GAINS, map(float, g), strict=True)) for g in gains]}
    return r


def _per_step(r: _Run):
    """A scheduled run's `(Params, Setpoints)` per touchdown (None otherwise)."""
    if r.schedule is None:
        return None
    return [(dataclasses.replace(r.params, **g), Setpoints(xd, l0))
            for g, xd, l0 in zip(r.schedule["gains"], r.schedule["xd_c_des"],
                                 r.schedule["l0_des"], strict=True)]


def _events_json(sim):
    from .simulation import event_list

    return [{"kind": kind, "t": t, "state": [float(a) for a in x], "phi_d": pd}
            for kind, t, x, pd in event_list(sim)]


def cmd_simulate(args):
    from .simulation import dense_trajectory

    r = _run(args)
    p, s, t, x0, start, sim = r.params, r.setpoints, r.thresholds, r.x0, r.start, r.sim
    traj = None
    if args.dense_dt is not None:
        if not args.dense_dt > 0:
            raise CLIError(f"--dense-dt must be > 0, got {args.dense_dt}")
        tr = dense_trajectory(sim, p, s, dt=args.dense_dt, per_step=_per_step(r))
        traj = {"t": tr.t.tolist(), "state": tr.state.tolist(),
                "phase": ["stance" if a else "flight" for a in tr.stance]}
    res = Result(int(sim.result))
    out = {
        "steps_completed": int(sim.steps_completed),
        "result": res.label,
        "result_message": res.message,
        "step_results": [Result(int(c)).label for c in np.asarray(sim.step_result)],
        "events": _events_json(sim),
        "trajectory": traj,
        "start": start,
        "x0": [float(a) for a in x0],
        "phi_d0": float(sim.phi_d0),
        "t_end": float(sim.t_end),
        "x_end": [float(a) for a in np.asarray(sim.x_end)],
        "parameters": as_dict(p, s, t),
        "terrain": t.terrain.as_json(),
        "version": __version__,
    }
    if r.schedule is not None:
        out["schedule"] = r.schedule
    if args.json:
        print(dumps(out))
    else:
        if r.schedule is not None:
            xd = r.schedule["xd_c_des"]
            print(f"gains from {args.schedule} at each touchdown; xd_c_des from "
                  f"{xd[0]:g} to {xd[-1]:g} (range {min(xd):g} to {max(xd):g}), l0_des "
                  f"{r.schedule['l0_des'][0]:g}")
        n_steps = len(np.asarray(sim.step_result))
        print(f"start {start}: {out['steps_completed']} of {n_steps} steps completed; "
              f"result: {res.label} ({res.message}) at t = {out['t_end']:.4f} s")
        for e in out["events"]:
            x = e["state"]
            print(f"  {e['kind']:9s} t={e['t']:8.4f}  y_c={x[1]:.4f}  theta={x[4]:+.4f}  "
                  f"xd_c={x[5]:.4f}  phi_d={e['phi_d']:.4f}")
    if res == Result.INVALID_START:
        if not args.json:
            print(f"ultmodel simulate: the start state is invalid ({res.message})",
                  file=sys.stderr)
        return EXIT_NO_RESULT
    return 0


def cmd_gait(args):
    from .plotting import gait_figure
    from .simulation import dense_trajectory

    check_out(args.out, exts="image")
    r = _run(args)
    p, s, sim = r.params, r.setpoints, r.sim
    tr = dense_trajectory(sim, p, s, dt=args.dt)
    fig = gait_figure(sim, tr, p, s, step=args.cycle, terrain=r.thresholds.terrain)
    fig.savefig(args.out, dpi=args.dpi, bbox_inches="tight")
    from .plotting import run_summary

    info = {"out": args.out, "steps_completed": int(sim.steps_completed),
            "result": Result(int(sim.result)).label, "cycle": args.cycle,
            "t_end": float(sim.t_end), "summary": run_summary(sim, args.steps)}
    print(dumps(info) if args.json else f"wrote {args.out}; the run {info['summary']}")
    return 0


def cmd_animate(args):
    from .plotting import animate
    from .simulation import dense_trajectory

    check_out(args.out, exts=(".gif", ".mp4"))
    r = _run(args)
    p, s, sim = r.params, r.setpoints, r.sim
    tr = dense_trajectory(sim, p, s, dt=1e-3, per_step=_per_step(r))
    try:
        n = animate(tr, p, args.out, fps=args.fps, speed=args.speed,
                    terrain=r.thresholds.terrain)
    except ValueError as e:
        raise CLIError(str(e)) from None
    from .plotting import run_summary

    info = {"out": args.out, "frames": n, "steps_completed": int(sim.steps_completed),
            "result": Result(int(sim.result)).label, "t_end": float(sim.t_end),
            "summary": run_summary(sim, args.steps)}
    print(dumps(info) if args.json else
          f"wrote {args.out} ({n} frames); the run {info['summary']}")
    return 0


def sweep_solver_options(name: str, rtol: float, atol: float):
    """`runner.solver_options`, its error in the command line's words."""
    from .runner import solver_options

    try:
        return solver_options(name, rtol, atol)
    except ValueError as e:
        raise CLIError(f"--{e}") from None


def _programs_text(d: dict) -> str:
    """'; programs: 2 compiled, 2 loaded from the cache' (what a sweep's devices did:
    with several, one compiles and the others load what it stored)."""
    parts = [f"{d[k]} {what}" for k, what in (("programs_compiled", "compiled"),
                                              ("programs_loaded", "loaded from the cache"))
             if d[k]]
    return "; programs: " + ", ".join(parts) if parts else ""


def cmd_sweep(args):
    from .sweep import steps_to_fall

    if args.coordinator:
        import jax

        if args.num_processes is None or args.process_id is None:
            raise CLIError("--coordinator needs --num-processes and --process-id")
        # CPU processes talk through gloo collectives (GPUs use their own)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    check_out(args.out)
    axes = [("xd_c_des", args.xd_des), ("l0_des", args.l0_des)]
    for item in args.axis:
        if "=" not in item:
            raise CLIError(f"--axis expects NAME=SPEC, got {item!r}")
        name, spec = item.split("=", 1)
        axes.append((name.strip(), spec))
    p, s, t = _model(argparse.Namespace(set=args.set, xd_des=None, l0_des=None,
                                        preset=args.preset, terrain=args.terrain))
    state = None
    if args.state is not None:
        state, _ = _state(args, p, s)
    try:
        opts = sweep_solver_options(args.solver, args.rtol, args.atol)
        schedule = None
        if args.schedule is not None:
            from .schedule import GainSchedule

            try:
                schedule = GainSchedule.from_atlas(args.schedule)
            except ValueError as e:
                raise CLIError(f"--schedule {args.schedule}: {e}") from None
        if os.path.exists(args.out) and not args.force:
            _check_same_sweep(args.out, axes, p, s, t, args, state, opts, schedule)
        ds, st = steps_to_fall(axes, p, s, t, start=args.start or "upright", state=state,
                               phi_d0=args.phi_d, n_steps=args.steps, out=args.out,
                               lanes=args.lanes, chunk_per_device=args.chunk,
                               save_every=args.save_every,
                               progress=not args.no_progress and not args.json,
                               opts=opts, schedule=schedule, terrain=args.terrain)
    except ValueError as e:
        raise CLIError(str(e)) from None
    sf = ds.steps_to_fall.values
    info = {"out": args.out, "cells": int(sf.size),
            "survivors": int((sf >= args.steps).sum()), "stats": st.as_dict()}
    if "schedule_cells_outside" in ds.attrs:
        info["cells_outside_schedule"] = int(ds.attrs["schedule_cells_outside"])
    if args.json:
        print(dumps(info))
    else:
        d = info["stats"]
        print(f"wrote {args.out}: {info['cells']} cells, {info['survivors']} survive "
              f"{args.steps} steps; jit {d['jit_s']:.1f} s, run {d['run_s']:.1f} s, "
              f"{d['us_per_lane_hop']:.0f} us per lane-hop, lane efficiency "
              f"{d['lane_efficiency']:.2f}, {d['devices']} device(s)"
              + (f", {d['cells_resumed']} cells resumed" if d["cells_resumed"] else "")
              + _programs_text(d))
    return 0


def _check_same_sweep(out, axes, p, s, t, args, state, opts, schedule=None):
    """An existing `out` must be a finished sweep of the same configuration (then it is
    recomputed and rewritten) unless --force."""
    from .sweep import make_spec, open_sweep

    spec = make_spec(axes, p, s, t, start=args.start or "upright", state=state,
                     n_steps=args.steps, opts=opts, phi_d0=args.phi_d, schedule=schedule,
                     terrain=args.terrain)
    try:
        old = open_sweep(out).attrs.get("config")
    except ValueError:
        old = None
    if old != json.dumps(spec.config(), sort_keys=True):
        raise CLIError(f"--out {out} exists and is not this sweep's result (another "
                       f"grid, parameters or options, or not a sweep file); choose "
                       f"another --out or give --force to overwrite it")


def cmd_plot_sweep(args):
    from .sweep import open_sweep
    from .sweep_plot import plot_sweeps

    check_out(args.out, exts="image")
    try:
        datasets = [open_sweep(f) for f in args.file]
        isel = {}
        for item in args.isel:
            name, i = item.split("=", 1)
            isel[name.strip()] = int(i)
        fig = plot_sweeps(datasets, isel)
    except ValueError as e:
        raise CLIError(str(e)) from None
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}")
    return 0


def cmd_plot_atlas(args):
    from .atlas import open_atlas
    from .atlas_plot import plot_atlas, plot_gains

    check_out(args.out, exts="image")
    try:
        ds = open_atlas(args.file)
    except ValueError as e:
        raise CLIError(str(e)) from None
    fig = plot_gains(ds) if args.what == "gains" else plot_atlas(ds)
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}")
    return 0


def _z0(args):
    try:
        return np.asarray(json.loads(args.z0), dtype=float)
    except (json.JSONDecodeError, TypeError, ValueError):
        raise CLIError(f"--z0 must be a JSON list of numbers, got {args.z0!r}") from None


def cmd_fixed_point(args):
    from .cycles import find_limit_cycle
    from .return_maps import SECTIONS

    p, s, t = _model(args)
    kw = {}
    if args.z0 is not None:
        kw["z0"] = _z0(args)
    elif args.start is not None or args.state is not None:
        x0, _ = _state(args, p, s)
        kw.update(x0=x0, phi_d0=args.phi_d, warmup_steps=args.warmup)
    else:
        if args.starts < 1:
            raise CLIError(f"--starts must be >= 1, got {args.starts}")
        kw.update(n_starts=args.starts, seed=args.seed)
    try:
        cyc = find_limit_cycle(p, s, t, section=args.section, **kw)
    except ValueError as e:
        raise CLIError(str(e)) from None
    where = f"at xd_c_des={float(s.xd_c_des):g}, l0_des={float(s.l0_des):g}"
    if cyc.result.label != "converged":
        if cyc.result.label == "no_cycle_found":
            why = (f"no limit cycle found {where} from {args.starts} multi-start "
                   f"guesses (seed {args.seed})")
            common = cyc.most_common_failure
            if common is not None:
                label, count = common
                why += (f": most starts ended with {label} ({count} of {args.starts}; "
                        + ", ".join(f"{k} {v}" for k, v in sorted(cyc.failures.items()))
                        + ")")
            why += "; try more --starts, another --seed, or a guess (--z0, --start)"
        else:
            why = (f"Newton from the given start did not find a limit cycle {where} "
                   f"({cyc.result.label}, residual {cyc.residual:.2e} after "
                   f"{cyc.iterations} steps)")
        if args.json:
            out = cyc.as_json()
            out.update(message=why, z=None, multipliers=None, jacobian=None,
                       spectral_radius=None, stable=False)
            print(dumps(out))
        else:
            print(f"ultmodel fixed-point: {why}", file=sys.stderr)
        return EXIT_NO_RESULT
    out = cyc.as_json()
    if args.json:
        print(dumps(out))
    else:
        names = SECTIONS[args.section]
        print(f"{args.section} fixed point ({out['result']}, residual "
              f"{out['residual']:.2e}, {out['iterations']} Newton steps, period "
              f"{out['period']:.4f} s):")
        for n, v in zip(names, out["z"], strict=True):
            print(f"  {n:10s} {v:+.6f}")
        print("multipliers |lambda|: " + ", ".join(f"{abs(complex(*m)):.4f}"
                                              for m in out["multipliers"]))
        print(f"spectral radius {out['spectral_radius']:.4f}: "
              f"{'stable' if out['stable'] else 'not stable'} "
              f"({out['structural_zeros']} multipliers structurally zero)")
        if cyc.posture is not None:
            print("trunk inclination over the period: " + _posture_text(cyc.posture))
    return 0


def _posture_text(p) -> str:
    d = p.degrees()
    return (f"mean {d['mean_theta']:+.2f} deg, range {d['min_theta']:+.2f} .. "
            f"{d['max_theta']:+.2f} deg (positive: forward lean)")


def _cli_names(msg: str) -> str:
    """A pipeline's message in the command line's words (its option names)."""
    for lib, cli in (("screen_candidates must", "--screen-candidates must"),
                     ("screen must", "--screen must"), ("without z0", "without --z0"),
                     ("give z0", "give --z0"), ("or run no screen", "or give --screen 0"),
                     ("or no screen", "or --screen 0"),
                     ("the tuned gains name", "--gains names")):
        msg = msg.replace(lib, cli)
    return msg


def _objective(args):
    """The tuning objective of `--objective`, `--posture`, `--posture-range`: a band
    given turns the posture term on (weight 1 unless `--objective` weighs it)."""
    import dataclasses

    from .posture import PostureBand
    from .tuning import Objective

    ob = Objective.parse(args.objective, perturbation=args.perturbation,
                         step_height=args.step_height, rough_sigma=args.rough_sigma,
                         rough_length=args.rough_length, rough_target=args.rough_target)
    if args.posture is None and args.posture_range is None:
        return ob
    try:
        band = PostureBand.parse(args.posture, args.posture_range)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return dataclasses.replace(ob, posture=ob.posture or 1.0, posture_band=band)


def cmd_uneven(args):
    from . import uneven
    from .cycles import find_limit_cycle

    if args.preset is not None and args.z0 is None:
        from .presets import get

        try:
            pr = get(args.preset)
        except ValueError as e:
            raise CLIError(f"--preset: {e}") from None
        # the preset's cycle, at its certified set-point unless one is given
        args.xd_des = pr.setpoint[0] if args.xd_des is None else args.xd_des
        args.l0_des = pr.setpoint[1] if args.l0_des is None else args.l0_des
    p, s, t = _model(args)
    if args.z0 is not None:
        z0 = _z0(args)
    elif args.preset is not None:
        z0 = np.asarray(pr.z, float)
    else:
        raise CLIError("uneven: give the gait: --preset NAME (its cycle) or --z0 "
                       "(an apex point near a cycle)")
    if not (args.step_down or args.step_up or args.rough is not None):
        raise CLIError("uneven: ask for at least one of --step-down, --step-up, "
                       "--rough SIGMA")
    if args.steps < 1:
        raise CLIError(f"--steps must be >= 1, got {args.steps}")
    if args.seeds < 1:
        raise CLIError(f"--seeds must be >= 1, got {args.seeds}")
    try:
        cyc = find_limit_cycle(p, s, t, z0=z0, posture=False)
    except ValueError as e:
        raise CLIError(str(e)) from None
    where = f"at xd_c_des={float(s.xd_c_des):g}, l0_des={float(s.l0_des):g}"
    if cyc.result.label != "converged":
        print(f"ultmodel uneven: no cycle {where} from that start "
              f"({cyc.result.label}); nothing to test", file=sys.stderr)
        return EXIT_NO_RESULT
    out = {"z": [float(v) for v in cyc.z],
           "max_abs_multiplier": float(np.max(np.abs(cyc.multipliers))),
           "n_steps": args.steps, "parameters": as_dict(p, s, t)}
    try:
        if args.step_down:
            out["step_down"] = uneven.max_step(cyc.z, p, s, t, up=False,
                                               n_steps=args.steps,
                                               max_height=args.max_height,
                                               lanes=args.lanes)
        if args.step_up:
            out["step_up"] = uneven.max_step(cyc.z, p, s, t, up=True, n_steps=args.steps,
                                             max_height=args.max_height,
                                             lanes=args.lanes)
        if args.rough is not None:
            out["rough"] = uneven.rough_survival(cyc.z, p, s, args.rough,
                                                 length=args.length, seeds=args.seeds,
                                                 n_steps=args.steps, thresholds=t,
                                                 lanes=args.lanes)
            out["rough"]["prediction"] = uneven.rough_hits(
                cyc.z, p, s, args.rough, length=args.length, n_steps=args.steps,
                thresholds=t)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if args.json:
        print(dumps(out))
        return 0
    print(f"cycle {where}: max |lambda| = {out['max_abs_multiplier']:.4f}")
    for key, word in (("step_down", "step down"), ("step_up", "step up")):
        if key in out:
            r = out[key]
            lim = " (every height tried survived)" if r["at_limit"] else (
                f"; {r['bracket'][1] * 100:.1f} cm falls ({r['first_fall']})")
            print(f"largest {word} survived for {args.steps} steps: "
                  f"{r['height'] * 100:.1f} cm{lim}; edge at x = {r['edge_x']:.3f} m")
    if "rough" in out:
        r = out["rough"]
        lo, hi = r["interval"]
        print(f"rough ground sigma = {r['sigma'] * 100:g} cm, pieces {r['length']:g} m: "
              f"{r['survived']} of {r['seeds']} grounds survived {args.steps} steps "
              f"(p = {r['probability']:.3f}, {r['confidence']:.0%} interval "
              f"{lo:.3f} to {hi:.3f}); falls: {r['falls'] or 'none'}")
        pr = r["prediction"]
        print(f"  predicted from the cycle's foot path: {pr['hits_per_step']:.4g} edges "
              f"hit per step, survival exp(-{args.steps} x that) = "
              f"{pr['predicted_survival']:.3g}")
    return 0


def _atlas_workers(n):
    """`--workers`: as given (an int >= 1), or by default one per CPU core this process
    may use, at most 8, on a CPU backend (1 on an accelerator, whose memory one process
    holds)."""
    if n is not None:
        if n < 1:
            raise CLIError(f"--workers must be >= 1, got {n}")
        return n
    import jax

    if jax.default_backend() != "cpu":
        return 1
    from .runner import cpu_cores

    return max(1, min(8, cpu_cores()))


def cmd_atlas(args):
    from .atlas import STATUS, AtlasSpec, atlas
    from .posture import PostureBand
    from .sweep import parse_axis

    check_out(args.out)
    if os.path.exists(args.out) and not args.force:
        raise CLIError(f"--out {args.out} exists; pass --force to overwrite it")
    p, _, t = _model(argparse.Namespace(set=args.set, xd_des=None, l0_des=None,
                                        preset=args.preset))
    try:
        xd = parse_axis("xd_c_des", args.xd_des)
        l0 = parse_axis("l0_des", args.l0_des)
        band = None
        if args.posture is not None or args.posture_range is not None:
            band = PostureBand.parse(args.posture, args.posture_range)
        spec = AtlasSpec(xd_c_des=xd, l0_des=l0, params=p, thresholds=t,
                         gains=tuple(g.strip() for g in args.gains.split(",")
                                     if g.strip()),
                         seeds=tuple(args.seed), posture=band, max_tune=args.max_tune,
                         max_starts=args.max_starts, basin_points=args.basin_points,
                         basin_lanes=args.basin_lanes, uneven=args.uneven,
                         rough_sigma=args.rough_sigma, rough_seeds=args.rough_seeds,
                         screen=args.screen)
        t0 = time.perf_counter()
        log = None if args.json else (lambda m: print(m, file=sys.stderr, flush=True))
        ds = atlas(spec, args.out, progress=not (args.no_progress or args.json), log=log,
                   force=args.force, workers=_atlas_workers(args.workers))
    except ValueError as e:
        raise CLIError(str(e)) from None
    seconds = time.perf_counter() - t0
    status = ds["status"].values
    counts = {STATUS[c]: int((status == c).sum()) for c in sorted(STATUS)}
    cert = int(ds["certified"].values.sum())
    n = status.size
    pos = int((ds["l0_des"].values > 0).sum()) * ds.sizes["xd_c_des"]
    cert_pos = int(ds["certified"].values[:, ds["l0_des"].values > 0].sum())
    summary = {"out": args.out, "cells": n, "certified": cert,
               "certified_l0_des_positive": cert_pos, "cells_l0_des_positive": pos,
               "status": counts, "seconds": round(seconds, 1)}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {args.out}: {cert} of {n} cells certified ("
              + ", ".join(f"{k} {v}" for k, v in counts.items() if v) + f"); "
              f"{seconds:.0f} s")
    return 0


def cmd_tune(args):
    from .pipelines import NoCycleError, tune_gait

    p, s, t = _model(args)
    gains = tuple(g.strip() for g in args.gains.split(",") if g.strip())

    def progress(st):
        if not args.json:
            print(f"  {st.iteration:4d} {st.reason:40.40s} objective "
                  f"{st.objective:9.4f}  max|lambda| {st.spectral_radius:7.4f}  "
                  f"speed {st.speed:6.3f}", flush=True)

    try:
        objective = _objective(args)
        z0 = _z0(args) if args.z0 is not None else None
        if args.screen > 0 and not args.json:
            print(f"screening {args.screen} gain sets (4 upright starts each, 100 "
                  f"steps), then tuning from the best cycles ...", flush=True)
        job = tune_gait(p, s, t, gains=gains, objective=objective, section=args.section,
                        z0=z0, n_starts=args.starts, seed=args.seed, screen=args.screen,
                        screen_candidates=args.screen_candidates,
                        check_steps=args.check_steps, perturbation=args.perturbation,
                        iterations=args.iterations, max_iterations=args.max_iterations,
                        learning_rate=args.learning_rate,
                        keep_certified=args.keep_certified,
                        target_radius=args.target_radius, progress=progress,
                        screen_progress=not args.json,
                        log=None if args.json else (lambda m: print(m, flush=True)))
    except NoCycleError as e:  # no result (exit 3), said plainly
        msg = _cli_names(str(e))
        if args.json:
            print(dumps({"result": "no_cycle_found", "message": msg}))
        else:
            print(f"ultmodel tune: {msg}", file=sys.stderr)
        return EXIT_NO_RESULT
    except ValueError as e:
        raise CLIError(_cli_names(str(e))) from None
    res, screen, out = job.result, job.screen, job.as_json()
    if args.json:
        print(dumps(out))
    else:
        if screen is not None:
            st = screen["start"]
            print(f"screen: {screen['survivors']} of {screen['n_samples']} gain sets "
                  f"survived, {screen['cycles']} cycles; tuned from set {st['index']} "
                  f"(max|lambda| {st['spectral_radius']:.4f}, speed {st['speed']:.3f})")
        print(f"tuned {', '.join(res.names)} on the {args.section} section: "
              f"{out['stop_reason']} after {out['iterations']} steps "
              f"({out['rejected_steps']} rejected), {out['seconds']:.0f} s")
        for n in res.names:
            print(f"  {n:8s} {out['gains_before'][n]:12.5g} -> "
                  f"{out['gains_after'][n]:12.5g}")
        print(f"max |lambda| {out['spectral_radius_before']:.4f} -> "
              f"{out['spectral_radius_after']:.4f}; mean speed "
              f"{out['speed_before']:.3f} -> {out['speed_after']:.3f} m/s "
              f"(desired {float(s.xd_c_des):.3f})")
        if res.posture_before is not None and res.posture_after is not None:
            print(f"trunk inclination before: {_posture_text(res.posture_before)}")
            print(f"trunk inclination after:  {_posture_text(res.posture_after)}")
        g0, g1 = out.get("ground_before"), out.get("ground_after")
        if g0 is not None and g1 is not None:
            if "step_contraction" in g0:
                print(f"step down {100 * g0['step_height']:g} cm (raised apex), mean "
                      f"log-contraction per hop: {g0['step_contraction']:.4f} -> "
                      f"{g1['step_contraction']:.4f}")
            if "rough_hits_per_step" in g0:
                print(f"rough ground {100 * g0['rough_sigma']:g} cm: predicted edges hit "
                      f"per step {g0['rough_hits_per_step']:.4g} -> "
                      f"{g1['rough_hits_per_step']:.4g} (predicted survival over "
                      f"{g0['rough_steps']} steps {g0['rough_predicted_survival']:.3g} -> "
                      f"{g1['rough_predicted_survival']:.3g}; measure it with ultmodel "
                      f"uneven --rough)")
        if "check" in out:
            c = out["check"]
            print(f"{c['n_steps']}-step simulation from the apex lowered by "
                  f"{100 * c['perturbation']:.1f} %: before {c['before']['steps']} "
                  f"steps ({c['before']['result']}), after {c['after']['steps']} steps "
                  f"({c['after']['result']})")
    return 0


def cmd_figures(args):
    from .figures import Settings, make_figures

    check_out(args.out, directory=True)
    settings = Settings.quick() if args.quick else Settings()
    if args.starts is not None:
        settings.n_starts = args.starts
    tuned = None
    if args.tuned is not None:
        try:
            with open(args.tuned) as f:
                d = json.load(f)
            p, s, _ = _model(argparse.Namespace(
                set=[f"{k}={v}" for k, v in d["values_after"].items()], xd_des=None,
                l0_des=None))
            tuned = {"params": p, "setpoints": s, "z": np.asarray(d["z_after"]),
                     "label": f"tuned gains at ({float(s.xd_c_des):g}, "
                              f"{float(s.l0_des):g})"}
        except (OSError, KeyError, json.JSONDecodeError) as e:
            raise CLIError(f"--tuned {args.tuned}: not a `ultmodel tune --json` output "
                           f"({e})") from None
    if args.preset is not None:
        if tuned is not None:
            raise CLIError("give --tuned or --preset, not both")
        from .presets import get

        try:
            pr = get(args.preset)
        except ValueError as e:
            raise CLIError(f"--preset: {e}") from None
        if pr.setpoint is None:
            raise CLIError(f"--preset {args.preset} has no certified cycle to add")
        tuned = {"params": pr.params(), "setpoints": Setpoints(*pr.setpoint),
                 "z": np.asarray(pr.z), "label": f"preset {pr.name}"}
    ds = None
    if args.atlas is not None:
        from .atlas import open_atlas

        try:
            ds = open_atlas(args.atlas)
        except ValueError as e:
            raise CLIError(f"--atlas: {e}") from None
    only = None if args.only is None else [n.strip() for n in args.only.split(",")
                                           if n.strip()]
    try:
        rep = make_figures(args.out, settings, tuned=tuned, only=only,
                           log=(lambda m: None) if args.json else print)
    except ValueError as e:
        raise CLIError(str(e)) from None
    if ds is not None:
        from .atlas_plot import plot_atlas, plot_gains

        for name, fig in (("atlas.png", plot_atlas(ds)), ("atlas_gains.png",
                                                          plot_gains(ds))):
            fig.savefig(os.path.join(args.out, name), dpi=120)
        rep["atlas"] = {"file": args.atlas, "figures": ["atlas.png", "atlas_gains.png"],
                        "certified": int(ds["certified"].values.sum()),
                        "cells": int(ds["certified"].size)}
    if args.json:
        print(dumps(rep))
    else:
        with open(os.path.join(args.out, "report.txt")) as f:
            print(f.read())
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="ultmodel",
        description="ULT-model hopper simulator (JAX). Angles in radians, SI units.")
    ap.add_argument("--version", action="version", version=__version__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    cache = argparse.ArgumentParser(add_help=False)
    g = cache.add_argument_group("compilation cache")
    g.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="where compiled programs are kept between runs (default "
                        "$ULTMODEL_CACHE_DIR, else $XDG_CACHE_HOME/ultmodel_jax or "
                        "~/.cache/ultmodel_jax)")
    g.add_argument("--no-cache", action="store_true",
                   help="compile everything anew and keep nothing (also "
                        "ULTMODEL_NO_CACHE=1)")
    _add = sub.add_parser
    sub.add_parser = lambda *a, **k: _add(*a, parents=[cache], **k)

    sp = sub.add_parser("simulate", help="simulate N steps from a flight state")
    _common(sp)
    _terrain_opt(sp)
    _start_opts(sp, 5)
    sp.add_argument("--dense-dt", type=float, default=None,
                    help="also return a dense trajectory sampled every DT seconds")
    _schedule_opts(sp)
    sp.set_defaults(func=cmd_simulate)

    gp = sub.add_parser("gait", help="the paper's gait-cycle figure for this model")
    _common(gp)
    _terrain_opt(gp)
    _start_opts(gp, 3)
    gp.add_argument("--out", required=True, help="output image (.png, .pdf, .svg)")
    gp.add_argument("--cycle", type=int, default=0,
                    help="which step to draw (touchdown CYCLE to CYCLE+1), default 0")
    gp.add_argument("--dt", type=float, default=1e-3, help="sampling step (s)")
    gp.add_argument("--dpi", type=int, default=120)
    gp.set_defaults(func=cmd_gait)

    an = sub.add_parser("animate", help="animate the hopper over a few steps")
    _common(an)
    _terrain_opt(an)
    _start_opts(an, 3)
    an.add_argument("--out", required=True, help="output .gif (or .mp4 with ffmpeg)")
    an.add_argument("--fps", type=int, default=25)
    an.add_argument("--speed", type=float, default=0.25, help="playback speed factor")
    _schedule_opts(an)
    an.set_defaults(func=cmd_animate)

    sw = sub.add_parser("sweep", help="steps-to-fall map over a grid (main job)")
    sw.add_argument("--xd-des", default="2:7:26",
                    help="xd_c_des axis START:STOP:NUM or v1,v2,... (m/s), default 2:7:26")
    sw.add_argument("--l0-des", default="0:0.2:21",
                    help="l0_des axis (m), default 0:0.2:21")
    sw.add_argument("--axis", action="append", default=[], metavar="NAME=SPEC",
                    help="another axis (repeatable): any parameter, set-point, "
                         "threshold, a start offset d_<state> (e.g. d_y_c), phi_d0, or "
                         "a terrain axis step_x, step_dh (with --terrain step:...), "
                         "rough_sigma, rough_seed (with --terrain rough:...)")
    _preset_opt(sw)
    _terrain_opt(sw)
    sw.add_argument("--schedule", default=None, metavar="ATLAS.nc",
                    help="each cell runs on the gains an atlas gives at its set-point "
                         "(bilinear on certified cells); cells outside its certified "
                         "region are not run")
    sw.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="fixed parameter values (repeatable)")
    _start_opts(sw, 100)
    sw.add_argument("--out", default="sweep.nc",
                    help="output netCDF file (default sweep.nc); progress is kept in "
                         "OUT.parts until it is complete, and the same command resumes")
    sw.add_argument("--force", action="store_true",
                    help="overwrite --out when it holds another sweep's result")
    sw.add_argument("--lanes", type=int, default=256,
                    help="lanes per device (default 256, runner.DEFAULT_LANES)")
    sw.add_argument("--chunk", type=int, default=None,
                    help="save progress every CHUNK finished cells per device (default: "
                         "every 2 %% of the grid), and at least every --save-every s")
    sw.add_argument("--save-every", type=float, default=10.0,
                    help="save progress at least every this many seconds (default 10)")
    sw.add_argument("--solver", choices=SWEEP_SOLVERS, default="Dopri8",
                    help="diffrax solver of the sweep engine, default Dopri8 (about 2x "
                         "faster than Tsit5 at rtol 1e-9, and as accurate; "
                         "docs/solvers.md)")
    sw.add_argument("--rtol", type=float, default=1e-9,
                    help="relative tolerance, default 1e-9 (the paper's)")
    sw.add_argument("--atol", type=float, default=1e-10,
                    help="absolute tolerance, default 1e-10 (the paper's)")
    sw.add_argument("--no-progress", action="store_true")
    sw.add_argument("--json", action="store_true", help="print a JSON summary")
    sw.add_argument("--coordinator", default=None,
                    help="host:port of process 0, for a multi-process sweep")
    sw.add_argument("--num-processes", type=int, default=None)
    sw.add_argument("--process-id", type=int, default=None)
    sw.set_defaults(func=cmd_sweep)

    at = sub.add_parser("atlas", help="a certified stable gait, with its gains, for every "
                                      "set-point of a grid (continuation from presets)")
    at.add_argument("--xd-des", default="2:7:26",
                    help="xd_c_des axis START:STOP:NUM or v1,v2,... (m/s), default 2:7:26")
    at.add_argument("--l0-des", default="0:0.2:21", help="l0_des axis (m), default "
                                                         "0:0.2:21")
    at.add_argument("--gains", default="c,b,K,phi0,d_vpp,delta,b_leg",
                    help="controller gains to tune (default all seven)")
    _preset_opt(at)
    at.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="body parameters or fall thresholds (repeatable); gains not "
                         "tuned keep the start's values")
    at.add_argument("--seed", action="append", default=[], metavar="PRESET",
                    help="start from this preset's certified gait (repeatable; default: "
                         "every preset certified inside the grid)")
    at.add_argument("--posture", default=None, metavar="MIN:MAX",
                    help="also certify the mean trunk inclination in [MIN, MAX] rad "
                         "(and tune for it); default: posture reported, not required")
    at.add_argument("--posture-range", default=None, metavar="MIN:MAX",
                    help="with --posture: the inclination over the whole cycle (rad, "
                         "default -0.1745:0.5236)")
    at.add_argument("--max-tune", type=int, default=60,
                    help="gradient steps per tuning run (default 60)")
    at.add_argument("--max-starts", type=int, default=2,
                    help="certified neighbours tried per cell (default 2)")
    at.add_argument("--basin-points", type=int, default=5,
                    help="values per axis of the basin box (default 5: 125 starts per "
                         "certified cell; docs/atlas.md)")
    at.add_argument("--uneven", action="store_true",
                    help="also measure, for every certified cell, the largest step down "
                         "and up survived and the survival on rough ground "
                         "(docs/uneven.md; off by default)")
    at.add_argument("--rough-sigma", type=float, default=0.001,
                    help="with --uneven: the rough ground's roughness (m, default "
                         "0.001; at 0.02 every gait measured so far falls)")
    at.add_argument("--rough-seeds", type=int, default=50,
                    help="with --uneven: rough grounds per cell (default 50)")
    at.add_argument("--screen", type=int, default=0, metavar="N",
                    help="where continuation fails, screen N gain sets globally (the "
                         "screen of `tune`, 12000 there) and tune from the best; then "
                         "continue from what it certifies (default 0: off)")
    at.add_argument("--basin-lanes", type=int, default=256,
                    help="sweep-engine lanes per device for the basin run (default 256, "
                         "the sweep's; results do not depend on it)")
    at.add_argument("--workers", type=int, default=None, metavar="N",
                    help="worker processes that solve a wave's cells at once (default: "
                         "one per CPU core, at most 8; 1 on a GPU); the file does not "
                         "depend on it")
    at.add_argument("--out", default="atlas.nc",
                    help="output netCDF (default atlas.nc); progress in OUT.parts, the "
                         "same command resumes")
    at.add_argument("--force", action="store_true",
                    help="overwrite --out, or restart over another atlas's OUT.parts")
    at.add_argument("--no-progress", action="store_true")
    at.add_argument("--json", action="store_true", help="print a JSON summary")
    at.set_defaults(func=cmd_atlas)

    un = sub.add_parser("uneven", help="robustness of a gait on uneven ground: largest "
                                       "step down/up survived, rough-ground survival")
    _common(un)
    un.add_argument("--z0", default=None,
                    help="apex point near the cycle (JSON list of 9); default with "
                         "--preset: the preset's cycle")
    un.add_argument("--step-down", action="store_true",
                    help="the largest step down survived (batched bisection)")
    un.add_argument("--step-up", action="store_true",
                    help="the largest step up survived")
    un.add_argument("--max-height", type=float, default=0.3,
                    help="largest step height tried (m), default 0.3")
    un.add_argument("--rough", type=float, default=None, metavar="SIGMA",
                    help="survival probability on rough ground of roughness SIGMA (m)")
    un.add_argument("--length", type=float, default=0.3,
                    help="rough ground's piece length (m), default 0.3")
    un.add_argument("--seeds", type=int, default=200,
                    help="rough grounds tried (default 200)")
    un.add_argument("--steps", type=int, default=100,
                    help="steps to survive (default 100)")
    un.add_argument("--lanes", type=int, default=64,
                    help="sweep-engine lanes per device (default 64; results do not "
                         "depend on it)")
    un.set_defaults(func=cmd_uneven)

    fp = sub.add_parser("fixed-point", help="a limit cycle by Newton with the exact "
                                            "Jacobian, its multipliers and stability")
    _common(fp)
    fp.add_argument("--section", choices=("apex", "touchdown", "liftoff"),
                    default="apex")
    fp.add_argument("--z0", default=None,
                    help="initial guess in section coordinates (JSON list)")
    g = fp.add_mutually_exclusive_group()
    g.add_argument("--start", choices=START_NAMES, default=None,
                   help="warm up from a named start instead of a guess")
    g.add_argument("--state", default=None, help="warm up from a 10-vector state")
    fp.add_argument("--phi-d", type=float, default=None)
    fp.add_argument("--warmup", type=int, default=2, help="warm-up steps before Newton")
    fp.add_argument("--starts", type=int, default=64,
                    help="multi-start guesses when no guess or start is given (default "
                         "64)")
    fp.add_argument("--seed", type=int, default=0)
    fp.set_defaults(func=cmd_fixed_point)

    tp = sub.add_parser("tune", help="tune controller gains by gradient through the "
                                     "limit cycle (optax, IFT)")
    _common(tp)
    tp.add_argument("--section", choices=("apex", "touchdown", "liftoff"),
                    default="apex")
    tp.add_argument("--gains", default="c,b,K,phi0,d_vpp,delta,b_leg",
                    help="comma-separated names to tune (gains c,b,K,phi0,d_vpp,delta,"
                         "b_leg and set-points xd_c_des,l0_des), default "
                         "c,b,K,phi0,d_vpp,delta,b_leg")
    tp.add_argument("--screen", type=int, default=12000,
                    help="first screen this many gain sets of the default box "
                         "(ultmodel_jax.screen.DEFAULT_BOX) on the sweep engine and tune "
                         "from the best cycles the survivors have (0: tune from the "
                         "given gains' cycle only); default 12000")
    tp.add_argument("--screen-candidates", type=int, default=5,
                    help="tune from at most this many screened cycles, best first, "
                         "until one converges and survives the check (default 5)")
    tp.add_argument("--objective", default="stability,speed=10,margin=0.1",
                    help="weighted terms stability, speed, robustness, margin, fold, "
                         "posture, step_down, rough, e.g. 'stability,speed=10' (default "
                         "stability,speed=10,margin=0.1)")
    tp.add_argument("--keep-certified", action="store_true",
                    help="reject every step whose cycle leaves max|lambda| <= "
                         "--target-radius, the speed within 2 %% (and the posture band "
                         "when given); the start (--screen 0) must meet them")
    tp.add_argument("--step-height", type=float, default=0.10,
                    help="the step_down term's step (m, default 0.10)")
    tp.add_argument("--rough-sigma", type=float, default=0.02,
                    help="the rough term's roughness (m, default 0.02)")
    tp.add_argument("--rough-length", type=float, default=0.3,
                    help="the rough term's piece length (m, default 0.3)")
    tp.add_argument("--rough-target", type=float, default=0.9,
                    help="with the rough term, tuning stops once the predicted survival "
                         "over 100 steps reaches this (default 0.9)")
    tp.add_argument("--posture", default=None, metavar="MIN:MAX",
                    help="keep the cycle's time-weighted mean trunk inclination in "
                         "[MIN, MAX] rad (positive: forward lean); turns the posture "
                         "term on (weight 1 unless --objective gives posture=W); "
                         "default: off; the band alone defaults to 0:0.2618 (0 to 15 "
                         "deg)")
    tp.add_argument("--posture-range", default=None, metavar="MIN:MAX",
                    help="with the posture term: keep the inclination over the whole "
                         "cycle in [MIN, MAX] rad (default -0.1745:0.5236, -10 to 30 "
                         "deg)")
    tp.add_argument("--iterations", type=int, default=None,
                    help="optimiser steps; default: until max|lambda| <= "
                         "--target-radius (and the speed within 2 %% when tracked)")
    tp.add_argument("--max-iterations", type=int, default=300)
    tp.add_argument("--learning-rate", type=float, default=0.05,
                    help="Adam step size in the log/logit variables (relative change)")
    tp.add_argument("--target-radius", type=float, default=0.9)
    tp.add_argument("--perturbation", type=float, default=0.075,
                    help="apex height lowering of the robustness term and the check")
    tp.add_argument("--check-steps", type=int, default=100,
                    help="simulate this many steps from the perturbed apex before and "
                         "after (0: skip)")
    tp.add_argument("--z0", default=None, help="cycle guess (JSON list); default: "
                                               "multi-start search")
    tp.add_argument("--starts", type=int, default=64,
                    help="multi-start Newton guesses when no --z0 is given")
    tp.add_argument("--seed", type=int, default=0)
    tp.set_defaults(func=cmd_tune)

    fg = sub.add_parser("figures", help="regenerate the paper's figures for this model, "
                                        "with a paper-vs-model report")
    fg.add_argument("--out", required=True, help="output directory")
    fg.add_argument("--quick", action="store_true",
                    help="small grids and few steps (a smoke test, not the figures)")
    fg.add_argument("--starts", type=int, default=None,
                    help="multi-start Newton guesses per paper set-point (default 64)")
    fg.add_argument("--only", default=None,
                    help="comma-separated subset of fixed_points, gait, sweep, "
                         "sweep_stable, perturbation, poincare (default: all)")
    fg.add_argument("--tuned", default=None,
                    help="a `ultmodel tune --json` output to add as a tuned cycle")
    fg.add_argument("--preset", default=None, metavar="NAME",
                    help="add a gain preset's certified cycle as the tuned one (e.g. "
                         "upright_5.0_0.087)")
    fg.add_argument("--atlas", default=None, metavar="ATLAS.nc",
                    help="also draw an atlas (atlas.png, atlas_gains.png)")
    fg.add_argument("--json", action="store_true", help="print the report as JSON")
    fg.set_defaults(func=cmd_figures)

    ps = sub.add_parser("plot-sweep", help="the paper's Fig. 'sweep' from a sweep file "
                                           "(several files: side by side)")
    ps.add_argument("file", nargs="+", help="sweep file(s) (netCDF); several are drawn "
                                            "side by side, each titled with its gains")
    ps.add_argument("--out", required=True)
    ps.add_argument("--isel", action="append", default=[], metavar="AXIS=INDEX",
                    help="index of an extra axis to show (default 0)")
    ps.add_argument("--dpi", type=int, default=120)
    ps.set_defaults(func=cmd_plot_sweep)

    pa = sub.add_parser("plot-atlas", help="figure of an atlas file (certified region, "
                                           "robustness, cost, posture; or the gains)")
    pa.add_argument("file", help="an atlas file written by `ultmodel atlas`")
    pa.add_argument("--out", required=True, help="output image (.png, .pdf, .svg)")
    pa.add_argument("--what", choices=("atlas", "gains"), default="atlas",
                    help="atlas: max|lambda|, largest drop, cost of transport, mean "
                         "inclination; gains: the certified gains (default atlas)")
    pa.add_argument("--dpi", type=int, default=120)
    pa.set_defaults(func=cmd_plot_atlas)
    return ap


#: options whose value is a range MIN:MAX that may start with a minus sign
_RANGE_OPTIONS = ("--posture", "--posture-range")


def _join_ranges(argv: list) -> list:
    """`--posture-range -0.3:0.5` as `--posture-range=-0.3:0.5`: argparse reads a value
    that starts with `-` (and is not a plain negative number) as an option."""
    import re

    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if (a in _RANGE_OPTIONS and i + 1 < len(argv)
                and re.fullmatch(r"-[0-9.eE+-]*:[-0-9.eE+]*", argv[i + 1])):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(_join_ranges(list(sys.argv[1:] if argv is None else argv)))
    if args.cmd == "sweep":
        use_all_cpu_cores()
    if args.cmd in ("gait", "animate", "plot-sweep", "plot-atlas", "figures"):
        import matplotlib

        matplotlib.use("Agg")  # files only; the library leaves the backend to the user
    try:
        from . import compile_cache

        try:
            # the sweep compiles the engine fresh (compile_cache.compile_program)
            compile_cache.configure(None if args.no_cache else (args.cache_dir or True),
                                    xla=args.cmd != "sweep")
        except ValueError as e:
            raise CLIError(str(e)) from None
        return args.func(args)
    except CLIError as e:
        print(f"ultmodel {args.cmd}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as e:
        _interrupted(args, e, sys.argv[1:] if argv is None else argv)


def _interrupted(args, e, argv):
    """Ctrl-C: say what was kept and how to go on, and exit 130 at once (threads that
    are still compiling cannot be stopped, so the process does not wait for them)."""
    import shlex

    from .atlas import AtlasInterrupted
    from .sweep import SweepInterrupted

    msg = f"ultmodel {args.cmd}: interrupted"
    if isinstance(e, (SweepInterrupted, AtlasInterrupted)) and e.parts:
        cmd = " ".join(shlex.quote(a) for a in ["ultmodel", *argv])
        msg += (f"; {e.saved} of {e.total} cells are saved in {e.parts}. The same "
                f"command resumes:\n  {cmd}")
    elif isinstance(e, SweepInterrupted):
        msg += "; nothing was saved (no --out)"
    print(msg, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(EXIT_INTERRUPTED)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

