"""Gain schedules from an atlas, and simulations whose set-point changes step by step.

`GainSchedule.from_atlas("atlas.nc")` holds the certified cells of an atlas
(`ultmodel atlas`). `gains_at(xd_c_des, l0_des)` interpolates the controller gains
bilinearly in the grid cell that holds the set-point; every grid node the
interpolation uses (four inside a cell, two on a grid line, one at a node) must be
certified, else it is a `ValueError` naming the set-point and the uncertified nodes (no
extrapolation). At a node the schedule gives that cell's gains exactly.

`simulate_scheduled(x0, params, schedule, setpoints)` simulates with one set-point
per step: entry `k` of `setpoints` (and the gains the schedule gives there) applies from
touchdown `k` on, the touchdown law at touchdown `k` included; entry 0 also applies to
the flight before the first touchdown. `ramp("3.6:5.6:60,5.6:3.6:60")` builds such a
list of speeds (legs of linearly spaced values).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import controller as ctl
from .hybrid import KIND_TOUCHDOWN, advance
from .params import Params, Setpoints, Thresholds, validate, validate_state
from .simulation import _capacity, _first_steps, _simulate
from .solver import SolverOptions

GAINS = ("c", "b", "K", "phi0", "d_vpp", "delta", "b_leg")


@dataclasses.dataclass(frozen=True)
class GainSchedule:
    """The certified gains of an atlas on its grid (NaN where not certified)."""

    xd_c_des: np.ndarray  # (nx,)
    l0_des: np.ndarray  # (nl,)
    gains: np.ndarray  # (nx, nl, 7), in GAINS order
    certified: np.ndarray  # (nx, nl) bool
    z: np.ndarray | None = None  # (nx, nl, 9): the certified cycles' apex points
    source: str = ""

    @classmethod
    def from_atlas(cls, atlas) -> GainSchedule:
        """From an atlas file name or its `xarray.Dataset` (`atlas.open_atlas`)."""
        from .atlas import open_atlas

        src = ""
        if isinstance(atlas, str):
            src = atlas
            atlas = open_atlas(atlas)
        cert = np.asarray(atlas["certified"].values, bool)
        if not cert.any():
            raise ValueError(f"atlas {src or '(dataset)'} has no certified cell to "
                             f"schedule gains from")
        g = np.stack([np.asarray(atlas[f"gain_{n}"].values, float) for n in GAINS], -1)
        return cls(xd_c_des=np.asarray(atlas["xd_c_des"].values, float),
                   l0_des=np.asarray(atlas["l0_des"].values, float), gains=g,
                   certified=cert, z=np.asarray(atlas["z"].values, float), source=src)

    def _axis(self, grid, v, name):
        if grid.size == 1:
            if not np.isclose(v, grid[0], rtol=0, atol=1e-12):
                raise ValueError(f"{name}={v:g} is outside the atlas grid ({grid[0]:g} "
                                 f"only)")
            return [(0, 1.0)]
        if not grid[0] - 1e-12 <= v <= grid[-1] + 1e-12:
            raise ValueError(f"{name}={v:g} is outside the atlas grid [{grid[0]:g}, "
                             f"{grid[-1]:g}]")
        i = int(np.clip(np.searchsorted(grid, v, side="right") - 1, 0, grid.size - 2))
        w = (v - grid[i]) / (grid[i + 1] - grid[i])
        if abs(w) < 1e-9:
            return [(i, 1.0)]
        if abs(w - 1.0) < 1e-9:
            return [(i + 1, 1.0)]
        return [(i, 1.0 - w), (i + 1, w)]

    def gains_at(self, xd_c_des: float, l0_des: float) -> dict:
        """The interpolated gains at a set-point (module docstring)."""
        xs = self._axis(self.xd_c_des, float(xd_c_des), "xd_c_des")
        ls = self._axis(self.l0_des, float(l0_des), "l0_des")
        bad = [(float(self.xd_c_des[i]), float(self.l0_des[j])) for i, _ in xs
               for j, _ in ls if not self.certified[i, j]]
        if bad:
            raise ValueError(
                f"set-point ({float(xd_c_des):g}, {float(l0_des):g}) is outside the "
                f"certified region of the atlas {self.source}: the grid node(s) "
                + ", ".join(f"({a:g}, {b:g})" for a, b in bad)
                + " have no certified gait")
        g = sum(wx * wl * self.gains[i, j] for i, wx in xs for j, wl in ls)
        return {n: float(v) for n, v in zip(GAINS, g, strict=True)}


    def stretch(self, j: int) -> tuple[float, float]:
        """`(slowest, fastest)` xd_c_des of the longest run of neighbouring certified
        nodes on the `l0_des[j]` grid line (the first of equal ones); a `ValueError`
        where no two neighbours are certified."""
        best, cur = (0, -1), None
        for i, c in enumerate(self.certified[:, j]):
            if c:
                cur = i if cur is None else cur
                if i - cur > best[1] - best[0]:
                    best = (cur, i)
            else:
                cur = None
        if best[1] <= best[0]:
            raise ValueError(f"no two neighbouring certified cells at l0_des = "
                             f"{self.l0_des[j]:g}")
        return float(self.xd_c_des[best[0]]), float(self.xd_c_des[best[1]])

    def nearest_cycle(self, xd_c_des: float, l0_des: float):
        """`(x0, phi_d0)`: the apex state of the certified cycle at the certified node
        nearest the set-point (grid spacings as the unit)."""
        from .return_maps import apex_to_state

        hx = np.min(np.diff(self.xd_c_des)) if self.xd_c_des.size > 1 else 1.0
        hl = np.min(np.diff(self.l0_des)) if self.l0_des.size > 1 else 1.0
        d = (((self.xd_c_des[:, None] - xd_c_des) / hx) ** 2
             + ((self.l0_des[None, :] - l0_des) / hl) ** 2)
        d = np.where(self.certified, d, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        x, phi = apex_to_state(jnp.asarray(self.z[i, j]))
        return np.asarray(x), float(phi)


def ramp(text: str) -> np.ndarray:
    """`"A:B:N[,C:D:M...]"`: legs of linearly spaced values (each leg `N` values from
    `A` to `B`, both included; a leg that starts where the last ended drops the
    repeat)."""
    out: list = []
    for leg in [t.strip() for t in text.split(",") if t.strip()]:
        parts = leg.split(":")
        try:
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if len(parts) != 3:
                raise ValueError
        except (ValueError, IndexError):
            raise ValueError(f"ramp leg {leg!r}: expected START:STOP:STEPS (numbers, "
                             f"STEPS an integer)") from None
        if n < 2:
            raise ValueError(f"ramp leg {leg!r}: STEPS must be >= 2")
        vals = list(np.linspace(a, b, n))
        if out and np.isclose(out[-1], vals[0]):
            vals = vals[1:]
        out += vals
    if not out:
        raise ValueError("empty ramp")
    return np.asarray(out, float)


def _with(params: Params, g, sp):
    params = eqx.tree_at(lambda p: [getattr(p, n) for n in GAINS], params,
                         [g[i] for i in range(len(GAINS))])
    return params, Setpoints(xd_c_des=sp[0], l0_des=sp[1])


TRACES = {"simulate_scheduled": 0}  # traces of the scheduled run's program (tests)


@functools.partial(jax.jit, static_argnames=("opts", "capacity"))
def _simulate_scheduled(x0, phi_d0, params, gains, setpts, thresholds, n_steps, opts,
                        capacity):
    """The scheduled run of `n_steps` (an integer array) steps, `gains` and `setpts`
    padded to `capacity + 1` entries (the last entry repeated), so that runs of up to
    `capacity` steps share one program, as `simulation.simulate`'s do."""
    TRACES["simulate_scheduled"] += 1

    def step_models(k):
        k = jnp.clip(k, 0, gains.shape[0] - 1)
        return _with(params, gains[k], setpts[k])

    def advance_k(hs, n_td, th, op):
        # n_td touchdowns so far: the segment runs on entry n_td - 1 (entry 0 before
        # the first touchdown), and the touchdown law at touchdown n_td on entry n_td
        p, s = step_models(n_td - 1)
        new, kind = advance(hs, p, s, th, op)
        p1, s1 = step_models(n_td)
        phi = jnp.where(kind == KIND_TOUCHDOWN,
                        ctl.angle_of_attack(new.x[5], p1, s1), new.phi_d)
        return eqx.tree_at(lambda h: h.phi_d, new, phi), kind

    p0, s0 = step_models(0)
    return _simulate(x0, phi_d0, p0, s0, thresholds, opts, capacity, advance_k=advance_k,
                     limit=n_steps)


