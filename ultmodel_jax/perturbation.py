"""The paper's perturbation test: a cycle's apex with the trunk's height lowered by a
fraction (the paper's 7.5 %), everything else unchanged, and the steps a simulation
survives from there (docs/model.md, return maps and stability). Used by the tuning
objective's robustness term, the tuning checks, the screen and the figures.

`basin_fraction`: the fraction of a fixed box of start offsets around a cycle's apex
that survives `n_steps` steps, run on the sweep engine (`sweep.run_starts`). The box
(`BASIN_BOX`): the trunk's apex height `y_c` scaled by `1 + a`, `a` in [-0.1, 0.1]
(the paper's -7.5 % inside it); its forward speed `xd_c` scaled by `1 + b`, `b` in
[-0.1, 0.1] (a horizontal push on the trunk alone: the foot keeps its velocity);
its pitch rate `thetad` shifted by `c` in [-0.5, 0.5] rad/s; everything else, `phi_d`
included, at the cycle's values. `points` equally spaced values per axis, ends
included (default 5: 125 starts, the unperturbed apex among them)."""

from __future__ import annotations

import jax.numpy as jnp

from .params import Params, Setpoints, Thresholds
from .results import Result
from .return_maps import SECTIONS, apex_to_state
from .solver import SolverOptions

#: index of `y_c` in the apex section's coordinates (`return_maps.SECTIONS`)
APEX_Y_C = SECTIONS["apex"].index("y_c")
APEX_Y_F = SECTIONS["apex"].index("y_f")

#: the paper's perturbation: the apex height lowered by 7.5 %
FRACTION = 0.075


def perturb_apex(z, fraction):
    """The apex point with the trunk height `y_c` lowered by `fraction`."""
    return z.at[APEX_Y_C].multiply(1.0 - fraction)


def raise_apex(z, height):
    """The apex point `height` m higher above the ground (trunk and foot): what a step
    down of `height` met before touchdown does (docs/uneven.md)."""
    return z.at[APEX_Y_C].add(height).at[APEX_Y_F].add(height)


def perturbed_start(z_apex, fraction: float = FRACTION):
    """`(x0, phi_d0)`: the cycle's apex with the trunk height lowered by `fraction`
    (the paper's perturbation test, docs/model.md), everything else unchanged."""
    x, phi_d = apex_to_state(perturb_apex(jnp.asarray(z_apex, jnp.float64), fraction))
    return x, phi_d


def perturbed_survival(z_apex, params: Params, setpoints: Setpoints,
                       thresholds: Thresholds | None = None, *,
                       fraction: float = FRACTION, n_steps: int = 100,
                       opts: SolverOptions | None = None):
    """Simulate `n_steps` from the perturbed apex; returns the `Simulation`."""
    from .simulation import simulate

    x0, phi_d0 = perturbed_start(z_apex, fraction)
    return simulate(x0, params, setpoints, n_steps=n_steps, phi_d0=phi_d0,
                    thresholds=thresholds, opts=opts)


def survival_check(z_apex, params: Params, setpoints: Setpoints,
                   thresholds: Thresholds | None = None, *, fraction: float = FRACTION,
                   n_steps: int = 100, opts: SolverOptions | None = None) -> dict:
    """`perturbed_survival` as JSON: `{"steps": steps completed, "result": label}`."""
    sim = perturbed_survival(z_apex, params, setpoints, thresholds, fraction=fraction,
                             n_steps=n_steps, opts=opts)
    return {"steps": int(sim.steps_completed), "result": Result(int(sim.result)).label}


#: the basin box: state name -> (how the offset applies, half-width)
BASIN_BOX = {"y_c": ("relative", 0.1), "xd_c": ("relative", 0.1),
             "thetad": ("absolute", 0.5)}
BASIN_POINTS = 5


def basin_offsets(z_apex, points: int = BASIN_POINTS) -> dict:
    """The sweep axes `{"d_<state>": offsets}` of the basin box around `z_apex`."""
    import numpy as np

    if not (isinstance(points, (int, np.integer)) and points >= 2):
        raise ValueError(f"basin points must be an int >= 2, got {points!r}")
    x, _ = apex_to_state(jnp.asarray(z_apex, jnp.float64))
    x = np.asarray(x)
    from .dynamics import IX

    axes = {}
    for name, (how, half) in BASIN_BOX.items():
        u = np.linspace(-half, half, int(points))
        axes[f"d_{name}"] = u * abs(x[IX[name]]) if how == "relative" else u
    return axes


