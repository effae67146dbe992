"""The paper's Fig. "sweep": steps to fall over a 2-D slice of a sweep."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

PAPER_POINTS = {"diamond": (5.0, 0.087, "D", "tab:green"),
                "X": (4.6, 0.091, "X", "tab:red")}


def plot_sweep(ds, isel: dict | None = None):
    """Figure of `ds.steps_to_fall` over its first two axes (others fixed by `isel`,
    default index 0). Cells that survive all N steps are highlighted."""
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
    fig, ax = plt.subplots(figsize=(7, 5))

    def edges(a):
        if len(a) == 1:
            return np.array([a[0] - 0.5, a[0] + 0.5])
        m = 0.5 * (a[1:] + a[:-1])
        return np.concatenate([[2 * a[0] - m[0]], m, [2 * a[-1] - m[-1]]])

    fallen = np.ma.masked_where(v >= n_steps, v)
    top = float(fallen.max()) if fallen.count() else 1.0
    mesh = ax.pcolormesh(edges(x), edges(y), fallen, cmap="viridis", vmin=0,
                         vmax=max(top, 1.0), shading="flat")
    surv = np.ma.masked_where(v < n_steps, np.ones_like(v))
    ax.pcolormesh(edges(x), edges(y), surv, cmap=ListedColormap(["#ffb000"]),
                  shading="flat")
    cb = fig.colorbar(mesh, ax=ax)
    cb.set_label(f"steps to fall (cells surviving all {n_steps} steps: orange)")
    ex, ey = edges(x), edges(y)
    if (xname, yname) == ("xd_c_des", "l0_des"):
        for name, (px, py, m, c) in PAPER_POINTS.items():
            inside = ex[0] <= px <= ex[-1] and ey[0] <= py <= ey[-1]
            ax.plot(px, py, m, color=c, ms=10, mec="k",
                    label=f"paper '{name}' ({px}, {py})"
                          + ("" if inside else ", outside this grid"))
        ax.legend(loc="upper left", fontsize=8)
    ax.set_xlim(ex[0], ex[-1])
    ax.set_ylim(ey[0], ey[-1])

    def label(n):
        u = ds[n].attrs.get("units", "") if n in ds else ""
        return f"{n} ({u})" if u else n

    ax.set_xlabel(label(xname))
    ax.set_ylabel(label(yname))
    n_surv = int((sf.values >= n_steps).sum())
    fixed = ", ".join(f"{k} = {float(ds[k][i]):g}" for k, i in isel.items())
    ax.set_title(f"ULT-model steps to fall (N = {n_steps}, start {ds.attrs['start']})\n"
                 f"{n_surv} of {sf.size} cells survive{'; ' + fixed if fixed else ''}",
                 fontsize=9)
    fig.tight_layout()
    return fig
