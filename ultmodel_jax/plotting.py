"""Figures: the gait cycle (paper Fig. "Simulation") and an animation of the hopper."""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation

from . import dynamics as dyn
from .params import Params, Setpoints
from .results import Result
from .simulation import Simulation, Trajectory

TRUNK_UP = 0.45  # m, drawn trunk extent above the CoM (a drawing choice, not a parameter)
STANCE_SHADE = "#d9e8f5"  # light blue: stance in the time panels


def run_summary(sim: Simulation, n_steps: int | None = None) -> str:
    """In words: how the run ended, e.g. "fell after 2 completed steps at t = 1.234 s:
    trunk_tilt (the trunk inclination left its band)"."""
    res = Result(int(sim.result))
    done = int(sim.steps_completed)
    if res == Result.COMPLETED:
        return f"completed all {done} steps" if n_steps is None else (
            f"completed all {n_steps} steps")
    return (f"fell after {done} completed step{'s' * (done != 1)} at t = "
            f"{float(sim.t_end):.3f} s: {res.label} ({res.message})")


def _geometry(traj: Trajectory, params: Params):
    """Host arrays of hip, VPP, leg length, leg angle and trunk force over a trajectory."""
    xs = jnp.asarray(traj.state)
    hip = np.asarray(jax.vmap(lambda x: dyn.hip(x, params))(xs))
    vpp = np.asarray(jax.vmap(lambda x: dyn.vpp_vector(x, params) + x[2:4])(xs))
    leg = np.asarray(jax.vmap(lambda x: dyn.leg_length(x, params))(xs))
    phi = np.asarray(jax.vmap(lambda x: dyn.leg_angle(x, params))(xs))
    force = np.asarray(jax.vmap(
        lambda x, tau, xi, st: dyn.trunk_force(x, params, tau, xi, st))(
        xs, jnp.asarray(traj.tau), jnp.asarray(traj.xi), jnp.asarray(traj.stance)))
    return hip, vpp, leg, phi, force


def _draw(ax, x, hip, vpp, stance, force, color="k", alpha=1.0, grf_scale=2.5e-4):
    th = x[4]
    e = np.array([np.sin(th), np.cos(th)])
    top = x[0:2] + TRUNK_UP * e
    arts = []
    arts += ax.plot([hip[0], top[0]], [hip[1], top[1]], "-", color=color, lw=4,
                    alpha=alpha, solid_capstyle="round")
    arts += ax.plot([x[0]], [x[1]], "o", ms=6, color="w", mec=color, alpha=alpha)
    arts += ax.plot([hip[0], x[2]], [hip[1], x[3]], "-", color="tab:blue", lw=2,
                    alpha=alpha)
    arts += ax.plot([x[2]], [x[3]], "o", ms=5, color="tab:blue", alpha=alpha)
    if stance:
        arts += ax.plot([vpp[0]], [vpp[1]], "+", ms=9, mew=2, color="tab:red",
                        alpha=alpha)
        f = force * grf_scale
        arts.append(ax.annotate("", xy=(x[2] + f[0], x[3] + f[1]), xytext=(x[2], x[3]),
                                arrowprops=dict(arrowstyle="->", color="tab:red",
                                                lw=1.5, alpha=alpha)))
    return arts


def _shade(ax, traj: Trajectory):
    t, st = traj.t, traj.stance
    edges = np.flatnonzero(np.diff(st.astype(int))) + 1
    bounds = np.concatenate([[0], edges, [len(t) - 1]])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if st[a]:
            ax.axvspan(t[a], t[b], color=STANCE_SHADE, lw=0)


