"""A parallel compiled loop of the sweep engine's method, the baseline of its benchmark:
the ULT-model on flat ground as plain scalar code compiled by numba, one cell per
iteration of a `numba.prange` loop over all CPU cores.

The method is the engine's: Dopri8 with diffrax's tableau (the coefficients read from
`ultmodel_jax.rk`, nothing else from the package), diffrax's `PIDController` at its
defaults (an I-controller: `0.9 err^(-1/8)`, the step grown by at most 10x and never
shrunk after an accepted step, shrunk by 0.2-0.9x after a rejected one; the RMS norm of
the error scaled by `atol + rtol max(|y0|, |y1|)`), a first step of 1e-4 s, events
detected by a sign change of their functions at each accepted step's end and located
to `event_tol` by Newton on the step re-taken from the step's start (started from the
root of the event function's cubic Hermite interpolant over the step; the engine
locates them by Newton on Dopri8's dense interpolant and re-takes the step to the
event). The model is written from the formulas of `tests/reference_model.py`
(the independent SciPy model of the tests: the stance torque from the angle to the
VPP), its events and checks those of the spec, for flat ground: the benchmark's.

    python sweeps/numba_loop.py [--preset full] [--json]

runs the benchmark's basin map (`sweeps/workload.py`) on it alone and prints the time
per hop; `python sweeps/benchmark.py --numba` runs it right after the engine on the
same cells and reports both, with the ratio and the cells whose steps to fall agree.
Needs numba (`pip install -e '.[bench]'`; not a dependency of the package).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

# the result labels of the loop's codes (index = code), the package's labels
LABELS = ("completed", "trunk_low", "hip_below_ground", "trunk_tilt", "stance_too_long",
          "flight_too_long", "flight_too_short", "moving_backwards",
          "touchdown_leg_extended", "stance_too_short", "foot_stuck", "solver_failed",
          "solver_max_steps")
# the parameter vector's entries (tests/reference_model.py's RefParams, flat ground)
PARAM_NAMES = ("m_c", "m_f", "J", "d", "l0", "k", "g", "c", "b", "phi0", "K", "d_vpp",
               "delta", "b_leg", "xd_c_des", "l0_des", "y_c_min", "theta_max",
               "t_phase_max", "t_phase_min")


def param_vector(p) -> np.ndarray:
    """The loop's parameter vector from a `RefParams` (tests/reference_model.py)."""
    return np.array([float(getattr(p, n)) for n in PARAM_NAMES])


def tableau():
    """Dopri8's `(a (13, 13) lower-triangular, e (14,))`, diffrax's numbers (the stage
    times are not needed: the model's vector field does not depend on time)."""
    import diffrax

    from ultmodel_jax import rk

    t = rk.erk(diffrax.Dopri8)
    a = np.zeros((13, 13))
    for i, row in enumerate(t.a):
        a[i, :len(row)] = row
    return a, np.array(t.e)


