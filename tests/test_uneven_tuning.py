"""Tuning for uneven ground (`tuning.Objective` terms `step_down` and `rough`;
`uneven.rough_hits`):

- the rough-ground prediction (an integral along the cycle's foot path) against the
  independent SciPy model (`reference_model.cycle_rough_hits_ref`, adaptive
  quadrature of DOP853's dense output at rtol 1e-12), to 1e-7 relative;
- the step_down term's premise, a step down met in flight = the apex raised by the
  step's height, by simulating both (`simulate` on the terrain vs on flat ground);
- the gradient of an objective with both terms against central differences;
- a tuning run with `keep_certified` accepts only certified gaits and reports both
  terms before and after; bad settings are clear errors;
- the atlas's uneven-ground columns, all cells in one engine run, equal each gait
  measured alone.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import event_list
from reference_model import RefParams, cycle_rough_hits_ref

import ultmodel_jax as u
from ultmodel_jax import presets, tuning, uneven
from ultmodel_jax.perturbation import raise_apex
from ultmodel_jax.return_maps import apex_to_state
from ultmodel_jax.terrain import Terrain

PRESET = presets.get("upright_5.0_0.087")
N = 4  # steps of the simulations (as tests/test_terrain.py: shared programs)
# every gain, so that the compiled objective is the one `ultmodel tune` runs
NAMES = ("c", "b", "K", "phi0", "d_vpp", "delta", "b_leg")
OBJECTIVE = tuning.Objective(stability=1.0, speed=10.0, step_down=1.0, rough=0.1)


def _gait():
    return PRESET.params(u.Params()), u.Setpoints(*PRESET.setpoint)


@pytest.mark.parametrize("sigma,length", [(0.02, 0.3), (0.005, 1.0)])
def test_rough_hits_matches_scipy_reference(sigma, length):
    p, s = _gait()
    got = uneven.rough_hits(PRESET.z, p, s, sigma, length=length, n_steps=100)
    x, phi = apex_to_state(jnp.asarray(PRESET.z))
    ref = cycle_rough_hits_ref(np.asarray(x), RefParams(**PRESET.gains,
                                                        xd_c_des=PRESET.setpoint[0],
                                                        l0_des=PRESET.setpoint[1]),
                               float(phi), sigma, length)
    assert got["hits_per_step"] == pytest.approx(ref, rel=1e-7)
    assert got["predicted_survival"] == pytest.approx(np.exp(-100 * ref), rel=1e-5)


def test_step_down_in_flight_is_the_raised_apex():
    """A step down of h whose edge the foot passes before touchdown, against the same
    gait started h higher on flat ground: the same events, heights shifted by h
    (to solver tolerance: the solver restarts at the edge)."""
    p, s = _gait()
    h = 0.1
    x_e = uneven.edge_position(PRESET.z, p, s)
    x0, phi = apex_to_state(jnp.asarray(PRESET.z))
    a = event_list(u.simulate(x0, p, s, n_steps=N, phi_d0=phi, thresholds=u.Thresholds(
        terrain=Terrain.step(x_e, -h))))
    xr, phr = apex_to_state(raise_apex(jnp.asarray(PRESET.z), h))
    b = event_list(u.simulate(xr, p, s, n_steps=N, phi_d0=phr))
    assert [e[0] for e in a] == [e[0] for e in b] and len(a) >= 3 * N
    shift = np.zeros(10)
    shift[[1, 3]] = h  # y_c, y_f
    for ea, eb in zip(a, b, strict=True):
        assert abs(ea[1] - eb[1]) <= 1e-7
        np.testing.assert_allclose(np.asarray(ea[2]) + shift, eb[2], rtol=0, atol=1e-7)


def test_ground_terms_gradient_matches_central_differences():
    p, s = _gait()
    prob = tuning.make_problem(p, s, gains=NAMES, objective=OBJECTIVE)
    z0 = np.asarray(PRESET.z)
    aux, g, _ = tuning.evaluate(prob, np.zeros(len(NAMES)), z0)
    assert np.isfinite(float(aux.step_contraction)) and float(aux.rough_hits) > 0
    # the term is the prediction of `uneven.rough_hits` at the same cycle
    want = uneven.rough_hits(np.asarray(aux.z), p, s, OBJECTIVE.rough_sigma,
                             length=OBJECTIVE.rough_length)["hits_per_step"]
    assert float(aux.rough_hits) == pytest.approx(want, rel=1e-9)
    h = 1e-4
    for i in (0, 3, 5):  # c (log scale), phi0 and delta (logistic)
        e = np.zeros(len(NAMES))
        e[i] = h
        fp = float(tuning.evaluate(prob, e, np.asarray(aux.z))[0].total)
        fm = float(tuning.evaluate(prob, -e, np.asarray(aux.z))[0].total)
        assert float(g[i]) == pytest.approx((fp - fm) / (2 * h), rel=1e-5, abs=1e-6), \
            NAMES[i]


def test_tuning_keeps_the_gait_certified_and_reports_the_ground_terms():
    p, s = _gait()
    with pytest.raises(ValueError, match="keep_certified needs a start cycle"):
        tuning.tune_gains(p, s, z0=PRESET.z, gains=NAMES, objective=OBJECTIVE,
                          iterations=1, keep_certified=True, target_radius=0.5)
    res = tuning.tune_gains(p, s, z0=PRESET.z, gains=NAMES, objective=OBJECTIVE,
                            iterations=3, keep_certified=True)
    for h in res.history:  # every accepted step is a certified gait
        if h.accepted:
            assert h.spectral_radius <= 0.9 and abs(h.speed / 5.0 - 1) <= 0.02
        else:
            assert h.reason.startswith("rejected")
    assert res.cycle_after.spectral_radius <= 0.9
    out = res.as_json()
    for key in ("ground_before", "ground_after"):
        g = out[key]
        assert g["step_height"] == 0.1 and g["rough_sigma"] == 0.02
        assert g["rough_predicted_survival"] == pytest.approx(
            np.exp(-100 * g["rough_hits_per_step"]))
    accepted = [h for h in res.history if h.accepted]
    if accepted:
        assert out["ground_after"] == accepted[-1].ground
    assert out["objective_history"][0] == pytest.approx(res.objective_before)


@pytest.mark.parametrize("kw,words", [
    (dict(step_height=0.0), "step_height must be a number > 0"),
    (dict(rough_sigma=-0.01), "rough_sigma must be a number > 0"),
    (dict(rough_length=float("nan")), "rough_length must be a number > 0"),
    (dict(rough_steps=0), "rough_steps must be an int >= 1"),
    (dict(rough_target=1.0), "rough_target must be in (0, 1)"),
])
def test_bad_ground_term_settings_are_clear_errors(kw, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        tuning.Objective(rough=1.0, **kw)


def test_tuning_refuses_a_terrain_and_the_step_term_off_the_apex_section():
    p, s = _gait()
    t = u.Thresholds(terrain=Terrain.step(1.0, -0.1))
    with pytest.raises(ValueError, match="thresholds.terrain must be flat"):
        tuning.tune_gains(p, s, t, z0=PRESET.z, gains=("c",), objective=OBJECTIVE)
    with pytest.raises(ValueError, match="the step_down term perturbs the apex height"):
        tuning.tune_gains(p, s, z0=np.zeros(6), gains=("c",), section="touchdown",
                          objective=dataclasses.replace(OBJECTIVE, robustness=0.0))
    with pytest.raises(ValueError, match="unknown objective term 'bumps'"):
        tuning.Objective.parse("stability,bumps=1")
    ob = tuning.Objective.parse("stability,rough=2,step_down", rough_sigma=0.01)
    assert ob.rough == 2.0 and ob.step_down == 1.0 and ob.rough_sigma == 0.01


def test_atlas_uneven_columns_equal_each_gait_alone():
    """`atlas.fill_uneven` measures all certified cells in the same engine runs
    (`uneven.max_steps`, `uneven.rough_survivals`); each cell equals its gait
    measured alone (`max_step`, `rough_survival`), and the atlas file carries them."""
    from ultmodel_jax import atlas as A

    names = ("upright_4.6_0.091", "upright_5.0_0.087")
    spec = A.AtlasSpec(xd_c_des=(4.6, 5.0), l0_des=(0.087, 0.091), uneven=True,
                       rough_sigma=0.01, rough_seeds=3)
    cells = {(0, 1): presets.get(names[0]), (1, 0): presets.get(names[1])}
    records = {k: {"status": "certified", "z": list(pr.z), "gains": dict(pr.gains)}
               for k, pr in cells.items()}
    records[(0, 0)] = {"status": "unstable"}
    kw = dict(n_steps=N, points=3, rounds=2, lanes=4)
    out = A.fill_uneven(spec, records, **kw)
    assert "rough_survival" not in out[(0, 0)]
    for k, pr in cells.items():
        p, s = pr.params(u.Params()), u.Setpoints(*pr.setpoint)
        # (the step down runs the same code with the other sign)
        alone = uneven.max_step(pr.z, p, s, up=True, max_height=uneven.STEP_MAX, **kw)
        assert out[k]["max_step_up"] == alone["height"], k
        assert 0 < out[k]["max_step_down"] <= uneven.STEP_MAX
        alone = uneven.rough_survival(pr.z, p, s, 0.01, seeds=3, n_steps=N, lanes=4)
        assert out[k]["rough_survival"] == alone["probability"], k
    ds = A.to_dataset(spec, out)
    assert float(ds["max_step_up"].sel(xd_c_des=5.0, l0_des=0.087)) == out[(1, 0)][
        "max_step_up"]
    assert np.isnan(float(ds["rough_survival"].sel(xd_c_des=4.6, l0_des=0.087)))
    assert "0.01" in ds.attrs["rough_ground"]
    assert spec.config()["uneven"] == {"rough_sigma": 0.01, "rough_seeds": 3}
    assert "uneven" not in A.AtlasSpec(xd_c_des=(5.0,), l0_des=(0.087,)).config()
