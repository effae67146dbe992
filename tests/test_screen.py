"""The derivative-free gain screen (`ultmodel_jax.screen`).

References: `simulate` (diffrax, one cell at a time) for every screened cell's steps
and result code; Newton's residual `|P(z) - z|` and the multipliers for the cycles of
the survivors; the Latin-hypercube property of the samples."""

import math

import numpy as np
import pytest
from helpers import TUNED

import ultmodel_jax as u
from ultmodel_jax import screen as sc
from ultmodel_jax.posture import PostureBand
from ultmodel_jax.return_maps import return_map
from ultmodel_jax.solver import SolverOptions
from ultmodel_jax.starts import upright_start

S = u.Setpoints(5.0, 0.087)
# `TUNED`: a stable gait at the paper's operating point (5.0, 0.087), found by
# `ultmodel tune` (screen, then gradient tuning; docs/tuning.md): max|lambda| 0.815,
# 5.09 m/s


def test_samples_are_a_latin_hypercube():
    box = {"c": (300.0, 20000.0, "log"), "delta": (0.0, 1.0, "linear")}
    n = 50
    v = sc.sample_box(box, n, seed=3)
    q_c = (np.log(v["c"]) - np.log(300.0)) / (np.log(20000.0) - np.log(300.0))
    for q in (q_c, v["delta"]):
        assert np.all((q >= 0) & (q < 1))
        assert sorted(np.floor(q * n).astype(int)) == list(range(n))  # one per stratum
    again = sc.sample_box(box, n, seed=3)
    assert all(np.array_equal(v[k], again[k]) for k in box)


@pytest.mark.parametrize("kw, match", [
    (dict(box={"m_c": (70.0, 90.0, "linear")}), "cannot screen 'm_c'"),
    (dict(box={"c": (2000.0, 1000.0, "log")}), "low < high"),
    (dict(box={"K": (0.0, 0.5, "log")}), "log scale needs low > 0"),
    (dict(box={"K": (0.0, 0.5, "cubic")}), "scale must be one of"),
    (dict(box={"phi0": (1.0, 4.0, "linear")}), "'phi0' must be in"),
    (dict(box={"c": (1.0, 2.0)}), "must be \\(low, high, scale\\)"),
    (dict(n_samples=0), "n_samples must be"),
    (dict(start_speeds=(1.0, -0.5)), "start_speeds must be"),
    (dict(names=("xd_c_des",)), "no default range"),
])
def test_bad_screen_input(kw, match):
    with pytest.raises(ValueError, match=match):
        sc.screen_gains(u.Params(), S, **kw)


def test_screen_cells_equal_simulate_and_survivors_have_cycles():
    # a small box around the tuned gains: its gain sets hop on at 5 m/s
    box = {n: (v * 0.98, v * 1.02, "linear") for n, v in TUNED.items()}
    speeds = (0.85, 1.0)
    res = sc.screen_gains(u.Params(), S, box=box, n_samples=3, start_speeds=speeds,
                          n_steps=20, seed=1, lanes=4)
    assert res.steps.shape == (3, 2) and res.start_speeds == (0.85 * 5.0, 5.0)
    for i in range(3):
        p = u.Params(**res.gains(i))
        for k, f in enumerate(speeds):
            x0 = upright_start(p, u.Setpoints(f * 5.0, 0.087))
            sim = u.simulate(x0, p, S, n_steps=20)
            assert int(res.steps[i, k]) == int(sim.steps_completed), (i, k)
            assert int(res.result[i, k]) == int(sim.result), (i, k)
    surv = res.survivors()
    assert len(surv) >= 1  # the tuned gait's neighbours catch an upright start
    cands = sc.screen_cycles(res, u.Params(), S)
    assert len(cands) >= 1
    for c in cands:
        assert c.index in surv
        p = u.Params(**c.gains)
        r = return_map("apex")(np.asarray(c.cycle.z), p, S, u.Thresholds(),
                               SolverOptions())
        assert np.max(np.abs(np.asarray(r.z) - c.cycle.z)) <= 1e-9
        assert c.cycle.spectral_radius < 1.0
        assert math.isfinite(c.speed) and 4.0 < c.speed < 6.0
    # every cycle carries its posture; the tuned gait's neighbours lean back (about
    # -10 deg on average), so a posture filter that wants an upright trunk (0 to 15
    # deg, no slack) drops every survivor before Newton, and one around their own
    # posture keeps them
    for c in cands:
        assert -0.25 < float(c.cycle.posture.mean_theta) < -0.1
        assert c.as_json()["posture"] == c.cycle.posture.as_json()
    assert sc.screen_cycles(res, u.Params(), S, posture=PostureBand(),
                            posture_slack=0.0) == []
    lean = PostureBand(mean_min=-0.3, mean_max=-0.05, theta_min=-0.6, theta_max=0.1)
    kept = sc.screen_cycles(res, u.Params(), S, posture=lean, posture_slack=0.0)
    assert [c.index for c in kept] == [c.index for c in cands]
    # the survivors run side by side in threads: the same candidates, bit for bit,
    # as one after the other
    one = sc.screen_cycles(res, u.Params(), S, threads=1)
    assert [c.index for c in one] == [c.index for c in cands]
    for a, b in zip(one, cands, strict=True):
        assert np.array_equal(a.cycle.z, b.cycle.z) and a.speed == b.speed
        assert np.array_equal(a.cycle.multipliers, b.cycle.multipliers)
