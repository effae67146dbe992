"""Uneven ground (docs/model.md, uneven ground): a piecewise-constant height profile.

`Terrain(breaks, heights)`: breakpoints `x_1 < ... < x_n` (m, absolute frame of a run
that starts at `x_c = 0`) and heights `h_0 ... h_n` (m): `h(x) = h_i` on
`[x_i, x_{i+1})`, `h_0` before `x_1`, `h_n` from `x_n` on (a point exactly on a
breakpoint stands on the ground to its right). Both are array leaves: a terrain can
be vmapped, swept and differentiated (the derivative with respect to a height is
exact; a breakpoint's position enters through the event times). The number of
breakpoints is the program's shape: another profile with as many breakpoints never
recompiles. `Terrain.flat()` (no breakpoint, `h = 0`) is the paper's ground, and the
model's code takes the flat path then (the same operations as without a terrain).

The model reads a terrain from `Thresholds.terrain` (the ground the fall rules are
measured from), so every tool that takes thresholds takes a terrain.
"""

from __future__ import annotations

import json
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

#: a breakpoint beyond every run (m): the edge function's value where there is none
_FAR = 1.0e6


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


class Terrain(eqx.Module):
    """A piecewise-constant ground height profile (see the module docstring)."""

    breaks: jax.Array = eqx.field(converter=_f64)  # (n,) m, strictly increasing
    heights: jax.Array = eqx.field(converter=_f64)  # (n + 1,) m

    @classmethod
    def flat(cls, height: float = 0.0) -> Terrain:
        """Level ground at `height` (default 0: the paper's ground)."""
        return cls(np.zeros((0,)), np.asarray([float(height)]))

    @classmethod
    def step(cls, x: float, dh: float) -> Terrain:
        """Flat at 0 before `x`, at `dh` from `x` on (`dh < 0`: a step down)."""
        return cls(np.asarray([float(x)]), np.asarray([0.0, float(dh)]))

    @classmethod
    def rough(cls, sigma: float, length: float, seed: int = 0, start: float = 1.0,
              end: float = 200.0) -> Terrain:
        """Rough ground: flat at 0 up to `start`, then pieces of `length` m up to `end`,
        each at an independent height drawn from N(0, sigma^2) (numpy's
        `default_rng(seed)`), then flat at 0 again."""
        _positive("sigma", sigma, allow_zero=True)
        _positive("length", length)
        if not end > start:
            raise ValueError(f"terrain rough: end must be > start = {start}, got {end}")
        n = int(math.ceil((end - start) / length))
        breaks = start + length * np.arange(n + 1)
        rng = np.random.default_rng(int(seed))
        heights = np.concatenate([[0.0], sigma * rng.standard_normal(n), [0.0]])
        return cls(breaks, heights)

    @property
    def n_breaks(self) -> int:
        return int(self.breaks.shape[-1])

    @property
    def is_flat(self) -> bool:
        """No breakpoint (static: the shape decides, never a value). In any layout:
        one run's `(n,)`, cells first `(cells, n)`, and the sweep engine's rows
        `(n, lanes)` (so the size, not the last axis)."""
        return self.breaks.shape[-1] == 0 or self.breaks.size == 0

    def as_json(self) -> dict:
        return {"breaks": np.asarray(self.breaks).tolist(),
                "heights": np.asarray(self.heights).tolist()}

    def describe(self) -> str:
        """One line for reports and file attributes."""
        if self.is_flat:
            return f"flat at {float(np.asarray(self.heights)[0]):g} m"
        return json.dumps(self.as_json())


def _positive(name, v, allow_zero=False):
    ok = (v >= 0) if allow_zero else (v > 0)
    if not (math.isfinite(v) and ok):
        raise ValueError(f"terrain: {name} must be {'>= 0' if allow_zero else '> 0'}, "
                         f"got {v}")


