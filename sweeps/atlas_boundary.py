"""What ends the certified region of an atlas: each boundary cell's family, followed.

    python sweeps/atlas_boundary.py docs/atlas/atlas_11x11.nc --steps 10 \
        --out docs/atlas/boundary.json [--workers 2]

For every uncertified cell next to a certified one (4-neighbours; `no_start` cells
included), the certified neighbour with the smallest max |lambda| is taken, and its
cycle family is followed with that neighbour's gains held fixed along the straight path
of set-points from the neighbour to the cell, in `--steps` equal steps: at each, Newton
from the cycle before (`find_limit_cycle`, no tuning), the multipliers, the mean speed
and the paper's -7.5 % test (100 steps). The first check that fails names what ends the
family there:

- `fold`: Newton loses the cycle while its leading multiplier is real and approaches +1
  (> 0.95 at the last converged step);
- `map_fails: <result>`: Newton loses the cycle and the map itself fails: the run from
  the last cycle, at the new set-point, falls in 20 steps (the fall's result code, e.g.
  `foot_stuck`, `touchdown_leg_extended`);
- `cycle_lost`: Newton loses the cycle, the leading multiplier is not near +1 and the run
  does not fall (another attractor takes over);
- `unstable (real +|real -|complex)`: the cycle goes on but max |lambda| exceeds 0.9
  (a fold, flip or Neimark-Sacker loss of stability);
- `speed`: the mean speed leaves the 2 % band;
- `falls: <result>`: the cycle is stable and on speed but the -7.5 % start falls, and
  how (the fall's result code);
- `none`: the family reaches the cell's set-point certified-like with the fixed gains
  (the atlas's own tuning failed there, not the family).

This follows the family with fixed gains; the atlas also tuned the gains along the way,
so the answer says what ends the neighbour's gait, the gait the atlas continued from.
Prints one line per boundary cell and writes the JSON (every step's numbers).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ultmodel_jax.runner import use_all_cpu_cores


def follow(z0, params, s0, s1, thresholds, steps, opts):
    from ultmodel_jax.atlas import FRACTION, N_STEPS, RADIUS, SPEED_TOL
    from ultmodel_jax.cycles import CycleResult, find_limit_cycle
    from ultmodel_jax.params import Setpoints
    from ultmodel_jax.perturbation import perturbed_survival
    from ultmodel_jax.results import Result
    from ultmodel_jax.return_maps import apex_to_state
    from ultmodel_jax.simulation import simulate
    from ultmodel_jax.tuning import cycle_speed

    z = np.asarray(z0, float)
    rows, lead = [], None
    for k in range(1, steps + 1):
        w = k / steps
        s = Setpoints(*(np.asarray(s0) + (np.asarray(s1) - np.asarray(s0)) * w))
        c = find_limit_cycle(params, s, thresholds, z0=z, posture=False, opts=opts)
        row = {"w": w, "setpoint": [float(s.xd_c_des), float(s.l0_des)],
               "newton": c.result.label}
        if c.result != CycleResult.CONVERGED:
            x, phi = apex_to_state(z)
            sim = simulate(x, params, s, n_steps=20, phi_d0=phi, thresholds=thresholds,
                           opts=opts)
            res = Result(int(sim.result))
            row["run_from_last_cycle"] = {"steps": int(sim.steps_completed),
                                          "result": res.label}
            rows.append(row)
            if lead is not None and abs(lead.imag) < 1e-9 and lead.real > 0.95:
                return "fold", rows
            if res != Result.COMPLETED:
                return f"map_fails: {res.label}", rows
            return "cycle_lost", rows
        z = c.z
        m = c.multipliers[0]
        lead = m
        speed = float(cycle_speed(z, params, s, thresholds, opts))
        err = speed / float(s.xd_c_des) - 1.0
        row.update(max_abs_multiplier=c.spectral_radius,
                   leading_multiplier=[float(m.real), float(m.imag)],
                   speed_error=err)
        rows.append(row)
        if c.spectral_radius > RADIUS:
            kind = ("complex" if abs(m.imag) > 1e-9 else
                    "real +" if m.real > 0 else "real -")
            return f"unstable ({kind})", rows
        if abs(err) > SPEED_TOL:
            return "speed", rows
        sim = perturbed_survival(z, params, s, thresholds, fraction=FRACTION,
                                 n_steps=N_STEPS, opts=opts)
        row["perturbed_steps"] = int(sim.steps_completed)
        if row["perturbed_steps"] < N_STEPS:
            return f"falls: {Result(int(sim.result)).label}", rows
    return "none", rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", default=None)
    ap.add_argument("--workers", type=int, default=1,
                    help="processes that follow the cells' families at once")
    args = ap.parse_args(argv)
    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off

    from ultmodel_jax.atlas import STATUS, cell_gait, file_thresholds, open_atlas
    from ultmodel_jax.solver import SolverOptions

    ds = open_atlas(args.file)
    th = file_thresholds(ds)
    opts = SolverOptions()
    cert = ds["certified"].values.astype(bool)
    status = ds["status"].values
    xd, l0 = ds["xd_c_des"].values, ds["l0_des"].values
    rho = ds["max_abs_multiplier"].values
    t0 = time.perf_counter()
    jobs = []
    for i in range(cert.shape[0]):
        for j in range(cert.shape[1]):
            if cert[i, j]:
                continue
            nb = [(a, b) for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))
                  if 0 <= a < cert.shape[0] and 0 <= b < cert.shape[1] and cert[a, b]]
            if not nb:
                continue
            a, b = min(nb, key=lambda c: rho[c])
            z, p, _ = cell_gait(ds, a, b)
            jobs.append(((i, j, a, b), (z, p, (xd[a], l0[b]), (xd[i], l0[j]), th,
                                        args.steps, opts)))
    pool = None
    if args.workers > 1:  # the atlas's workers: spawned, on this process's caches
        from ultmodel_jax.atlas import _worker_pool

        pool = _worker_pool(args.workers)
        results = pool.map(follow, *zip(*(job for _, job in jobs), strict=True))
    else:
        results = (follow(*job) for _, job in jobs)
    cells = []
    for ((i, j, a, b), _), (end, rows) in zip(jobs, results, strict=True):
        rec = {"cell": [float(xd[i]), float(l0[j])],
               "atlas_status": STATUS[int(status[i, j])],
               "from": [float(xd[a]), float(l0[b])], "ends": end, "path": rows}
        cells.append(rec)
        print(f"({xd[i]:.2f}, {l0[j]:.3f}) {rec['atlas_status']:11s} from "
              f"({xd[a]:.2f}, {l0[b]:.3f}): {end}", flush=True)
    if pool is not None:
        pool.shutdown()
    counts = {}
    for c in cells:
        key = c["ends"].split(":")[0]
        counts[key] = counts.get(key, 0) + 1
    summary = {"file": args.file, "steps": args.steps, "cells": len(cells),
               "ends": counts, "wall_s": round(time.perf_counter() - t0, 1)}
    print(json.dumps(summary))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"summary": summary, "cells": cells}, f, indent=1)


if __name__ == "__main__":
    main()