def basin_starts(z_apex, points: int = BASIN_POINTS):
    """`(x0 (points**3, 10), phi_d0)`: the basin box's starts around `z_apex`, in the
    C order of `basin_offsets`' axes (the order a sweep over those axes uses)."""
    import numpy as np

    from .dynamics import IX

    x, phi_d = apex_to_state(jnp.asarray(z_apex, jnp.float64))
    axes = basin_offsets(z_apex, points)
    grids = np.meshgrid(*axes.values(), indexing="ij")
    x0 = np.tile(np.asarray(x), (grids[0].size, 1))
    for name, g in zip(axes, grids, strict=True):
        x0[:, IX[name[2:]]] += g.ravel()
    return x0, float(phi_d)


def basin_fractions(cycles, thresholds: Thresholds | None = None, *,
                    points: int = BASIN_POINTS, n_steps: int = 100, lanes: int = 128):
    """`basin_fraction` of many cycles in one run of the sweep engine: `cycles` is a
    list of `(z_apex, params, setpoints)`; all their starts share the lanes (refilled
    as runs end), so the cost is about that of the starts, not of the cycles one after
    the other. Returns a numpy array, one fraction per cycle."""
    import numpy as np

    from .params import stack_rows
    from .sweep import run_starts

    cycles = list(cycles)
    if not cycles:
        return np.zeros(0)
    thresholds = Thresholds() if thresholds is None else thresholds
    x0s, phis = [], []
    for z, _, _ in cycles:
        x0, phi = basin_starts(z, points)
        x0s.append(x0)
        phis.append(np.full(len(x0), phi))
    m = len(x0s[0])
    p = stack_rows(c[1] for c in cycles for _ in range(m))
    s = stack_rows(c[2] for c in cycles for _ in range(m))
    res, _ = run_starts(p, s, thresholds, np.concatenate(x0s), np.concatenate(phis),
                        n_steps=n_steps, lanes=lanes)
    return (res["steps"].reshape(len(cycles), m) >= n_steps).mean(axis=1)


def basin_fraction(z_apex, params: Params, setpoints: Setpoints,
                   thresholds: Thresholds | None = None, *, points: int = BASIN_POINTS,
                   n_steps: int = 100, lanes: int = 128) -> float:
    """The fraction of the basin box's `points**3` starts around the apex `z_apex`
    (module docstring) that survive `n_steps` steps, on the sweep engine with its
    default solver (`sweep.DEFAULT_OPTS`: Dopri8, rtol 1e-9, atol 1e-10). `lanes` per
    device does not change the result (the engine's results do not depend on the
    schedule). Many cycles at once: `basin_fractions`."""
    return float(basin_fractions([(z_apex, params, setpoints)], thresholds, points=points,
                                 n_steps=n_steps, lanes=lanes)[0])


def run_apexes(rows, thresholds: Thresholds, *, n_steps: int, lanes: int, opts=None):
    """Run each row `(z_apex, params, setpoints)` from its apex point (flight,
    `apex_to_state`) for `n_steps` steps, all rows in one run of the sweep engine
    (`sweep.run_starts`; each row its own parameters); returns `(steps, result
    codes)`, numpy arrays."""
    import numpy as np

    from .params import stack_rows
    from .sweep import run_starts

    starts = [apex_to_state(jnp.asarray(z, jnp.float64)) for z, _, _ in rows]
    x0 = np.stack([np.asarray(x) for x, _ in starts])
    phi = np.asarray([float(ph) for _, ph in starts])
    p = stack_rows(r[1] for r in rows)
    s = stack_rows(r[2] for r in rows)
    res, _ = run_starts(p, s, thresholds, x0, phi, n_steps=n_steps, opts=opts,
                        lanes=lanes)
    return res["steps"], res["result"]


def check_counts(prefix: str = "", **counts):
    """`ValueError` (named, after `prefix`) unless every count is an int >= 1 (numpy
    ints too)."""
    import numpy as np

    for name, v in counts.items():
        if isinstance(v, bool) or not (isinstance(v, (int, np.integer)) and v >= 1):
            raise ValueError(f"{prefix}{name} must be an int >= 1, got {v!r}")


