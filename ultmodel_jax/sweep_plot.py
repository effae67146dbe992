"""The paper's Fig. "sweep": steps to fall over a 2-D slice of a sweep."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

SURVIVOR_COLOUR = "#ff8c00"  # orange: apart from viridis and the red X
WORDS = {
    "xd_c_des": "desired forward speed", "l0_des": "swing-leg retraction",
    "c": "swing-leg stiffness", "b": "swing-leg damping", "K": "foot-placement gain",
    "phi0": "neutral angle of attack", "d_vpp": "VPP height above the CoM",
    "delta": "VPP angle offset", "b_leg": "swing-leg axial damping",
    "phi_d0": "first angle of attack", "m_c": "trunk mass", "m_f": "foot mass",
    "J": "trunk inertia", "d": "CoM to hip distance", "l0": "leg rest length",
    "k": "leg stiffness", "g": "gravity",
}

PAPER_POINTS = {"diamond": (5.0, 0.087, "D", "tab:green"),
                "X": (4.6, 0.091, "X", "tab:red")}


def plot_sweep(ds, isel: dict | None = None):
    """Figure of `ds.steps_to_fall` over its first two axes (others fixed by `isel`,
    default index 0). Cells that survive all N steps are highlighted."""
    return plot_sweeps([ds], isel)


def plot_sweeps(datasets, isel: dict | None = None):
    """`plot_sweep` of each sweep in `datasets`, side by side in one figure (e.g. the
    paper's gains and tuned ones over the same grid), each panel titled with its gains
    (`gains_label`)."""
    datasets = list(datasets)
    if not datasets:
        raise ValueError("plot_sweeps needs at least one sweep")
    fig, axes = plt.subplots(1, len(datasets), figsize=(7 * len(datasets), 5.8),
                             squeeze=False)
    for ds, ax in zip(datasets, axes[0], strict=True):
        _panel(fig, ax, ds, isel)
    fig.tight_layout()
    return fig


def gains_label(ds) -> str:
    """The controller gains of a sweep file, in words: the preset whose gains they are
    (`Table I` for `paper`), else the values that differ from Table I; gains that are
    axes of the sweep are left out. '' where the file records no parameters."""
    from .presets import PRESETS

    names = list(PRESETS["paper"].gains)
    axes = set(ds.steps_to_fall.dims)
    fixed = [n for n in names if n not in axes]
    if not all(f"param_{n}" in ds.attrs for n in fixed):
        return ""
    vals = {n: float(ds.attrs[f"param_{n}"]) for n in fixed}

    def differ(gains):  # the fixed gains whose values are not `gains`'s
        return [n for n in fixed if not np.isclose(vals[n], gains[n], rtol=1e-12,
                                                   atol=1e-15)]

    for name, pr in PRESETS.items():
        if not differ(pr.gains):
            return ("gains: Table I" if name == "paper" else f"gains: preset {name}")
    return "gains: Table I but " + ", ".join(
        f"{n} = {vals[n]:.4g}" for n in differ(PRESETS["paper"].gains))


def _panel(fig, ax, ds, isel):
    sf = ds.steps_to_fall
    isel = dict(isel or {})
    for d in sf.dims[2:]:
        isel.setdefault(d, 0)
    unknown = set(isel) - set(sf.dims)
    if unknown:
        raise ValueError(f"--isel names unknown axes {sorted(unknown)}; axes: {sf.dims}")
    sl = sf.isel(isel)
    n_steps = int(ds.attrs["n_steps"])
    if sl.ndim == 1:
        sl = sl.expand_dims("_", axis=1)
    xname, yname = sl.dims[0], sl.dims[1]
    x = ds[xname].values if xname in ds else np.zeros(1)
    y = ds[yname].values if yname in ds else np.zeros(1)
    v = sl.values.T.astype(float)

    def edges(a):
        if len(a) == 1:
            return np.array([a[0] - 0.5, a[0] + 0.5])
        m = 0.5 * (a[1:] + a[:-1])
        return np.concatenate([[2 * a[0] - m[0]], m, [2 * a[-1] - m[-1]]])

    fallen = np.ma.masked_where(v >= n_steps, v)
    top = int(fallen.max()) if fallen.count() else 0
    # one colour per whole number of steps (viridis without its yellow end, so that the
    # survivors stand apart)
    base = plt.get_cmap("viridis")
    cmap = ListedColormap(base(np.linspace(0.0, 0.8, top + 1)))
    norm = BoundaryNorm(np.arange(-0.5, top + 1.5), cmap.N)
    ex, ey = edges(x), edges(y)
    mesh = ax.pcolormesh(ex, ey, fallen, cmap=cmap, norm=norm, shading="flat")
    surv = np.ma.masked_where(v < n_steps, np.ones_like(v))
    n_here = int(surv.count())
    ax.pcolormesh(ex, ey, surv, cmap=ListedColormap([SURVIVOR_COLOUR]), shading="flat")
    cb = fig.colorbar(mesh, ax=ax, ticks=MaxNLocator(integer=True, nbins=10))
    cb.set_label("steps completed before the fall")
    handles = []
    if n_here:
        handles.append(Patch(facecolor=SURVIVOR_COLOUR, edgecolor="k",
                             label=f"survives all {n_steps} steps ({n_here} cells)"))
    if (xname, yname) == ("xd_c_des", "l0_des"):
        for name, (px, py, m, c) in PAPER_POINTS.items():
            inside = ex[0] <= px <= ex[-1] and ey[0] <= py <= ey[-1]
            (h,) = ax.plot(px, py, m, color=c, ms=10, mec="k", ls="none",
                           label=f"paper's '{name}' point ({px}, {py})"
                                 + ("" if inside else ", outside this grid"))
            handles.append(h)
    if handles:  # below the axes, off the data
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14),
                  ncol=min(len(handles), 3), fontsize=8, frameon=False)
    ax.set_xlim(ex[0], ex[-1])
    ax.set_ylim(ey[0], ey[-1])
    ax.set_xlabel(axis_label(ds, xname))
    ax.set_ylabel(axis_label(ds, yname))
    n_surv = int((sf.values >= n_steps).sum())
    fixed = ", ".join(f"{k} = {float(ds[k][i]):g}" for k, i in isel.items())
    gains = gains_label(ds)
    ax.set_title(f"ULT-model steps to fall (N = {n_steps}, start {ds.attrs['start']})\n"
                 + (gains + "\n" if gains else "")
                 + f"{n_surv} of {sf.size} cells survive{'; ' + fixed if fixed else ''}",
                 fontsize=9)


def axis_label(ds, name: str) -> str:
    """`words name (units)`, e.g. "desired forward speed xd_c_des (m/s)"; a start
    offset `d_<state>` reads "start offset of <state>"."""
    u = ds[name].attrs.get("units", "") if name in ds else ""
    words = WORDS.get(name) or (f"start offset of {name[2:]}" if name.startswith("d_")
                                else "")
    text = f"{words} {name}" if words else name
    return f"{text} ({u})" if u else text
