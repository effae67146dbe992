"""Add `basin_fraction` to a finished atlas file made before the atlas computed it.

    python sweeps/atlas_basin.py docs/atlas/atlas_11x11.nc [--lanes 512]

For every certified cell: the fraction of the basin box's starts
(`perturbation.BASIN_BOX`, 5 values per axis: 125 starts) around its cycle that survive
100 steps, all cells in one run of the sweep engine (`perturbation.basin_fractions`,
the same function the atlas calls at its end). The file is rewritten atomically with
the variable `basin_fraction` and the attribute `basin_box` added; nothing else changes.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ultmodel_jax.runner import use_all_cpu_cores


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--lanes", type=int, default=512, help="sweep-engine lanes per device")
    args = ap.parse_args(argv)
    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off

    from ultmodel_jax.atlas import (
        _FLOATS,
        N_STEPS,
        basin_box_text,
        certified_gaits,
        file_thresholds,
        open_atlas,
    )
    from ultmodel_jax.perturbation import BASIN_POINTS, basin_fractions
    from ultmodel_jax.sweep_io import write_dataset

    ds = open_atlas(args.file)
    th = file_thresholds(ds)
    keys, cycles = certified_gaits(ds)
    t = time.perf_counter()
    fr = basin_fractions(cycles, th, points=BASIN_POINTS, n_steps=N_STEPS,
                         lanes=args.lanes)
    wall = time.perf_counter() - t
    grid = np.full(ds["certified"].shape, np.nan)
    for (i, j), f in zip(keys, fr, strict=True):
        grid[i, j] = f
    long, units = _FLOATS["basin_fraction"]
    ds["basin_fraction"] = (("xd_c_des", "l0_des"), grid,
                            {"long_name": long, "units": units})
    ds.attrs["basin_box"] = basin_box_text(BASIN_POINTS)
    write_dataset(ds, args.file)
    print(json.dumps({"file": args.file, "cells": len(keys),
                      "starts": len(keys) * BASIN_POINTS**3, "wall_s": round(wall, 1),
                      "basin_fraction": {"min": float(fr.min()), "median":
                                         float(np.median(fr)), "max": float(fr.max())}}))


if __name__ == "__main__":
    main()
