"""Uneven ground (docs/model.md, uneven ground): the terrain in the simulator, the
sweep engine and the return maps, against the SciPy reference (tests/reference_model.py,
its own terrain code), an analytic ballistic drop, flat ground bit for bit, and the
Jacobian through a touchdown on a step against central differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_events_match, event_list
from reference_model import RefParams, simulate_ref

import ultmodel_jax as u
from ultmodel_jax import presets
from ultmodel_jax import terrain as T
from ultmodel_jax.results import Result
from ultmodel_jax.return_maps import apex_map, apex_to_state
from ultmodel_jax.terrain import Terrain

TOL = 1e-7  # as tests/test_reference.py: event times and states, absolute
# Steps of every run (one compiled simulate program per terrain shape, shared by the
# tests; `n_steps` is a static argument of `simulate`)
N = 4

PRESET = presets.get("upright_5.0_0.087")


def _gait():
    p = PRESET.params(u.Params())
    s = u.Setpoints(*PRESET.setpoint)
    x0, phi = apex_to_state(jnp.asarray(PRESET.z))
    return p, s, np.asarray(x0), float(phi)


def _ref_params(p, s):
    names = [f for f in u.params.PARAM_NAMES]
    return RefParams(**{n: float(getattr(p, n)) for n in names},
                     xd_c_des=float(s.xd_c_des), l0_des=float(s.l0_des))


# ------------------------------------------------------------------ terrain objects

def test_height_index_and_edges():
    tr = Terrain(np.array([1.0, 2.0, 3.5]), np.array([0.0, -0.1, 0.05, 0.2]))
    xs = np.array([-5.0, 0.999, 1.0, 1.5, 2.0, 3.49, 3.5, 10.0])
    want_i = [0, 0, 1, 1, 2, 2, 3, 3]  # a point on a breakpoint stands to its right
    assert [int(T.index(tr, x)) for x in xs] == want_i
    assert [float(T.height(tr, x)) for x in xs] == [tr.heights[i] for i in want_i]
    # the engine's row layout: breakpoint axis first, lanes last
    rows = T.Terrain(np.repeat(tr.breaks[:, None], len(xs), 1),
                     np.repeat(tr.heights[:, None], len(xs), 1))
    assert np.asarray(T.index(rows, jnp.asarray(xs))).tolist() == want_i
    assert float(T.edge_distance(tr, 1, 1.2)) == pytest.approx(0.2)
    assert float(T.edge_distance(tr, 1, 1.9)) == pytest.approx(0.1)
    assert int(T.crossed_index(tr, 1, 2.0 - 1e-12)) == 2
    assert int(T.crossed_index(tr, 1, 1.0 + 1e-12)) == 0
    assert float(T.edge_distance(Terrain.step(1.0, 0.1), 0, -3.0)) == pytest.approx(4.0)


@pytest.mark.parametrize("text,fragment", [
    ("step:x=1.5", "missing dh"),
    ("step:x=a,dh=0.1", "x must be a number"),
    ("step:x=1,dh=0.1,w=2", "unknown key 'w'"),
    ("rough:sigma=0.02", "missing length"),
    ("rough:sigma=-1,length=0.3", "sigma must be >= 0"),
    ("hills", "expected flat, step"),
])
def test_bad_terrain_text_is_a_clear_error(text, fragment):
    with pytest.raises(ValueError, match=fragment):
        T.parse(text)


def test_bad_terrain_arrays_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="strictly increasing"):
        T.validate(Terrain(np.array([2.0, 1.0]), np.zeros(3)))
    with pytest.raises(ValueError, match="one entry more"):
        T.validate(Terrain(np.array([1.0]), np.zeros(3)))
    f = tmp_path / "bad.json"
    f.write_text('{"breaks": [1.0]}')
    with pytest.raises(ValueError, match="terrain file"):
        T.parse(str(f))
    f.write_text('{"breaks": [1.0, 2.0], "heights": [0, -0.1, 0]}')
    tr = T.parse(str(f))
    assert tr.n_breaks == 2
    with pytest.raises(ValueError, match="strictly increasing"):
        u.simulate(np.zeros(10) + [0, 1.2, 0.3, 0.2, 0, 5, 0, 5, 0, 0],
                   thresholds=u.Thresholds(terrain=Terrain(np.array([2.0, 1.0]),
                                                           np.zeros(3))))


def test_parse_forms():
    assert T.parse("flat").is_flat
    st = T.parse("step:x=1.5,dh=-0.1")
    assert np.asarray(st.breaks).tolist() == [1.5]
    assert np.asarray(st.heights).tolist() == [0.0, -0.1]
    r1, r2 = T.parse("rough:sigma=0.02,length=0.3,seed=3"), Terrain.rough(0.02, 0.3, 3)
    np.testing.assert_array_equal(r1.heights, r2.heights)
    assert np.asarray(r1.heights)[0] == 0.0 and np.asarray(r1.heights)[-1] == 0.0
    assert 0.015 < np.std(np.asarray(r1.heights)[1:-1]) < 0.025


# ------------------------------------------------------------------ the model

def _flight_equilibrium(v, y_f0, p, s):
    """A flight state in which every internal force is zero (leg at its flight length
    `l0 - l0_des`, at the angle `phi_d`, no relative motion, upright trunk): trunk and
    foot fall ballistically, moving forward at `v`."""
    L = float(p.l0 - s.l0_des)
    phi = float(p.phi0)
    y_h = y_f0 + L * math.sin(phi)
    x = np.zeros(10)
    x[1] = y_h + float(p.d)
    x[2] = L * math.cos(phi)
    x[3] = y_f0
    x[5] = x[7] = v
    return x, phi


@pytest.mark.parametrize("case", ["flat", "edge_then_low", "lands_before_edge",
                                  "hits_step_up"])
def test_ballistic_drop_hits_the_ground_at_the_analytic_time(case):
    p, s = u.Params(), u.Setpoints()
    g, v, y0 = float(p.g), 1.0, 0.3
    x0, phi = _flight_equilibrium(v, y0, p, s)
    x_f0 = x0[2]
    t_flat = math.sqrt(2 * y0 / g)
    if case == "flat":
        tr, want_t, want_h = Terrain.flat(), t_flat, 0.0
    elif case == "edge_then_low":  # the foot passes the edge high, lands 0.1 lower
        tr = Terrain.step(x_f0 + 0.5 * v * t_flat, -0.1)
        want_t, want_h = math.sqrt(2 * (y0 + 0.1) / g), -0.1
    elif case == "lands_before_edge":  # the step down comes after the landing point
        tr = Terrain.step(x_f0 + 1.5 * v * t_flat, -0.1)
        want_t, want_h = t_flat, 0.0
    else:  # a 0.2 m step up reached when the foot is below 0.2 m: it hits the face
        t_e = 0.9 * t_flat
        tr = Terrain.step(x_f0 + v * t_e, 0.2)
        want_t, want_h = t_e, None
    th = u.Thresholds(terrain=tr)
    # 4 steps (only the first touchdown is checked): the program of the other tests
    sim = u.simulate(x0, p, s, n_steps=N, phi_d0=phi, thresholds=th)
    if want_h is None:
        assert Result(int(sim.result)) == Result.FOOT_HIT_STEP
        assert float(sim.t_end) == pytest.approx(want_t, abs=1e-9)
        return
    t_td = float(sim.touchdown.t[0])
    assert t_td == pytest.approx(want_t, abs=1e-9)
    np.testing.assert_allclose(np.asarray(sim.touchdown.state[0])[[2, 3]],
                               [x_f0 + v * want_t, want_h], atol=1e-9)


def test_zero_height_terrain_is_the_flat_model():
    """The uneven-ground code (heights looked up, edge events) on pieces all at 0:
    with its breakpoints beyond the run it gives the flat model's bits (the ground adds
    no arithmetic to a run that meets no edge); with edges the foot passes, the same
    events to solver tolerance (an edge ends a segment solve, and the solver restarts
    there)."""
    p, s, x0, phi = _gait()
    a = event_list(u.simulate(x0, p, s, n_steps=N, phi_d0=phi))
    far = Terrain(np.array([500.0]), np.zeros(2))
    b = event_list(u.simulate(x0, p, s, n_steps=N, phi_d0=phi,
                              thresholds=u.Thresholds(terrain=far)))
    for ea, eb in zip(a, b, strict=True):
        assert ea[0] == eb[0] and ea[1] == eb[1]
        np.testing.assert_array_equal(ea[2], eb[2])
    crossed = Terrain(np.array([2.5]), np.zeros(2))
    c = event_list(u.simulate(x0, p, s, n_steps=N, phi_d0=phi,
                              thresholds=u.Thresholds(terrain=crossed)))
    assert [e[0] for e in c] == [e[0] for e in a]
    for ea, ec in zip(a, c, strict=True):
        assert abs(ea[1] - ec[1]) <= TOL
        np.testing.assert_allclose(ea[2], ec[2], rtol=0, atol=TOL)


@pytest.mark.parametrize("name,tr", [
    ("step-down", Terrain.step(3.0, -0.05)),
    ("step-up", Terrain.step(3.0, 0.03)),
    ("rough", Terrain.rough(0.005, 0.3, seed=1, start=1.0, end=9.0)),
    ("rough-fall", Terrain.rough(0.02, 0.3, seed=3, start=1.0, end=9.0)),
])
def test_matches_scipy_reference_on_uneven_ground(name, tr):
    n_steps = N
    p, s, x0, phi = _gait()
    sim = u.simulate(x0, p, s, n_steps=n_steps, phi_d0=phi,
                     thresholds=u.Thresholds(terrain=tr))
    ref, ref_result = simulate_ref(x0, _ref_params(p, s), n_steps, phi_d0=phi,
                                   ground=(np.asarray(tr.breaks), np.asarray(tr.heights)))
    got = assert_events_match(sim, ref, ref_result, TOL)
    assert len(got) >= 3
    # touchdowns stand on the ground under the foot
    for kind, _, x, _ in got:
        if kind == "touchdown":
            assert x[3] == pytest.approx(float(T.height(tr, x[2])), abs=1e-9)


def test_engine_matches_simulate_on_uneven_ground():
    """The sweep engine (its own stepping and event location) on one terrain per row:
    steps and codes as `simulate`, last apex within solver tolerance."""
    from ultmodel_jax.sweep import run_starts
    from ultmodel_jax.uneven import pad

    p, s, x0, phi = _gait()
    # (each step padded to the 128 breakpoints of the rough-ground tests below, whose
    # engine program it then shares: the extra breakpoints do not change the ground)
    terrains = [pad(Terrain.step(3.0, dh), 128) for dh in (-0.05, 0.0, 0.03, 0.15)]
    rows = T.stack(terrains)
    n = len(terrains)
    out, _ = run_starts(p, s, u.Thresholds(terrain=rows), np.repeat(x0[None], n, 0), phi,
                        n_steps=N, lanes=4)
    for i, tr in enumerate(terrains):
        sim = u.simulate(x0, p, s, n_steps=N, phi_d0=phi,
                         thresholds=u.Thresholds(terrain=tr))
        assert int(out["steps"][i]) == int(sim.steps_completed), i
        assert int(out["result"][i]) == int(sim.result), i
        k = int(sim.steps_completed) - 1
        if k >= 0:
            np.testing.assert_allclose(out["apex_x"][i], np.asarray(sim.apex.state[k]),
                                       rtol=0, atol=2e-6)


def test_return_map_jacobian_through_a_touchdown_on_a_step():
    """The apex map from `x_c = 0` over a step down that the foot lands beyond: its
    Jacobian by forward-mode AD (edge event, touchdown on the lower piece) equals
    central differences, with respect to the apex point and to the step's height."""
    p, s, _, _ = _gait()
    z0 = jnp.asarray(PRESET.z)
    breaks = jnp.asarray([1.0])

    @jax.jit  # (one program for the 21 evaluations below, not each one op by op)
    def f(z, dh):
        th = u.Thresholds(terrain=Terrain(breaks, jnp.stack([0.0 * dh, dh])))
        m = apex_map(z, p, s, th)
        return m.z, m.result, m.x_liftoff

    _, res, td_x = f(z0, -0.05)
    assert int(res) == 0
    # the foot landed on the lower piece, beyond the edge (the state at lift-off)
    td_x = np.asarray(td_x)
    assert td_x[2] > 1.0 and td_x[3] == pytest.approx(-0.05, abs=1e-9)
    jz, jh = jax.jacfwd(lambda z, dh: f(z, dh)[0], argnums=(0, 1))(z0, -0.05)
    eps = 1e-6
    fd_z = np.stack([(np.asarray(f(z0.at[i].add(eps), -0.05)[0])
                      - np.asarray(f(z0.at[i].add(-eps), -0.05)[0])) / (2 * eps)
                     for i in range(9)], axis=1)
    fd_h = (np.asarray(f(z0, -0.05 + eps)[0])
            - np.asarray(f(z0, -0.05 - eps)[0])) / (2 * eps)
    np.testing.assert_allclose(np.asarray(jz), fd_z, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jh), fd_h, rtol=1e-4, atol=1e-6)
    assert np.abs(np.asarray(jh)).max() > 0.1  # the height matters: not a vacuous check