def build():
    """The compiled `run(x0 (n, 10), phi_d0 (n,), P, n_steps, rtol, atol, event_tol,
    max_steps, a, e) -> (steps, codes, t_end, attempts, located)` (numba)."""
    import numba as nb

    @nb.njit(cache=False, inline="always")
    def rhs(x, P, phi_d, stance, out):
        m_c, m_f, J, d, l0, k, g = P[0], P[1], P[2], P[3], P[4], P[5], P[6]
        c, b, d_vpp, delta, b_leg, l0_des = P[7], P[8], P[11], P[12], P[13], P[15]
        xc, yc, xf, yf, th = x[0], x[1], x[2], x[3], x[4]
        vxc, vyc, vxf, vyf, om = x[5], x[6], x[7], x[8], x[9]
        s, co = math.sin(th), math.cos(th)
        xh, yh = xc - d * s, yc - d * co
        rlx, rly = xh - xf, yh - yf
        l2 = rlx * rlx + rly * rly
        l = math.sqrt(l2)
        vxh, vyh = vxc - d * om * co, vyc + d * om * s
        if stance:
            vxf = 0.0
            vyf = 0.0
        drx, dry = vxh - vxf, vyh - vyf
        if stance:
            fs = k * (l0 / l - 1.0)
            vx = xc + d_vpp * math.sin(th + delta) - xf
            vy = yc + d_vpp * math.cos(th + delta) - yf
            gam = math.atan2(vy, vx) - math.atan2(rly, rlx)
            gam = (gam + math.pi) % (2 * math.pi) - math.pi
            tau = -fs * l2 * math.tan(gam)
        else:
            ldot = (rlx * drx + rly * dry) / l
            fs = k * ((l0 - l0_des) / l - 1.0) - b_leg * ldot / l
            phi = math.atan2(rly, -rlx)
            phidot = (rly * drx - rlx * dry) / l2
            tau = c * (phi_d - phi) - b * phidot
        Fx, Fy = fs * rlx, fs * rly
        Ftx, Fty = -tau * rly / l2, tau * rlx / l2
        out[0], out[1], out[2], out[3], out[4] = vxc, vyc, vxf, vyf, om
        out[5] = (Fx - Ftx) / m_c
        out[6] = (Fy - Fty) / m_c - g
        if stance:
            out[7] = 0.0
            out[8] = 0.0
        else:
            out[7] = (-Fx + Ftx) / m_f
            out[8] = (-Fy + Fty) / m_f - g
        moment = -d * s * (Fy - Fty) + d * co * (Fx - Ftx) + tau
        out[9] = -moment / J

    @nb.njit(cache=False, inline="always")
    def leg_vector(x, P):
        """The leg from the foot to the hip, `(rlx, rly)`."""
        return (x[0] - P[3] * math.sin(x[4]) - x[2], x[1] - P[3] * math.cos(x[4]) - x[3])

    @nb.njit(cache=False, inline="always")
    def leg_length(x, P):
        rlx, rly = leg_vector(x, P)
        return math.sqrt(rlx * rlx + rly * rly)

    @nb.njit(cache=False, inline="always")
    def event_value(i, x, P):
        # 0 trunk low, 1 hip below ground, 2 trunk tilt (falls, all down), 3 lift-off
        # (up), 4 touchdown (down), 5 apex (down)
        if i == 0:
            return x[1] - P[16]
        if i == 1:
            return x[1] - P[3] * math.cos(x[4])
        if i == 2:
            return P[17] - abs(x[4])
        if i == 3:
            return leg_length(x, P) - P[4]
        if i == 4:
            return x[3]
        return x[6]

    @nb.njit(cache=False, inline="always")
    def event_rate(i, x, f, P):
        """The time derivative of event `i` at `x` along the vector field `f`."""
        if i == 0:
            return f[1]
        if i == 1:
            return f[1] + P[3] * math.sin(x[4]) * f[4]
        if i == 2:
            return -f[4] if x[4] > 0 else f[4]
        if i == 3:
            rlx, rly = leg_vector(x, P)
            drx = f[0] - P[3] * math.cos(x[4]) * f[4] - f[2]
            dry = f[1] + P[3] * math.sin(x[4]) * f[4] - f[3]
            return (rlx * drx + rly * dry) / leg_length(x, P)
        if i == 4:
            return f[3]
        return f[6]

    @nb.njit(cache=False, inline="always")
    def step(x, f0, h, P, phi_d, stance, a, e, K, y, ytmp, err_out, with_err):
        """One Dopri8 step of `h` from `x` (`f0` its vector field): `y`, the stages
        in `K`; with `with_err`, the error vector in `err_out`."""
        for j in range(10):
            K[0, j] = f0[j]
        for i in range(1, 14):
            for j in range(10):
                acc = 0.0
                for m in range(i):
                    acc += a[i - 1, m] * K[m, j]
                ytmp[j] = x[j] + h * acc
            rhs(ytmp, P, phi_d, stance, K[i])
        for j in range(10):
            y[j] = ytmp[j]  # (the last stage's input is the solution: FSAL)
        if with_err:
            for j in range(10):
                acc = 0.0
                for m in range(14):
                    acc += e[m] * K[m, j]
                err_out[j] = h * acc

    @nb.njit(cache=False)
    def run_cell(x_in, phi_d0, P, n_steps, rtol, atol, event_tol, max_steps, a, e):
        x = x_in.copy()
        y, ytmp, err = np.empty(10), np.empty(10), np.empty(10)
        f0 = np.empty(10)
        K = np.empty((14, 10))
        yl, Kl, xb = np.empty(10), np.empty((14, 10)), np.empty(10)
        gp, gn = np.empty(6), np.empty(6)
        phi_d = phi_d0
        t, t_phase = 0.0, 0.0
        stance, check_min = False, False
        apex_pending = x[6] > 0
        n_td, attempts, located = 0, 0, 0
        dt = 1e-4
        rhs(x, P, phi_d, stance, f0)
        for i in range(6):
            gp[i] = event_value(i, x, P)
        seg = 0
        while True:
            t_lim = t_phase + P[18]
            t1 = min(t + dt, t_lim)
            h = t1 - t
            step(x, f0, h, P, phi_d, stance, a, e, K, y, ytmp, err, True)
            attempts += 1
            seg += 1
            if seg > max_steps:
                return n_td, 12, t, attempts, located
            acc = 0.0
            finite = True
            for j in range(10):
                if not math.isfinite(y[j]):
                    finite = False
                sc = err[j] / (atol + max(abs(x[j]), abs(y[j])) * rtol)
                acc += sc * sc
            en = math.sqrt(acc / 10.0)
            keep = finite and en < 1.0
            if not finite:
                if h < 1e-14:
                    return n_td, 11, t, attempts, located
                dt = 0.2 * h
                continue
            fac = 0.9 * (1.0 / en) ** 0.125 if en > 0 else 10.0
            if keep:
                fac = min(max(fac, 1.0), 10.0)
            else:
                fac = min(max(fac, 0.2), 0.9)
                dt = h * fac
                continue
            dt_next = h * fac
            # events: sign changes at the step's end, the earliest located
            best, tau_best = -1, 2.0 * h
            for i in range(6):
                if i == 3 and not stance:
                    continue
                if (i == 4 or i == 5) and stance:
                    continue
                if i == 5 and not apex_pending:
                    continue
                gn[i] = event_value(i, y, P)
                if i == 3:
                    hit = gn[i] > 0 and gp[i] <= 0
                else:
                    hit = gn[i] <= 0 and gp[i] > 0
                if not hit:
                    continue
                # a first guess from the cubic Hermite interpolant of the event
                # function over the step, then Newton on the step re-taken to it
                # (the derivative exact: the event function's along the vector field)
                d0 = event_rate(i, x, f0, P) * h
                d1 = event_rate(i, y, K[13], P) * h
                g0, g1 = gp[i], gn[i]
                sg = g0 / (g0 - g1)  # (the secant's root)
                for _ in range(8):
                    s2, s3 = sg * sg, sg * sg * sg
                    hv = ((2 * s3 - 3 * s2 + 1) * g0 + (s3 - 2 * s2 + sg) * d0
                          + (-2 * s3 + 3 * s2) * g1 + (s3 - s2) * d1)
                    hd = ((6 * s2 - 6 * sg) * g0 + (3 * s2 - 4 * sg + 1) * d0
                          + (-6 * s2 + 6 * sg) * g1 + (3 * s2 - 2 * sg) * d1)
                    if hd == 0:
                        break
                    sn = min(max(sg - hv / hd, 0.0), 1.0)
                    if abs(sn - sg) < 1e-15:
                        sg = sn
                        break
                    sg = sn
                tau = sg * h
                for _ in range(20):
                    step(x, f0, tau, P, phi_d, stance, a, e, Kl, yl, ytmp, err,
                         False)
                    located += 1
                    gt = event_value(i, yl, P)
                    rate = event_rate(i, yl, Kl[13], P)
                    if rate == 0:
                        break
                    tn = min(max(tau - gt / rate, 0.0), h)
                    if abs(tn - tau) <= event_tol:
                        break
                    tau = tn
                if tau < tau_best:
                    best, tau_best = i, tau
                    for j in range(10):
                        xb[j] = yl[j]
            if best < 0:
                for j in range(10):
                    x[j] = y[j]
                    f0[j] = K[13, j]
                for i in range(6):
                    gp[i] = event_value(i, x, P)
                t = t1
                dt = dt_next
                if t >= t_lim:
                    return n_td, 4 if stance else 5, t, attempts, located
                continue
            for j in range(10):  # the state at the earliest event
                x[j] = xb[j]
            t = t + tau_best
            dt = dt_next
            if best <= 2:
                return n_td, 1 + best, t, attempts, located
            if best == 4:  # touchdown
                if check_min and t - t_phase < P[19]:
                    return n_td, 6, t, attempts, located
                if x[5] < 0:
                    return n_td, 7, t, attempts, located
                if leg_length(x, P) >= P[4]:
                    return n_td, 8, t, attempts, located
                x[7] = 0.0
                x[8] = 0.0
                phi_d = P[9] + P[10] * (P[14] - x[5])
                stance, t_phase, check_min, seg = True, t, True, 0
                n_td += 1
                if n_td == n_steps + 1:
                    return n_td, 0, t, attempts, located
            elif best == 3:  # lift-off
                if t - t_phase < P[19]:
                    return n_td, 9, t, attempts, located
                rhs(x, P, phi_d, False, ytmp)
                if ytmp[8] <= 0:
                    return n_td, 10, t, attempts, located
                stance, t_phase, check_min, seg = False, t, True, 0
                apex_pending = x[6] > 0
            else:  # apex
                apex_pending = False
            rhs(x, P, phi_d, stance, f0)
            for i in range(6):
                gp[i] = event_value(i, x, P)

    @nb.njit(parallel=True, cache=False)
    def run(x0, phi_d0, P, n_steps, rtol, atol, event_tol, max_steps, a, e):
        n = x0.shape[0]
        td = np.zeros(n, np.int64)
        codes = np.zeros(n, np.int64)
        t_end = np.zeros(n)
        att = np.zeros(n, np.int64)
        loc = np.zeros(n, np.int64)
        for i in nb.prange(n):
            r = run_cell(x0[i], phi_d0[i], P, n_steps, rtol, atol, event_tol, max_steps,
                         a, e)
            td[i], codes[i], t_end[i], att[i], loc[i] = r
        return td, codes, t_end, att, loc

    return run


