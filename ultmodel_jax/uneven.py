"""Robustness of a gait on uneven ground (docs/uneven.md), on the sweep engine.

A gait is given by its cycle's apex point `z` (apex section, `return_maps.SECTIONS`)
with its parameters and set-points; every run starts at that apex with `x_c = 0` on
flat ground at 0 and meets the terrain ahead:

- `max_step`: the largest step down (or up) the gait survives for `n_steps` steps.
  The step's edge is put halfway between the foot's position at the apex and at the
  cycle's touchdown (`edge_position`), so that the foot passes it on its way down
  and (for a step down) lands on the new level. Batched bisection: each round runs
  `points` heights at once; the answer is the largest height such that it and every
  smaller height tried survived (the bracket up to the first fall is reported with
  the fall's code).
- `rough_survival`: the fraction of `seeds` rough grounds (`Terrain.rough`, pieces of
  `length` m at N(0, sigma^2) heights, from the same edge position on) on which the
  gait survives `n_steps` steps, with a Wilson score interval.
- `rough_hits` / `map_rough_hits`: a smooth prediction of that survival from the
  cycle alone (the tuning objective's `rough` term). On rough ground the gaits fall
  where the swinging foot, low above the ground just after lift-off or just before
  touchdown, passes an edge to a higher piece (`foot_hit_step`). With edges a
  distance `length` apart at a uniformly random offset, and the next piece higher than
  the current one by `dh ~ N(0, 2 sigma^2)`, the expected number of such edges per
  step is

      N = (1 / length) * integral over the flight of Q(y_f / (sqrt(2) sigma)) |xd_f| dt

  (`Q` the standard normal tail, `y_f` the foot's height above the flat cycle's
  ground): each stretch `|xd_f| dt` of the foot's travel holds an edge with
  probability `|xd_f| dt / length`, and that edge is hit when the height step exceeds
  the foot's height. The prediction `exp(-n_steps N)` for surviving `n_steps` steps
  ignores what a survived piece does to the next steps (the cycle perturbed by the
  changed ground, the piece heights the foot passes after the first edge), so it is
  a surrogate, compared with `rough_survival` in docs/uneven.md. The integral runs
  along the logged segments of one return of the map (`return_maps.resolve_segment`:
  no event is located again), so it is smooth in the cycle and the gains.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .params import Params, Setpoints, Thresholds
from .results import Result
from .terrain import Terrain, stack

STEP_MAX = 0.3  # m, the largest step height `max_step` tries by default


def _cycle_geometry(z, params, setpoints, thresholds, opts):
    """`(edge position, step length)` of one step from the apex `z` on flat ground
    (`simulate`): the edge halfway between the foot at the apex and at touchdown."""
    import jax.numpy as jnp

    from .return_maps import apex_to_state
    from .simulation import simulate

    x0, phi = apex_to_state(jnp.asarray(z, jnp.float64))
    flat = dataclasses.replace(thresholds, terrain=Terrain.flat())
    sim = simulate(x0, params, setpoints, n_steps=1, phi_d0=phi, thresholds=flat,
                   opts=opts)
    if int(sim.result) != Result.COMPLETED or not bool(sim.apex.valid[0]):
        raise ValueError(f"the gait does not complete a step from its apex on flat ground "
                         f"({Result(int(sim.result)).label}); give a cycle's apex point")
    x_td = float(sim.touchdown.state[0, 2])
    return 0.5 * (float(np.asarray(z)[1]) + x_td), float(sim.apex.state[0, 0])


def edge_position(z, params: Params, setpoints: Setpoints,
                  thresholds: Thresholds | None = None, opts=None) -> float:
    """The x (m) of the edge `max_step` and `rough_survival` put ahead of the apex:
    halfway between the foot at the apex (`x_c = 0`) and at the cycle's touchdown."""
    thresholds = Thresholds() if thresholds is None else thresholds
    return _cycle_geometry(z, params, setpoints, thresholds, opts)[0]


def _survive(rows, thresholds, terrains, n_steps, lanes, opts):
    """Run each row `(z, params, setpoints)` from its apex on its terrain of
    `terrains` (same number of breakpoints), all rows in one run of the engine (each
    row its own parameters, `perturbation.run_apexes`); returns `(steps, result
    codes)`."""
    from .perturbation import run_apexes

    th = dataclasses.replace(thresholds, terrain=stack(terrains))
    return run_apexes(rows, th, n_steps=n_steps, lanes=lanes, opts=opts)