# ------------------------------------------------------------------ the command line

def test_cli_terrain(tmp_path, capsys):
    from helpers import run_cli, strict_json

    code, _, err = run_cli(["simulate", "--terrain", "step:x=1"], capsys)
    assert code == 2 and "--terrain: terrain step: missing dh" in err
    code, out, _ = run_cli(["simulate", "--preset", "upright_5.0_0.087", "--xd-des", "5",
                            "--l0-des", "0.087", "--steps", str(N), "--terrain",
                            "step:x=3,dh=-0.05", "--json"], capsys)
    assert code == 0
    d = strict_json(out)
    assert d["terrain"] == {"breaks": [3.0], "heights": [0.0, -0.05]}
    tds = [e["state"] for e in d["events"] if e["kind"] == "touchdown"]
    assert [round(x[3], 9) for x in tds] == [0.0 if x[2] < 3.0 else -0.05 for x in tds]
    assert any(x[2] > 3.0 for x in tds)
    nc = str(tmp_path / "s.nc")
    code, out, _ = run_cli(["sweep", "--xd-des", "4.8:5.2:2", "--l0-des", "0.087",
                            "--preset", "upright_5.0_0.087", "--terrain",
                            "step:x=3,dh=-0.05", "--steps", str(N), "--lanes", "4",
                            "--out", nc, "--json"], capsys)
    assert code == 0
    from ultmodel_jax.sweep import open_sweep

    ds = open_sweep(nc)
    assert '"breaks": [3.0]' in ds.attrs["terrain"]
    assert '"terrain"' in ds.attrs["config"]


