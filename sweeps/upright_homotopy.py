"""Posture homotopy: carry a certified lean-back gait towards an upright trunk.

Start: a tuning result (`ultmodel tune --json` output, e.g.
`docs/tuning/tune_screen_5.0_0.087.json`): its gains and cycle. Three modes, each
written so that one mode's JSON output is the next mode's start:

- `linear`: `--stages` stages; at stage j of n the posture band moves linearly from
  the start cycle's own posture (mean, minimum) to the target band (mean 0 to 15 deg,
  inclination over the cycle -10 to 30 deg); at each stage `tune_gains` re-tunes all
  seven controller parameters (`--objective`, default
  `stability,speed=10,margin=0.1,posture=1`, at most 400
  steps, step size `--learning-rate`, default 0.05) until max |lambda| <= 0.9, speed
  within 2 % and the exact posture inside that stage's band; it stops at the first
  stage that does not get there.
- `bound`: from stage `--stage` of a `linear` output, the mean band is the target's
  and the lower bound of the inclination rises by 1 deg per stage up to -10 deg (at
  most 300 steps per stage, step size `--learning-rate`, default 0.01); it stops at
  the first stage that does not converge.
- `pareto`: from stage `--stage` of a `linear` or `bound` output, for each lower bound
  of `--bounds` (deg) in turn, `--steps` tuning steps (no early stop) from where the
  previous bound ended; the best max |lambda| among the accepted steps whose speed is
  within 2 % and whose exact posture is inside the band: the stability margin reached
  at that bound. `--over min` bounds the inclination over the cycle from below (mean
  0 to 15 deg), `--over mean` the mean (the excursions free).

`linear` and `bound` end with the last converged stage's cycle (or the start's)
re-verified independently:
Newton from scratch (`find_limit_cycle`), its mean speed, posture, and 100 steps
simulated from its apex lowered by 7.5 % (`perturbation.survival_check`).

    python sweeps/upright_homotopy.py linear --start TUNE.json --out a.json
    python sweeps/upright_homotopy.py bound --start TUNE.json --from a.json \
        --stage 3 --out b.json
    python sweeps/upright_homotopy.py pareto --start TUNE.json --from a.json \
        --stage 1 --bounds=-20,-18,-16,-14,-13,-12,-11,-10 --out c.json

    python sweeps/upright_homotopy.py plot --from c.json[,d.json] --out pareto.png

(`TUNE.json`: e.g. `docs/tuning/tune_screen_5.0_0.087.json`.)
"""

from __future__ import annotations

import argparse
import json
import math
import time

GAINS = ("c", "b", "K", "phi0", "d_vpp", "delta", "b_leg")
OBJECTIVE = "stability,speed=10,margin=0.1,posture=1"


def _model(start, stage_file=None, stage=None):
    import numpy as np

    from ultmodel_jax.params import Params, Setpoints, with_values

    d = json.load(open(start))
    p, s, _ = with_values(Params(), Setpoints(), **d["values_after"])
    z = np.asarray(d["z_after"])
    if stage_file is not None:
        st = json.load(open(stage_file))["stages"][stage]
        p, s, _ = with_values(p, s, **st["gains"])
        z = np.asarray(st["z"])
    return p, s, z


def _stage_record(band, res):
    return {"band": band.as_json(), "converged": res.converged, "reason": res.reason,
            "steps": len(res.history), "rho": res.cycle_after.spectral_radius,
            "speed": res.speed_after, "posture": res.posture_after.as_json(),
            "gains": res.values_after, "z": res.cycle_after.z.tolist(),
            "seconds": res.seconds}


def _verify(p, s, z):
    from ultmodel_jax.cycles import find_limit_cycle
    from ultmodel_jax.perturbation import survival_check
    from ultmodel_jax.posture import PostureBand
    from ultmodel_jax.tuning import cycle_speed

    c = find_limit_cycle(p, s, z0=z)
    return {"gains": {g: float(getattr(p, g)) for g in GAINS}, "z": c.z.tolist(),
            "residual": c.residual, "rho": c.spectral_radius,
            "multipliers": [[m.real, m.imag] for m in c.multipliers],
            "speed": cycle_speed(c.z, p, s), "posture": c.posture.as_json(),
            "check": survival_check(c.z, p, s, fraction=0.075, n_steps=100),
            "in_band": PostureBand().contains(c.posture)}


def _progress(t0, every):
    def prog(h):
        if h.iteration % every == 0 or not h.accepted:
            print(f"  {time.time() - t0:6.0f}s {h.iteration:4d} {h.reason[:30]:30s} "
                  f"obj {h.objective:8.4f} rho {h.spectral_radius:.4f} v {h.speed:.3f}",
                  flush=True)
    return prog


