"""Paired A/B of the sweep engine's pool program: `ultmodel_jax/engine.py` at a baseline
commit against this checkout's, in one process, alternating.

    python sweeps/engine_ab.py --baseline HEAD [--pairs 30] [--iterations 1000]
        [--lanes 256] [--json]

This project's machine drifts in speed within minutes (the full benchmark's figure
moved by 15 % between two runs of the same code), which hides a change of a few
percent. So both versions' pool programs are compiled in one process, on one CPU
device, and run one right after the other, `--pairs` times, each run `--iterations`
solver iterations of `pool_advance` over the benchmark's basin map (4 096 random
offsets around its stable cycle, `--lanes` lanes (default: the sweeps' default,
`runner.DEFAULT_LANES`), Dopri8 at rtol 1e-9 / atol 1e-10); the
ratio of each pair (this checkout / baseline) is robust to the slow drift. Prints
the median ratio and its quartiles (per iteration, and per accepted step, the figure
to read where the versions handle events at other times), and whether the two
pools' states after the first run are bit for bit the same. Only `engine.py` comes
from the baseline (run as a module of this checkout's package): the rest of the
package is this checkout's, so this compares changes to the engine module alone.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import types

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _baseline_module(commit: str):
    """`ultmodel_jax/engine.py` at `commit`, run as a module of this checkout's package
    (its relative imports resolve to it), without a file."""
    src = subprocess.run(["git", "-C", ROOT, "show", f"{commit}:ultmodel_jax/engine.py"],
                         check=True, capture_output=True, text=True).stdout
    mod = types.ModuleType("ultmodel_jax._engine_baseline")
    mod.__package__ = "ultmodel_jax"
    sys.modules[mod.__name__] = mod  # (dataclasses look their module up there)
    exec(compile(src, f"{commit}:ultmodel_jax/engine.py", "exec"), mod.__dict__)
    return mod


CELLS = 4096  # the A/B workload's cells


def random_cells(E, m: int = CELLS):
    """The A/B workload: `m` random start offsets (initial height +-0.04 m, forward
    speed +-0.4 m/s; seed 0) around the benchmark's stable cycle (docs/cycles.md), as
    `E.Cells` of the engine module `E`, with the solver options (Dopri8 at rtol 1e-9 /
    atol 1e-10). Shared by `sweeps/event_slots_ab.py`."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from workload import stable_cycle

    from ultmodel_jax.params import Thresholds
    from ultmodel_jax.runner import solver_options

    p, s, _, x_star, phi = stable_cycle()
    rng = np.random.default_rng(0)
    x0 = np.tile(x_star, (m, 1))
    x0[:, 1] += rng.uniform(-0.04, 0.04, m)
    x0[:, 5] += rng.uniform(-0.4, 0.4, m)

    def rows(tree):
        return jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(jnp.asarray(a), (m,) + jnp.shape(a)), tree)

    cells = E.Cells(rows(p), rows(s), rows(Thresholds()), jnp.asarray(x0),
                    jnp.full((m,), float(phi)), jnp.ones((m,), bool))
    return cells, solver_options("Dopri8", 1e-9, 1e-10)


def whole_queue(E, cells):
    """Every cell of `cells` as one queue of the engine module `E` (what
    `engine.run_pool` builds). Shared by the scripts that run `pool_advance` directly."""
    import jax.numpy as jnp

    m = cells.x0.shape[0]
    return E.Queue(cells, jnp.arange(m, dtype=jnp.int32), jnp.asarray(m, jnp.int32),
                   jnp.asarray(False))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="HEAD", help="git commit of the baseline engine")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--lanes", type=int, default=None,
                    help="lanes (default: runner.DEFAULT_LANES)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1 "
                                       "--xla_cpu_prefer_vector_width=512")
    import jax
    import numpy as np

    from ultmodel_jax import engine
    from ultmodel_jax.runner import DEFAULT_LANES

    base = _baseline_module(args.baseline)
    m, lanes = CELLS, args.lanes or DEFAULT_LANES

    def program(E):
        cells, opts = random_cells(E)

        def run(c):
            pool = E.pool_init(c, lanes, opts)
            pool, fin = E.pool_advance(pool, whole_queue(E, c), 100, args.iterations,
                                       opts)
            return pool.packed, fin.n, pool.stats.accepted_steps

        return jax.jit(run), cells

    (f0, c0), (f1, c1) = program(base), program(engine)
    t = time.perf_counter()
    out0 = jax.block_until_ready(f0(c0))
    out1 = jax.block_until_ready(f1(c1))
    compile_s = time.perf_counter() - t
    same = all(np.array_equal(np.asarray(out0[0][g]), np.asarray(out1[0][g]),
                              equal_nan=True) for g in out0[0])
    t_base, t_this = [], []
    for _ in range(args.pairs):
        for f, c, ts in ((f0, c0, t_base), (f1, c1, t_this)):
            t = time.perf_counter()
            jax.block_until_ready(f(c))
            ts.append(time.perf_counter() - t)
    t_base, t_this = np.array(t_base), np.array(t_this)
    r = t_this / t_base
    # per accepted step: the figure where the versions handle events at other times
    # (other event slots: the pools' states then differ after a fixed iteration count)
    acc = (int(out0[2]), int(out1[2]))
    r_acc = r * acc[0] / acc[1]
    out = {
        "baseline": args.baseline,
        "pairs": args.pairs,
        "iterations": args.iterations,
        "lanes": lanes,
        "cells": m,
        "pools_bit_equal": bool(same),
        "ratio_median": float(np.median(r)),
        "ratio_q25": float(np.quantile(r, 0.25)),
        "ratio_q75": float(np.quantile(r, 0.75)),
        "us_per_iteration_baseline": float(1e6 * np.median(t_base) / args.iterations),
        "us_per_iteration_this": float(1e6 * np.median(t_this) / args.iterations),
        "accepted_steps_baseline": acc[0],
        "accepted_steps_this": acc[1],
        "per_accepted_step_ratio_median": float(np.median(r_acc)),
        "compile_and_first_runs_s": compile_s,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:34s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
