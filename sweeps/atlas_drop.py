"""`max_drop` of an atlas file's certified cells, batched, against the serial bisection.

    python sweeps/atlas_drop.py docs/atlas/atlas_11x11.nc [--serial 8] [--write]

For every certified cell: the largest relative apex-height drop survived for 100 steps
(`perturbation.max_drops`: from the paper's 7.5 % up to 20 %, 7 drops per round, 2
rounds, every round for all cells in one run of the sweep engine; what the atlas's
`fill_drop` does). The baseline, measured in the same run on the first `--serial`
cells: the bisection the atlas ran before, one cell after the other (`simulate`, the
20 % drop, then 5 halvings between 7.5 % and 20 %). Prints the wall times, their
ratio per cell, and how the batched values compare with the file's and the serial
ones. `--write` rewrites the file's `max_drop` with the batched values (atomically;
nothing else changes).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ultmodel_jax.runner import use_all_cpu_cores


def serial_max_drop(z, p, s, th, known, top, halvings):
    """The atlas's bisection before the batched one: `top` if survived, else
    `halvings` halvings of `[known, top]` (the value returned is survived)."""
    from ultmodel_jax.perturbation import perturbed_survival

    def ok(f):
        return int(perturbed_survival(z, p, s, th, fraction=f, n_steps=100)
                   .steps_completed) >= 100

    if ok(top):
        return top
    lo, hi = known, top
    for _ in range(halvings):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--serial", type=int, default=8,
                    help="cells for the serial baseline (0: none)")
    ap.add_argument("--lanes", type=int, default=512, help="sweep-engine lanes per device")
    ap.add_argument("--write", action="store_true", help="rewrite the file's max_drop")
    args = ap.parse_args(argv)
    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off

    from ultmodel_jax.atlas import (
        _FLOATS,
        DROP_RESOLUTION,
        FRACTION,
        MAX_DROP,
        N_STEPS,
        _drop_value,
        certified_gaits,
        file_thresholds,
        open_atlas,
    )
    from ultmodel_jax.perturbation import max_drops
    from ultmodel_jax.sweep_io import write_dataset

    ds = open_atlas(args.file)
    th = file_thresholds(ds)
    cells, gaits = certified_gaits(ds)
    old = np.array([float(ds["max_drop"].values[i, j]) for i, j in cells])
    # the engine's programs first (loaded or compiled), so that the timing is the run
    t = time.perf_counter()
    max_drops(gaits[:1], th, known=FRACTION, max_drop=MAX_DROP, n_steps=N_STEPS,
              lanes=args.lanes, rounds=1, points=1)
    warm = time.perf_counter() - t
    t = time.perf_counter()
    res = max_drops(gaits, th, known=FRACTION, max_drop=MAX_DROP, n_steps=N_STEPS,
                    lanes=args.lanes)
    batched_s = time.perf_counter() - t
    new = np.array([_drop_value(d) for d in res])
    out = {"file": args.file, "cells": len(cells), "programs_s": round(warm, 1),
           "batched_s": round(batched_s, 1),
           "batched_s_per_cell": round(batched_s / len(cells), 3),
           "resolution": DROP_RESOLUTION,
           "runs": sum(len(d["tested"]) for d in res),
           "max_drop": {"min": float(new.min()), "median": float(np.median(new)),
                        "max": float(new.max())},
           "vs_file": {"max_abs_difference": float(np.nanmax(np.abs(new - old))),
                       "within_old_resolution": int(np.sum(np.abs(new - old)
                                                           <= 0.125 / 32 + 1e-12))}}
    if args.serial > 0:
        k = min(args.serial, len(cells))
        t = time.perf_counter()
        ser = [serial_max_drop(z, p, s, th, FRACTION, MAX_DROP, 5)
               for z, p, s in gaits[:k]]
        serial_s = time.perf_counter() - t
        out["serial"] = {"cells": k, "wall_s": round(serial_s, 1),
                         "s_per_cell": round(serial_s / k, 3),
                         "ratio_per_cell": round((serial_s / k)
                                                 / (batched_s / len(cells)), 1),
                         "max_abs_difference": float(np.max(np.abs(new[:k]
                                                                   - np.array(ser))))}
    if args.write:
        grid = np.full(ds["certified"].shape, np.nan)
        for (i, j), v in zip(cells, new, strict=True):
            grid[i, j] = v
        long, units = _FLOATS["max_drop"]
        ds["max_drop"] = (("xd_c_des", "l0_des"), grid, {"long_name": long, "units": units})
        write_dataset(ds, args.file)
        out["written"] = True
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