def validate(terrain) -> None:
    """Raise `ValueError` for a malformed terrain (concrete values only)."""
    if not isinstance(terrain, Terrain):
        raise ValueError(f"terrain must be a Terrain, got {type(terrain).__name__}")
    if isinstance(terrain.breaks, jax.core.Tracer) or isinstance(terrain.heights,
                                                                  jax.core.Tracer):
        return
    b, h = np.asarray(terrain.breaks), np.asarray(terrain.heights)
    if b.ndim != 1 or h.shape != (b.shape[0] + 1,):
        raise ValueError(f"terrain: heights must have one entry more than breaks "
                         f"(shape ({b.shape[0] + 1 if b.ndim == 1 else '?'},)), got "
                         f"breaks {b.shape}, heights {h.shape}")
    if not (np.all(np.isfinite(b)) and np.all(np.isfinite(h))):
        raise ValueError("terrain: breaks and heights must be finite")
    if np.any(np.diff(b) <= 0):
        raise ValueError(f"terrain: breaks must be strictly increasing, got {b.tolist()}")
    if np.any(np.abs(b) >= _FAR) or np.any(np.abs(h) >= 100.0):
        raise ValueError(f"terrain: breaks must be within +-{_FAR:g} m and heights "
                         "within +-100 m")


def broadcast(terrain: Terrain, n: int) -> Terrain:
    """The terrain with a leading axis of `n` cells (as numpy arrays; a terrain that
    already has it is returned as it is)."""
    b, h = np.asarray(terrain.breaks), np.asarray(terrain.heights)
    if b.ndim == 2:
        if b.shape[0] != n:
            raise ValueError(f"terrain has {b.shape[0]} rows, expected {n}")
        return terrain
    return Terrain(np.broadcast_to(b, (n,) + b.shape), np.broadcast_to(h, (n,) + h.shape))


def one_ground(terrain: Terrain) -> bool:
    """Whether `terrain` is one ground (`(k,)` arrays), not one row per cell (static:
    the arrays' rank decides)."""
    return np.ndim(terrain.breaks) == 1


def for_cells(terrain: Terrain, n: int) -> Terrain:
    """The terrain of `n` cells as the sweep engine takes it (`engine.Cells`): one
    uneven ground stays as it is, the ground of every cell (the engine then reads that
    one copy instead of carrying one per lane); flat ground, or a terrain that already
    has one row per cell, as `broadcast` gives it."""
    if one_ground(terrain) and not terrain.is_flat:
        return Terrain(np.asarray(terrain.breaks), np.asarray(terrain.heights))
    return broadcast(terrain, n)


def stack(terrains) -> Terrain:
    """One terrain per row (a leading axis), from terrains with as many breakpoints."""
    return Terrain(np.stack([np.asarray(t.breaks) for t in terrains]),
                   np.stack([np.asarray(t.heights) for t in terrains]))


# ------------------------------------------------------------------ evaluation
# Written for one run (`breaks` (n,), `x` a scalar) and for the sweep engine's rows
# (`breaks` (n, lanes), `x` (lanes,)) alike: the breakpoint axis is axis 0.

def _take(a, i):
    return jnp.take_along_axis(a, jnp.asarray(i, jnp.int32)[None], axis=0)[0]


def index(terrain: Terrain, x):
    """The ground piece under `x`: the number of breakpoints `<= x` (int32), by
    binary search (`ceil(log2(n + 1))` steps)."""
    n = terrain.breaks.shape[0]
    lo = jnp.zeros(jnp.shape(x), jnp.int32)
    if n == 0:
        return lo
    hi = jnp.full(jnp.shape(x), n, jnp.int32)
    for _ in range(int(math.ceil(math.log2(n + 1)))):
        mid = (lo + hi) // 2
        go = (mid < hi) & (_take(terrain.breaks, jnp.minimum(mid, n - 1)) <= x)
        lo = jnp.where(go, mid + 1, lo)
        hi = jnp.where(go, hi, mid)
    return lo


def height_of(terrain: Terrain, i):
    """The height of ground piece `i`."""
    return _take(terrain.heights, i)


def height(terrain: Terrain, x):
    """`h(x)`."""
    return height_of(terrain, index(terrain, x))


def _edges(terrain: Terrain, i):
    """`(left, right)`: the edges of ground piece `i` (`-+_FAR` where unbounded)."""
    n = terrain.breaks.shape[0]
    left = jnp.where(i > 0, _take(terrain.breaks, jnp.clip(i - 1, 0, n - 1)), -_FAR)
    right = jnp.where(i < n, _take(terrain.breaks, jnp.clip(i, 0, n - 1)), _FAR)
    return left, right


