"""Independent plain NumPy/SciPy implementation of the ULT-model spec, for tests only.

Written from `shared/spec/ULT-MODEL.md` without importing `ultmodel_jax`: scalar
formulas, `scipy.integrate.solve_ivp` (DOP853) with terminal events. The stance torque
is computed from the angle gamma (`|F| l tan(gamma)`, sign fixed so the trunk force
points at the VPP), not from the vector form used in the package.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp


@dataclass
class RefParams:
    m_c: float = 80.0
    m_f: float = 3.4
    J: float = 5.0
    d: float = 0.1
    l0: float = 1.0
    k: float = 21000.0
    g: float = 9.81
    c: float = 1900.0
    b: float = 80.37
    phi0: float = math.radians(70.0)
    K: float = 0.15
    d_vpp: float = 0.25
    delta: float = 0.0
    b_leg: float = 0.0
    xd_c_des: float = 5.0
    l0_des: float = 0.087
    y_c_min: float = 0.5
    theta_max: float = 1.2
    t_phase_max: float = 2.0
    t_phase_min: float = 0.005
    extra: dict = field(default_factory=dict)


def geometry(x, p: RefParams):
    xc, yc, xf, yf, th = x[0], x[1], x[2], x[3], x[4]
    xh = xc - p.d * math.sin(th)
    yh = yc - p.d * math.cos(th)
    rlx, rly = xh - xf, yh - yf
    l = math.hypot(rlx, rly)
    return xh, yh, rlx, rly, l


def rhs(t, x, p: RefParams, phi_d, stance, tau_override=None, xi_override=None):
    xc, yc, xf, yf, th, vxc, vyc, vxf, vyf, om = x
    xh, yh, rlx, rly, l = geometry(x, p)
    vxh = vxc - p.d * om * math.cos(th)
    vyh = vyc + p.d * om * math.sin(th)
    if stance:
        vxf = vyf = 0.0
    drx, dry = vxh - vxf, vyh - vyf
    ldot = (rlx * drx + rly * dry) / l
    if stance:
        xi = 0.0
        fs = p.k * ((p.l0 + xi) / l - 1.0)
        Fx, Fy = fs * rlx, fs * rly
        # angle from r_l to r_VPP (counter-clockwise positive)
        vx = xc + p.d_vpp * math.sin(th + p.delta) - xf
        vy = yc + p.d_vpp * math.cos(th + p.delta) - yf
        gamma = math.atan2(vy, vx) - math.atan2(rly, rlx)
        gamma = (gamma + math.pi) % (2 * math.pi) - math.pi
        # F - F_tau || r_VPP needs tau = -fs l^2 tan(gamma) (derived in the spec notes:
        # |F| l tan(gamma) with gamma measured from r_VPP to r_l).
        tau = -fs * l * l * math.tan(gamma)
    else:
        xi = -p.l0_des
        fs = p.k * ((p.l0 + xi) / l - 1.0) - p.b_leg * ldot / l
        Fx, Fy = fs * rlx, fs * rly
        phi = math.atan2(rly, -rlx)
        phidot = (rly * drx - rlx * dry) / (l * l)
        tau = p.c * (phi_d - phi) - p.b * phidot
    if tau_override is not None:
        tau = tau_override
    if xi_override is not None:
        xi = xi_override
        fs = p.k * ((p.l0 + xi) / l - 1.0)
        Fx, Fy = fs * rlx, fs * rly
    Ftx, Fty = -tau * rly / (l * l), tau * rlx / (l * l)
    axc = (Fx - Ftx) / p.m_c
    ayc = (Fy - Fty) / p.m_c - p.g
    if stance:
        axf = ayf = 0.0
    else:
        axf = (-Fx + Ftx) / p.m_f
        ayf = (-Fy + Fty) / p.m_f - p.g
    # r_d x (F - F_tau) with r_d = (-d sin th, -d cos th)
    rdx, rdy = -p.d * math.sin(th), -p.d * math.cos(th)
    moment = rdx * (Fy - Fty) - rdy * (Fx - Ftx) + tau
    omd = -moment / p.J
    return np.array([vxc, vyc, vxf, vyf, om, axc, ayc, axf, ayf, omd])


def _ev(fn, direction):
    fn.terminal = True
    fn.direction = direction
    return fn


def simulate_ref(x0, p: RefParams, n_steps, phi_d0=None, rtol=1e-12, atol=1e-12,
                 dense=None, ground=None):
    """Reference simulation. Returns a list of events `(kind, t, state, phi_d)` and the
    final result label (same labels as the package). `dense`: a list that gets
    `(t_start, t_end, solution)` of every segment (scipy dense output). `ground`:
    `(breaks, heights)` of a piecewise-constant ground (spec section 9; default flat
    at 0): `h = heights[i]` with `i` the number of breaks `<= x`."""
    breaks, heights = ([], [0.0]) if ground is None else (list(ground[0]),
                                                          list(ground[1]))

    def h_of(xx):
        return heights[bisect.bisect_right(breaks, xx)]

    x = np.array(x0, float)
    i_f = bisect.bisect_right(breaks, x[2])  # ground piece under the foot
    phi_d = p.phi0 + p.K * (p.xd_c_des - x[5]) if phi_d0 is None else phi_d0
    t = 0.0
    stance = False
    apex_pending = x[6] > 0
    t_phase = 0.0
    check_min = False
    n_td = 0
    out = []
    while True:
        def trunk_low(t, y):
            return y[1] - h_of(y[0]) - p.y_c_min

        def hip_low(t, y):
            g = geometry(y, p)
            return g[1] - h_of(g[0])

        def tilt(t, y):
            return p.theta_max - abs(y[4])

        falls = [_ev(trunk_low, -1), _ev(hip_low, -1), _ev(tilt, -1)]
        if stance:
            def lo(t, y):
                return geometry(y, p)[4] - p.l0
            main = [("liftoff", _ev(lo, 1))]
        else:
            def td(t, y, hf=heights[i_f]):
                return y[3] - hf
            main = [("touchdown", _ev(td, -1))]
            if apex_pending:
                def ap(t, y):
                    return y[6]
                main.append(("apex", _ev(ap, -1)))
            if i_f > 0:
                def edge_left(t, y, b=breaks[i_f - 1]):
                    return y[2] - b
                main.append(("edge_left", _ev(edge_left, -1)))
            if i_f < len(breaks):
                def edge_right(t, y, b=breaks[i_f]):
                    return b - y[2]
                main.append(("edge_right", _ev(edge_right, -1)))
        evs = [m[1] for m in main] + falls
        sol = solve_ivp(lambda tt, y, pd=phi_d, st=stance: rhs(tt, y, p, pd, st),
                        (t, t_phase + p.t_phase_max), x, method="DOP853",
                        rtol=rtol, atol=atol, events=evs,
                        dense_output=dense is not None)
        if sol.status == -1:
            return out, "solver_failed"
        # earliest event
        best = None
        for i, te in enumerate(sol.t_events):
            if len(te):
                if best is None or te[0] < best[1]:
                    best = (i, te[0], sol.y_events[i][0])
        if best is None:
            return out, "stance_too_long" if stance else "flight_too_long"
        if dense is not None:
            dense.append((t, best[1], sol.sol))
        i, t, x = best
        if i >= len(main):
            return out, ["trunk_low", "hip_below_ground", "trunk_tilt"][i - len(main)]
        kind = main[i][0]
        if kind == "touchdown":
            if check_min and t - t_phase < p.t_phase_min:
                return out, "flight_too_short"
            if x[5] < 0:
                return out, "moving_backwards"
            if geometry(x, p)[4] >= p.l0:
                return out, "touchdown_leg_extended"
            x = x.copy()
            x[7] = x[8] = 0.0
            phi_d = p.phi0 + p.K * (p.xd_c_des - x[5])
            stance, t_phase, check_min = True, t, True
            out.append(("touchdown", t, x, phi_d))
            n_td += 1
            if n_td == n_steps + 1:
                return out, "completed"
        elif kind == "liftoff":
            if t - t_phase < p.t_phase_min:
                return out, "stance_too_short"
            if rhs(t, x, p, phi_d, False)[8] <= 0:
                return out, "foot_stuck"
            stance, t_phase, check_min = False, t, True
            apex_pending = x[6] > 0
            out.append(("liftoff", t, x, phi_d))
        elif kind.startswith("edge"):
            i_f += -1 if kind == "edge_left" else 1
            if x[3] < heights[i_f]:
                return out, "foot_hit_step"
        else:
            apex_pending = False
            if n_td > 0:
                out.append(("apex", t, x, phi_d))


def cycle_posture_ref(x0, p: RefParams, phi_d0, rtol=1e-12, atol=1e-12):
    """Trunk inclination over one apex-to-apex cycle from the apex state `x0`:
    `(mean, min, max, period)`, the mean by adaptive quadrature of the dense output,
    the extremes by a bounded scalar search around the best of 2000 samples per
    segment."""
    from scipy.integrate import quad
    from scipy.optimize import minimize_scalar

    dense = []
    events, _ = simulate_ref(x0, p, 1, phi_d0=phi_d0, rtol=rtol, atol=atol, dense=dense)
    t_end = next(t for kind, t, _, _ in events if kind == "apex")
    pieces = [(a, min(b, t_end), f) for a, b, f in dense if a < t_end]
    total = sum(quad(lambda t, f=f: f(t)[4], a, b, epsabs=1e-13, epsrel=1e-13,
                     limit=200)[0] for a, b, f in pieces)
    ext = []
    for sign in (1.0, -1.0):
        best = -math.inf
        for a, b, f in pieces:
            ts = np.linspace(a, b, 2000)
            th = sign * f(ts)[4]
            j = int(np.argmax(th))
            lo, hi = ts[max(j - 1, 0)], ts[min(j + 1, len(ts) - 1)]
            if hi > lo:
                r = minimize_scalar(lambda t, f=f, sg=sign: -sg * f(t)[4], bounds=(lo, hi),
                                    method="bounded", options={"xatol": 1e-12})
                best = max(best, th[j], -r.fun)
            else:
                best = max(best, th[j])
        ext.append(sign * best)
    return total / t_end, ext[1], ext[0], t_end


def cycle_rough_hits_ref(x0, p: RefParams, phi_d0, sigma, length, rtol=1e-12,
                         atol=1e-12):
    """The rough-ground prediction of `ultmodel_jax.uneven.map_rough_hits` over one
    apex-to-apex return from the apex state `x0`: `(1/length) * integral of
    Q(y_f / (sqrt(2) sigma)) |xd_f| dt`, by adaptive quadrature of the dense output
    (stance pieces add 0: the foot is still)."""
    from scipy.integrate import quad
    from scipy.special import erfc

    dense = []
    events, _ = simulate_ref(x0, p, 1, phi_d0=phi_d0, rtol=rtol, atol=atol, dense=dense)
    t_end = next(t for kind, t, _, _ in events if kind == "apex")
    pieces = [(a, min(b, t_end), f) for a, b, f in dense if a < t_end]
    scale = math.sqrt(2.0) * sigma

    def rate(t, f):
        y = f(t)
        return 0.5 * erfc(y[3] / scale / math.sqrt(2.0)) * abs(y[7]) / length

    return sum(quad(rate, a, b, args=(f,), epsabs=1e-13, epsrel=1e-12, limit=400)[0]
               for a, b, f in pieces)
