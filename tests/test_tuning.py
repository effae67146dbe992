"""Gain tuning through the limit cycle.

References and tolerances:
- the gradient of the tuning objective (every term: stability surrogate, speed,
  robustness, lift-off margin), taken by forward-mode autodiff through the IFT fixed
  point, equals Richardson-extrapolated central differences of the objective with Newton
  re-solved at every perturbed gain set (h = 1e-4, 5e-5 in the log/logit variables):
  relative error <= 1e-5 per component (plain central differences at h = 1e-4 are off
  by 2e-4, converging to the AD value as h^2);
- the IFT tangent dz*/du equals the same differences of Newton fixed points;
- Gelfand's surrogate is an upper bound of the spectral radius and converges to it;
- a rejected step never changes the gains or the cycle: after forced rejections the
  returned cycle is a fixed point of the returned gains (re-solved independently).
"""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import strict_json

import ultmodel_jax as u
from ultmodel_jax import cycles
from ultmodel_jax import tuning as tn
from ultmodel_jax.cycles import find_limit_cycle
from ultmodel_jax.posture import PostureBand, cycle_posture
from ultmodel_jax.starts import STABLE_GUESS

P = u.Params(c=3800.0, d_vpp=0.1)
S = u.Setpoints(2.5, 0.05)
GUESS = list(STABLE_GUESS)
# the paper's five gains, delta and the set-point l0_des: seven, as the atlas tunes
# (its seventh is b_leg), so that this file, the atlas, the ground terms' tests, the
# gain-tuning notebook and the CLI test run one tuning program (it depends on the
# number of gains, not on which)
GAINS = ("c", "b", "K", "phi0", "d_vpp", "delta", "l0_des")
# a posture band the stable cycle here violates on three sides (its mean inclination is
# 0.170 rad, its range 0.073 .. 0.246 rad), so that the posture term and its gradient
# are not zero
BAND = PostureBand(mean_min=0.2, mean_max=0.3, theta_min=0.1, theta_max=0.2)
# every term on but the ground terms (one compiled program holds every term, each
# switched by its weight: every objective here and the CLI test share it)
OB_ALL = tn.Objective.parse(
    "stability,speed=10,robustness=0.5,margin=0.1,fold=0.1,posture=0.2",
    perturbation=0.01, posture_band=BAND)
# weighted for stability, with robustness and posture on at a tiny weight (their parts
# are computed: `TuneAux` holds NaN for a term that is off)
OB = tn.Objective.parse("stability,robustness=1e-9,margin=0.1,fold=0.1,posture=1e-9",
                        perturbation=0.01, posture_band=BAND)
# the posture term alone (the others weighted 1e-12), for its own gradient check
OB_POSTURE = tn.Objective.parse(
    "stability=1e-12,speed=1e-12,robustness=1e-12,margin=1e-12,fold=1e-12,posture=1",
    perturbation=0.01, posture_band=BAND)


@pytest.fixture(scope="module")
def cycle():
    c = find_limit_cycle(P, S, z0=GUESS)
    assert c.stable
    return c


def test_gelfand_bounds_and_converges():
    rng = np.random.default_rng(0)
    for _ in range(20):
        J = rng.normal(size=(6, 6)) * rng.uniform(0.1, 3)
        rho = np.max(np.abs(np.linalg.eigvals(J)))
        g5 = float(tn.gelfand_radius(jnp.asarray(J), 5))
        g8 = float(tn.gelfand_radius(jnp.asarray(J), 8))
        assert rho <= g8 * (1 + 1e-12) <= g5 * (1 + 1e-9)
        assert g8 == pytest.approx(rho, rel=0.05)
    # a defective-free diagonal matrix: surrogate = radius up to the n^(1/2k) factor
    g = float(tn.gelfand_radius(jnp.diag(jnp.array([0.5, -0.9, 0.1])), 5))
    assert 0.9 <= g <= 0.9 * 3 ** (1 / 64) + 1e-12


