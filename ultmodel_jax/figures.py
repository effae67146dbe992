"""The paper's figures and claims, regenerated for this model (`ultmodel figures`).

Every number in the text report is computed here, in the same run, from the package:

- `gait.png`: the gait cycle (paper Fig. "gait") of the stable cycle this project found
  (c = 3800 Nm/rad, d_VPP = 0.1 m, body Table I, set-point (2.5, 0.05));
- `sweep.png`: steps to fall over (xd_c_des, l0_des) with Table I gains from the upright
  start (paper Fig. "sweep"), and `sweep_stable.png`: the same map around the stable
  cycle's gains, started from its apex, with the continued cycles' stability boundary
  (max |lambda| = 1) overlaid;
- `fixed_points.png`: this model's cycles at the paper's two set-points (Table I gains)
  and their multipliers against the unit circle, next to the stable cycle;
- `perturbation.png`: the -7.5 % apex-height test (paper Fig. "limit_cycles"): phase
  portraits of the nominal and the perturbed runs;
- `poincare.png`: apex CoM speed n -> n+1 with cobwebs (paper Fig. "poincare"), with the
  angle-of-attack law and with a constant phi_d;
- `report.txt`: paper value vs this model's value for each claim.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import matplotlib.pyplot as plt
import numpy as np  # noqa: E402

from .cycles import CycleResult, continue_grid, find_cycles, find_limit_cycle  # noqa: E402
from .params import Params, Setpoints  # noqa: E402
from .results import Result  # noqa: E402
from .return_maps import apex_to_state  # noqa: E402
from .starts import PAPER_STATES, STABLE_GUESS, STABLE_PARAMS, STABLE_SETPOINT  # noqa: E402, F401

SECTION8 = ("y_c", "x_f - x_c", "y_f", "theta", "xd_c", "xd_f", "yd_f", "thetad")
#: extra Newton starts at the paper's set-points (Table I gains): rounded cycles an
#: earlier, differently seeded multi-start search found (the report counts what this
#: run's search finds, these included)
PAPER_GUESSES = {
    "diamond": [[1.1601, 0.3979, 0.1701, 0.4665, 5.3401, 3.1045, 2.8998, -0.9062, 1.2023]],
    "X": [[1.2426, 0.3054, 0.2076, 0.3382, 4.5982, 5.5118, -4.0472, -0.2980, 1.2333]],
}


@dataclasses.dataclass
class Settings:
    """What `make_figures` computes; `quick()` is a small version for tests."""

    sweep_xd: str = "2:7:26"
    sweep_l0: str = "0:0.2:21"
    stable_xd: str = "2.3:2.7:9"
    stable_l0: str = "0.02:0.08:7"
    n_steps: int = 100
    n_starts: int = 64
    cobweb_steps: int = 25
    lanes: int = 512

    @classmethod
    def quick(cls):
        return cls(sweep_xd="4.5:5.1:3", sweep_l0="0.08:0.1:2", stable_xd="2.45:2.55:3",
                   stable_l0="0.045:0.055:2", n_steps=10, n_starts=16, cobweb_steps=6,
                   lanes=4)  # the lane count of the test suite's sweeps: one program


def _apex_start(z):
    x, phi_d = apex_to_state(np.asarray(z, float))
    return np.asarray(x), float(phi_d)


def _sim_from_apex(z, p, s, n_steps, fraction=0.0):
    """`n_steps` from the apex point `z`, its height lowered by `fraction`."""
    from .perturbation import perturbed_survival

    return perturbed_survival(z, p, s, fraction=fraction, n_steps=n_steps)


def _stable(params=None):
    p = dataclasses.replace(params or Params(), **{k: np.float64(v) for k, v in
                                                   STABLE_PARAMS.items()})
    s = Setpoints(*STABLE_SETPOINT)
    return p, s, find_limit_cycle(p, s, z0=STABLE_GUESS)


def _fmt(v):
    return "[" + ", ".join(f"{a:.4f}" for a in v) + "]"


def fig_gait(out, p, s, cyc):
    from .plotting import gait_figure
    from .simulation import dense_trajectory

    sim = _sim_from_apex(cyc.z, p, s, 3)
    fig = gait_figure(sim, dense_trajectory(sim, p, s, dt=1e-3), p, s, step=1)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return sim


def fig_sweep(out, settings, params=None, setpoints=None, state=None, phi_d0=None,
              radius=None):
    from .sweep import steps_to_fall
    from .sweep_plot import plot_sweep

    ds, stats = steps_to_fall([("xd_c_des", settings.sweep_xd if state is None else
                                settings.stable_xd),
                               ("l0_des", settings.sweep_l0 if state is None else
                                settings.stable_l0)],
                              params, setpoints, state=state, phi_d0=phi_d0,
                              n_steps=settings.n_steps, lanes=settings.lanes,
                              progress=False)
    fig = plot_sweep(ds)
    ax = fig.axes[0]
    if radius is not None and np.isfinite(radius.values).any():
        xs, ls = radius.xd_c_des.values, radius.l0_des.values
        R = radius.values.T
        found = np.isfinite(R)
        if len(xs) > 1 and len(ls) > 1:
            ax.contour(xs, ls, np.nan_to_num(R, nan=np.inf), levels=[1.0],
                       colors="k", linewidths=2)
            ax.contour(xs, ls, found.astype(float), levels=[0.5], colors="0.4",
                       linestyles=":", linewidths=1.2)
        st = found & (R < 1)
        gx, gy = np.meshgrid(xs, ls)
        extra = [ax.plot([], [], "k-", lw=2, label="continued cycle: max |lambda| = 1")[0],
                 ax.plot([], [], ":", color="0.4",
                         label="extent of the continued family")[0],
                 ax.plot(gx[st], gy[st], "k.", ms=4,
                         label="stable cycle (continuation)")[0]]
        # one legend below the axes, off the data: plot_sweep's entries and these
        old = ax.get_legend()
        handles = (list(old.legend_handles) if old is not None else []) + extra
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14),
                  ncol=2, fontsize=8, frameon=False)
        fig.set_size_inches(fig.get_figwidth(), fig.get_figheight() + 0.6)
        fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return ds, stats


def _unit_circle(ax):
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(np.cos(t), np.sin(t), "k-", lw=0.8)
    ax.axhline(0, color="0.7", lw=0.5)
    ax.axvline(0, color="0.7", lw=0.5)
    ax.set_aspect("equal")


def fig_fixed_points(out, cycles: dict):
    """Multipliers of each cycle in the complex plane (unit circle drawn)."""
    fig, axes = plt.subplots(1, len(cycles), figsize=(4.2 * len(cycles), 4.2))
    axes = np.atleast_1d(axes)
    for ax, (name, (c, label)) in zip(axes, cycles.items(), strict=True):
        _unit_circle(ax)
        if c is not None and c.result == CycleResult.CONVERGED:
            m = c.multipliers
            ax.plot(m.real, m.imag, "o", color="tab:red" if not c.stable else "tab:green")
            lim = max(1.3, 1.1 * float(np.max(np.abs(m))))
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_title(f"{name}: {label}\nmax |lambda| = {c.spectral_radius:.3f} "
                         f"({'stable' if c.stable else 'unstable'}), "
                         f"apex xd_c = {c.z[4]:.2f} m/s", fontsize=8)
        else:
            ax.set_title(f"{name}: {label}\nno cycle found", fontsize=8)
        ax.set_xlabel("Re lambda")
        ax.set_ylabel("Im lambda")
    fig.suptitle("Floquet multipliers (eigenvalues of the exact apex-map Jacobian)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def fig_perturbation(out, runs: list, fraction=0.075):
    """Phase portraits (y_c, yd_c) and (theta, thetad) of nominal and perturbed runs;
    `runs`: list of `(label, z_apex, params, setpoints, n_steps)`."""
    from .simulation import dense_trajectory

    fig, axes = plt.subplots(len(runs), 2, figsize=(10, 3.2 * len(runs)), squeeze=False)
    summary = []
    for row, (label, z, p, s, n) in zip(axes, runs, strict=True):
        res = {}
        for frac, color, name in ((0.0, "tab:blue", "cycle"),
                                  (fraction, "tab:red", f"-{100 * fraction:.1f} %")):
            sim = _sim_from_apex(z, p, s, n, frac)
            tr = dense_trajectory(sim, p, s, dt=2e-3)
            x = tr.state
            k = int(sim.steps_completed)
            why = Result(int(sim.result)).label
            res[name] = (k, why)
            lab = f"{name}: {k} steps ({why})"
            row[0].plot(x[:, 1], x[:, 6], "-", color=color, lw=0.7, label=lab)
            row[1].plot(np.degrees(x[:, 4]), np.degrees(x[:, 9]), "-", color=color,
                        lw=0.7, label=lab)
        summary.append((label, res))
        row[0].set_xlabel("y_c (m)")
        row[0].set_ylabel("yd_c (m/s)")
        row[1].set_xlabel("theta (deg)")
        row[1].set_ylabel("thetad (deg/s)")
        row[0].set_title(label, fontsize=8)
        row[0].legend(fontsize=7)
        row[1].legend(fontsize=7)
    fig.suptitle(f"Perturbation test: apex height lowered by {100 * fraction:.1f} % "
                 "(paper Fig. 'limit_cycles')", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return summary


def _apex_speeds(sim):
    v = np.asarray(sim.apex.valid)
    return np.asarray(sim.apex.state)[v, 5]


def fig_poincare(out, z, p, s, n_steps, dv=0.15):
    """Apex CoM speed n -> n+1 from a start with the apex speed raised by `dv`, with
    the law and with `phi_d` held at the cycle's value (K = 0, phi0 = phi_d*)."""
    z = np.array(z, float)
    zs = z.copy()
    zs[4] += dv
    zs[5] += dv  # the foot moves with the trunk at the apex
    const = dataclasses.replace(p, K=np.float64(0.0), phi0=np.float64(z[8]))
    runs = {}
    fig, ax = plt.subplots(figsize=(6, 6))
    for name, pp, color in (("angle-of-attack law", p, "tab:blue"),
                            ("constant phi_d", const, "tab:orange")):
        sim = _sim_from_apex(zs, pp, s, n_steps)
        v = np.concatenate([[zs[4]], _apex_speeds(sim)])
        runs[name] = (v, int(sim.steps_completed), Result(int(sim.result)).label)
        ax.plot(v[:-1], v[1:], "o", color=color, ms=4,
                label=f"{name}: {int(sim.steps_completed)} steps "
                      f"({Result(int(sim.result)).label})")
        cx, cy = [v[0]], [v[0]]
        for a, b in zip(v[:-1], v[1:], strict=True):
            cx += [a, b]
            cy += [b, b]
        ax.plot(cx, cy, "-", color=color, lw=0.7)
    allv = np.concatenate([r[0] for r in runs.values()])
    lo, hi = float(allv.min()) - 0.05, float(allv.max()) + 0.05
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="xd_n+1 = xd_n")
    ax.plot(z[4], z[4], "k*", ms=12, label=f"cycle apex speed {z[4]:.3f} m/s")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_aspect("equal")
    ax.set_xlabel("apex CoM speed xd_c, hop n (m/s)")
    ax.set_ylabel("apex CoM speed xd_c, hop n + 1 (m/s)")
    ax.set_title("CoM-speed Poincaré map with cobweb (paper Fig. 'poincare')\n"
                 f"stable cycle, start +{dv} m/s", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return runs


FIGURES = ("fixed_points", "gait", "sweep", "sweep_stable", "perturbation", "poincare")


def make_figures(outdir: str, settings: Settings | None = None, tuned: dict | None = None,
                 log=print, only=None) -> dict:
    """Write every figure (or those named in `only`, from `FIGURES`) and `report.txt`
    (the claims of those figures) into `outdir`; returns the report dict.
    `tuned`: optional `{"params": Params, "setpoints": Setpoints, "z": apex cycle,
    "label": str}` added to the perturbation and fixed-point figures."""
    settings = settings or Settings()
    only = FIGURES if only is None else tuple(only)
    bad = [n for n in only if n not in FIGURES]
    if bad or not only:
        raise ValueError(f"unknown figure(s) {bad}; allowed: {', '.join(FIGURES)}")
    os.makedirs(outdir, exist_ok=True)
    t0 = time.perf_counter()
    rep: dict = {"claims": []}
    lines = []

    def claim(what, paper, model):
        rep["claims"].append({"claim": what, "paper": paper, "model": model})
        lines.append(f"- {what}\n    paper: {paper}\n    model: {model}")

    p_st, s_st, stable = _stable()
    log(f"stable cycle: {stable.result.label}, max|lambda| {stable.spectral_radius:.3f}")

    # fixed points at the paper's set-points, Table I gains
    paper_cycles = {}
    for name, (state, (xd, l0d)) in PAPER_STATES.items():
        if "fixed_points" not in only and "perturbation" not in only:
            break
        s = Setpoints(xd, l0d)
        found = find_cycles(Params(), s, n_starts=settings.n_starts,
                            guesses=PAPER_GUESSES[name])
        c = found[0] if found else None
        paper_cycles[name] = (c, s, found)
        z_paper = np.concatenate([[state[1]], [state[2] - state[0]], state[3:6],
                                  state[7:10]])
        model = (f"{len(found)} distinct cycle(s) from {settings.n_starts} random + "
                 f"{len(PAPER_GUESSES[name])} stored Newton starts; "
                 + ("none" if c is None else
                    f"least unstable: apex z = {_fmt(c.z[:8])} (phi_d {c.z[8]:.4f}), "
                    f"max |lambda| {c.spectral_radius:.3f}, period {c.period:.3f} s; "
                    f"largest difference from the paper's state "
                    f"{np.max(np.abs(c.z[:8] - z_paper)):.3f} (in "
                    f"{SECTION8[int(np.argmax(np.abs(c.z[:8] - z_paper)))]})"))
        claim(f"fixed point '{name}' at (xd_c_des, l0_des) = ({xd}, {l0d}), Table I "
              f"gains, apex section [y_c, x_f - x_c, y_f, theta, xd_c, xd_f, yd_f, "
              f"thetad]", f"{_fmt(z_paper)}, stable", model)
        log(f"{name}: {model}")
    if "fixed_points" in only:
        _fixed_points_figure(outdir, paper_cycles, stable, tuned, claim)

    if "gait" in only:  # gait figure of the stable cycle
        fig_gait(os.path.join(outdir, "gait.png"), p_st, s_st, stable)
        log("gait.png")
    if "sweep" in only:
        _sweep_figure(outdir, settings, claim, log)
    if "sweep_stable" in only:
        _stable_sweep_figure(outdir, settings, p_st, s_st, stable, claim, log)
    if "perturbation" in only:
        _perturbation_figure(outdir, settings, paper_cycles, p_st, s_st, stable, tuned,
                             claim, log)
    if "poincare" in only:
        _poincare_figure(outdir, settings, p_st, s_st, stable, claim, log)

    rep["seconds"] = time.perf_counter() - t0
    text = ("ULT-model: the paper's claims vs this model (computed by `ultmodel figures`"
            f", {rep['seconds']:.0f} s)\n\n" + "\n".join(lines) + "\n")
    with open(os.path.join(outdir, "report.txt"), "w") as f:
        f.write(text)
    with open(os.path.join(outdir, "report.json"), "w") as f:
        json.dump(rep, f, indent=1)
    return rep


def _fixed_points_figure(outdir, paper_cycles, stable, tuned, claim):
    cyc_fig = {f"'{n}' set-point": (c, f"Table I gains at ({float(s.xd_c_des):g}, "
                                       f"{float(s.l0_des):g})")
               for n, (c, s, _) in paper_cycles.items()}
    cyc_fig["stable cycle"] = (stable, "c = 3800, d_VPP = 0.1 at (2.5, 0.05)")
    if tuned is not None:
        tc = find_limit_cycle(tuned["params"], tuned["setpoints"], z0=tuned["z"])
        cyc_fig["tuned"] = (tc, tuned["label"])
    fig_fixed_points(os.path.join(outdir, "fixed_points.png"), cyc_fig)
    claim("stability of the two published fixed points", "both stable",
          "; ".join(f"'{n}': " + ("no cycle found" if c is None else
                                  f"max |lambda| {c.spectral_radius:.3f}")
                    for n, (c, _, _) in paper_cycles.items()))


def _sweep_figure(outdir, settings, claim, log):
    ds, st = fig_sweep(os.path.join(outdir, "sweep.png"), settings)
    n_surv = int((ds.steps_to_fall.values >= settings.n_steps).sum())
    claim(f"steps-to-fall map over xd_c_des {settings.sweep_xd} x l0_des "
          f"{settings.sweep_l0} (Table I gains, upright start, N = {settings.n_steps})",
          "a region survives 100 steps (around the two marked points)",
          f"{n_surv} of {ds.steps_to_fall.size} cells survive; most steps survived "
          f"{int(ds.steps_to_fall.values.max())}")
    log(f"sweep.png ({st.run_s:.1f} s)")


def _stable_sweep_figure(outdir, settings, p_st, s_st, stable, claim, log):
    grid = continue_grid(stable, _axis("xd_c_des", settings.stable_xd),
                         _axis("l0_des", settings.stable_l0), p_st, s_st)
    x_apex, phi_d = _apex_start(stable.z)
    ds2, _ = fig_sweep(os.path.join(outdir, "sweep_stable.png"), settings, p_st, s_st,
                       state=x_apex, phi_d0=phi_d, radius=grid.spectral_radius)
    n2 = int((ds2.steps_to_fall.values >= settings.n_steps).sum())
    n_stable = int(grid.stable.values.sum())
    claim("stable region with changed gains (c = 3800, d_VPP = 0.1), started from the "
          "stable cycle's apex", "(not in the paper)",
          f"{n2} of {ds2.steps_to_fall.size} cells survive {settings.n_steps} steps; "
          f"continuation reached {int(grid.converged.values.sum())} grid points, "
          f"{n_stable} with a stable cycle")
    log("sweep_stable.png")


def _perturbation_figure(outdir, settings, paper_cycles, p_st, s_st, stable, tuned, claim,
                         log):
    runs = []
    for name, (c, s, _) in paper_cycles.items():
        if c is not None:
            runs.append((f"this model's cycle at the '{name}' set-point, Table I gains",
                         c.z, Params(), s, settings.n_steps))
    runs.append(("stable cycle (c = 3800, d_VPP = 0.1, (2.5, 0.05))", stable.z, p_st,
                 s_st, settings.n_steps))
    if tuned is not None:
        runs.append((tuned["label"], tuned["z"], tuned["params"], tuned["setpoints"],
                     settings.n_steps))
    summary = fig_perturbation(os.path.join(outdir, "perturbation.png"), runs)
    claim("-7.5 % initial height: 'diamond' returns to its cycle, 'X' diverges",
          "diamond returns, X diverges",
          "; ".join(f"{lab}: cycle {r['cycle'][0]} steps ({r['cycle'][1]}), perturbed "
                    f"{r['-7.5 %'][0]} steps ({r['-7.5 %'][1]})" for lab, r in summary))
    log("perturbation.png")


def _poincare_figure(outdir, settings, p_st, s_st, stable, claim, log):
    pc = fig_poincare(os.path.join(outdir, "poincare.png"), stable.z, p_st, s_st,
                      settings.cobweb_steps)
    claim("CoM-speed Poincaré map: with the angle-of-attack law the apex speed "
          "converges to the cycle's; with a constant phi_d it does not (paper Fig. "
          "'poincare')", "law converges, constant phi_d diverges",
          "; ".join(f"{k}: {n} steps ({why}), apex speeds {v[0]:.3f} -> {v[-1]:.3f} "
                    f"m/s (cycle {stable.z[4]:.3f})" for k, (v, n, why) in pc.items()))
    log("poincare.png")


def _axis(name, spec):
    from .sweep import parse_axis

    return parse_axis(name, spec)