def linear(args):
    from ultmodel_jax.cycles import find_limit_cycle
    from ultmodel_jax.posture import PostureBand

    p, s, z = _model(args.start)
    c0 = find_limit_cycle(p, s, z0=z)
    po0 = c0.posture
    print("start", c0.spectral_radius, po0.degrees(), flush=True)
    target = PostureBand()
    t0 = time.time()
    log = {"start": {"gains": {g: float(getattr(p, g)) for g in GAINS}, "z": c0.z.tolist(),
                     "rho": c0.spectral_radius, "posture": po0.as_json()}, "stages": []}
    n = args.stages
    bands = []
    for j in range(1, n + 1):
        a = j / n
        band = PostureBand(
            mean_min=(1 - a) * min(float(po0.mean_theta), 0.0) + a * target.mean_min,
            mean_max=target.mean_max,
            theta_min=((1 - a) * min(float(po0.min_theta), target.theta_min)
                       + a * target.theta_min),
            theta_max=max(target.theta_max, float(po0.max_theta)))
        bands.append((f"stage {j}/{n}", band))
    return _staged(args, log, bands, p, s, z, max_iterations=400,
                   learning_rate=args.learning_rate or 0.05, every=10, t0=t0,
                   best_rho=False)


def _staged(args, log, bands, p, s, z, *, max_iterations, learning_rate, every, t0,
            best_rho):
    """Tune through `bands` (`(label, PostureBand)`) in turn, each from the cycle the
    one before converged to; stop at the first that does not converge. Returns `(log,
    params, setpoints, z)` of the last converged stage (or the start)."""
    from ultmodel_jax.tuning import Objective, tune_gains

    for label, band in bands:
        ob = Objective.parse(args.objective, posture_band=band)
        res = tune_gains(p, s, z0=z, gains=GAINS, objective=ob,
                         max_iterations=max_iterations, learning_rate=learning_rate,
                         progress=_progress(t0, every))
        print(f"{label}: {res.reason}, {len(res.history)} steps, rho "
              f"{res.cycle_after.spectral_radius:.4f}, v {res.speed_after:.3f}, posture "
              f"{res.posture_after.degrees()}", flush=True)
        rec = _stage_record(band, res)
        if best_rho:
            rec["best_rho"] = min([h.spectral_radius for h in res.history if h.accepted]
                                  or [math.nan])
        log["stages"].append(rec)
        json.dump(log, open(args.out, "w"), indent=1)
        if not res.converged:
            print("stage did not converge; stopping", flush=True)
            break
        p, s, z = res.params, res.setpoints, res.cycle_after.z
    return log, p, s, z


def bound(args):
    import numpy as np

    from ultmodel_jax.cycles import find_limit_cycle
    from ultmodel_jax.posture import PostureBand

    p, s, z = _model(args.start, args.from_, args.stage)
    c0 = find_limit_cycle(p, s, z0=z)
    print("start", c0.spectral_radius, c0.posture.degrees(), flush=True)
    t0 = time.time()
    log = {"from_stage": args.stage, "lr": args.learning_rate or 0.01, "stages": []}
    lo0 = math.degrees(float(c0.posture.min_theta))
    bounds = list(np.arange(math.floor(lo0) + 1, -10.0 + 1e-9, 1.0))
    if not bounds or bounds[-1] != -10.0:
        bounds.append(-10.0)
    target = PostureBand()
    bands = [(f"bound min>={b:.1f}",
              PostureBand(mean_min=0.0, mean_max=target.mean_max,
                          theta_min=math.radians(b), theta_max=target.theta_max))
             for b in bounds]
    return _staged(args, log, bands, p, s, z, max_iterations=300,
                   learning_rate=args.learning_rate or 0.01, every=20, t0=t0,
                   best_rho=True)


def pareto(args):
    from ultmodel_jax.posture import PostureBand
    from ultmodel_jax.tuning import Objective, tune_gains

    p, s, z = _model(args.start, args.from_, args.stage)
    xd = float(s.xd_c_des)
    n = args.steps
    out = {"lr": args.learning_rate or 0.01, "steps": n, "over": args.over, "points": []}
    t0 = time.time()
    for b in [float(v) for v in args.bounds.split(",")]:
        if args.over == "min":
            band = PostureBand(mean_min=0.0, mean_max=math.radians(15),
                               theta_min=math.radians(b), theta_max=math.radians(30))
        else:  # the mean at least b deg, the excursions free (-40 .. 60 deg)
            band = PostureBand(mean_min=math.radians(b),
                               mean_max=math.radians(max(15.0, b)),
                               theta_min=math.radians(-40), theta_max=math.radians(60))
        ob = Objective.parse(args.objective, posture_band=band)
        res = tune_gains(p, s, z0=z, gains=GAINS, objective=ob, iterations=n,
                         learning_rate=args.learning_rate or 0.01, target_radius=0.0)
        ok = [(h.spectral_radius, i) for i, h in enumerate(res.history)
              if h.accepted and abs(h.speed / xd - 1) <= 0.02
              and band.mean_min <= h.posture["mean_theta"] <= band.mean_max
              and h.posture["min_theta"] >= band.theta_min
              and h.posture["max_theta"] <= band.theta_max]
        best = min(ok) if ok else (math.nan, -1)
        out["points"].append({
            "bound_deg": b, "band": band.as_json(), "best_rho": best[0],
            "n_feasible": len(ok),
            "best_step": best[1], "final_rho": res.cycle_after.spectral_radius,
            "best_values": res.history[best[1]].values if ok else None,
            "best_posture": res.history[best[1]].posture if ok else None,
            "best_speed": res.history[best[1]].speed if ok else None})
        print(f"{time.time() - t0:6.0f}s bound {b:6.1f} deg: best feasible rho "
              f"{best[0]:.4f} ({len(ok)} feasible of {n}), final "
              f"{res.cycle_after.spectral_radius:.4f}", flush=True)
        json.dump(out, open(args.out, "w"), indent=1)
        p, s, z = res.params, res.setpoints, res.cycle_after.z