def _richardson(f, u0, h):
    """Central differences at h and h/2, extrapolated: error O(h^4)."""
    cols = []
    for i in range(len(u0)):
        d = []
        for hh in (h, h / 2):
            e = np.zeros(len(u0))
            e[i] = hh
            d.append((np.asarray(f(u0 + e)) - np.asarray(f(u0 - e))) / (2 * hh))
        cols.append((4 * d[1] - d[0]) / 3)
    return np.stack(cols, axis=-1)


def _n_programs():
    # the tuning objective's programs this process traced or loaded from the cache
    return cycles.TRACES["tune_objective"] + cycles.LOADS["tune_objective"]


def test_objective_gradient_matches_finite_differences(cycle):
    prob = tn.make_problem(P, S, gains=GAINS, objective=OB_ALL)
    u0 = np.zeros(len(GAINS))
    aux, grad, dz = tn._value_and_grad(prob, jnp.asarray(u0), jnp.asarray(cycle.z))
    assert float(aux.residual) <= 1e-10
    assert np.isfinite(float(aux.contraction))
    assert float(aux.liftoff_acceleration) > 0
    assert np.isfinite(float(aux.fold))
    # the parts are what they claim: radius bound and speed of the cycle
    rho = np.max(np.abs(np.linalg.eigvals(np.asarray(aux.jacobian))))
    assert rho <= float(aux.gelfand) <= 1.5 * rho
    assert rho == pytest.approx(cycle.spectral_radius, rel=1e-8)

    def obj_and_z(uu):  # (the same compiled program; its aux holds both)
        a = tn._value_and_grad(prob, jnp.asarray(uu), jnp.asarray(cycle.z))[0]
        return np.r_[float(a.total), np.asarray(a.z)]

    h = 1e-4
    n_programs = _n_programs()
    assert n_programs >= 1
    fd_all = _richardson(obj_and_z, u0, h)  # (one evaluation per point for both)
    fd, fdz = fd_all[0], fd_all[1:]
    # other gain values (u) and another problem of the same structure (other
    # parameter and set-point values) run the same program
    other = tn.make_problem(u.Params(c=3810.0), u.Setpoints(2.51, 0.05), gains=GAINS,
                            objective=OB_ALL)
    tn._value_and_grad(other, jnp.asarray(u0), jnp.asarray(cycle.z))
    assert _n_programs() == n_programs
    # so does an objective with its optional terms off: those parts read NaN and add
    # nothing (the total is the stability bound alone)
    plain = tn.make_problem(P, S, gains=GAINS, objective=tn.Objective(stability=1.0))
    a0 = tn._value_and_grad(plain, jnp.asarray(u0), jnp.asarray(cycle.z))[0]
    assert _n_programs() == n_programs
    assert np.isnan([float(a0.contraction), float(a0.liftoff_acceleration),
                     float(a0.posture_violation), float(a0.step_contraction),
                     float(a0.rough_hits)]).all()
    assert float(a0.total) == float(a0.gelfand) == float(aux.gelfand)
    # and the same gains in another order: the same program, the same objective, the
    # gradient in that order
    rev = tn.make_problem(P, S, gains=GAINS[::-1], objective=OB_ALL)
    a_rev, g_rev, _ = tn._value_and_grad(rev, jnp.asarray(u0), jnp.asarray(cycle.z))
    assert _n_programs() == n_programs
    assert float(a_rev.total) == pytest.approx(float(aux.total), rel=1e-13)
    np.testing.assert_allclose(np.asarray(g_rev)[::-1], np.asarray(grad), rtol=1e-12)
    g = np.asarray(grad)
    assert np.all(np.abs(g) > 1e-3)  # every gain matters here
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7 * np.max(np.abs(g)))
    dz = np.asarray(dz)
    np.testing.assert_allclose(dz, fdz, rtol=1e-5, atol=1e-6 * np.max(np.abs(dz)))