def max_step(z, params: Params, setpoints: Setpoints,
             thresholds: Thresholds | None = None, *, up: bool = False,
             n_steps: int = 100, max_height: float = STEP_MAX, points: int = 15,
             rounds: int = 2, lanes: int = 64, opts=None) -> dict:
    """The largest step down (`up=False`) or up the gait at apex `z` survives for
    `n_steps` steps (module docstring). Returns `{"height": m, "bracket": [survived,
    first fall], "first_fall": code label or None, "edge_x": m, "at_limit": True if
    no height up to `max_height` fell, "tested": {height: steps}}`. The engine's
    solver is `opts` (default `sweep.DEFAULT_OPTS`). The bracket's width is at most
    `max_height / points / (points + 1)**(rounds - 1)` (1.25 mm by default). Many
    gaits at once: `max_steps`."""
    return max_steps([(z, params, setpoints)], thresholds, up=up, n_steps=n_steps,
                     max_height=max_height, points=points, rounds=rounds, lanes=lanes,
                     opts=opts)[0]


def max_steps(gaits, thresholds: Thresholds | None = None, *, up: bool = False,
              n_steps: int = 100, max_height: float = STEP_MAX, points: int = 15,
              rounds: int = 2, lanes: int = 64, opts=None) -> list:
    """`max_step` for each gait `(z, params, setpoints)` of `gaits`, every round of
    the bisection for all gaits in one run of the engine (the same answers as one
    gait at a time: the engine's results do not depend on the schedule)."""
    from .perturbation import check_counts, largest_survived

    thresholds = Thresholds() if thresholds is None else thresholds
    if not max_height > 0:
        raise ValueError(f"max_step: max_height must be > 0, got {max_height!r}")
    # (before the edge positions' simulations; largest_survived checks them too)
    check_counts("max_step: ", points=points, rounds=rounds, n_steps=n_steps)
    gaits = list(gaits)
    sign = 1.0 if up else -1.0
    x_e = [edge_position(z, p, s, thresholds, opts) for z, p, s in gaits]

    def run(pairs):  # round 0 tries 0 (flat ground) too
        return _survive([gaits[g] for g, _ in pairs], thresholds,
                        [Terrain.step(x_e[g], sign * h) for g, h in pairs], n_steps,
                        lanes, opts)

    out = largest_survived([0.0] * len(gaits), [float(max_height)] * len(gaits), run,
                           n_steps=n_steps, points=points, rounds=rounds)
    return [{"height": d["value"], "bracket": d["bracket"], "edge_x": x,
             "first_fall": d["first_fall"], "at_limit": d["at_limit"],
             "tested": d["tested"], "flat_falls": d["base_falls"]}
            for d, x in zip(out, x_e, strict=True)]


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion `k / n`."""
    from statistics import NormalDist

    if n <= 0:
        raise ValueError(f"wilson_interval: n must be >= 1, got {n}")
    zq = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    den = 1 + zq * zq / n
    mid = (p + zq * zq / (2 * n)) / den
    half = zq * math.sqrt(p * (1 - p) / n + zq * zq / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def pad(terrain: Terrain, n: int) -> Terrain:
    """The terrain with `n` breakpoints: extra ones 1 m apart past its last one, each
    at the last height (the ground does not change; they only fix the program's
    shape)."""
    b, h = np.asarray(terrain.breaks), np.asarray(terrain.heights)
    if len(b) > n:
        raise ValueError(f"pad: the terrain has {len(b)} breakpoints, more than {n}")
    last = b[-1] if len(b) else 0.0
    extra = last + 1.0 + np.arange(n - len(b))
    return Terrain(np.concatenate([b, extra]),
                   np.concatenate([h, np.full(n - len(b), h[-1])]))


def rough_survival(z, params: Params, setpoints: Setpoints, sigma: float, *,
                   length: float = 0.3, seeds: int = 200, first_seed: int = 0,
                   n_steps: int = 100, thresholds: Thresholds | None = None,
                   lanes: int = 64, confidence: float = 0.95, opts=None) -> dict:
    """The survival probability of the gait at apex `z` over `n_steps` steps on rough
    ground of roughness `sigma` (m) and piece length `length` (m), estimated on
    `seeds` grounds (seeds `first_seed, first_seed + 1, ...`), with its Wilson
    interval at `confidence`. The rough part starts at `edge_position` and runs for
    `n_steps + 2` step lengths and a quarter more; the terrains are padded to a
    power-of-two number of breakpoints (shared compiled programs). Many gaits at
    once: `rough_survivals`."""
    return rough_survivals([(z, params, setpoints)], sigma, length=length, seeds=seeds,
                           first_seed=first_seed, n_steps=n_steps,
                           thresholds=thresholds, lanes=lanes, confidence=confidence,
                           opts=opts)[0]


def rough_survivals(gaits, sigma: float, *, length: float = 0.3, seeds: int = 200,
                    first_seed: int = 0, n_steps: int = 100,
                    thresholds: Thresholds | None = None, lanes: int = 64,
                    confidence: float = 0.95, opts=None) -> list:
    """`rough_survival` for each gait `(z, params, setpoints)` of `gaits` (each on
    the same seeds, from its own edge position), all runs in one run of the engine."""
    thresholds = Thresholds() if thresholds is None else thresholds
    if not (isinstance(seeds, int) and seeds >= 1):
        raise ValueError(f"rough_survival: seeds must be an int >= 1, got {seeds!r}")
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"rough_survival: confidence must be in (0, 1), got {confidence}")
    gaits = list(gaits)
    geo, ts = [], []
    for z, p, s in gaits:
        x_e, step_len = _cycle_geometry(z, p, s, thresholds, opts)
        end = x_e + 1.25 * (n_steps + 2) * max(step_len, 0.1)
        geo.append((x_e, end))
        ts += [Terrain.rough(float(sigma), float(length), first_seed + i, start=x_e,
                             end=end) for i in range(seeds)]
    n_b = max(t.n_breaks for t in ts)
    size = 1 << int(math.ceil(math.log2(n_b)))
    ts = [pad(t, size) for t in ts]
    rows = [g for g in gaits for _ in range(seeds)]
    steps, codes = _survive(rows, thresholds, ts, n_steps, lanes, opts)
    out = []
    for g, (x_e, end) in enumerate(geo):
        sg, cg = steps[g * seeds:(g + 1) * seeds], codes[g * seeds:(g + 1) * seeds]
        ok = sg >= n_steps
        k = int(ok.sum())
        lo, hi = wilson_interval(k, seeds, confidence)
        falls = {}
        for c in cg[~ok]:
            lab = Result(int(c)).label
            falls[lab] = falls.get(lab, 0) + 1
        out.append({"sigma": float(sigma), "length": float(length), "seeds": seeds,
                    "first_seed": first_seed, "survived": k, "probability": k / seeds,
                    "interval": [lo, hi], "confidence": confidence, "falls": falls,
                    "edge_x": x_e, "end_x": end, "breakpoints": size,
                    "median_steps": float(np.median(sg))})
    return out


def map_rough_hits(r, params: Params, setpoints: Setpoints, opts, sigma, length):
    """`N`, the expected number of edges the foot hits per step on rough ground of
    roughness `sigma` and piece length `length` (module docstring), along the return
    `r` of a map (`return_maps.MapResult`); pure JAX, NaN where the map did not
    complete. `sigma`, `length` may be traced values."""
    import jax
    import jax.numpy as jnp

    from .dynamics import IX
    from .return_maps import resolve_segment

    yf, xdf = IX["y_f"], IX["xd_f"]
    log = r.segments
    scale = jnp.sqrt(2.0) * sigma

    def rates(x):  # Q(y / scale) |xd_f| / length (0 in stance: the foot is still)
        return (0.5 * jax.scipy.special.erfc(x[yf] / (scale * jnp.sqrt(2.0)))
                * jnp.abs(x[xdf]) / length)[None]

    def body(_, seg):
        x0, ta, ph, st = seg
        _, q = resolve_segment(x0, ta, ph, st, params, setpoints, opts, 2, rates)
        # a segment that did not run (t1 == t0) or a stance adds nothing
        return None, jnp.where((ta > 0) & ~st, q[0], 0.0)

    tau = log.t1 - log.t0
    _, q = jax.lax.scan(body, None, (log.x0, tau, log.phi_d, log.stance))
    return jnp.where(r.result == Result.COMPLETED, jnp.sum(q), jnp.nan)


def rough_hits(z, params: Params, setpoints: Setpoints, sigma: float, *,
               length: float = 0.3, n_steps: int = 100,
               thresholds: Thresholds | None = None, opts=None) -> dict:
    """The smooth prediction for the cycle at apex `z` (module docstring): the
    expected edges hit per step `hits_per_step` and `predicted_survival =
    exp(-n_steps * hits_per_step)`. One compiled program (`cycles._program`, new values
    do not recompile)."""
    import jax.numpy as jnp

    from .cycles import _program
    from .return_maps import return_map
    from .solver import with_defaults

    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"rough_hits: sigma must be > 0 m, got {sigma!r}")
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"rough_hits: length must be > 0 m, got {length!r}")
    params, setpoints, thresholds, opts = with_defaults(params, setpoints, thresholds,
                                                        opts)
    flat = dataclasses.replace(thresholds, terrain=Terrain.flat())

    def fn(zz, p, s, t, sg, ln):
        return map_rough_hits(return_map("apex")(zz, p, s, t, opts), p, s, opts, sg, ln)

    n = float(_program("rough_hits", (opts,), fn,
                       (jnp.asarray(z, jnp.float64), params, setpoints, flat,
                        jnp.asarray(sigma, jnp.float64),
                        jnp.asarray(length, jnp.float64))))
    return {"sigma": float(sigma), "length": float(length), "hits_per_step": n,
            "n_steps": int(n_steps), "predicted_survival": math.exp(-n_steps * n)}


__all__ = ["STEP_MAX", "edge_position", "map_rough_hits", "max_step", "max_steps", "pad",
           "rough_hits", "rough_survival", "rough_survivals", "wilson_interval"]
