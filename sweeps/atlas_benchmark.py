"""The gait atlas against issue 18's targets: wall time, coverage, and the file compared.

    python sweeps/atlas_benchmark.py [--xd-des 3.6:5.6:11 --l0-des 0.04:0.14:11]
        [--compare docs/atlas/atlas_11x11.nc] [--screen N] [--out atlas.nc] [--json]

Runs `ultmodel atlas` as a user does (a new process, the program cache as it is:
`--cold` gives it an empty cache directory of its own) and prints its wall time, the
certified cells (of all and of those with `l0_des > 0`, the issue's 60 % target on the
26 x 21 default grid), the statuses, the gradient steps, and the certified region's
robustness. `--compare FILE`: the statuses that differ from FILE's, and the largest
differences of gains, cycles, multipliers, `max_drop` and basin fractions over the
cells certified in both (an earlier run of the same grid: the atlas is deterministic).
Defaults: the 11 x 11 grid of docs/atlas.md (target: 10 min). The default grid of the
command (26 x 21, target: 60 min) is `--xd-des 2:7:26 --l0-des 0:0.2:21`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def compare(ds, ref) -> dict:
    """How `ds` differs from `ref` (same grid): statuses, then over the cells certified
    in both the largest absolute differences of the numbers the atlas certifies."""
    if ds.status.shape != ref.status.shape or not (
            np.allclose(ds.xd_c_des, ref.xd_c_des) and np.allclose(ds.l0_des, ref.l0_des)):
        raise SystemExit("--compare: the files hold different grids")
    st, rs = ds.status.values, ref.status.values
    both = ds.certified.values.astype(bool) & ref.certified.values.astype(bool)
    out = {"status_differs": int((st != rs).sum()), "certified_in_both": int(both.sum())}
    for name in ["z", "multipliers_re", "multipliers_im", "max_abs_multiplier",
                 "max_drop", "basin_fraction"] + [v for v in ds.data_vars
                                                   if v.startswith("gain_")]:
        if name in ds and name in ref:
            a, b = ds[name].values[both], ref[name].values[both]
            out[f"max_diff_{name}"] = float(np.max(np.abs(a - b))) if a.size else 0.0
    return out


def summary(ds) -> dict:
    import json as _json

    codes = _json.loads(ds.attrs["status_codes"])
    names = {v: k for k, v in codes.items()}
    st = ds.status.values
    cert = ds.certified.values.astype(bool)
    pos = np.asarray(ds.l0_des) > 0
    out = {"cells": int(st.size), "certified": int(cert.sum()),
           "cells_l0_positive": int(st[:, pos].size),
           "certified_l0_positive": int(cert[:, pos].sum()),
           "statuses": {names[int(c)]: int((st == c).sum()) for c in np.unique(st)},
           "tune_steps": int(np.nansum(ds.tune_steps.values))}
    out["fraction_l0_positive"] = out["certified_l0_positive"] / max(
        1, out["cells_l0_positive"])
    for name in ("max_abs_multiplier", "max_drop", "basin_fraction", "mean_theta"):
        v = ds[name].values[cert]
        if v.size:
            if name == "mean_theta":
                v = np.degrees(v)
            out[name] = {"min": float(v.min()), "median": float(np.median(v)),
                         "max": float(v.max())}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--xd-des", default="3.6:5.6:11")
    ap.add_argument("--l0-des", default="0.04:0.14:11")
    ap.add_argument("--screen", type=int, default=0, help="the atlas's --screen")
    ap.add_argument("--compare", default=None, metavar="FILE",
                    help="an atlas file of the same grid to compare with")
    ap.add_argument("--out", default=None, help="keep the atlas file here")
    ap.add_argument("--cold", action="store_true",
                    help="run with an empty cache directory of its own")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    from ultmodel_jax.atlas import open_atlas

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or os.path.join(tmp, "atlas.nc")
        cmd = ["ultmodel", "atlas", f"--xd-des={args.xd_des}", f"--l0-des={args.l0_des}",
               "--out", out, "--no-progress", "--force"]
        if args.screen:
            cmd += ["--screen", str(args.screen)]
        env = dict(os.environ)
        if args.cold:
            env["ULTMODEL_CACHE_DIR"] = os.path.join(tmp, "cache")
        t = time.perf_counter()
        r = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
        wall = time.perf_counter() - t
        if r.returncode != 0:
            sys.stderr.write(r.stderr[-4000:])
            raise SystemExit(f"ultmodel atlas failed (exit {r.returncode})")
        ds = open_atlas(out)
        rep = {"command": " ".join(cmd[:-4] + (["--screen", str(args.screen)]
                                                if args.screen else [])),
               "cold_cache": bool(args.cold), "wall_s": wall, **summary(ds)}
        if args.compare:
            rep["compare"] = {"file": args.compare, **compare(ds, open_atlas(args.compare))}
        ds.close()
    if args.json:
        print(json.dumps(rep, indent=1))
        return
    print(f"{rep['command']}: {wall:.1f} s wall ({wall / 60:.1f} min)"
          + (", cold cache" if args.cold else ""))
    print(f"certified {rep['certified']} of {rep['cells']} cells; with l0_des > 0: "
          f"{rep['certified_l0_positive']} of {rep['cells_l0_positive']} "
          f"({100 * rep['fraction_l0_positive']:.1f} %)")
    print("statuses: " + ", ".join(f"{k} {v}" for k, v in rep["statuses"].items())
          + f"; gradient steps {rep['tune_steps']}")
    for name in ("max_abs_multiplier", "max_drop", "basin_fraction", "mean_theta"):
        if name in rep:
            q = rep[name]
            print(f"  {name}: {q['min']:.3g} .. {q['max']:.3g} (median {q['median']:.3g})"
                  + (" deg" if name == "mean_theta" else ""))
    if "compare" in rep:
        c = rep["compare"]
        print(f"against {c['file']}: statuses differ in {c['status_differs']} cells; "
              f"certified in both {c['certified_in_both']}; largest differences: "
              + ", ".join(f"{k[9:]} {v:.2g}" for k, v in c.items()
                          if k.startswith("max_diff_")))


if __name__ == "__main__":
    main()