def test_posture_term_and_its_gradient(cycle):
    prob = tn.make_problem(P, S, gains=GAINS, objective=OB_POSTURE)
    u0 = np.zeros(len(GAINS))
    n_programs = _n_programs()
    aux, grad, _ = tn._value_and_grad(prob, jnp.asarray(u0), jnp.asarray(cycle.z))
    assert _n_programs() == n_programs  # OB_ALL's program
    # the term is the band's squared violations in units of POSTURE_SCALE, from the
    # cycle's posture (the same numbers as the cycle's own record)
    po = aux.posture
    ref = cycle_posture(cycle.z, P, S)
    for n in ("mean_theta", "min_theta", "max_theta", "soft_min_theta",
              "soft_max_theta"):
        assert float(getattr(po, n)) == pytest.approx(float(getattr(ref, n)), abs=1e-9)
    assert float(po.soft_min_theta) < float(po.min_theta) < BAND.theta_min
    assert float(po.soft_max_theta) > float(po.max_theta) > BAND.theta_max
    assert float(po.mean_theta) < BAND.mean_min
    want = ((BAND.mean_min - float(po.mean_theta)) ** 2
            + (BAND.theta_min - float(po.soft_min_theta)) ** 2
            + (float(po.soft_max_theta) - BAND.theta_max) ** 2) / tn.POSTURE_SCALE**2
    assert float(aux.posture_violation) == pytest.approx(want, rel=1e-12)
    assert float(aux.total) == pytest.approx(want, rel=1e-9)

    def obj(uu):
        return tn._value_and_grad(prob, jnp.asarray(uu), jnp.asarray(cycle.z))[0].total

    g = np.asarray(grad)
    assert np.max(np.abs(g)) > 1e-2
    fd = _richardson(obj, u0, 1e-4)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7 * np.max(np.abs(g)))


def test_reparametrisation_keeps_ranges():
    names = ("c", "phi0", "l0_des", "b_leg", "delta")
    p, s = u.Params(b_leg=0.0, delta=0.3), u.Setpoints(5.0, 0.087)
    ref = tn._ref_values(names, p, s)
    v0 = tn._values(jnp.zeros(5), names, ref, p)
    assert float(v0["c"]) == pytest.approx(1900.0)
    assert float(v0["phi0"]) == pytest.approx(math.radians(70.0))
    assert float(v0["l0_des"]) == pytest.approx(0.087)
    assert float(v0["b_leg"]) == tn.ZERO_START["b_leg"]
    assert float(v0["delta"]) == pytest.approx(0.3)
    for big in (-40.0, 40.0):
        v = tn._values(jnp.full(5, big), names, ref, p)
        assert float(v["c"]) >= 0 and float(v["b_leg"]) >= 0
        assert 0 <= float(v["phi0"]) <= math.pi / 2
        assert 0 <= float(v["l0_des"]) <= 1.0
        assert -math.pi / 2 <= float(v["delta"]) <= math.pi / 2


def test_rejected_steps_keep_the_last_cycle(cycle):
    # a huge step size: trial steps lose the cycle and are rejected, then recover
    res = tn.tune_gains(P, S, z0=cycle.z, gains=GAINS, learning_rate=3.0, iterations=3,
                        objective=OB_ALL)
    assert any(not h.accepted for h in res.history)
    assert all(h.reason.startswith("rejected") for h in res.history if not h.accepted)
    assert all(np.isnan(h.spectral_radius) for h in res.history
               if h.reason.startswith("rejected: Newton"))
    again = find_limit_cycle(res.params, res.setpoints, z0=res.cycle_after.z)
    assert again.residual <= 1e-10
    np.testing.assert_allclose(again.z, res.cycle_after.z, atol=1e-9)
    assert again.spectral_radius == pytest.approx(res.cycle_after.spectral_radius,
                                                  rel=1e-7)
    for n in GAINS:
        model = res.params if n in u.Params.__dataclass_fields__ else res.setpoints
        assert float(getattr(model, n)) == pytest.approx(res.values_after[n])


