"""Benchmark of the steps-to-fall sweep engine, with the SciPy reference model measured
in the same run.

Workload: a basin map of start offsets (initial height d_y_c x forward speed d_xd_c)
around a stable limit cycle of the apex map with a stiffer swing and a lower VPP
(c = 3800 Nm/rad, d_VPP = 0.1 m; body and other gains Table I) at (xd_c_des, l0_des) =
(2.5, 0.05): a slow gait (about 1.02 m/s; largest |multiplier| about 0.77). It was
found by a multi-start Newton search and is refined here by Newton from a 4-digit
guess. Cells near it hop all N steps, the others fall at varied steps: long-lived
lanes, a mixed grid.

    python sweeps/benchmark.py --preset full --json

prints `us_per_lane_hop` (run time / simulated hops, a hop = one step completed or the
step a fall ended in), `jit_s`, `run_s`, `lane_efficiency`, `survivor_fraction`,
`vector_field_us_per_lane_hop` (the floor: the engine's vector field alone, timed on
all devices at once, times the engine's stage evaluations per hop; with
`ratio_vs_vector_field`), `scipy_us_per_lane_hop` (tests/reference_model.py, DOP853
at the same rtol 1e-9 / atol 1e-10, serial, on a subsample) and `ratio_vs_scipy`.
With `--numba` (`pip install -e '.[bench]'`) the same cells run right after the engine
on a parallel compiled loop of the same method (`sweeps/numba_loop.py`): `numba_us_per_hop`,
`ratio_numba_vs_engine` and the fractions of cells whose steps and results agree.
The engine runs the sweeps' default, Dopri8; `--solver Tsit5 --rtol 1e-11 --atol
1e-12` runs it with another diffrax solver and tolerances (the SciPy reference stays
at 1e-9 / 1e-10). A drained pool moves into fewer lanes only where that program is at
hand (this process or the program cache) or the drain lasts `runner.DRAIN_AFTER_S`
(2 s), so on a fresh machine the full preset's short drain does not shrink;
`--prime` runs the sweep once first, unmeasured, getting those programs, as on a
machine that has run longer drains before (`shrinks` says how many pools shrank).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

PRESETS = {  # (cells per axis, steps)
    "tiny": (8, 20),
    "small": (16, 100),
    "full": (64, 100),
    "gpu": (256, 100),
}


SCIPY_RTOL, SCIPY_ATOL = 1e-9, 1e-10  # the reference's tolerances (the paper's)


def vector_field_floor(x_star, phi_star, p, s, lanes, reps=2000):
    """Nanoseconds per lane of one evaluation of the engine's vector field, run on every
    device at once (wall time / (reps x lanes x devices)): the model alone, the floor
    under the engine's cost. The engine's own call (`controller.vector_field` with its
    polynomial trig, struct-of-arrays `(10, lanes)` rows, per-lane parameters) in a
    `fori_loop` of `reps` evaluations on states spread around the cycle's, half the
    lanes in stance; each evaluation also adds its result into the next state (one
    multiply-add per row, so that XLA cannot hoist the call out of the loop)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ultmodel_jax import controller, engine
    from ultmodel_jax import events as ev

    rng = np.random.default_rng(1)
    x = np.asarray(x_star)[:, None] * (1 + 1e-3 * rng.standard_normal((10, lanes)))
    stance = np.arange(lanes) % 2 == 0
    per_lane = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.broadcast_to(jnp.asarray(a, jnp.float64), (lanes,)), tree)

    def loop(x, pp, ss, phi, st):
        args = ev.segment_args(pp, ss, phi, st, jnp.zeros(lanes, bool), None,
                               engine.TRIG)
        return jax.lax.fori_loop(
            0, reps, lambda i, y: y + 1e-12 * controller.vector_field(0.0, y, args), x)

    f = jax.jit(loop)
    devs = jax.local_devices()
    ins = [jax.device_put((jnp.asarray(x), per_lane(p), per_lane(s),
                           jnp.full(lanes, float(phi_star)), jnp.asarray(stance)), d)
           for d in devs]
    jax.block_until_ready([f(*a) for a in ins])  # (compiles for each device)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready([f(*a) for a in ins])
        best = min(best, time.perf_counter() - t)
    return 1e9 * best / (reps * lanes * len(devs))


