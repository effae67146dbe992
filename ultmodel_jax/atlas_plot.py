"""Figures of an atlas: where the hopper has a certified gait, and what it is like
there; and the speed tracking of a scheduled run."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap

from .sweep_plot import PAPER_POINTS

PANELS = (
    ("max_abs_multiplier", "max |lambda|", 1.0, "viridis"),
    ("max_drop", "largest apex drop survived (100 steps)", 1.0, "viridis"),
    ("basin_fraction", "basin fraction (100 steps)", 1.0, "viridis"),
    ("cost_of_transport", "cost of transport (hip, positive work)", 1.0, "magma"),
    ("mean_theta", "mean trunk inclination (deg)", 180 / math.pi, "coolwarm"),
)


def _edges(a):
    a = np.asarray(a, float)
    if len(a) == 1:
        return np.array([a[0] - 0.5, a[0] + 0.5])
    m = 0.5 * (a[1:] + a[:-1])
    return np.concatenate([[2 * a[0] - m[0]], m, [2 * a[-1] - m[-1]]])


def plot_atlas(ds, panels=PANELS):
    """One panel per variable of `panels` over `(xd_c_des, l0_des)`, certified cells
    coloured, the rest grey by status; the paper's two points marked."""
    from .atlas import STATUS

    x, y = ds["xd_c_des"].values, ds["l0_des"].values
    ex, ey = _edges(x), _edges(y)
    cert = ds["certified"].values.astype(bool)
    status = ds["status"].values
    panels = [p for p in panels if p[0] in ds]  # (files made before a variable)
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.4), squeeze=False)
    greys = ListedColormap(["#f0f0f0", "#d9d9d9", "#bdbdbd", "#969696", "#737373",
                            "#525252", "#ffffff", "#000000", "#ffffff"])
    for ax, (name, label, scale, cmap) in zip(axes[0], panels, strict=True):
        ax.pcolormesh(ex, ey, np.ma.masked_where(cert, status).T, cmap=greys,
                      vmin=-0.5, vmax=len(STATUS) - 0.5, shading="flat")
        v = np.ma.masked_where(~cert | ~np.isfinite(ds[name].values), ds[name].values)
        kw = {}
        if cmap == "coolwarm" and v.count():  # diverging: 0 (upright) in the middle
            top = float(np.abs(v * scale).max())
            kw = {"vmin": -top, "vmax": top}
        m = ax.pcolormesh(ex, ey, (v * scale).T, cmap=cmap, shading="flat", **kw)
        fig.colorbar(m, ax=ax, shrink=0.85)
        for px, py, marker, colour in PAPER_POINTS.values():
            ax.plot(px, py, marker, color=colour, ms=8, mec="k")
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("xd_c_des (m/s)")
    axes[0][0].set_ylabel("l0_des (m)")
    from matplotlib.patches import Patch

    shown = [c for c in sorted(STATUS) if c != 0 and (status == c).any()]
    axes[0][0].legend(handles=[Patch(facecolor=greys(c), edgecolor="0.5",
                                     label=STATUS[c]) for c in shown],
                      loc="lower left", fontsize=7, framealpha=0.9)
    counts = {STATUS[c]: int((status == c).sum()) for c in sorted(STATUS)}
    fig.suptitle(f"certified stable gaits: {int(cert.sum())} of {cert.size} cells ("
                 + ", ".join(f"{k} {v}" for k, v in counts.items() if v and
                             k != "certified") + "; grey: no certified gait)",
                 fontsize=10)
    fig.tight_layout()
    return fig


def plot_gains(ds):
    """The certified gains over the plane, one panel per gain."""
    from .atlas import GAINS

    x, y = ds["xd_c_des"].values, ds["l0_des"].values
    ex, ey = _edges(x), _edges(y)
    cert = ds["certified"].values.astype(bool)
    fig, axes = plt.subplots(1, len(GAINS), figsize=(3.3 * len(GAINS), 3.6),
                             squeeze=False)
    for ax, n in zip(axes[0], GAINS, strict=True):
        v = np.ma.masked_where(~cert, ds[f"gain_{n}"].values)
        if n in ("phi0", "delta"):
            v = np.degrees(v)
        m = ax.pcolormesh(ex, ey, v.T, cmap="viridis", shading="flat")
        fig.colorbar(m, ax=ax, shrink=0.85)
        ax.set_title(n + (" (deg)" if n in ("phi0", "delta") else ""), fontsize=10)
        ax.set_xlabel("xd_c_des (m/s)")
    axes[0][0].set_ylabel("l0_des (m)")
    fig.tight_layout()
    return fig


def plot_speed_tracking(sim, setpoints):
    """Mean speed of each step (touchdown to touchdown) and the set-point (entry `k`
    applies from touchdown `k`) against time."""
    td_t = np.asarray(sim.touchdown.t)
    td_x = np.asarray(sim.touchdown.state)
    ok = np.isfinite(td_t)
    t, xc = td_t[ok], td_x[ok, 0]
    v = np.diff(xc) / np.diff(t)
    sp = np.asarray(setpoints, float)
    fig, ax = plt.subplots(figsize=(8, 3.8))
    ax.step(t, sp[: len(t), 0], where="post", color="k", lw=1.2,
            label="set-point xd_c_des (from each touchdown)")
    ax.plot(0.5 * (t[1:] + t[:-1]), v, "o-", ms=3, color="tab:blue",
            label="mean speed of the step")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("forward speed (m/s)")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


__all__ = ["PANELS", "plot_atlas", "plot_gains", "plot_speed_tracking"]
