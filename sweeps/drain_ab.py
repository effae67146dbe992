"""Paired A/B of the runner's end of a sweep, in one process, alternating: this
checkout's schedule (`runner.fair_take`, `runner.DEFAULT_LANES` lanes per device)
against the one before it (every device keeps a full queue, 512 lanes), and the fair
take with 512 lanes (`fair512`, the lane count's share), on the benchmark's full
preset (64 x 64 basin map, 100 steps, Dopri8 at rtol 1e-9 / atol 1e-10).

    python sweeps/drain_ab.py [--pairs 5] [--json]

The machine drifts in speed within minutes, so the arms run one right after the
other (the order alternating) and the ratio of each round's wall times (arm /
before) is the figure; prints its median and range for `this` and `fair512`, each
run's lane efficiency and shrinks, and checks that all give the same steps to fall.
All use this checkout's programs (the first round compiles or loads them and is not
counted)."""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from ultmodel_jax import runner
    from ultmodel_jax.runner import use_all_cpu_cores

    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure(xla=False)
    import numpy as np
    from workload import basin_axes, stable_cycle

    from ultmodel_jax.sweep import steps_to_fall

    p, s, _, x_star, phi_star = stable_cycle()
    axes = basin_axes(64)
    fair = runner.fair_take
    arms = {"before": (lambda remaining, devices, queue: min(queue, remaining), 512),
            "fair512": (fair, 512), "this": (fair, runner.DEFAULT_LANES)}
    runs = {k: [] for k in arms}
    ref = None
    for i in range(args.pairs + 1):
        for name in (tuple(arms) if i % 2 == 0 else tuple(arms)[::-1]):
            take, lanes = arms[name]
            runner.fair_take = take
            t = time.perf_counter()
            ds, st = steps_to_fall(axes, p, s, state=x_star, phi_d0=phi_star,
                                   n_steps=100, lanes=lanes)
            wall = time.perf_counter() - t
            sf = ds.steps_to_fall.values
            ref = sf.copy() if ref is None else ref
            if not np.array_equal(sf, ref):
                raise SystemExit("the two schedules gave other steps to fall")
            d = st.as_dict()
            row = {"wall_s": wall, "lanes": lanes, "lane_efficiency": d["lane_efficiency"],
                   "shrinks": d["shrinks"], "us_per_lane_hop": 1e6 * wall / d["hops"]}
            if i:  # (the first pair compiles or loads the programs)
                runs[name].append(row)
            if not args.json:
                print(f"{i} {name:7s} lanes {lanes:4d} wall {wall:6.2f} s  "
                      f"efficiency {d['lane_efficiency']:.3f}  shrinks {d['shrinks']}",
                      flush=True)
    runner.fair_take = fair
    def ratio(arm):
        return np.array([b["wall_s"] / a["wall_s"]
                         for a, b in zip(runs["before"], runs[arm], strict=True)])

    r, r512 = ratio("this"), ratio("fair512")
    out = {"pairs": args.pairs, "median_wall_ratio": float(np.median(r)),
           "min_wall_ratio": float(r.min()), "max_wall_ratio": float(r.max()),
           "median_wall_ratio_fair512": float(np.median(r512)),
           "runs": runs, "same_steps": True}
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for name, x in (("this", r), ("fair512", r512)):
            print(f"wall {name} / before: median {np.median(x):.3f} "
                  f"(range {x.min():.3f}-{x.max():.3f}) over {args.pairs} rounds")


if __name__ == "__main__":
    main()
