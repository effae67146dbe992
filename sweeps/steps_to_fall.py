"""Steps-to-fall map over (xd_c_des, l0_des) (paper Fig. "sweep"), as a script.

Thin over `ultmodel sweep` / `ultmodel plot-sweep`: same options, e.g.

    python sweeps/steps_to_fall.py --xd-des 2:7:26 --l0-des 0:0.2:21 --out sweep.nc
    python sweeps/steps_to_fall.py --out sweep.nc --png sweep.png

Rerunning the same command after an interruption resumes from the saved cells.
"""

import sys

from ultmodel_jax.cli import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    png = None
    if "--png" in argv:
        i = argv.index("--png")
        png = argv[i + 1]
        del argv[i:i + 2]
    code = main(["sweep", *argv])
    if code == 0 and png:
        out = argv[argv.index("--out") + 1] if "--out" in argv else "sweep.nc"
        code = main(["plot-sweep", out, "--out", png])
    sys.exit(code)