def simulate_scheduled(x0, params: Params, schedule: GainSchedule, setpoints,
                       *, phi_d0=None, thresholds: Thresholds | None = None,
                       opts: SolverOptions | None = None):
    """Simulate `len(setpoints) - 1` steps, entry `k` of `setpoints` (pairs
    `(xd_c_des, l0_des)`) and the schedule's gains there applying from touchdown `k`
    (module docstring). Returns `(Simulation, gains per entry (n, 7))`; a set-point
    outside the certified region is a `ValueError` before anything runs."""
    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts
    sp = np.asarray(setpoints, float)
    if sp.ndim != 2 or sp.shape[1] != 2 or sp.shape[0] < 2:
        raise ValueError(f"setpoints must be pairs (xd_c_des, l0_des), at least 2 (one "
                         f"per touchdown), got shape {sp.shape}")
    g = np.array([[schedule.gains_at(*row)[n] for n in GAINS] for row in sp])
    p0, s0 = _with(params, jnp.asarray(g[0]), jnp.asarray(sp[0]))
    validate(p0, s0, thresholds)
    validate_state(x0, "x0")
    x0 = jnp.asarray(x0, jnp.float64)
    if phi_d0 is None:
        phi_d0 = ctl.angle_of_attack(x0[5], p0, s0)
    n = int(sp.shape[0] - 1)
    cap = _capacity(n)
    pad = ((0, cap + 1 - sp.shape[0]), (0, 0))  # (the last entry, repeated)
    sim = _simulate_scheduled(x0, jnp.asarray(phi_d0, jnp.float64), params,
                              jnp.asarray(np.pad(g, pad, mode="edge")),
                              jnp.asarray(np.pad(sp, pad, mode="edge")), thresholds,
                              jnp.asarray(n, jnp.int32), opts, cap)
    return _first_steps(sim, n), g


__all__ = ["GAINS", "GainSchedule", "ramp", "simulate_scheduled"]
