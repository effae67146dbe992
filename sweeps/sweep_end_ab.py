"""Paired A/B of the end of a sweep, in one process, alternating: this checkout's rules
(the event path runs once a quarter of the running lanes waits, `engine.EVENT_SHARE`
4; a drained pool moves into half its lanes, then an eighth, `runner.DRAIN_DIVISORS`
(2, 8)) against the rules before them (every running lane waits, 1; one step into an
eighth, (8,)), and each of the two changes alone, on the benchmark's full preset (64 x
64 basin map, 100 steps, Dopri8 at rtol 1e-9 / atol 1e-10); `--workload tuned` the
sweep of `ultmodel sweep --preset tuned_5.0_0.087` (the default 26 x 21 set-point
grid, 100 steps: 36 cells run all 100 steps, the others fall early, so most of its run
is the drain), `--workload default` that of `ultmodel sweep` (Table I's gains: every
cell falls within a few steps); `--grid 128` a larger basin map of the full preset
(16 384 cells: its drain a smaller part of the run, as in the gpu preset's).

    python sweeps/sweep_end_ab.py [--rounds 6] [--arms this,before,share,chain]
                                  [--workload full|tuned|default] [--grid 64] [--json]

Each arm compiles its own programs in a first round (the drained pools' too: the
shrinks at once, `runner.DRAIN_AFTER_S` 0; not counted), with the program cache off
(the rules are read when a program is traced, and the cache's key does not see
them); then the arms run one right after the other, the order alternating, since the
machine drifts in speed within minutes. Prints each run's run time, lane efficiency,
share of lane-iterations waiting for the event path and shrinks, and the median and
range of each round's run-time ratio (arm / before); checks that every run gives the
same steps to fall."""

from __future__ import annotations

import argparse
import json
import time

ARMS = {"this": (4, (2, 8)), "before": (1, (8,)), "share": (4, (8,)), "chain": (1, (2, 8))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--arms", default="this,before",
                    help=f"comma-separated, of {', '.join(ARMS)} (before is always run)")
    ap.add_argument("--workload", choices=("full", "tuned", "default"), default="full")
    ap.add_argument("--grid", type=int, default=64,
                    help="cells per axis of the full workload's basin map (default 64)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    names = [a for a in args.arms.split(",") if a]
    if any(a not in ARMS for a in names):
        ap.error(f"--arms: each of {', '.join(ARMS)}, got {args.arms!r}")
    if "before" not in names:
        names.append("before")

    from ultmodel_jax import engine, runner
    from ultmodel_jax.runner import use_all_cpu_cores

    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure(False, xla=False)
    import numpy as np
    from workload import basin_axes, stable_cycle

    import ultmodel_jax as u
    from ultmodel_jax.sweep import steps_to_fall

    if args.workload == "full":
        p, s, _, x_star, phi_star = stable_cycle()
        axes, start = basin_axes(args.grid), {"state": x_star, "phi_d0": phi_star}
    else:
        p = u.Params.preset("tuned_5.0_0.087") if args.workload == "tuned" else u.Params()
        s, start = u.Setpoints(), {}
        axes = {"xd_c_des": "2:7:26", "l0_des": "0:0.2:21"}  # (the CLI's default grid)
    kept = engine.EVENT_SHARE, runner.DRAIN_DIVISORS, runner.DRAIN_AFTER_S, runner._PROGRAMS
    programs = {a: {} for a in names}
    runs = {a: [] for a in names}
    ref = None
    try:
        for i in range(args.rounds + 1):
            for name in (names if i % 2 == 0 else names[::-1]):
                engine.EVENT_SHARE, runner.DRAIN_DIVISORS = ARMS[name]
                runner._PROGRAMS = programs[name]  # (each arm its own programs)
                runner.DRAIN_AFTER_S = 0.0 if i == 0 else kept[2]
                t = time.perf_counter()
                ds, st = steps_to_fall(axes, p, s, n_steps=100, **start)
                wall = time.perf_counter() - t
                sf = ds.steps_to_fall.values
                ref = sf.copy() if ref is None else ref
                if not np.array_equal(sf, ref):
                    raise SystemExit(f"{name} gave other steps to fall")
                d = st.as_dict()
                row = {k: d[k] for k in ("run_s", "lane_efficiency", "waiting_fraction",
                                         "shrinks", "us_per_lane_hop")}
                row["wall_s"] = wall
                if i:  # (the first round compiles the programs)
                    runs[name].append(row)
                if not args.json:
                    print(f"{i} {name:6s} run {d['run_s']:5.2f} s  efficiency "
                          f"{d['lane_efficiency']:.4f}  waiting "
                          f"{d['waiting_fraction']:.4f}  shrinks {d['shrinks']}  "
                          f"{d['us_per_lane_hop']:.1f} us per lane-hop", flush=True)
    finally:
        (engine.EVENT_SHARE, runner.DRAIN_DIVISORS, runner.DRAIN_AFTER_S,
         runner._PROGRAMS) = kept

    out = {"workload": args.workload, "grid": args.grid, "rounds": args.rounds,
           "same_steps": True,
           "arms": {}}
    for name in names:
        r = np.array([b["run_s"] / a["run_s"]
                      for a, b in zip(runs["before"], runs[name], strict=True)])
        eff = [x["lane_efficiency"] for x in runs[name]]
        out["arms"][name] = {
            "event_share": ARMS[name][0], "drain_divisors": list(ARMS[name][1]),
            "median_run_ratio": float(np.median(r)), "min_run_ratio": float(r.min()),
            "max_run_ratio": float(r.max()), "min_lane_efficiency": min(eff),
            "max_lane_efficiency": max(eff), "runs": runs[name]}
        if not args.json:
            print(f"{name}: run / before median {np.median(r):.3f} (range "
                  f"{r.min():.3f}-{r.max():.3f}), lane efficiency {min(eff):.4f}-"
                  f"{max(eff):.4f} over {args.rounds} rounds")
    if args.json:
        print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
