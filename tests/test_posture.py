"""Posture measures of a cycle (`ultmodel_jax.posture`).

References and tolerances:
- the independent SciPy model (`reference_model.cycle_posture_ref`: DOP853 at rtol
  1e-12 with dense output, the mean by adaptive quadrature, the extremes by a bounded
  scalar search): mean inclination and period to 1e-9 (measured 2.5e-11 rad and
  3.4e-11 s at the stable cycle), extremes to 1e-6 rad (measured 6.4e-8);
- the soft extremes bound the exact ones from outside by at most log(samples) / k;
- the issue's own measurement of the tuned gait at (5.0, 0.087) (independent SciPy
  integration at rtol 1e-11): mean -10.1 deg, range -25.7 .. -2.9 deg.
"""

import math

import numpy as np
import pytest
from helpers import TUNED, TUNED_Z
from reference_model import RefParams, cycle_posture_ref

import ultmodel_jax as u
from ultmodel_jax import posture as pst
from ultmodel_jax.return_maps import apex_map, apex_to_state
from ultmodel_jax.starts import STABLE_GUESS, STABLE_PARAMS, STABLE_SETPOINT

CASES = [
    ("stable-2.5", STABLE_PARAMS, STABLE_SETPOINT, STABLE_GUESS),
    ("tuned-5.0", TUNED, (5.0, 0.087), TUNED_Z),
]


@pytest.mark.parametrize("name,pk,sp,z", CASES, ids=[c[0] for c in CASES])
def test_posture_matches_scipy_reference(name, pk, sp, z):
    p, s = u.Params(**pk), u.Setpoints(*sp)
    po = pst.cycle_posture(z, p, s)
    x, phi_d = apex_to_state(np.asarray(z))
    mean, lo, hi, period = cycle_posture_ref(np.asarray(x),
                                             RefParams(**pk, xd_c_des=sp[0],
                                                       l0_des=sp[1]), float(phi_d))
    assert float(po.period) == pytest.approx(period, abs=1e-9)
    assert float(po.period) == pytest.approx(float(apex_map(z, p, s).period), abs=1e-12)
    assert float(po.mean_theta) == pytest.approx(mean, abs=1e-9)
    assert float(po.min_theta) == pytest.approx(lo, abs=1e-6)
    assert float(po.max_theta) == pytest.approx(hi, abs=1e-6)
    bound = math.log(3 * pst.N_NODES) / pst.SHARPNESS
    assert float(po.min_theta) - bound <= float(po.soft_min_theta) < float(po.min_theta)
    assert float(po.max_theta) < float(po.soft_max_theta) <= float(po.max_theta) + bound
    if name == "tuned-5.0":  # the table: the tuned gait leans back
        d = po.degrees()
        assert round(d["mean_theta"], 1) == -10.1
        assert round(d["min_theta"], 1) == -25.7 and round(d["max_theta"], 1) == -2.9


def test_posture_band_checks_and_parses():
    band = pst.PostureBand.parse("0:0.2618", "-0.1745:0.5236")
    assert band.mean_max == 0.2618 and band.theta_min == -0.1745
    assert pst.PostureBand() == pst.PostureBand(0.0, math.radians(15), math.radians(-10),
                                                math.radians(30))
    with pytest.raises(ValueError, match="--posture must be MIN:MAX in rad"):
        pst.PostureBand.parse("0.1")
    with pytest.raises(ValueError, match="mean_min 0.3 > mean_max 0.1"):
        pst.PostureBand(mean_min=0.3, mean_max=0.1)
    with pytest.raises(ValueError, match="theta_max must be a finite angle"):
        pst.PostureBand(theta_max=float("nan"))
    with pytest.raises(ValueError, match="n_nodes must be an int >= 3"):
        pst.cycle_posture(STABLE_GUESS, n_nodes=2)
    p = pst.Posture(*(np.float64(v) for v in (0.1, -0.1, 0.3, -0.12, 0.32, 0.4)))
    assert pst.PostureBand(0.0, 0.2, -0.2, 0.4).contains(p)
    assert not pst.PostureBand(0.0, 0.2, -0.05, 0.4).contains(p)
    # violations in rad^2: soft extremes by default, exact ones on request
    b = pst.PostureBand(0.15, 0.2, -0.11, 0.31).as_array()
    assert float(pst.violation(b, p)) == pytest.approx(0.05**2 + 0.01**2 + 0.01**2)
    assert float(pst.violation(b, p, smooth=False)) == pytest.approx(0.05**2)


def test_tune_gait_says_when_the_posture_filter_left_no_candidate(monkeypatch):
    # the pipeline's message when the screen's posture filter dropped every survivor
    # (the library calls it makes are replaced: this checks the message only)
    import types

    from ultmodel_jax import cycles, pipelines, screen, tuning

    fake = types.SimpleNamespace(result=types.SimpleNamespace(label="converged"),
                                 z=np.zeros(9))
    monkeypatch.setattr(cycles, "find_limit_cycle", lambda *a, **k: fake)
    monkeypatch.setattr(tuning, "cycle_speed", lambda *a, **k: 1.0)
    monkeypatch.setattr(screen, "screen_and_tune", lambda *a, **k: (
        None, {"survivors": 4, "posture_filter": {**pst.PostureBand().as_json(),
                                                  "slack": 0.1}}))
    ob = tuning.Objective(posture=1.0)
    with pytest.raises(pipelines.NoCycleError,
                       match=r"no cycle to tune from \(4 survivors, none with a posture "
                             r"within 0.1 rad of the posture band\)"):
        pipelines.tune_gait(u.Params(), u.Setpoints(), gains=("c",), screen=10,
                            z0=np.zeros(9), objective=ob)


def test_new_values_do_not_retrace_the_posture_program():
    from ultmodel_jax import cycles

    p, s = u.Params(**STABLE_PARAMS), u.Setpoints(*STABLE_SETPOINT)
    pst.cycle_posture(STABLE_GUESS, p, s)
    n = cycles.TRACES["posture"]
    po = pst.cycle_posture(np.asarray(STABLE_GUESS) * 1.0001,
                           u.Params(c=3810.0, d_vpp=0.1), u.Setpoints(2.51, 0.05))
    assert n + cycles.LOADS["posture"] >= 1 and cycles.TRACES["posture"] == n
    assert np.isfinite(float(po.mean_theta))