def test_tuning_lowers_the_radius(cycle):
    # With delta and l0_des among the gains, at learning rate 0.02 the first three
    # trial steps are rejected and the accepted fourth lowers max|lambda| (0.770 ->
    # 0.748) but raises the objective (1.039 -> 1.077: Adam's first steps move every
    # variable by about the step size, which is no descent direction here). At 0.01
    # the second accepted step brings it to 1.008, max|lambda| 0.756 (measured).
    res = tn.tune_gains(P, S, z0=cycle.z, gains=GAINS, iterations=4,
                        learning_rate=0.01, objective=OB)
    acc = [h for h in res.history if h.accepted]
    assert acc and res.cycle_after.result.label == "converged"
    assert res.objective_history[-1] < res.objective_history[0]
    assert res.cycle_after.spectral_radius < cycle.spectral_radius
    d = res.as_json()
    for key in ("section", "coordinates", "gains_before", "gains_after",
                "objective_history", "multipliers_before", "multipliers_after",
                "z_before", "z_after", "speed_before", "speed_after", "result"):
        assert key in d
    assert d["gains_before"]["c"] == pytest.approx(3800.0)


@pytest.mark.parametrize("kw, match", [
    (dict(gains=("m_c",)), "cannot tune 'm_c'"),
    (dict(gains=("c", "c")), "twice"),
    (dict(gains=()), "at least one"),
    (dict(section="touchdown", objective=tn.Objective(robustness=1.0),
          z0=np.zeros(6)), "robustness"),
    (dict(section="sideways"), "unknown section"),
    (dict(z0=[1.0, 2.0]), "z0 must be 9"),
    (dict(iterations=0), "iterations"),
    (dict(gains=("l0_des",), setpoints=u.Setpoints(2.5, 0.0)), "l0_des needs a start"),
    (dict(learning_rate=-1.0), "learning_rate"),
])
def test_bad_input(kw, match):
    kw = {"z0": GUESS, **kw}
    s = kw.pop("setpoints", S)
    with pytest.raises(ValueError, match=match):
        tn.tune_gains(P, s, **kw)


@pytest.mark.parametrize("text, match", [
    ("stability,sped", "unknown objective term 'sped'"),
    ("speed=fast", "must be a number"),
    ("stability=0", "at least one weight"),
    ("stability=-1", "finite and >= 0"),
])
def test_objective_parse_errors(text, match):
    with pytest.raises(ValueError, match=match):
        tn.Objective.parse(text)
    assert tn.Objective.parse("stability,speed=10").speed == 10.0


def test_screen_and_tune_starts_from_a_survivor_and_reports_the_given_before():
    # here, not in test_screen.py: it tunes with this file's program (seven gains,
    # OB_ALL), compiled once per test process; the atlas's seven, which the screen's
    # box holds
    from helpers import TUNED

    from ultmodel_jax import screen as sc

    gains = ("c", "b", "K", "phi0", "d_vpp", "delta", "b_leg")
    box = {n: (v * 0.99, v * 1.01, "linear") for n, v in TUNED.items() if n in gains}
    assert set(box) == set(gains)
    p, s5 = u.Params(b_leg=TUNED["b_leg"]), u.Setpoints(5.0, 0.087)
    # OB_ALL's posture band is far from these gaits' (they lean back): a posture slack
    # of 1.5 rad lets the screen's posture filter pass them
    kw = dict(gains=gains, objective=OB_ALL, box=box, n_samples=2, candidates=1,
              check_steps=5, perturbation=0.075, max_iterations=3, lanes=4,
              posture_slack=1.5)
    res, summary = sc.screen_and_tune(p, s5, **kw)
    assert summary["survivors"] >= 1 and summary["cycles"] >= 1
    assert summary["posture_filter"] == {**BAND.as_json(), "slack": 1.5}
    assert len(summary["tried"]) == 1
    assert res is not None and summary["start"]["index"] == summary["tried"][0]["index"]
    start = summary["start"]
    # the tuning started at the screened gain set and its cycle
    assert res.values_before == pytest.approx({n: start["gains"][n] for n in gains})
    np.testing.assert_allclose(res.cycle_before.z, start["z"], atol=1e-9)
    # its check is the simulation from the tuned apex lowered by 7.5 %
    sim = tn.perturbed_survival(res.cycle_after.z, res.params, s5, fraction=0.075,
                                n_steps=5)
    assert summary["tried"][0]["check"] == {"steps": int(sim.steps_completed),
                                            "result": u.Result(int(sim.result)).label}
    assert summary["passed"] == (res.converged and int(sim.steps_completed) == 5)
    # with before=(cycle, speed), "before" is the given model's gains and that cycle
    res2, _ = sc.screen_and_tune(p, s5, before=(res.cycle_after, 1.23), **kw)
    assert res2.values_before == pytest.approx({n: float(getattr(p, n)) for n in gains})
    assert res2.cycle_before is res.cycle_after and res2.speed_before == 1.23
    np.testing.assert_allclose(res2.cycle_after.z, res.cycle_after.z, atol=1e-12)


