"""Accuracy of the sweep engine's solvers against a tight SciPy reference, on the
benchmark's workload.

A `--cells` x `--cells` grid over the benchmark's basin map (start offsets d_y_c in
+-4 cm x d_xd_c in +-0.4 m/s around the stable cycle of `benchmark.py`), `--steps`
steps, run by the engine with each `SOLVER,RTOL,ATOL` given, and by the SciPy
reference model of the tests (DOP853, serial) at rtol 1e-12 / atol 1e-13. Prints per
configuration: cells whose steps to fall agree, and the largest deviation of the last
apex state, over all cells that agree, over the cells that survive all steps, and
over the survivors without the two neutral coordinates (x_c and x_f, which no
dynamics contracts, so their errors add up hop by hop).

    python sweeps/accuracy.py Dopri8,1e-9,1e-10 Tsit5,1e-9,1e-10 [--cells 6 --steps 100]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, HERE)

REF_RTOL, REF_ATOL = 1e-12, 1e-13


def main(argv=None):
    from ultmodel_jax.runner import solver_options, use_all_cpu_cores

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("configs", nargs="+", help="SOLVER,RTOL,ATOL, e.g. Dopri8,1e-9,1e-10")
    ap.add_argument("--cells", type=int, default=6, help="cells per axis")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    configs = []
    for c in args.configs:
        parts = c.split(",")
        if len(parts) != 3:
            ap.error(f"a configuration is SOLVER,RTOL,ATOL, got {c!r}")
        try:
            configs.append((parts[0], solver_options(parts[0], float(parts[1]),
                                                     float(parts[2]))))
        except ValueError as e:
            ap.error(f"configuration {c!r}: {e}")

    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure(xla=False)  # fresh engine compiles; ULTMODEL_NO_CACHE=1: off
    import numpy as np
    from reference_model import simulate_ref
    from workload import basin_axes, reference_params, stable_cycle

    from ultmodel_jax.sweep import steps_to_fall

    n, ns = args.cells, args.steps
    p, s, _, x_star, phi_star = stable_cycle()
    axes = basin_axes(n)
    runs = []
    for name, opts in configs:
        ds, _ = steps_to_fall(axes, p, s, state=x_star, phi_d0=float(phi_star),
                              n_steps=ns, lanes=64, opts=opts)
        runs.append((name, opts, ds))
    ds = runs[0][2]
    rp = reference_params()
    ref_steps = np.zeros((n, n), int)
    ref_apex = np.full((n, n, 10), np.nan)
    for i in range(n):
        for j in range(n):
            x0 = x_star.copy()
            x0[1] += float(ds.d_y_c[i])
            x0[5] += float(ds.d_xd_c[j])
            events, _ = simulate_ref(x0, rp, ns, phi_d0=float(phi_star), rtol=REF_RTOL,
                                     atol=REF_ATOL)
            ref_steps[i, j] = max(sum(e[0] == "touchdown" for e in events) - 1, 0)
            apex = [e[2] for e in events if e[0] == "apex"]
            if apex:
                ref_apex[i, j] = apex[-1]
    out = []
    for name, opts, ds in runs:
        steps = ds.steps_to_fall.values
        dev = np.abs(ds.apex_state.values - ref_apex)
        agree = steps == ref_steps
        surv = agree & (ref_steps >= ns)

        def worst(mask, d):
            v = np.where(mask, np.nanmax(d, axis=-1), np.nan)
            return float(np.nanmax(v)) if np.any(np.isfinite(v)) else None

        out.append({"solver": name, "rtol": opts.rtol, "atol": opts.atol,
                    "steps_agree": f"{int(agree.sum())}/{agree.size}",
                    "apex_dev_max": worst(agree, dev),
                    "apex_dev_survivors": worst(surv, dev),
                    "apex_dev_survivors_no_x": worst(surv, dev[..., [1, 3, 4, 5, 6, 7, 8,
                                                                    9]]),
                    "disagree": [(int(a), int(b)) for a, b in
                                 zip(steps[~agree], ref_steps[~agree], strict=True)]})
    meta = {"cells": n * n, "steps": ns, "reference": f"DOP853 rtol {REF_RTOL} atol "
                                                      f"{REF_ATOL}"}
    if args.json:
        print(json.dumps({**meta, "runs": out}))
    else:
        print(json.dumps(meta))
        for r in out:
            print(json.dumps(r))


if __name__ == "__main__":
    main()