def largest_survived(lo, hi, run, *, n_steps: int, points: int, rounds: int) -> list:
    """Batched bisection for many items at once: for item `g`, the largest value `v` in
    `[lo[g], hi[g]]` such that `v` and every smaller value tried survived `n_steps`
    steps. Round 0 tries `lo[g]` and `points` values up to `hi[g]`; each later round
    tries `points` values strictly inside the bracket left (its upper end fell).
    `run(pairs)`, `pairs` a list of `(g, value)`, runs them all (one engine run) and
    returns `(steps, result codes)` in that order. Returns per item `{"value",
    "bracket": [survived, first fall], "first_fall": label or None, "at_limit": True
    if no value up to `hi` fell, "base_falls": True if `lo` itself fell (then
    `value` is `lo`), "tested": {value: steps}}`. The bracket's width is at most
    `(hi - lo) / points / (points + 1)**(rounds - 1)`."""
    import numpy as np

    check_counts(points=points, rounds=rounds, n_steps=n_steps)
    st = [{"lo": float(a), "hi": float(b), "tested": {}, "first": None,
           "at_limit": False, "base_falls": False, "open": True}
          for a, b in zip(lo, hi, strict=True)]
    for r in range(rounds):
        todo = [g for g, d in enumerate(st) if d["open"]]
        if not todo:
            break
        vs = {g: (np.linspace(st[g]["lo"], st[g]["hi"], points + 1) if r == 0
                  else np.linspace(st[g]["lo"], st[g]["hi"], points + 2)[1:-1])
              for g in todo}
        steps, codes = run([(g, float(v)) for g in todo for v in vs[g]])
        at = 0
        for g in todo:
            v = vs[g]
            sg, cg = np.asarray(steps[at:at + len(v)]), np.asarray(codes[at:at + len(v)])
            at += len(v)
            d = st[g]
            d["tested"].update({float(a): int(b) for a, b in zip(v, sg, strict=True)})
            ok = sg >= n_steps
            if r == 0 and not ok[0]:
                d.update(hi=d["lo"], first=Result(int(cg[0])).label, base_falls=True,
                         open=False)
                continue
            fails = np.nonzero(~ok)[0]
            if len(fails) == 0:
                if r == 0:
                    d.update(lo=d["hi"], at_limit=True, open=False)
                else:
                    d["lo"] = float(v[-1])
                continue
            f = int(fails[0])
            d["first"] = Result(int(cg[f])).label
            d["lo"], d["hi"] = (float(v[f - 1]) if f > 0 else d["lo"]), float(v[f])
    return [{"value": d["lo"], "bracket": [d["lo"], d["lo"] if d["at_limit"] else d["hi"]],
             "first_fall": None if d["at_limit"] else d["first"],
             "at_limit": d["at_limit"], "base_falls": d["base_falls"],
             "tested": d["tested"]} for d in st]


#: `max_drop`: drops tried up to `MAX_DROP`, `DROP_POINTS` per round, `DROP_ROUNDS`
#: rounds (from the paper's 7.5 %: to within 0.125 / 7 / 8 = 0.0022)
MAX_DROP = 0.2
DROP_POINTS = 7
DROP_ROUNDS = 2


def max_drops(gaits, thresholds: Thresholds | None = None, *, known: float = 0.0,
              max_drop: float = MAX_DROP, n_steps: int = 100, points: int = DROP_POINTS,
              rounds: int = DROP_ROUNDS, lanes: int = 128, opts=None) -> list:
    """The largest relative apex-height drop (the apex's `y_c` lowered by that
    fraction, `perturbed_start`) from which each gait `(z_apex, params, setpoints)`
    of `gaits` survives `n_steps` steps, up to `max_drop`: `largest_survived` from
    `known` (a drop known to be survived; it is tried too), every round for all gaits
    in one run of the sweep engine (`sweep.run_starts`, solver `opts`, default
    `sweep.DEFAULT_OPTS`). Returns per gait `{"drop", "bracket", "first_fall",
    "at_limit", "base_falls", "tested"}` (`largest_survived`; `drop` is its value)."""
    if not (0.0 <= known < max_drop < 1.0):
        raise ValueError(f"max_drop: need 0 <= known < max_drop < 1, got known={known!r}, "
                         f"max_drop={max_drop!r}")
    gaits = list(gaits)
    thresholds = Thresholds() if thresholds is None else thresholds

    def run(pairs):
        return run_apexes([(perturb_apex(jnp.asarray(gaits[g][0], jnp.float64), v),
                            gaits[g][1], gaits[g][2]) for g, v in pairs], thresholds,
                          n_steps=n_steps, lanes=lanes, opts=opts)

    out = largest_survived([known] * len(gaits), [max_drop] * len(gaits), run,
                           n_steps=n_steps, points=points, rounds=rounds)
    return [dict(drop=d.pop("value"), **d) for d in out]


def max_drop(z_apex, params: Params, setpoints: Setpoints,
             thresholds: Thresholds | None = None, **kw) -> dict:
    """`max_drops` for one gait."""
    return max_drops([(z_apex, params, setpoints)], thresholds, **kw)[0]


__all__ = ["BASIN_BOX", "BASIN_POINTS", "FRACTION", "basin_fraction", "basin_fractions",
           "basin_offsets", "basin_starts", "largest_survived", "max_drop", "max_drops",
           "MAX_DROP", "run_apexes",
           "perturb_apex", "perturbed_start", "perturbed_survival", "raise_apex",
           "survival_check"]
