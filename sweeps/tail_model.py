"""How much of a sweep's idle lane time the order of its cells could save: the end of
a sweep, modelled on the benchmark's full preset.

Runs the full preset once (`sweeps/benchmark.py`'s 64 x 64 basin map, 100 steps,
Dopri8 at rtol 1e-9 / atol 1e-10), takes each cell's simulated time `t_end` as its
length (a lane's iterations grow with it), and replays the runner's schedule on a
model: one pool of `--lanes` lanes (the runner's two devices of 256 end together, so
one pool of 512) that takes the next cell of the queue whenever a run ends. Orders of
the queue compared: as the runner takes them (row-major cell ids); random; the last
`--tail` cells longest first (an oracle: their true lengths), and the same with each
length guessed from the finished cells around it in the grid (the mean over the 3 x 3
neighbourhood, known at the time of the reordering). For each: the model's makespan
against the ideal (all lane time busy) and its lane efficiency (busy / lanes x
makespan; the engine's figure also counts the lanes that wait for the event path,
which the model does not have).

    python sweeps/tail_model.py [--lanes 512] [--tail 2048] [--json]

A cell's results do not depend on the order (tests), so any order is free to choose:
the question is only whether one shortens the tail."""

from __future__ import annotations

import argparse
import heapq
import json
import os
import sys
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def replay(length, order, lanes, tail=None, guess=None):
    """(makespan, lane efficiency) of the queue `order` on `lanes` lanes; with `tail`,
    once `tail` cells are left they are sorted longest first by `guess(pending,
    finished)` (numpy arrays of cell ids and a finished mask)."""
    import numpy as np

    pend = list(order)[::-1]  # (popped from the end, as the runner's)
    t, busy, sorted_ = 0.0, 0.0, tail is None
    finished = np.zeros(len(length), bool)
    running = []
    for _ in range(min(lanes, len(pend))):
        i = pend.pop()
        heapq.heappush(running, (length[i], i))
    while running:
        t, i = heapq.heappop(running)
        finished[i] = True
        busy += length[i]
        if not sorted_ and len(pend) <= tail:
            sorted_ = True
            g = guess(np.asarray(pend), finished)
            pend = [pend[k] for k in np.argsort(g, kind="stable")]
        if pend:
            j = pend.pop()
            heapq.heappush(running, (t + length[j], j))
    return t, busy / (lanes * t)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lanes", type=int, default=512)
    ap.add_argument("--tail", type=int, default=2048)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from ultmodel_jax.runner import use_all_cpu_cores

    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure(xla=False)
    import numpy as np
    from workload import basin_axes, stable_cycle

    from ultmodel_jax.sweep import steps_to_fall

    p, s, _, x_star, phi_star = stable_cycle()
    ds, st = steps_to_fall(basin_axes(64), p, s, state=x_star, phi_d0=phi_star,
                           n_steps=100)
    shape = ds.t_end.shape
    length = ds.t_end.values.ravel().astype(float)

    def oracle(pend, finished):
        return length[pend]

    def neighbours(pend, finished):
        grid = np.where(finished, length, np.nan).reshape(shape)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # (an all-NaN window)
            mean = np.nanmean(grid)
            out = []
            for c in pend:
                a, b = np.unravel_index(c, shape)
                w = grid[max(a - 1, 0):a + 2, max(b - 1, 0):b + 2]
                out.append(np.nanmean(w) if np.isfinite(w).any() else mean)
        return np.asarray(out)

    n = length.size
    ideal = length.sum() / args.lanes
    rows = {}
    for name, order, tail, guess in (
            ("as run (row-major)", np.arange(n), None, None),
            ("random", np.random.default_rng(0).permutation(n), None, None),
            (f"last {args.tail} longest first (oracle)", np.arange(n), args.tail, oracle),
            (f"random, last {args.tail} longest first (oracle)",
             np.random.default_rng(0).permutation(n), args.tail, oracle),
            (f"random, last {args.tail} longest first (guessed from neighbours)",
             np.random.default_rng(0).permutation(n), args.tail, neighbours)):
        m, e = replay(length, order, args.lanes, tail, guess)
        rows[name] = {"makespan_over_ideal": m / ideal, "lane_efficiency": e}
    out = {"lanes": args.lanes, "tail": args.tail, "cells": n,
           "longest_over_ideal_makespan": float(length.max() / ideal),
           "engine_lane_efficiency": st.lane_efficiency,
           "engine_waiting_fraction": st.waiting_fraction, "orders": rows}
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(f"{n} cells on {args.lanes} lanes; the longest run is "
          f"{out['longest_over_ideal_makespan']:.3f} of the ideal makespan; the engine's "
          f"own run: lane efficiency {st.lane_efficiency:.3f}, waiting "
          f"{st.waiting_fraction:.3f}")
    for name, r in rows.items():
        print(f"  {name:58s} makespan {r['makespan_over_ideal']:.3f} of ideal, "
              f"lane efficiency {r['lane_efficiency']:.3f}")


if __name__ == "__main__":
    main()
