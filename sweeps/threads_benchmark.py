"""The cycle programs run side by side in threads, one per CPU core (the default),
against one after the other (`threads=1`), in the same process on the same work:

- the multi-start Newton search (`find_cycles`, `ultmodel fixed-point` without a
  guess, `ultmodel tune` without `--z0`): the library's default model (the paper's
  gains and set-point, (5.0, 0.087)), 64 wide starts (seed 0, as `ultmodel
  fixed-point`);
- the continuation over a grid (`continue_grid`, the figures' `sweep_stable`): the
  stable cycle at c = 3800 Nm/rad, d_VPP = 0.1 m, (2.5, 0.05), over the figures' 9 x 7
  grid (xd_c_des 2.3..2.7, l0_des 0.02..0.08).

    python sweeps/threads_benchmark.py [--starts 64] [--rounds 3] [--json]

The programs are loaded or compiled before the rounds; the rounds alternate the
order of the two arms. Prints each run's wall time, the median ratio (threads / one
after the other) and whether every run gave the same bits (NaNs of failed starts
and unreached grid points included) as the first."""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    import jax
    import numpy as np

    import ultmodel_jax as u
    from ultmodel_jax import compile_cache, cycles
    from ultmodel_jax.runner import cpu_cores
    from ultmodel_jax.solver import with_defaults
    from ultmodel_jax.starts import STABLE_GUESS

    compile_cache.configure()
    p, s, t, opts = with_defaults(None, None, None, None)
    Z0 = cycles._wide_guesses(args.starts, p, s, np.random.default_rng(0))
    p_st, s_st = u.Params(c=3800.0, d_vpp=0.1), u.Setpoints(2.5, 0.05)
    xs, ls = np.linspace(2.3, 2.7, 9), np.linspace(0.02, 0.08, 7)
    counts = {}

    def search(threads):
        fps = cycles._solve_multi_newton(Z0, p, s, t, "apex", opts, 1e-11, 30,
                                         threads=threads)
        counts["search: converged starts"] = int(np.sum(np.asarray(fps.converged)))
        return [np.asarray(a) for a in jax.tree_util.tree_leaves(fps)]

    def grid(threads):
        g = cycles.continue_grid(stable, xs, ls, p_st, s_st, threads=threads)
        counts["grid: points reached"] = int(g.converged.sum())
        return [g[v].values for v in sorted(g.data_vars)]

    t0 = time.perf_counter()
    cycles._solve_multi_newton(Z0[:1], p, s, t, "apex", opts, 1e-11, 30)
    stable = cycles.find_limit_cycle(p_st, s_st, z0=STABLE_GUESS)
    cycles.continue_grid(stable, xs[:2], ls[:2], p_st, s_st)
    prepare_s = time.perf_counter() - t0
    cores = cpu_cores()
    out = {"cores": cores, "starts": args.starts, "grid_shape": [len(xs), len(ls)],
           "prepare_s": prepare_s, "jax": jax.__version__}
    same = True
    for job, fn in (("search", search), ("grid", grid)):
        times = {1: [], None: []}
        ref = None
        for r in range(args.rounds):
            for threads in ((1, None) if r % 2 == 0 else (None, 1)):
                t0 = time.perf_counter()
                leaves = fn(threads)
                wall = time.perf_counter() - t0
                times[threads].append(wall)
                ref = leaves if ref is None else ref
                same &= all(np.array_equal(a, b, equal_nan=True)
                            for a, b in zip(ref, leaves, strict=True))
                if not args.json:
                    arm = "one after the other" if threads == 1 else f"{cores} threads"
                    print(f"{job}, round {r}: {arm}: {wall:.2f} s", flush=True)
        ratios = [b / a for a, b in zip(times[1], times[None], strict=True)]
        out[job] = {"one_after_the_other_s": times[1], "threads_s": times[None],
                    "ratio_median": float(np.median(ratios)), "ratio_min": min(ratios),
                    "ratio_max": max(ratios)}
        if not args.json:
            print(f"{job}: threads / one after the other {np.median(ratios):.3f} "
                  f"(median; {min(ratios):.3f}-{max(ratios):.3f})", flush=True)
    out.update(counts, same_bits=bool(same))
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{cores} cores; {counts}; the same bits in every run: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
