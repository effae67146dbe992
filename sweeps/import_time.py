"""Wall time of importing the package and what it stands on, each in a fresh process:
a command's cost before it does anything.

    python sweeps/import_time.py [--python PY ...] [--rounds N] [--json]

For each interpreter `PY` (default: this one; give two, e.g. two virtual environments
that differ in one dependency, for an A/B in one run) and each round, in turn (the
interpreters' order reversed every other round), a new process runs `import M` for
each module `M` below and reports its wall time, Python's start-up included. Printed:
the versions of numpy, ml_dtypes, jax and jaxlib each interpreter sees, then the
best and the median over the rounds per module.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

MODULES = ("numpy", "ml_dtypes", "jax", "ultmodel_jax", "ultmodel_jax.cli")
VERSIONS = ("import importlib.metadata as m; "
            "print(' '.join(f'{d}={m.version(d)}' for d in "
            "('numpy', 'ml_dtypes', 'jax', 'jaxlib')))")


def wall(python: str, module: str) -> float:
    t = time.perf_counter()
    subprocess.run([python, "-c", f"import {module}"], check=True)
    return time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", action="append", metavar="PY",
                    help="an interpreter to measure (repeatable; default: this one)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds (default 5)")
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    pythons = args.python or [sys.executable]
    versions = {py: subprocess.run([py, "-c", VERSIONS], check=True, capture_output=True,
                                   text=True).stdout.strip() for py in pythons}
    for py in pythons:
        print(f"{py}: {versions[py]}", flush=True)
    times = {py: {m: [] for m in MODULES} for py in pythons}
    for r in range(args.rounds):
        for py in (pythons if r % 2 == 0 else pythons[::-1]):
            for m in MODULES:
                times[py][m].append(wall(py, m))
        print(f"round {r + 1} of {args.rounds} done", flush=True)
    out = {"date": time.strftime("%Y-%m-%d"), "rounds": args.rounds, "interpreters": []}
    print(f"{'module':20s}" + "".join(f"  {'best':>6s} {'median':>6s}" for _ in pythons))
    for m in MODULES:
        cells = [(min(times[py][m]), statistics.median(times[py][m])) for py in pythons]
        print(f"{m:20s}" + "".join(f"  {b:6.2f} {md:6.2f}" for b, md in cells))
    for py in pythons:
        out["interpreters"].append({
            "python": py, "versions": versions[py],
            "wall_s": {m: [round(t, 3) for t in times[py][m]] for m in MODULES}})
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
