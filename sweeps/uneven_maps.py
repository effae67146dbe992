"""Step and rough-ground maps of a gait (docs/uneven.md), on the sweep engine.

    python sweeps/uneven_maps.py --preset upright_5.0_0.087 --out docs/uneven

From the preset's cycle apex (`x_c = 0`), with its gains and set-point:

1. steps to fall (100 steps) over a step of height `step_dh` (down < 0 < up) at
   position `step_x` (from the apex's hip to beyond the second touchdown);
2. the fraction of rough grounds that the gait survives for 100 steps, over the
   roughness `rough_sigma`, `--seeds` grounds (seeds 0, 1, ...) per value, pieces of
   `--length` m from `--rough-start` m on, with Wilson 95 % intervals.

Writes `steps_<preset>.png`, `rough_<preset>.png` and `uneven_<preset>.json` (the
numbers, the commands' settings and the wall times) into `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from ultmodel_jax.runner import use_all_cpu_cores


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="upright_5.0_0.087")
    ap.add_argument("--dh", default="-0.5:0.5:41", help="step heights (m)")
    ap.add_argument("--x", default="0.2:6.0:30", help="step positions (m)")
    ap.add_argument("--sigma", default="0.0025,0.005,0.01,0.02",
                    help="roughness values (m)")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--length", type=float, default=0.3)
    ap.add_argument("--rough-start", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", default="docs/uneven")
    a = ap.parse_args(argv)
    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import ultmodel_jax as u
    from ultmodel_jax import presets
    from ultmodel_jax.results import Result
    from ultmodel_jax.return_maps import apex_to_state
    from ultmodel_jax.uneven import wilson_interval

    pr = presets.get(a.preset)
    p, s = pr.params(u.Params()), u.Setpoints(*pr.setpoint)
    x0, phi = apex_to_state(jnp.asarray(pr.z))
    x0, phi = np.asarray(x0), float(phi)
    os.makedirs(a.out, exist_ok=True)
    report = {"preset": a.preset, "setpoint": list(pr.setpoint), "n_steps": a.steps,
              "command": "python sweeps/uneven_maps.py " + " ".join(
                  f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items())}

    t = time.perf_counter()
    ds, st = u.steps_to_fall({"step_dh": a.dh, "step_x": a.x}, p, s, state=x0,
                             phi_d0=phi, n_steps=a.steps, terrain="step:x=1,dh=0")
    report["steps_map"] = {"wall_s": time.perf_counter() - t, "stats": st.as_dict(),
                           "step_dh": ds.step_dh.values.tolist(),
                           "step_x": ds.step_x.values.tolist(),
                           "steps_to_fall": ds.steps_to_fall.values.tolist(),
                           "result": [[Result(int(c)).label for c in row]
                                      for row in ds.result.values]}
    sf = ds.steps_to_fall.values
    ok = sf >= a.steps
    dh = ds.step_dh.values
    def largest(sign):
        """The largest step (m) such that it and every smaller one of that sign on
        the grid survived at every position."""
        best = None
        for i in np.argsort(sign * dh):
            if sign * dh[i] < 0:
                continue
            if not ok[i].all():
                break
            best = float(sign * dh[i])
        return best

    report["steps_map"]["all_positions"] = {"step_down": largest(-1.0),
                                            "step_up": largest(1.0)}
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    im = ax.pcolormesh(ds.step_x.values, dh * 100, sf, shading="nearest",
                       cmap="viridis", vmin=0, vmax=a.steps)
    fig.colorbar(im, ax=ax, label=f"steps to fall (of {a.steps})")
    codes = ds.result.values
    for code, mark in ((Result.FOOT_HIT_STEP, "x"), (Result.TRUNK_TILT, "+")):
        i, j = np.nonzero(codes == code)
        if len(i):
            ax.scatter(ds.step_x.values[j], dh[i] * 100, marker=mark, s=10, c="w",
                       lw=0.6, label=Result(code).label)
    ax.axhline(0, color="w", lw=0.5)
    ax.set_xlabel("step position x (m), the run starts at the apex with x_c = 0")
    ax.set_ylabel("step height (cm), < 0 down")
    ax.set_title(f"{a.preset} at xd_c_des={pr.setpoint[0]}, l0_des={pr.setpoint[1]}: "
                 "one step in the ground", fontsize=9)
    ax.legend(loc="lower right", fontsize=7, framealpha=0.6)
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, f"steps_{a.preset}.png"), dpi=120)
    plt.close(fig)

    t = time.perf_counter()
    ds2, st2 = u.steps_to_fall(
        {"rough_sigma": a.sigma, "rough_seed": f"0:{a.seeds - 1}:{a.seeds}"}, p, s,
        state=x0, phi_d0=phi, n_steps=a.steps,
        terrain=f"rough:sigma=0.01,length={a.length},start={a.rough_start},"
                f"end={a.rough_start + 1.25 * (a.steps + 2) * 3.9}")
    surv = (ds2.steps_to_fall.values >= a.steps)
    rows = []
    for i, sg in enumerate(ds2.rough_sigma.values):
        k = int(surv[i].sum())
        lo, hi = wilson_interval(k, a.seeds)
        falls = {}
        for c in ds2.result.values[i][~surv[i]]:
            falls[Result(int(c)).label] = falls.get(Result(int(c)).label, 0) + 1
        rows.append({"sigma": float(sg), "survived": k, "seeds": a.seeds,
                     "probability": k / a.seeds, "interval": [lo, hi], "falls": falls,
                     "median_steps": float(np.median(ds2.steps_to_fall.values[i]))})
    report["rough"] = {"wall_s": time.perf_counter() - t, "stats": st2.as_dict(),
                       "length": a.length, "rows": rows}
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    sg = np.array([r["sigma"] for r in rows]) * 100
    pr_ = np.array([r["probability"] for r in rows])
    err = np.array([[r["probability"] - r["interval"][0],
                     r["interval"][1] - r["probability"]] for r in rows]).T
    ax.errorbar(sg, pr_, yerr=err, marker="o", capsize=3)
    med = [r["median_steps"] for r in rows]
    for x, y, m in zip(sg, pr_, med, strict=True):
        ax.annotate(f"median {m:.0f} steps", (x, y), textcoords="offset points",
                    xytext=(4, 6), fontsize=7)
    ax.set_xscale("log")
    ax.set_xticks(sg, [f"{v:g}" for v in sg])
    ax.minorticks_off()
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("roughness sigma (cm)")
    ax.set_ylabel(f"P(survive {a.steps} steps)")
    ax.set_title(f"{a.preset}: rough ground, pieces {a.length} m, {a.seeds} grounds "
                 "per value (95 % Wilson)", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, f"rough_{a.preset}.png"), dpi=120)
    plt.close(fig)
    with open(os.path.join(a.out, f"uneven_{a.preset}.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps({"all_positions": report["steps_map"]["all_positions"],
                      "steps_map_s": report["steps_map"]["wall_s"],
                      "rough_s": report["rough"]["wall_s"],
                      "rough": [(r["sigma"], r["survived"], r["interval"], r["falls"])
                                for r in rows]}, indent=1))


if __name__ == "__main__":
    main()