def plot(args):
    """The stability margin reached against the bound, one panel per pareto output."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = args.from_.split(",")
    fig, axes = plt.subplots(1, len(files), figsize=(5 * len(files), 3.6), squeeze=False)
    for ax, f in zip(axes[0], files, strict=True):
        d = json.load(open(f))
        over = d.get("over", "min")
        pts = d["points"]
        b = [p.get("bound_deg", p.get("theta_min_bound_deg")) for p in pts]
        best = [p["best_rho"] if p["best_rho"] is not None else math.nan for p in pts]
        ax.plot(b, best, "o-", color="k", label="best feasible max |lambda|")
        for bb, r in zip(b, best, strict=True):
            if not math.isfinite(r):
                ax.plot([bb], [0.8], "x", color="tab:red")
        ax.axhline(0.9, color="tab:green", ls="--", lw=1, label="0.9 (certified)")
        ax.axhline(1.0, color="0.5", ls=":", lw=1, label="1 (stability limit)")
        ax.set_xlabel("lower bound of the trunk inclination over the cycle (deg)"
                      if over == "min" else "lower bound of the mean inclination (deg)")
        ax.set_ylabel("max |lambda|")
        ax.grid(alpha=0.3)
        ax.set_title(f"{d['steps']} steps per bound, speed within 2 %"
                     + (", mean 0 to 15 deg" if over == "min" else "") +
                     "\n(x: no feasible step)", fontsize=9)
        ax.legend(fontsize=8)
    fig.suptitle(args.title, fontsize=10, y=1.06)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    print(f"wrote {args.out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=("linear", "bound", "pareto", "plot"))
    ap.add_argument("--start", default=None, help="an `ultmodel tune --json` output")
    ap.add_argument("--title", default="", help="plot: the figure's title")
    ap.add_argument("--objective", default=OBJECTIVE,
                    help=f"the tuning objective (default {OBJECTIVE}); its posture band "
                         f"is each stage's")
    ap.add_argument("--out", required=True)
    ap.add_argument("--from", dest="from_", default=None,
                    help="bound, pareto: the output of an earlier mode")
    ap.add_argument("--stage", type=int, default=-1, help="its stage to start from")
    ap.add_argument("--stages", type=int, default=6, help="linear: number of stages")
    ap.add_argument("--learning-rate", type=float, default=None,
                    help="tuning step size (default: 0.05 for linear, 0.01 otherwise)")
    ap.add_argument("--steps", type=int, default=100, help="pareto: steps per bound")
    ap.add_argument("--bounds", default="-20,-18,-16,-14,-13,-12,-11,-10",
                    help="pareto: the lower bounds, deg")
    ap.add_argument("--over", choices=("min", "mean"), default="min",
                    help="pareto: bound the inclination over the cycle (mean 0 to 15 "
                         "deg, at most 30 deg), or the mean (at least the bound; the "
                         "inclination free in -40 .. 60 deg)")
    args = ap.parse_args()
    if args.mode in ("bound", "pareto", "plot") and args.from_ is None:
        ap.error(f"{args.mode} needs --from")
    if args.mode != "plot" and args.start is None:
        ap.error(f"{args.mode} needs --start")
    if args.mode == "plot":  # --from: pareto outputs, comma-separated
        plot(args)
        return
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off
    if args.mode == "pareto":
        pareto(args)
        return
    log, p, s, z = (linear if args.mode == "linear" else bound)(args)
    log["final"] = _verify(p, s, z)
    json.dump(log, open(args.out, "w"), indent=1)
    f = log["final"]
    print(f"final (re-verified): rho {f['rho']:.4f}, speed {f['speed']:.3f}, posture "
          f"{ {k: round(math.degrees(v), 2) for k, v in f['posture'].items()} }, -7.5 % "
          f"start: {f['check']}, in the upright band: {f['in_band']}", flush=True)


if __name__ == "__main__":
    main()