def gait_figure(sim: Simulation, traj: Trajectory, params: Params, setpoints: Setpoints,
                step: int = 0, n_captures: int = 9, terrain=None):
    """Stick-figure captures over one cycle (touchdown `step` to touchdown `step + 1`,
    or to where the run ended) above hip torque, trunk height, leg length and trunk
    inclination against time; stance shaded grey. The inclination panel marks the
    upright (0) and the time-weighted mean over the shown cycle (trapezoidal rule on
    the plotted samples), with its range in the panel's label. On `terrain` (a
    `terrain.Terrain`; default flat) each capture stands on the ground around its own
    foot, +-0.35 m of it drawn (the captures are spread apart, so there is no single
    ground line)."""
    td_t = np.asarray(sim.touchdown.t)
    td_v = np.asarray(sim.touchdown.valid)
    if step >= len(td_v) or not td_v[step]:
        t0 = 0.0
    else:
        t0 = float(td_t[step])
    t1 = float(td_t[step + 1]) if step + 1 < len(td_v) and td_v[step + 1] else float(
        sim.t_end)
    sel = (traj.t >= t0 - 1e-12) & (traj.t <= t1 + 1e-12)
    # at a phase boundary the trajectory holds both sides; keep the touchdown's stance
    sel &= ~((np.abs(traj.t - t0) <= 1e-12) & ~traj.stance & (t0 > 0))
    if sel.sum() < 2:
        sel = np.ones_like(traj.t, bool)
    tr = Trajectory(*(np.asarray(a)[sel] for a in (traj.t, traj.state, traj.stance,
                                                     traj.phi_d, traj.tau, traj.xi)))
    hip, vpp, leg, _, force = _geometry(tr, params)

    fig = plt.figure(figsize=(10, 9))
    gs = fig.add_gridspec(5, 1, height_ratios=[2.2, 1, 1, 1, 1], hspace=0.35)
    ax = fig.add_subplot(gs[0])
    idx = np.unique(np.linspace(0, len(tr.t) - 1, n_captures).round().astype(int))
    x_shift = tr.state[idx[0], 0]
    spread = 0.75  # m between captures, so that they do not overlap
    for j, i in enumerate(idx):
        off = np.array([-tr.state[i, 0] + x_shift + spread * j, 0.0])
        x = tr.state[i].copy()
        x[0:2] += off
        x[2:4] += off
        _draw(ax, x, hip[i] + off, vpp[i] + off, bool(tr.stance[i]), force[i],
              color="k" if tr.stance[i] else "0.35")
        ax.text(x_shift + spread * j, -0.12, f"{tr.t[i] - t0:.3f} s", ha="center",
                fontsize=8)
        if terrain is not None and not terrain.is_flat:  # the ground around this foot
            xf = float(tr.state[i, 2])
            _ground(ax, terrain, xf - 0.35, xf + 0.35, shift=off[0])
    if terrain is None or terrain.is_flat:
        _ground(ax, terrain, 0.0, 1.0)
    ax.set_aspect("equal")
    ax.set_ylim(-0.2, 1.7)
    ax.set_xlim(x_shift - 0.6, x_shift + spread * (len(idx) - 1) + 0.6)
    ax.set_yticks([0, 0.5, 1.0, 1.5])
    ax.set_ylabel("y (m)")
    ax.set_xticks([])
    ax.set_title(
        f"ULT-model gait cycle: xd_c_des = {float(setpoints.xd_c_des):g} m/s, "
        f"l0_des = {float(setpoints.l0_des):g} m, c = {float(params.c):g} Nm/rad\n"
        f"run: {run_summary(sim)}\n"
        "(captures spread horizontally; black = stance, grey = flight; "
        "red: VPP and ground reaction)", fontsize=9)

    t = tr.t - t0
    rows = [
        (tr.tau, "hip torque (Nm)"),
        (tr.state[:, 1], "trunk height y_c (m)"),
        (leg, "leg length l (m)"),
        (np.degrees(tr.state[:, 4]), "trunk inclination (deg)"),
    ]
    for k, (y, lab) in enumerate(rows):
        a = fig.add_subplot(gs[k + 1])
        _shade(a, Trajectory(t, tr.state, tr.stance, tr.phi_d, tr.tau, tr.xi))
        a.plot(t, y, "k-", lw=1.3)
        a.set_ylabel(lab, fontsize=8)
        a.set_xlim(t[0], t[-1])
        a.grid(alpha=0.3)
        if k == 2:
            a.axhline(float(params.l0), color="tab:blue", ls=":", lw=1)
        if k == 3 and t[-1] > t[0]:
            mean = float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)) / (t[-1] - t[0]))
            a.axhline(0.0, color="0.5", ls=":", lw=1)
            a.axhline(mean, color="tab:green", ls="--", lw=1.2)
            a.set_title(f"trunk inclination: mean {mean:+.1f} deg (dashed), range "
                        f"{y.min():+.1f} .. {y.max():+.1f} deg (+ = forward lean)",
                        fontsize=8, loc="right", pad=3, color="tab:green")
        if k < 3:
            a.tick_params(labelbottom=False)
    a.set_xlabel("time since touchdown (s)  [shaded blue: stance]")
    return fig