# ------------------------------------------------------------------ sweeps and robustness

def test_sweep_over_step_axes_matches_simulate_per_cell():
    p, s, x0, phi = _gait()
    ds, _ = u.steps_to_fall({"step_dh": "-0.1:0.1:3", "step_x": "1.0,2.0"}, p, s,
                            state=x0, phi_d0=phi, n_steps=N, lanes=4,
                            terrain="step:x=1,dh=0")
    assert ds.steps_to_fall.dims == ("step_dh", "step_x")
    assert ds.step_dh.attrs["units"] == "m"
    for i, dh in enumerate(ds.step_dh.values):
        for j, x in enumerate(ds.step_x.values):
            sim = u.simulate(x0, p, s, n_steps=N, phi_d0=phi,
                             thresholds=u.Thresholds(terrain=Terrain.step(x, dh)))
            assert int(ds.steps_to_fall[i, j]) == int(sim.steps_completed), (dh, x)
            assert int(ds.result[i, j]) == int(sim.result), (dh, x)
    # a 10 cm step up just past the first touchdown point: the foot hits its face
    assert Result(int(ds.result.sel(step_dh=0.1, step_x=2.0))) == Result.FOOT_HIT_STEP


def test_one_ground_for_every_cell_gives_the_results_of_a_copy_per_cell():
    """A ground that every cell shares stays one copy (`terrain.for_cells`), which the
    engine reads for all its lanes (`engine.shared_ground`) instead of a copy per
    lane: the same results as the same ground given once per cell. (XLA fuses the
    step's operations differently around the shared ground: on rough-ground sweeps of
    256 and 1 024 cells the apex's vertical speed, zero by the apex's definition and
    about 1e-15 there, differed in the last bits, by at most 8.2e-26, in 5 of 2 560
    and 35 of 10 240 apex-state components; everything else was equal.)"""
    from ultmodel_jax.engine import shared_ground
    from ultmodel_jax.sweep import make_cells, make_spec, run_starts

    p, s, x0, phi = _gait()
    n = 6
    starts = np.repeat(np.asarray(x0)[None], n, 0)
    starts[:, 1] += np.linspace(-0.03, 0.03, n)
    tr = Terrain.step(3.0, -0.05)
    one, _ = run_starts(p, s, u.Thresholds(terrain=tr), starts, phi, n_steps=N, lanes=4)
    each, _ = run_starts(p, s, u.Thresholds(terrain=T.stack([tr] * n)), starts, phi,
                         n_steps=N, lanes=4)
    assert set(one) == {"steps", "result", "apex_x", "apex_phi_d", "t_end"} == set(each)
    for k in ("steps", "result", "apex_phi_d", "t_end"):
        np.testing.assert_array_equal(one[k], each[k], err_msg=k)
    np.testing.assert_allclose(one["apex_x"], each["apex_x"], rtol=0, atol=1e-20)
    assert (one["steps"] >= 2).any()  # (runs that reach the step, 3 m on)
    # the sweeps' cells: one ground unless a terrain axis gives each cell its own
    plain = make_spec({"d_y_c": [0.0, 0.01]}, terrain="step:x=3,dh=-0.05")
    axis = make_spec({"step_dh": [-0.05, 0.0]}, terrain="step:x=3,dh=0")
    assert shared_ground(make_cells(plain, np.arange(2)))
    assert not shared_ground(make_cells(axis, np.arange(2)))
    assert not shared_ground(make_cells(make_spec({"d_y_c": [0.0]}), np.arange(1)))


