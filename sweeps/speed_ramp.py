"""Speed change with a gain schedule: along the `l0_des` grid line of an atlas, from the
slowest to the fastest certified speed of the longest certified stretch and back, the
gains interpolated at each touchdown (`ultmodel_jax.schedule`).

    python sweeps/speed_ramp.py ATLAS.nc --l0-des 0.09 --steps 60 \
        --out docs/atlas/speed_ramp.png --json docs/atlas/speed_ramp.json

Prints (and writes) the steps completed, the result and how closely each step's mean
speed follows the set-point.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("atlas")
    ap.add_argument("--l0-des", type=float, default=0.09)
    ap.add_argument("--steps", type=int, default=60, help="steps each way")
    ap.add_argument("--out", default=None, help="figure")
    ap.add_argument("--json", default=None, help="result file")
    args = ap.parse_args(argv)

    from ultmodel_jax import compile_cache

    compile_cache.configure()
    import matplotlib

    matplotlib.use("Agg")
    from ultmodel_jax.atlas_plot import plot_speed_tracking
    from ultmodel_jax.params import Params
    from ultmodel_jax.results import Result
    from ultmodel_jax.schedule import GainSchedule, simulate_scheduled

    sch = GainSchedule.from_atlas(args.atlas)
    j = int(np.argmin(np.abs(sch.l0_des - args.l0_des)))
    l0 = float(sch.l0_des[j])
    try:
        lo, hi = sch.stretch(j)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    xd = np.r_[np.linspace(lo, hi, args.steps + 1), np.linspace(hi, lo, args.steps + 1)[1:]]
    sp = np.stack([xd, np.full_like(xd, l0)], 1)
    x0, phi = sch.nearest_cycle(lo, l0)
    sim, _ = simulate_scheduled(x0, Params(), sch, sp, phi_d0=phi)
    n = int(sim.steps_completed)
    td_t = np.asarray(sim.touchdown.t)[: n + 1]
    td_x = np.asarray(sim.touchdown.state)[: n + 1]
    v = np.diff(td_x[:, 0]) / np.diff(td_t)
    err = v - xd[:n]  # step k runs on entry k (from touchdown k)
    res = {"atlas": args.atlas, "l0_des": l0, "xd_c_des_range": [lo, hi],
           "steps_each_way": args.steps, "steps": len(xd) - 1, "steps_completed": n,
           "result": Result(int(sim.result)).label,
           "max_abs_speed_error": float(np.max(np.abs(err))) if n else None,
           "mean_abs_speed_error": float(np.mean(np.abs(err))) if n else None,
           "command": "python sweeps/speed_ramp.py " + " ".join(argv or sys.argv[1:])}
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    if args.out:
        fig = plot_speed_tracking(sim, sp)
        fig.axes[0].set_title(f"gain schedule from the atlas, l0_des = {l0:g} m: "
                              f"{n} of {len(xd) - 1} steps, {res['result']}", fontsize=10)
        fig.tight_layout()
        fig.savefig(args.out, dpi=120)
    return 0 if res["result"] == "completed" else 1


if __name__ == "__main__":
    sys.exit(main())