def numba_baseline(ds, x_star, phi_star, n_steps, args, d):
    """The same cells on the parallel compiled loop (`sweeps/numba_loop.py`, all CPU
    cores), run right after the engine: its time per hop, the engine's speed-up over
    it, and the cells whose steps to fall and result agree with the engine's."""
    import numpy as np
    from numba_loop import param_vector, run_cells
    from workload import grid_starts, reference_params

    from ultmodel_jax.results import Result

    if args.solver != "Dopri8":
        raise SystemExit("--numba: the loop is Dopri8 (the engine's default solver)")
    x0 = grid_starts(x_star, ds.d_y_c.values, ds.d_xd_c.values)
    r, compile_s, run_s = run_cells(x0, float(phi_star), param_vector(reference_params()),
                                    n_steps, args.rtol, args.atol)
    steps = ds.steps_to_fall.values.ravel()
    labels = np.array([Result(int(c)).label for c in ds.result.values.ravel()])
    us = 1e6 * run_s / max(r["hops"], 1)
    return {"numba_us_per_hop": us, "numba_run_s": run_s, "numba_compile_s": compile_s,
            "numba_threads": r["threads"], "numba_hops": r["hops"],
            "numba_step_attempts_per_hop": r["attempts"] / max(r["hops"], 1),
            "numba_event_steps_per_hop": r["located"] / max(r["hops"], 1),
            "numba_survivor_fraction": float(np.mean(r["steps"] >= n_steps)),
            "numba_steps_agree": float(np.mean(r["steps"] == steps)),
            "numba_results_agree": float(np.mean(r["result"] == labels)),
            "ratio_numba_vs_engine": us / d["us_per_lane_hop"]}


