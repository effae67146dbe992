"""What uneven ground costs the sweep engine: one sweep on flat ground, on a step and
on rough grounds, alternately, in one process.

    python sweeps/terrain_cost.py [--rounds 2] [--steps 40]

The sweep: 24 x 24 start offsets (`d_y_c` -0.02..0.02 m, `d_thetad` -0.3..0.3 rad/s)
around the apex of the preset `tuned_5.0_0.087` (about 2.1 m per step), `--steps`
steps, the engine's defaults (Dopri8, 256 lanes on every CPU device). The rough
grounds (sigma 3 mm, pieces of 0.3 m from x = 1 m): to 60 m (198 breakpoints); the
same ground with 467 more breakpoints beyond x = 10 km, where no run gets (the same
runs and events, 665 breakpoints: what the ground's size costs); and the default
ground to 200 m (665 breakpoints, rough all along the runs: more edge events, what
more events cost); and that default ground once more with a copy of it in every lane,
as the engine ran every uneven ground before `terrain.for_cells` (and still runs a
sweep over grounds, one per cell): it reads the one ground that all cells share
otherwise (`engine.shared_ground`; the same steps to fall, checked). Each terrain's
programs are compiled (or loaded) before its first
timed run. Prints, per terrain and round, the breakpoints, microseconds per lane-hop,
per busy lane-hop (times the lane efficiency), and the ratio of the latter to flat
ground's in the same round."""

from __future__ import annotations

import argparse
import json
import os
import tempfile


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--json", action="store_true", help="one JSON line per run")
    args = ap.parse_args(argv)
    from ultmodel_jax.runner import use_all_cpu_cores

    use_all_cpu_cores()
    from ultmodel_jax import sweep as sweep_module
    from ultmodel_jax.params import Params, Setpoints
    from ultmodel_jax.sweep import steps_to_fall
    from ultmodel_jax.terrain import broadcast, parse

    p, s = Params.preset("tuned_5.0_0.087"), Setpoints(5.0, 0.087)
    axes = {"d_y_c": "-0.02:0.02:24", "d_thetad": "-0.3:0.3:24"}
    rough = "rough:sigma=0.003,length=0.3,seed=1"
    r60 = parse(rough + ",end=60")
    extra = 665 - r60.n_breaks  # beyond every run's reach, at the last height
    padded = os.path.join(tempfile.mkdtemp(), "rough60_padded.json")
    with open(padded, "w") as f:
        json.dump({"breaks": [*map(float, r60.breaks), *(1e4 + k for k in range(extra))],
                   "heights": [*map(float, r60.heights),
                               *[float(r60.heights[-1])] * extra]}, f)
    per_lane = rough + " (a copy per lane)"
    terrains = ["flat", "step:x=3,dh=0.01", rough + ",end=60", padded, rough, per_lane]
    names = {padded: rough + ",end=60 + 467 beyond 10 km"}

    def run(t):
        # (a copy of the ground per lane: the cells get it as `terrain.broadcast` gives
        # it, one row per cell, as they did before `terrain.for_cells`)
        keep = sweep_module.terrain_for_cells
        if t == per_lane:
            sweep_module.terrain_for_cells = broadcast
        try:
            ds, st = steps_to_fall(axes, p, s, n_steps=args.steps,
                                   terrain=None if t == "flat"
                                   else rough if t == per_lane else t)
        finally:
            sweep_module.terrain_for_cells = keep
        return ds, st.as_dict()

    for t in terrains:  # compile (or load) every terrain's programs first
        run(t)
    print(f"{'terrain':46s} {'breaks':>6s} {'us/lane-hop':>11s} {'eff':>5s} "
          f"{'us/busy':>8s} {'vs flat':>7s}")
    for r in range(args.rounds):
        order = terrains if r % 2 == 0 else terrains[::-1]
        rows = {}
        for t in order:
            ds, d = run(t)
            busy = d["us_per_lane_hop"] * d["lane_efficiency"]
            rows[t] = (d, busy, float((ds.steps_to_fall.values >= args.steps).mean()),
                       ds.steps_to_fall.values)
        if not (rows[per_lane][3] == rows[rough][3]).all():
            raise SystemExit("the ground's copy per lane gave other steps to fall")
        for t in terrains:
            d, busy, surv, _ = rows[t]
            nb = 0 if t == "flat" else parse(rough if t == per_lane else t).n_breaks
            ratio = busy / rows["flat"][1]
            print(f"{names.get(t, t):46s} {nb:6d} {d['us_per_lane_hop']:11.1f} "
                  f"{d['lane_efficiency']:5.3f} {busy:8.1f} {ratio:7.2f}", flush=True)
            if args.json:
                print(json.dumps({"round": r, "terrain": names.get(t, t), "breaks": nb,
                                  "us_per_lane_hop": d["us_per_lane_hop"],
                                  "lane_efficiency": d["lane_efficiency"],
                                  "us_per_busy_lane_hop": busy, "vs_flat": ratio,
                                  "hops": d["hops"], "run_s": d["run_s"],
                                  "survivor_fraction": surv}))


if __name__ == "__main__":
    main()
