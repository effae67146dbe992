"""Set-point homotopy with re-tuning: carry a stable slow gait towards a faster set-point.

Start: the stable cycle of the benchmark (c = 3800 Nm/rad, d_VPP = 0.1 m, other gains
Table I) at (xd_c_des, l0_des) = (2.5, 0.05), which runs at 1.02 m/s. The law
`phi_d = phi0 + K (xd_c_des - xd_c)` only sees `phi0 + K xd_c_des`, so the same cycle is
written at `xd_c_des = 1.0` with `phi0` shifted by `K * 1.5` (nothing moves). Then, stage by
stage, the desired speed goes up by `--dv` (keeping `phi0 + K xd_c_des`, so the cycle is
unchanged), `l0_des` moves linearly towards `--l0-target` (Newton follows the cycle), and
`tuning.tune_gains` re-tunes the gains for stability and speed tracking
(`--objective`), starting from the previous stage's cycle. Every stage's cycle is then
checked by simulation: 100 steps from the -7.5 % apex-height start
(`tuning.perturbed_survival`).

    python sweeps/speed_homotopy.py --out homotopy.json [--dv 0.25] [--to 5.0]

Prints one line per stage and writes the list of stages as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--dv", type=float, default=0.25, help="speed step per stage, m/s")
    ap.add_argument("--to", type=float, default=5.0, help="last desired speed, m/s")
    ap.add_argument("--l0-target", type=float, default=0.087,
                    help="l0_des reached at the last desired speed, m")
    ap.add_argument("--objective", default="stability,speed=10,margin=0.1")
    ap.add_argument("--gains", default="c,b,K,phi0,d_vpp,b_leg")
    ap.add_argument("--iterations", type=int, default=60,
                    help="most tuning steps per stage")
    ap.add_argument("--check-steps", type=int, default=100)
    args = ap.parse_args()
    if not args.dv > 0:
        raise SystemExit(f"--dv must be > 0 m/s, got {args.dv}")
    if not args.to > 1.0:
        raise SystemExit(f"--to must be above the start speed 1.0 m/s, got {args.to}")
    if not 0 < args.l0_target < 1.0:
        raise SystemExit(f"--l0-target must be in (0, l0 = 1) m, got {args.l0_target}")
    if args.iterations < 1 or args.check_steps < 1:
        raise SystemExit("--iterations and --check-steps must be >= 1")

    import jax.numpy as jnp
    import numpy as np

    import ultmodel_jax as u
    from ultmodel_jax import tuning
    from ultmodel_jax.cycles import newton_fixed_point
    from ultmodel_jax.figures import STABLE_GUESS, STABLE_PARAMS, STABLE_SETPOINT
    from ultmodel_jax.runner import use_all_cpu_cores

    use_all_cpu_cores()
    from ultmodel_jax import compile_cache

    compile_cache.configure()  # ULTMODEL_NO_CACHE=1 turns it off
    p = u.Params(**STABLE_PARAMS)
    xd_start, l0_start = STABLE_SETPOINT
    fp = newton_fixed_point(np.array(STABLE_GUESS), p, u.Setpoints(xd_start, l0_start))
    if not bool(fp.converged):
        raise SystemExit("the start cycle did not converge")
    z = np.asarray(fp.z)
    v0 = 1.0
    p = dataclasses.replace(p, phi0=jnp.asarray(float(p.phi0)
                                                + float(p.K) * (xd_start - v0)))
    s = u.Setpoints(v0, l0_start)
    obj = tuning.Objective.parse(args.objective)
    gains = tuple(args.gains.split(","))
    stages, v = [], v0
    while True:
        t = time.perf_counter()
        r = tuning.tune_gains(p, s, z0=z, gains=gains, objective=obj,
                              max_iterations=args.iterations)
        c = r.cycle_after
        surv = tuning.perturbed_survival(np.asarray(c.z), r.params, r.setpoints,
                                         n_steps=args.check_steps)
        rec = dict(xd_c_des=float(s.xd_c_des), l0_des=float(s.l0_des),
                   spectral_radius_before=r.cycle_before.spectral_radius,
                   spectral_radius=c.spectral_radius, speed=r.speed_after,
                   converged=r.converged, reason=r.reason, tuning_steps=len(r.history),
                   gains=r.values_after, z=np.asarray(c.z).tolist(),
                   perturbed_steps=int(surv.steps_completed),
                   perturbed_result=u.Result(int(surv.result)).label,
                   seconds=time.perf_counter() - t)
        stages.append(rec)
        print(json.dumps({k: rec[k] for k in ("xd_c_des", "l0_des", "spectral_radius",
                                              "speed", "converged", "perturbed_steps",
                                              "perturbed_result", "seconds")}),
              flush=True)
        with open(args.out, "w") as f:
            json.dump(stages, f, indent=1)
        if v >= args.to - 1e-9:
            break
        p, s, z = r.params, r.setpoints, np.asarray(c.z)
        vn = min(args.to, v + args.dv)
        frac = (vn - v0) / (args.to - v0)
        ln = l0_start + (args.l0_target - l0_start) * frac
        p = dataclasses.replace(p, phi0=jnp.asarray(float(p.phi0) - float(p.K) * (vn - v)))
        s = u.Setpoints(vn, ln)
        v = vn
        fp = newton_fixed_point(z, p, s)
        if not bool(fp.converged):
            print(json.dumps({"stop": f"cycle lost when l0_des moved to {ln:.4f} "
                                      f"(xd_c_des {vn})"}))
            break
        z = np.asarray(fp.z)


if __name__ == "__main__":
    main()