def run_cells(x0, phi_d0, P, n_steps, rtol=1e-9, atol=1e-10, event_tol=1e-12,
              max_steps=4096):
    """`(result dict, compile_s, run_s)` of the loop on the cells `x0` `(n, 10)`:
    `steps` (steps to fall: touchdowns after the first), `result` (labels), `t_end`,
    `hops` (steps + the step a fall ended in), `attempts` (step attempts), `located`
    (steps re-taken to locate events)."""
    import numba

    a, e = tableau()
    x0 = np.ascontiguousarray(x0, np.float64)
    phi_d0 = np.ascontiguousarray(np.broadcast_to(phi_d0, (x0.shape[0],)), np.float64)
    t = time.perf_counter()
    run = build()
    run(x0[:1], phi_d0[:1], P, 1, rtol, atol, event_tol, max_steps, a, e)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    td, codes, t_end, att, loc = run(x0, phi_d0, P, int(n_steps), rtol, atol, event_tol,
                                     int(max_steps), a, e)
    run_s = time.perf_counter() - t
    steps = np.maximum(td - 1, 0)
    hops = int(np.sum(steps + (codes != 0)))
    out = {"steps": steps, "result": np.array([LABELS[k] for k in codes]),
           "t_end": t_end, "hops": hops, "attempts": int(att.sum()),
           "located": int(loc.sum()), "threads": numba.get_num_threads()}
    return out, compile_s, run_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", choices=("tiny", "small", "full", "gpu"), default="full")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from benchmark import PRESETS
    from workload import basin_axes, grid_starts, reference_params, stable_cycle

    from ultmodel_jax.sweep import parse_axis

    n_axis, n_steps = PRESETS[args.preset]
    _, _, _, x_star, phi = stable_cycle()
    x0 = grid_starts(x_star, *(parse_axis(k, v) for k, v in basin_axes(n_axis).items()))
    out, compile_s, run_s = run_cells(x0, phi, param_vector(reference_params()), n_steps)
    d = {"preset": args.preset, "cells": len(x0), "hops": out["hops"],
         "compile_s": compile_s, "run_s": run_s,
         "us_per_hop": 1e6 * run_s / max(out["hops"], 1),
         "attempts_per_hop": out["attempts"] / max(out["hops"], 1),
         "located_steps_per_hop": out["located"] / max(out["hops"], 1),
         "survivor_fraction": float(np.mean(out["steps"] >= n_steps)),
         "threads": out["threads"]}
    if args.json:
        print(json.dumps(d, indent=1))
    else:
        print(f"{d['cells']} cells, {d['hops']} hops on {d['threads']} threads: "
              f"{d['us_per_hop']:.1f} us per hop (run {run_s:.2f} s, compile "
              f"{compile_s:.1f} s); {d['attempts_per_hop']:.1f} step attempts and "
              f"{d['located_steps_per_hop']:.1f} event-location steps per hop; "
              f"survivors {d['survivor_fraction']:.4f}")


if __name__ == "__main__":
    main()