def _ground(ax, terrain, xmin, xmax, shift=0.0):
    """The ground line: flat at 0, or the terrain's steps between `xmin` and `xmax`,
    drawn `shift` m to the right."""
    if terrain is None or terrain.is_flat:
        ax.axhline(0.0 if terrain is None else float(np.asarray(terrain.heights)[0]),
                   color="0.3", lw=1)
        return
    b, h = np.asarray(terrain.breaks), np.asarray(terrain.heights)
    inside = (b > xmin) & (b < xmax)
    xs = np.concatenate([[xmin], b[inside], [xmax]])
    i0 = int(np.searchsorted(b, xmin, side="right"))
    hs = h[i0:i0 + len(xs) - 1]
    ax.stairs(hs, xs + shift, color="0.3", lw=1, baseline=None)


def animate(traj: Trajectory, params: Params, out: str, fps: int = 30,
            speed: float = 0.25, terrain=None):
    """Write a GIF (or MP4 where ffmpeg exists and `out` ends in .mp4) of the hopper
    moving: trunk, leg, foot, and in stance the VPP and the ground reaction (on
    `terrain`, a `terrain.Terrain`, default flat). `speed` < 1 is slow motion."""
    if not out.endswith((".gif", ".mp4")):
        raise ValueError(f"animation output must end in .gif or .mp4, got {out!r}")
    if out.endswith(".mp4") and shutil.which("ffmpeg") is None:
        raise ValueError("--out .mp4 needs ffmpeg on PATH; use a .gif instead")
    hip, vpp, _, _, force = _geometry(traj, params)
    t = traj.t
    frames_t = np.arange(t[0], t[-1], speed / fps)
    idx = np.clip(np.searchsorted(t, frames_t), 0, len(t) - 1)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    xmin, xmax = traj.state[:, [0, 2]].min() - 0.6, traj.state[:, [0, 2]].max() + 0.6
    arts = []

    def frame(k):
        for a in arts:
            a.remove()
        arts.clear()
        i = idx[k]
        arts.extend(_draw(ax, traj.state[i], hip[i], vpp[i], bool(traj.stance[i]),
                          force[i]))
        arts.append(ax.text(0.01, 0.92, f"t = {t[i]:.3f} s  "
                            f"{'stance' if traj.stance[i] else 'flight'}",
                            transform=ax.transAxes, fontsize=9))
        return arts

    _ground(ax, terrain, xmin, xmax)
    ax.set_aspect("equal")
    ax.set_xlim(xmin, xmax)
    lo = 0.0 if terrain is None else min(0.0, float(np.asarray(terrain.heights).min()))
    ax.set_ylim(lo - 0.1, 1.7)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    anim = animation.FuncAnimation(fig, frame, frames=len(idx), blit=False)
    if out.endswith(".mp4"):
        anim.save(out, writer=animation.FFMpegWriter(fps=fps))
    else:
        anim.save(out, writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return len(idx)
