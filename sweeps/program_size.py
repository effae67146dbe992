"""Size and compile time of the sweep engine's pool program (`engine.pool_advance`).

    python sweeps/program_size.py [--lanes 512] [--json]

Lowers and compiles the program a default `ultmodel sweep` runs, on one CPU device,
with the caches off, and prints the number of StableHLO operations, the seconds spent
tracing and lowering and the seconds spent in XLA's compile. The compile time of a
cold sweep follows the program's size; this script measures it without running a
sweep.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lanes", type=int, default=512, help="lanes per device")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1 "
                                       "--xla_cpu_prefer_vector_width=512")
    from ultmodel_jax import compile_cache

    compile_cache.configure(None)
    import ultmodel_jax as u
    from ultmodel_jax import runner
    from ultmodel_jax.sweep import steps_to_fall

    seen = {}

    def measure(name, jitted, call_args, device, *_, **__):
        t0 = time.perf_counter()
        lowered = jitted.lower(*call_args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        ops = len(re.findall(r"\b(?:stablehlo|chlo)\.[a-z_]+", lowered.as_text()))
        seen[name] = {"stablehlo_ops": ops, "trace_lower_s": round(t1 - t0, 2),
                      "compile_s": round(t2 - t1, 2)}
        return compiled, False

    runner.compile_cache.compile_program = measure
    steps_to_fall({"xd_c_des": [2.0, 3.0], "l0_des": [0.05, 0.1]}, u.Params(),
                  n_steps=3, lanes=args.lanes)
    out = {"lanes": args.lanes, **{k: seen[k] for k in ("pool_init", "pool_advance")}}
    if args.json:
        print(json.dumps(out))
    else:
        for k in ("pool_init", "pool_advance"):
            d = out[k]
            print(f"{k}: {d['stablehlo_ops']} StableHLO operations, traced and lowered "
                  f"in {d['trace_lower_s']} s, compiled in {d['compile_s']} s")


if __name__ == "__main__":
    main()