@pytest.mark.parametrize("axes,terrain,fragment", [
    ({"step_dh": "-0.1:0.1:3"}, None, "needs a step terrain"),
    ({"rough_sigma": "0:0.02:3"}, "step:x=1,dh=0", "needs a rough terrain"),
    ({"rough_seed": "0.5,1"}, "rough:sigma=0.01,length=0.3", "integers >= 0"),
    ({"rough_sigma": "-0.1,0.1"}, "rough:sigma=0.01,length=0.3", "sigma must be >= 0"),
])
def test_bad_terrain_axes_are_clear_errors(axes, terrain, fragment):
    from ultmodel_jax.sweep import make_spec

    with pytest.raises(ValueError, match=fragment):
        make_spec(axes, terrain=terrain)


def test_wilson_interval():
    from ultmodel_jax.uneven import wilson_interval

    lo, hi = wilson_interval(0, 200)
    z2 = 1.959963984540054 ** 2
    assert lo == 0.0 and hi == pytest.approx(z2 / (200 + z2), rel=1e-12)
    lo, hi = wilson_interval(200, 200)
    assert hi == 1.0 and lo == pytest.approx(200 / (200 + z2), rel=1e-12)
    lo, hi = wilson_interval(50, 100)
    assert (lo + hi) / 2 == pytest.approx(0.5) and 0.40 < lo < 0.41