def test_tune_cli_json(capsys):
    # here, not in test_cli.py: `ultmodel tune` runs in this process with this file's
    # program (seven gains, OB_ALL), compiled once per test process
    from helpers import run_cli

    from ultmodel_jax.figures import STABLE_GUESS

    z0 = json.dumps(STABLE_GUESS)
    code, out, _ = run_cli(["tune", "--xd-des", "2.5", "--l0-des", "0.05", "--set",
                            "c=3800", "--set", "d_vpp=0.1", "--z0", z0,
                            "--iterations", "2", "--learning-rate", "0.02",
                            "--gains", ",".join(GAINS), "--screen", "0",
                            # the terms of tests/test_tuning.py (one compilation)
                            "--objective",
                            "stability,speed=10,robustness=0.5,margin=0.1,fold=0.1",
                            "--posture", "0.2:0.3", "--posture-range", "0.1:0.2",
                            "--perturbation", "0.01", "--check-steps", "3", "--json"],
                           capsys)
    assert code == 0
    d = strict_json(out)
    for key in ("section", "coordinates", "gains_before", "gains_after",
                "objective_history", "multipliers_before", "multipliers_after",
                "z_before", "z_after", "speed_before", "speed_after", "result"):
        assert key in d, key
    assert d["gains_before"]["c"] == 3800.0 and d["result"] == "converged"
    assert set(d["gains_after"]) == set(GAINS)
    assert "screen" not in d
    assert len(d["objective_history"]) == 1 + 2 - d["rejected_steps"]
    # the survival check is the simulation from the -7.5 % apex, before and after
    for when, vals, z in (("before", d["gains_before"], d["z_before"]),
                          ("after", d["values_after"], d["z_after"])):
        p = u.Params(**{k: v for k, v in {**{"c": 3800.0, "d_vpp": 0.1}, **vals}.items()
                        if k in u.Params.__dataclass_fields__})
        sp = u.Setpoints(2.5, vals["l0_des"])  # (l0_des is among the tuned gains)
        sim = tn.perturbed_survival(z, p, sp, fraction=0.01, n_steps=3)
        assert d["check"][when] == {"steps": int(sim.steps_completed),
                                    "result": u.Result(int(sim.result)).label}
        # the cycle's posture (rad), as the posture module measures it
        assert set(d[f"posture_{when}"]) == {"mean_theta", "min_theta", "max_theta"}
        po = cycle_posture(z, p, sp).as_json()
        assert d[f"posture_{when}"] == pytest.approx(po, abs=1e-10)
    code, _, err = run_cli(["tune", "--gains", "m_c", "--z0", z0], capsys)
    assert code == 2 and "cannot tune 'm_c'" in err
    code, _, err = run_cli(["tune", "--objective", "speedy", "--z0", z0], capsys)
    assert code == 2 and "unknown objective term 'speedy'" in err
    code, _, err = run_cli(["tune", "--screen", "-1", "--z0", z0], capsys)
    assert code == 2 and "--screen must be >= 0" in err
    code, _, err = run_cli(["tune", "--gains", "xd_c_des", "--z0", z0], capsys)
    assert code == 2 and "varies gains of" in err
    code, _, err = run_cli(["tune", "--posture", "0.1", "--z0", z0], capsys)
    assert code == 2 and "--posture must be MIN:MAX in rad, got '0.1'" in err
    code, _, err = run_cli(["tune", "--posture-range", "0.3:0.1", "--z0", z0], capsys)
    assert code == 2 and "theta_min 0.3 > theta_max 0.1" in err
    code, _, err = run_cli(["tune", "--posture", "0:2", "--z0", z0], capsys)
    assert code == 2 and "mean_max must be a finite angle in (-pi/2, pi/2)" in err
