"""Wall time of the README's commands from a cold and from a warm compilation cache,
for this checkout and (optionally) an earlier commit measured in the same run.

    python sweeps/startup_benchmark.py [--baseline REV] [--tune] [--json]

Each version runs in its own fresh cache folder (`ULTMODEL_CACHE_DIR`), each command
as a new process (`python -m ultmodel_jax ...` of that version's folder, Python
start-up included), in this order: the default sweep (cold, then warm), a sweep of
another grid and other values (warm), the README's fixed-point command (cold, then
warm: the caches filled by the first run), a fixed-point at other values (warm), the
bare `fixed-point` (the multi-start search on defaults, warm) and,
with `--tune`, the default `tune` (cold) and a `tune` at a new set-point (warm).
`--baseline REV`: the same for `git archive REV` of this repository, run from a
temporary folder, one version right after the other.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
Z0 = "[1.1352, 0.1553, 0.0616, 0.2452, 1.0187, 1.3762, 2.0665, 0.3121, 1.4462]"
FP = ["fixed-point", "--xd-des", "2.5", "--l0-des", "0.05", "--set", "c=3800",
      "--set", "d_vpp=0.1", "--z0", Z0]
COMMANDS = [
    ("sweep, cold", ["sweep", "--out", "s.nc", "--no-progress"]),
    ("sweep, warm", ["sweep", "--out", "s.nc", "--no-progress"]),
    ("sweep of another grid and values, warm",
     ["sweep", "--xd-des", "2:6:11", "--l0-des", "0.01:0.15:7", "--set", "c=3000",
      "--out", "s2.nc", "--no-progress"]),
    ("fixed-point, cold", FP),
    ("fixed-point, warm", FP),
    ("fixed-point at other values, warm",
     FP[:1] + ["--xd-des", "2.45", "--l0-des", "0.05", "--set", "c=3790", "--set",
               "d_vpp=0.1", "--z0", Z0]),
    ("fixed-point, no guess (64 starts), warm", ["fixed-point"]),
]
TUNE = [
    ("tune, cold", ["tune", "--json"]),
    ("tune at a new set-point, warm", ["tune", "--xd-des", "4.8", "--l0-des", "0.087",
                                       "--json"]),
]


# runs `python -m ultmodel_jax` from the folder `sys.argv[1]`: an editable install's
# import hook would otherwise find the installed checkout first, whatever the path says
LAUNCH = """import runpy, sys
src = sys.argv.pop(1)
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
sys.path.insert(0, src)
import ultmodel_jax
assert ultmodel_jax.__file__.startswith(src), ultmodel_jax.__file__
runpy.run_module("ultmodel_jax", run_name="__main__", alter_sys=True)
"""


def run_version(src: str, commands, work: str) -> list[dict]:
    cache = tempfile.mkdtemp(prefix="ultmodel-bench-cache-", dir=work)
    env = {**os.environ, "ULTMODEL_CACHE_DIR": cache}
    env.pop("ULTMODEL_NO_CACHE", None)
    env.pop("XLA_FLAGS", None)
    rows = []
    for label, argv in commands:
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-c", LAUNCH, src, *argv], cwd=work,
                           env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
        last = (p.stdout.strip().splitlines() or [""])[-1] if "--json" not in argv \
            else ""
        rows.append({"command": label, "argv": argv, "wall_s": round(wall, 2),
                     "exit": p.returncode, "last_line": last[:160]})
        print(f"  {label:42s} {wall:7.1f} s  (exit {p.returncode})", flush=True)
        if p.returncode not in (0, 3):
            print(p.stderr[-2000:], file=sys.stderr)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", metavar="REV",
                    help="an earlier commit to measure in the same run")
    ap.add_argument("--tune", action="store_true", help="also time `ultmodel tune`")
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end")
    args = ap.parse_args(argv)
    commands = COMMANDS + (TUNE if args.tune else [])
    out = {"date": time.strftime("%Y-%m-%d"), "versions": {}}
    with tempfile.TemporaryDirectory(prefix="ultmodel-bench-") as work:
        versions = [("this checkout", ROOT)]
        if args.baseline:
            src = os.path.join(work, "baseline")
            os.makedirs(src)
            archive = subprocess.run(["git", "-C", ROOT, "archive", args.baseline],
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", src], input=archive, check=True)
            versions.append((f"baseline {args.baseline}", src))
        for name, src in versions:
            print(f"{name}:", flush=True)
            out["versions"][name] = run_version(src, commands, work)
    if len(versions) == 2:
        a, b = (out["versions"][n] for n, _ in versions)
        print("ratio baseline / this checkout:")
        for ra, rb in zip(a, b, strict=True):
            print(f"  {ra['command']:42s} {rb['wall_s'] / ra['wall_s']:6.2f}x")
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
