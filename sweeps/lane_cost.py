"""The sweep engine's cost per solver iteration against the lane count: the pool's
program (`engine.pool_advance`) on every CPU device at once, all lanes busy (cells
near the benchmark's stable cycle, Dopri8 at rtol 1e-9 / atol 1e-10).

    python sweeps/lane_cost.py [--lanes 16,32,64,128,256,512] [--iterations 600]

For each lane count: milliseconds per iteration (each device runs its own pool; the
wall time of `--iterations` iterations minus that of 10, best of 3) and microseconds
per lane-iteration. The lane count a drained pool shrinks into, and the default lanes
per device, are chosen from these figures (docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lanes", default="16,32,64,128,256,512")
    ap.add_argument("--iterations", type=int, default=600)
    args = ap.parse_args(argv)
    from ultmodel_jax.runner import solver_options, use_all_cpu_cores

    use_all_cpu_cores()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ultmodel_jax import engine
    from ultmodel_jax.params import Thresholds

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from engine_ab import whole_queue
    from workload import stable_cycle

    p, s, _, x_star, phi = stable_cycle()
    opts = solver_options("Dopri8", 1e-9, 1e-10)
    devs = jax.local_devices()
    its = args.iterations
    for lanes in (int(v) for v in args.lanes.split(",")):
        rng = np.random.default_rng(0)
        x0 = np.tile(x_star, (lanes, 1))
        x0[:, 1] += rng.uniform(-0.004, 0.004, lanes)  # near the cycle: all run on
        x0[:, 5] += rng.uniform(-0.04, 0.04, lanes)

        def rows(tree, m=lanes):
            return jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(jnp.asarray(a), (m,) + jnp.shape(a)), tree)

        cells = engine.Cells(rows(p), rows(s), rows(Thresholds()), jnp.asarray(x0),
                             jnp.full((lanes,), float(phi)), jnp.ones((lanes,), bool))

        def run(c, it, lanes=lanes):
            pool = engine.pool_init(c, lanes, opts)
            pool, _ = engine.pool_advance(pool, whole_queue(engine, c), 1000, it, opts)
            return pool.stats.busy_lane_iterations

        f = jax.jit(run)
        cs = [jax.device_put(cells, d) for d in devs]

        def on_all(n, f=f, cs=cs):
            return jax.block_until_ready(
                [f(c, jax.device_put(jnp.asarray(n, jnp.int32), d))
                 for c, d in zip(cs, devs, strict=True)])

        on_all(10)  # (compiles)
        best = np.inf
        for _ in range(3):
            t = time.perf_counter()
            busy = on_all(its)
            dt = time.perf_counter() - t
            t = time.perf_counter()
            on_all(10)
            best = min(best, (dt - (time.perf_counter() - t)) / (its - 10))
        print(f"lanes {lanes:5d}  {1e3 * best:.3f} ms per iteration  "
              f"{1e6 * best / lanes:.3f} us per lane-iteration  "
              f"busy {int(busy[0]) / (lanes * its):.3f}", flush=True)


if __name__ == "__main__":
    main()