def main(argv=None):
    from ultmodel_jax.runner import (
        DEFAULT_LANES,
        SWEEP_SOLVERS,
        solver_options,
        use_all_cpu_cores,
    )

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", choices=PRESETS, default="small")
    ap.add_argument("--lanes", type=int, default=None, help="lanes per device")
    ap.add_argument("--scipy-cells", type=int, default=4)
    ap.add_argument("--half-width", type=float, default=0.04,
                    help="offset range: d_y_c +- W (m), d_xd_c +- 10 W (m/s)")
    ap.add_argument("--solver", choices=SWEEP_SOLVERS, default="Dopri8",
                    help="the engine's solver (diffrax), default Dopri8 (the sweeps')")
    ap.add_argument("--rtol", type=float, default=1e-9)
    ap.add_argument("--atol", type=float, default=1e-10)
    ap.add_argument("--numba", action="store_true",
                    help="also run the same cells on a parallel compiled loop of the "
                         "same method (sweeps/numba_loop.py; needs numba), right after "
                         "the engine")
    ap.add_argument("--prime", action="store_true",
                    help="run the sweep once first, unmeasured, with the drained pools' "
                    "programs got at the first drain (`runner.DRAIN_AFTER_S` 0), so that "
                    "the measured run has them at hand")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure(xla=False)  # fresh engine compiles; ULTMODEL_NO_CACHE=1: off
    import jax
    import numpy as np
    from workload import basin_axes, stable_cycle  # the cycle of docs/cycles.md

    from ultmodel_jax.results import Result
    from ultmodel_jax.sweep import steps_to_fall

    n_axis, n_steps = PRESETS[args.preset]
    gpu = jax.default_backend() != "cpu"
    lanes = args.lanes or (8192 if gpu else DEFAULT_LANES)
    t = time.perf_counter()
    p, s, fp, x_star, phi_star = stable_cycle()  # (Newton, and the cycle's apex state)
    newton_s = time.perf_counter() - t
    axes = basin_axes(n_axis, args.half_width)
    opts = solver_options(args.solver, args.rtol, args.atol)

    def sweep(progress):
        return steps_to_fall(axes, p, s, state=x_star, phi_d0=float(phi_star),
                             n_steps=n_steps, lanes=lanes, progress=progress, opts=opts)

    if args.prime:  # (the same sweep, so that it gets the same programs)
        from ultmodel_jax import runner

        after, runner.DRAIN_AFTER_S = runner.DRAIN_AFTER_S, 0.0
        try:
            sweep(False)
        finally:
            runner.DRAIN_AFTER_S = after
    ds, st = sweep(not args.json)
    sf = ds.steps_to_fall.values
    survivors = float(np.mean(sf >= n_steps))

    # SciPy reference on a subsample of the same cells (serial, same tolerances)
    from reference_model import simulate_ref
    from workload import reference_params

    rp = reference_params()
    rng = np.random.default_rng(0)
    flat = rng.choice(sf.size, size=min(args.scipy_cells, sf.size), replace=False)
    hops, t_ref, agree = 0, 0.0, 0
    for f in flat:
        i, j = np.unravel_index(f, sf.shape)
        x0 = x_star.copy()
        x0[1] += float(ds.d_y_c[i])
        x0[5] += float(ds.d_xd_c[j])
        t = time.perf_counter()
        events, res = simulate_ref(x0, rp, n_steps, phi_d0=float(phi_star), rtol=SCIPY_RTOL,
                                   atol=SCIPY_ATOL)
        t_ref += time.perf_counter() - t
        n_td = sum(e[0] == "touchdown" for e in events)
        steps = max(n_td - 1, 0)
        hops += steps + (res != "completed")
        agree += int(steps == int(sf[i, j]))
    scipy_us = 1e6 * t_ref / max(hops, 1)
    d = st.as_dict()
    # the floor: the vector field alone, at the engine's count of evaluations per hop
    # (every step attempt of a running cell evaluates the tableau's stages but the
    # first, which is the last step's last: first-same-as-last; the event polish's
    # steps are not counted)
    from ultmodel_jax import rk

    vf_ns = vector_field_floor(x_star, phi_star, p, s, lanes)
    attempts = d["busy_lane_iterations"] / max(d["hops"], 1)
    evals = (rk.tableau(opts.solver).stages - 1) * attempts
    floor_us = 1e-3 * vf_ns * evals
    out = {
        "preset": args.preset,
        "grid": [n_axis, n_axis],
        "n_steps": n_steps,
        "cells": int(sf.size),
        "hops": d["hops"],
        "us_per_lane_hop": d["us_per_lane_hop"],
        "jit_s": d["jit_s"],
        "run_s": d["run_s"],
        "drain_jit_s": d["drain_jit_s"],  # (a drained pool's program got; not in run_s)
        "shrinks": d["shrinks"],
        "lane_efficiency": d["lane_efficiency"],
        # the idle rest: cells waiting for the event path, and lanes without a cell
        "waiting_fraction": d["waiting_fraction"],
        "empty_fraction": 1.0 - d["lane_efficiency"] - d["waiting_fraction"],
        "programs_loaded": d["programs_loaded"],
        "programs_compiled": d["programs_compiled"],
        "survivor_fraction": survivors,
        "mean_steps_to_fall": float(sf.mean()),
        "steps_histogram_deciles": np.percentile(sf, [10, 50, 90]).tolist(),
        "falls_by_result": {Result(int(c)).label: int(n) for c, n in
                            zip(*np.unique(ds.result.values, return_counts=True),
                                strict=True)},
        "step_attempts_per_hop": attempts,
        "accepted_steps_per_hop": d["accepted_steps"] / max(d["hops"], 1),
        "vector_field_ns_per_lane_eval": vf_ns,
        "vector_field_evals_per_hop": evals,
        "vector_field_us_per_lane_hop": floor_us,
        "ratio_vs_vector_field": d["us_per_lane_hop"] / floor_us,
        "scipy_us_per_lane_hop": scipy_us,
        "scipy_cells": len(flat),
        "scipy_steps_agree": f"{agree}/{len(flat)}",
        "ratio_vs_scipy": scipy_us / d["us_per_lane_hop"],
        "lanes_per_device": lanes,
        "devices": d["devices"],
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "cpu": platform.processor() or platform.machine(),
        "cycle_max_abs_multiplier": float(np.max(np.abs(np.asarray(fp.multipliers)))),
        "newton_s": newton_s,
        "solver": args.solver,
        "rtol": args.rtol,
        "atol": args.atol,
        "scipy_rtol": SCIPY_RTOL,
        "scipy_atol": SCIPY_ATOL,
    }
    if args.numba:
        out.update(numba_baseline(ds, x_star, phi_star, n_steps, args, d))
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:28s} {v}")


if __name__ == "__main__":
    main()
