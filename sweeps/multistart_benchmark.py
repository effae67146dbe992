"""The multi-start Newton search (`find_cycles`, `ultmodel fixed-point` without a
guess, `ultmodel tune` without `--z0`) with its starts in threads, one per CPU core
(the default), against one after the other (`threads=1`), in the same process on the
same starts: the library's default model (the paper's gains and set-point, (5.0,
0.087)), 64 wide starts (seed 0, as `ultmodel fixed-point`), Newton's program loaded
or compiled once before the rounds.

    python sweeps/multistart_benchmark.py [--starts 64] [--rounds 3] [--json]

The rounds alternate the order of the two arms; prints each run's wall time, the
median ratio (threads / one after the other) and whether every round gave the same
bits (NaNs of failed starts included) as the first."""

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

    from ultmodel_jax import compile_cache, cycles
    from ultmodel_jax.solver import with_defaults

    compile_cache.configure()
    p, s, t, opts = with_defaults(None, None, None, None)
    Z0 = cycles._wide_guesses(args.starts, p, s, np.random.default_rng(0))

    converged = None

    def run(threads):
        t0 = time.perf_counter()
        fps = cycles._solve_multi_newton(Z0, p, s, t, "apex", opts, 1e-11, 30,
                                         threads=threads)
        nonlocal converged
        converged = int(np.sum(np.asarray(fps.converged)))
        return time.perf_counter() - t0, [np.asarray(a) for a in
                                          jax.tree_util.tree_leaves(fps)]

    t0 = time.perf_counter()
    cycles._solve_multi_newton(Z0[:1], p, s, t, "apex", opts, 1e-11, 30)
    prepare_s = time.perf_counter() - t0
    threads = cycles._cpu_cores()
    arms = {"one after the other": 1, f"{threads} threads": None}
    times = {k: [] for k in arms}
    ref, same = None, True
    for r in range(args.rounds):
        for name in (list(arms) if r % 2 == 0 else list(arms)[::-1]):
            wall, leaves = run(arms[name])
            times[name].append(wall)
            ref = leaves if ref is None else ref
            same &= all(np.array_equal(a, b, equal_nan=True)
                        for a, b in zip(ref, leaves, strict=True))
            if not args.json:
                print(f"round {r}: {name}: {wall:.2f} s", flush=True)
    base, thr = times["one after the other"], times[f"{threads} threads"]
    ratios = [b / a for a, b in zip(base, thr, strict=True)]
    out = {"starts": args.starts, "cores": threads, "prepare_s": prepare_s,
           "one_after_the_other_s": base, "threads_s": thr,
           "ratio_median": float(np.median(ratios)), "ratio_min": min(ratios),
           "ratio_max": max(ratios), "converged": converged, "same_bits": bool(same),
           "jax": jax.__version__}
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{args.starts} starts on {threads} cores: threads / one after the other "
              f"{out['ratio_median']:.3f} (median; {min(ratios):.3f}-{max(ratios):.3f}), "
              f"same bits in every round: {same}; {converged} of them converged")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
