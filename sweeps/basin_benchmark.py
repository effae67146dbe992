"""Basin fractions of many cycles: one batched run of the sweep engine against the
cycles one after the other, measured in the same run (warm programs for both).

    python sweeps/basin_benchmark.py [--copies 2] [--lanes 512]

Cycles: the certified presets (`presets.PRESETS` with a set-point), `--copies` times
each. Prints JSON: wall seconds of each way, their ratio, and that the fractions agree.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ultmodel_jax.runner import use_all_cpu_cores


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=2)
    ap.add_argument("--lanes", type=int, default=512)
    args = ap.parse_args(argv)
    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off
    import jax

    from ultmodel_jax.params import Params, Setpoints
    from ultmodel_jax.perturbation import basin_fraction, basin_fractions
    from ultmodel_jax.presets import PRESETS

    names = [n for n, p in PRESETS.items() if p.setpoint is not None] * args.copies
    cycles = [(np.asarray(PRESETS[n].z), Params.preset(n), Setpoints(*PRESETS[n].setpoint))
              for n in names]
    t = time.perf_counter()
    basin_fraction(*cycles[0], lanes=args.lanes)  # programs loaded (or compiled)
    warm = time.perf_counter() - t
    t = time.perf_counter()
    batch = basin_fractions(cycles, lanes=args.lanes)
    t_batch = time.perf_counter() - t
    t = time.perf_counter()
    one = [basin_fraction(*c, lanes=args.lanes) for c in cycles]
    t_one = time.perf_counter() - t
    print(json.dumps({
        "cycles": len(cycles), "starts": 125 * len(cycles), "lanes": args.lanes,
        "devices": len(jax.local_devices()), "first_call_s": round(warm, 1),
        "batched_s": round(t_batch, 1), "one_by_one_s": round(t_one, 1),
        "speedup": round(t_one / t_batch, 2),
        "equal": bool(np.array_equal(batch, np.asarray(one))),
        "fractions": dict(zip(names[:len(names) // args.copies],
                              [float(f) for f in batch], strict=False))}))


if __name__ == "__main__":
    main()