def edge_distance(terrain: Terrain, i, x):
    """How far `x` is inside ground piece `i`: the distance to its nearer edge
    (positive inside; `_FAR`-sized where the piece is unbounded). Continuous in `x`:
    the edge event fires where it crosses 0 downwards."""
    left, right = _edges(terrain, i)
    return jnp.minimum(x - left, right - x)


def crossed_index(terrain: Terrain, i, x):
    """The piece entered at an edge event of piece `i` at `x` (on the nearer edge)."""
    left, right = _edges(terrain, i)
    return jnp.where(x - left < right - x, i - 1, i + 1).astype(jnp.int32)


# ------------------------------------------------------------------ parsing

def _kv(text: str, kind: str, allowed: dict) -> dict:
    out = {}
    for item in filter(None, text.split(",")):
        if "=" not in item:
            raise ValueError(f"terrain {kind}: expected key=value, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip()
        if k not in allowed:
            raise ValueError(f"terrain {kind}: unknown key {k!r}; allowed: "
                             f"{', '.join(allowed)}")
        try:
            out[k] = allowed[k](v)
        except ValueError:
            raise ValueError(f"terrain {kind}: {k} must be a number, got {v!r}") from None
    return out


#: sweep axes over a terrain family: axis -> (family kind, its parameter)
AXES = {"step_x": ("step", "x"), "step_dh": ("step", "dh"),
        "rough_sigma": ("rough", "sigma"), "rough_seed": ("rough", "seed")}


def family(text: str) -> dict:
    """The family and parameters of a terrain's command-line form (see `parse`):
    `{"kind": "flat"}`, `{"kind": "step", "x": .., "dh": ..}`, `{"kind": "rough",
    "sigma": .., "length": .., "seed": .., "start": .., "end": ..}` or
    `{"kind": "file", "path": ..}`."""
    text = text.strip()
    kind, _, rest = text.partition(":")
    if kind == "flat" and not rest:
        return {"kind": "flat"}
    if kind == "step":
        kw = _kv(rest, "step", {"x": float, "dh": float})
        missing = [k for k in ("x", "dh") if k not in kw]
        if missing:
            raise ValueError(f"terrain step: missing {', '.join(missing)} (e.g. "
                             "step:x=1.5,dh=-0.1)")
        return {"kind": "step"} | kw
    if kind == "rough":
        kw = _kv(rest, "rough", {"sigma": float, "length": float, "seed": int,
                                 "start": float, "end": float})
        missing = [k for k in ("sigma", "length") if k not in kw]
        if missing:
            raise ValueError(f"terrain rough: missing {', '.join(missing)} (e.g. "
                             "rough:sigma=0.02,length=0.3,seed=3)")
        return {"kind": "rough", "seed": 0, "start": 1.0, "end": 200.0} | kw
    if os.path.exists(text):
        return {"kind": "file", "path": text}
    raise ValueError(f"terrain {text!r}: expected flat, step:x=..,dh=.., "
                     "rough:sigma=..,length=..[,seed=..], or a JSON file")


def build(fam: dict) -> Terrain:
    """The terrain of a `family` description (validated)."""
    kind = fam["kind"]
    if kind == "flat":
        return Terrain.flat()
    if kind == "step":
        tr = Terrain.step(fam["x"], fam["dh"])
    elif kind == "rough":
        seed = fam["seed"]
        if not (float(seed) == int(seed) and int(seed) >= 0):
            raise ValueError(f"terrain rough: seed must be an integer >= 0, got {seed}")
        tr = Terrain.rough(fam["sigma"], fam["length"], int(seed), fam["start"],
                           fam["end"])
    else:
        path = fam["path"]
        try:
            with open(path) as f:
                data = json.load(f)
            tr = Terrain(np.asarray(data["breaks"], float),
                         np.asarray(data["heights"], float))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"terrain file {path!r}: expected JSON "
                             f'{{"breaks": [...], "heights": [...]}} ({e})') from None
    validate(tr)
    return tr


def parse(text: str) -> Terrain:
    """A terrain from its command-line form: `flat`, `step:x=1.5,dh=-0.1`,
    `rough:sigma=0.02,length=0.3,seed=3[,start=1,end=200]`, or the path of a JSON
    file `{"breaks": [...], "heights": [...]}`."""
    return build(family(text))