def test_max_step_brackets_the_first_fall():
    """The batched bisection's answer survives and its bracket's upper end falls,
    each checked by `simulate` on that step."""
    from ultmodel_jax.uneven import max_step

    p, s, x0, phi = _gait()
    r = max_step(np.asarray(PRESET.z), p, s, up=True, n_steps=N, max_height=0.8,
                 points=3, rounds=2, lanes=4)
    assert not r["at_limit"] and r["bracket"][1] - r["bracket"][0] <= 0.8 / 3 / 4 + 1e-12
    for h, survives in ((r["height"], True), (r["bracket"][1], False)):
        sim = u.simulate(x0, p, s, n_steps=N, phi_d0=phi, thresholds=u.Thresholds(
            terrain=Terrain.step(r["edge_x"], h)))
        assert (int(sim.steps_completed) >= N) == survives, (h, r)
        if not survives:
            assert Result(int(sim.result)).label == r["first_fall"]


def test_rough_survival_counts_the_runs_that_survive():
    from ultmodel_jax.uneven import pad, rough_survival

    p, s, x0, phi = _gait()
    # (the default piece length, 0.3 m: 128 breakpoints, the engine program of the
    # uneven atlas test, tests/test_uneven_tuning.py, compiled once in the suite)
    r = rough_survival(np.asarray(PRESET.z), p, s, 0.01, seeds=4, n_steps=N, lanes=4)
    assert r["seeds"] == 4 and r["breakpoints"] == 128
    assert 0 < r["survived"] < 4  # both outcomes: some grounds survived, some not
    lo, hi = r["interval"]
    assert lo <= r["probability"] <= hi
    survived = 0
    for seed in range(4):
        tr = pad(Terrain.rough(0.01, r["length"], seed, start=r["edge_x"], end=r["end_x"]),
                 r["breakpoints"])
        sim = u.simulate(x0, p, s, n_steps=N, phi_d0=phi,
                         thresholds=u.Thresholds(terrain=tr))
        survived += int(sim.steps_completed) >= N
    assert survived == r["survived"]
    assert sum(r["falls"].values()) == 4 - r["survived"]


@pytest.mark.parametrize("args,words", [
    (["uneven", "--step-down"], "give the gait: --preset NAME"),
    (["uneven", "--preset", "upright_5.0_0.087"], "at least one of --step-down"),
    (["uneven", "--preset", "nope", "--step-up"], "--preset: unknown preset 'nope'"),
    (["uneven", "--preset", "upright_5.0_0.087", "--step-up", "--steps", "0"],
     "--steps must be >= 1"),
])
def test_cli_uneven_bad_input_is_a_clear_error(args, words, capsys):
    from helpers import run_cli

    code, _, err = run_cli(args, capsys)
    assert code == 2 and words in err
