"""The stable-gait atlas: seeds and waves, certification checked against the
independent SciPy model, a cell alone equals the cell in a larger atlas, resume gives
the same file, clear errors; the effort measures against the energy balance."""

import json
import os

import numpy as np
import pytest
from reference_model import RefParams, simulate_ref

from ultmodel_jax import atlas as A
from ultmodel_jax.dynamics import energy
from ultmodel_jax.effort import _segment, cycle_effort
from ultmodel_jax.params import Setpoints
from ultmodel_jax.presets import get
from ultmodel_jax.results import Result
from ultmodel_jax.return_maps import apex_map
from ultmodel_jax.solver import SolverOptions

SEED = "tuned_5.0_0.087"
# two cells that Newton reaches from the seed without tuning (no tuning program to
# compile in the suite): the seed's cell (5.0, 0.087) and its neighbour 4.8
# the basin: the box's 8 corners on 4 lanes (the sweep tests' programs)
SPEC = dict(xd_c_des=(4.8, 5.0), l0_des=(0.087,), seeds=(SEED,), basin_points=2,
            basin_lanes=4)


def test_waves_count_grid_steps_from_the_seeds():
    seeds = {(0, 0): ["a"], (2, 3): ["b"], (0, 5): ["c"]}
    d = A.waves((4, 6), seeds)
    i, j = np.indices((4, 6))
    manhattan = np.min([np.abs(i - a) + np.abs(j - b) for a, b in seeds], axis=0)
    assert (d == manhattan).all()


def test_seed_cells_are_the_nearest_cells_inside_the_grid():
    spec = A.AtlasSpec(xd_c_des=(4.0, 4.5, 5.0), l0_des=(0.08, 0.09, 0.1))
    cells = A.seed_cells(spec)
    assert cells == {(2, 1): ["tuned_5.0_0.087", "upright_5.0_0.087"],
                     (1, 1): ["tuned_4.6_0.091", "upright_4.6_0.091"],
                     (0, 0): ["tuned_4.0_0.08"]}
    far = A.AtlasSpec(xd_c_des=(6.0, 7.0), l0_des=(0.08, 0.09))
    with pytest.raises(ValueError, match="no seed: no preset is certified inside"):
        A.atlas(far)


@pytest.mark.parametrize("kw,words", [
    (dict(xd_c_des=(5.0, 4.0)), "strictly increasing"),
    (dict(xd_c_des=()), "non-empty"),
    (dict(l0_des=(0.1, 1.5)), "must lie in [0, l0)"),
    (dict(gains=("c", "xd_c_des")), "must be controller gains"),
    (dict(gains=("c", "nope")), "nope"),
    (dict(seeds=("paper",)), "no certified gait to start from"),
    (dict(seeds=("nope",)), "unknown preset 'nope'"),
    (dict(max_tune=0), "max_tune must be an int >= 1"),
])
def test_bad_specs_are_clear_errors(kw, words):
    base = dict(xd_c_des=(5.0,), l0_des=(0.087,))
    base.update(kw)
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("(", r"\(")
                       .replace(")", r"\)")):
        A.AtlasSpec(**base)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("atlas") / "a.nc")
    ds = A.atlas(A.AtlasSpec(**SPEC), out)
    return out, ds


def test_small_atlas_certifies_both_cells_with_the_schema(small):
    out, ds = small
    assert not os.path.exists(out + ".parts")
    ds2 = A.open_atlas(out)
    assert ds2["certified"].values.ravel().tolist() == [1, 1]
    assert ds2["status"].attrs["flag_meanings"].split()[0] == "certified"
    for v in ("certified", "status", "z", "multipliers_re", "multipliers_im",
              "max_abs_multiplier", "mean_speed", "period", "step_length",
              "perturbed_steps", "max_drop", "basin_fraction", "peak_leg_force",
              "peak_hip_torque",
              "impact_loss", "hip_work", "cost_of_transport", "mean_theta", "min_theta",
              "max_theta", *(f"gain_{n}" for n in A.GAINS)):
        assert v in ds2, v
    assert ds2["z"].dims == ("xd_c_des", "l0_des", "apex_coordinate")
    assert ds2.attrs["param_m_c"] == 80.0 and "param_c" not in ds2.attrs
    assert (ds2["max_abs_multiplier"].values <= 0.9).all()
    assert (np.abs(ds2["speed_error"].values) <= 0.02).all()
    assert (ds2["max_drop"].values >= 0.075).all()
    assert ((ds2["basin_fraction"].values >= 0) & (ds2["basin_fraction"].values <= 1)).all()
    assert ds2.attrs["basin_box"].startswith("2**3 = 8 starts from the cycle's apex")


def test_certified_cell_agrees_with_the_independent_scipy_model(small):
    _, ds = small
    cell = ds.isel(xd_c_des=0, l0_des=0)  # (4.8, 0.087), reached by continuation
    z = cell["z"].values
    gains = {n: float(cell[f"gain_{n}"]) for n in A.GAINS}
    p = RefParams(**gains, xd_c_des=4.8, l0_des=0.087)
    x0 = np.array([0.0, z[0], z[1], z[2], z[3], z[4], 0.0, z[5], z[6], z[7]])
    events, result = simulate_ref(x0, p, 2, phi_d0=z[8])
    apex = [e for e in events if e[0] == "apex"][0]
    x = apex[2]
    back = np.array([x[1], x[2] - x[0], x[3], x[4], x[5], x[7], x[8], x[9], apex[3]])
    np.testing.assert_allclose(back, z, atol=1e-7)  # one return of SciPy's map: z
    np.testing.assert_allclose(x[0] / apex[1], float(cell["mean_speed"]), rtol=1e-8)
    np.testing.assert_allclose(apex[1], float(cell["period"]), rtol=1e-8)
    # the perturbed run, in SciPy: the apex lowered by 7.5 % survives 100 steps
    xp = x0.copy()
    xp[1] *= 1 - 0.075
    _, result = simulate_ref(xp, p, 100, phi_d0=z[8], rtol=1e-10, atol=1e-10)
    assert result == "completed"


def test_a_cell_alone_equals_the_cell_in_the_atlas(small):
    _, ds = small
    alone = A.atlas(A.AtlasSpec(xd_c_des=(5.0,), l0_des=(0.087,), seeds=(SEED,),
                                basin_points=2, basin_lanes=4))
    a, b = alone.isel(xd_c_des=0, l0_des=0), ds.isel(xd_c_des=1, l0_des=0)
    for n in A.GAINS:
        np.testing.assert_allclose(float(a[f"gain_{n}"]), float(b[f"gain_{n}"]),
                                   rtol=1e-8)
    np.testing.assert_allclose(a["z"].values, b["z"].values, atol=1e-8)
    # the basin, computed for both cells in one run, is the cell's own
    assert float(a["basin_fraction"]) == float(b["basin_fraction"])


def test_worker_processes_write_the_same_file_as_one_process(tmp_path, monkeypatch):
    # 2 x 2 cells, all certified (a cell at l0_des 0.1 after gradient steps): wave 1
    # holds two cells, which the two workers solve at once; with workers every cell
    # runs on them, none here
    spec = A.AtlasSpec(**{**SPEC, "l0_des": (0.087, 0.1)})
    one, two = str(tmp_path / "one.nc"), str(tmp_path / "two.nc")
    A.atlas(spec, one)
    here, lines = [], []
    cell = A._cell  # (a worker's `_cell` is its own module's, not this patch)
    monkeypatch.setattr(A, "_cell", lambda *a: here.append(a[1:3]) or cell(*a))
    ds = A.atlas(spec, two, workers=2, log=lines.append)
    assert ds["certified"].values.all()
    assert here == []  # (so the workers did solve them)
    with open(one, "rb") as f, open(two, "rb") as g:
        assert f.read() == g.read()
    # the workers' lines come back to the log: every cell's verdict
    assert sum(m.startswith("cell (") for m in lines) == 4
    with pytest.raises(ValueError, match="workers must be an int >= 1, got 0"):
        A.atlas(spec, workers=0)


def test_basin_fraction_is_the_sweep_over_its_box_and_each_start_is_simulate():
    from ultmodel_jax.params import Params
    from ultmodel_jax.perturbation import (
        basin_fraction,
        basin_fractions,
        basin_offsets,
        basin_starts,
    )
    from ultmodel_jax.return_maps import apex_to_state
    from ultmodel_jax.simulation import simulate
    from ultmodel_jax.sweep import DEFAULT_OPTS, steps_to_fall

    pr = get(SEED)
    p, s, z = Params.preset(SEED), Setpoints(*pr.setpoint), np.asarray(pr.z)
    x, phi = apex_to_state(z)
    offs = basin_offsets(z, 2)  # the box's 8 corners
    assert [list(v) for v in offs.values()] == [
        [-0.1 * z[0], 0.1 * z[0]], [-0.1 * z[4], 0.1 * z[4]], [-0.5, 0.5]]
    ds, _ = steps_to_fall(offs, p, s, state=np.asarray(x), phi_d0=float(phi),
                          n_steps=100, lanes=4)
    frac = basin_fraction(z, p, s, points=2, lanes=4)
    assert frac == np.mean(ds["steps_to_fall"].values >= 100)
    x0, phi0 = basin_starts(z, 2)
    steps = [int(simulate(x0[k], p, s, n_steps=100, phi_d0=phi0,
                          opts=DEFAULT_OPTS).steps_completed) for k in range(len(x0))]
    assert steps == ds["steps_to_fall"].values.ravel().tolist()
    assert 0 < frac < 1  # the corners are a real test: some survive, some fall
    # two cycles in one run: each its own fraction
    other = "tuned_4.6_0.091"
    both = basin_fractions([(z, p, s), (np.asarray(get(other).z), Params.preset(other),
                                        Setpoints(*get(other).setpoint))],
                           points=2, lanes=4)
    assert both[0] == frac and both[1] == basin_fraction(
        np.asarray(get(other).z), Params.preset(other), Setpoints(*get(other).setpoint),
        points=2, lanes=4)


def test_largest_survived_brackets_a_threshold():
    """The batched bisection on a known answer: survive iff value <= a threshold."""
    from ultmodel_jax.perturbation import largest_survived

    limits = [0.1234, 0.5, 0.01, -1.0]
    calls = []

    def run(pairs):
        calls.append(len(pairs))
        return (np.array([100 if v <= limits[g] else 7 for g, v in pairs]),
                np.array([0 if v <= limits[g] else int(Result.TRUNK_TILT)
                          for g, v in pairs]))

    lo, hi = [0.0, 0.0, 0.02, 0.0], [0.3, 0.3, 0.3, 0.3]
    out = largest_survived(lo, hi, run, n_steps=100, points=5, rounds=3)
    w = 0.3 / 5 / 6**2
    a = out[0]  # inside: a bracket around the threshold, its width the resolution
    assert a["value"] <= 0.1234 < a["bracket"][1] and a["bracket"][1] - a["value"] <= w
    assert a["first_fall"] == Result.TRUNK_TILT.label and not a["at_limit"]
    assert all(v <= a["value"] or st < 100 for v, st in a["tested"].items())
    assert out[1]["at_limit"] and out[1]["value"] == 0.3 and out[1]["bracket"] == [0.3] * 2
    assert out[2]["base_falls"] and out[2]["value"] == 0.02  # the base itself fell
    assert out[3]["base_falls"]
    # round 0 for all four, then only the one open bracket
    assert calls == [4 * 6, 5, 5]
    # the counts: ints >= 1 (numpy ints too), named in the error; nothing runs
    assert largest_survived([0.0], [0.2], run, n_steps=np.int64(100), points=2,
                            rounds=1)[0]["value"] == 0.1  # tried 0, 0.1, 0.2
    from ultmodel_jax.uneven import max_steps

    for kw, name in ((dict(points=0), "points"), (dict(rounds=1.5), "rounds"),
                     (dict(n_steps=True), "n_steps")):
        n = len(calls)
        with pytest.raises(ValueError, match=f"^{name} must be an int >= 1"):
            largest_survived([0.0], [0.3], run, **{**dict(n_steps=100, points=5,
                                                           rounds=2), **kw})
        with pytest.raises(ValueError, match=f"^max_step: {name} must be an int >= 1"):
            max_steps([], **kw)
        assert len(calls) == n


def test_max_drop_is_the_batched_bisection_of_simulate_runs(small):
    """Every drop the batched bisection tried survives exactly as many steps in
    `simulate` (the engine's solver); all drops up to the answer survived and the
    bracket's upper end fell; a gait in a batch equals the gait alone; the atlas's
    column is this answer."""
    from ultmodel_jax.perturbation import max_drop, max_drops, perturbed_start
    from ultmodel_jax.simulation import simulate
    from ultmodel_jax.sweep import DEFAULT_OPTS

    out, ds = small
    cells, gaits = A.certified_gaits(A.open_atlas(out))
    both = max_drops(gaits, known=A.FRACTION, lanes=4)
    assert [A._drop_value(d) for d in both] == [float(ds["max_drop"].values[c])
                                                for c in cells]
    assert max_drop(*gaits[1], known=A.FRACTION, lanes=4) == both[1]
    brackets = [d for d in both if not d["at_limit"]]
    assert brackets  # a real bracket to check (not every drop up to 20 % survived)
    d = brackets[0]
    z, p, s = gaits[both.index(d)]
    for f, steps in d["tested"].items():
        x0, phi = perturbed_start(z, f)
        assert int(simulate(x0, p, s, n_steps=100, phi_d0=phi,
                            opts=DEFAULT_OPTS).steps_completed) == steps, f
    assert all(st >= 100 for f, st in d["tested"].items() if f <= d["drop"])
    assert d["tested"][d["bracket"][1]] < 100
    assert 0 < d["bracket"][1] - d["drop"] <= A.DROP_RESOLUTION + 1e-12


def test_resume_after_an_interruption_gives_the_same_file(small, tmp_path):
    out0, _ = small
    out = str(tmp_path / "r.nc")
    calls = []

    def stop_after_first(msg):
        calls.append(msg)
        if len(calls) == 1:  # the first cell's line comes before it is saved
            return
        raise KeyboardInterrupt

    with pytest.raises(A.AtlasInterrupted) as e:
        A.atlas(A.AtlasSpec(**SPEC), out, log=stop_after_first)
    assert e.value.saved == 1 and not os.path.exists(out)
    with pytest.raises(ValueError, match="partial results in"):
        A.open_atlas(out)
    other = A.AtlasSpec(**{**SPEC, "max_tune": 5})
    with pytest.raises(ValueError, match="different atlas"):
        A.atlas(other, out)
    A.atlas(A.AtlasSpec(**SPEC), out)
    with open(out, "rb") as f, open(out0, "rb") as g:
        assert f.read() == g.read()


def test_stance_hip_work_is_the_energy_change_and_effort_is_finite():
    pr = get("upright_5.0_0.087")
    p, s, opts = pr.params(), Setpoints(*pr.setpoint), SolverOptions()
    r = apex_map(np.asarray(pr.z), p, s, None, opts)
    log = r.segments
    dur = np.asarray(log.t1 - log.t0)
    k = [i for i in range(len(dur)) if bool(log.stance[i]) and dur[i] > 0][0]
    xs, w_net, w_pos, _, _ = _segment(log.x0[k], dur[k], log.phi_d[k], log.stance[k], p,
                                      s, opts, 65)
    de = float(energy(xs[-1], p) - energy(xs[0], p))
    np.testing.assert_allclose(float(w_net), de, rtol=1e-6, atol=1e-6)
    assert float(w_pos) >= float(w_net)
    e = cycle_effort(np.asarray(pr.z), p, s).as_json()
    assert all(np.isfinite(v) for v in e.values()), e
    assert e["hip_work"] > 0 and e["impact_loss"] > 0 and e["peak_leg_force"] > 0
    np.testing.assert_allclose(e["step_length"], float(r.x[0]), rtol=1e-9)


def test_cli_atlas_json_and_errors(small, tmp_path, capsys):
    from helpers import run_cli, strict_json

    out = str(tmp_path / "c.nc")
    code, so, _ = run_cli(["atlas", "--xd-des", "4.8,5.0", "--l0-des", "0.087",
                           "--seed", SEED, "--basin-points", "2", "--basin-lanes", "4",
                           "--out", out, "--json"],
                          capsys)
    assert code == 0
    d = strict_json(so)
    assert d["certified"] == 2 and d["status"]["certified"] == 2
    with open(out, "rb") as f, open(small[0], "rb") as g:
        assert f.read() == g.read()
    code, _, err = run_cli(["atlas", "--xd-des", "4.8,5.0", "--l0-des", "0.087",
                            "--out", out], capsys)
    assert code == 2 and "exists; pass --force" in err
    code, _, err = run_cli(["atlas", "--xd-des", "6:7:2", "--l0-des", "0.087",
                            "--out", str(tmp_path / "n.nc")], capsys)
    assert code == 2 and "no seed" in err
    code, _, err = run_cli(["atlas", "--xd-des", "4.8,5.0", "--l0-des", "0.087",
                            "--workers", "0", "--out", str(tmp_path / "w.nc")], capsys)
    assert code == 2 and "--workers must be >= 1, got 0" in err
    bad = tmp_path / "bad.nc"
    bad.write_text("not netcdf")
    with pytest.raises(ValueError, match="not a netCDF atlas"):
        A.open_atlas(str(bad))
    json.dumps(d)


# ---------------------------------------------------------------- gain schedules


def test_schedule_gives_a_certified_cells_gains_at_its_setpoint(small):
    from ultmodel_jax.schedule import GainSchedule

    out, ds = small
    sch = GainSchedule.from_atlas(out)
    for i, xd in enumerate((4.8, 5.0)):
        g = sch.gains_at(xd, 0.087)
        assert g == {n: float(ds[f"gain_{n}"].values[i, 0]) for n in A.GAINS}
    mid = sch.gains_at(4.9, 0.087)
    for n in A.GAINS:
        np.testing.assert_allclose(mid[n], 0.5 * float(ds[f"gain_{n}"].values.sum()),
                                   rtol=1e-12)
    with pytest.raises(ValueError, match=r"xd_c_des=5.1 is outside the atlas grid"):
        sch.gains_at(5.1, 0.087)
    with pytest.raises(ValueError, match=r"l0_des=0.09 is outside the atlas grid"):
        sch.gains_at(5.0, 0.09)
    holed = GainSchedule(sch.xd_c_des, sch.l0_des, sch.gains,
                         np.array([[True], [False]]), sch.z, "holed")
    assert holed.gains_at(4.8, 0.087) == sch.gains_at(4.8, 0.087)
    with pytest.raises(ValueError, match=r"outside the certified region.*\(5, 0.087\)"):
        holed.gains_at(4.9, 0.087)


def test_ramp_legs():
    from ultmodel_jax.schedule import ramp

    np.testing.assert_allclose(ramp("1:2:3,2:1:3"), [1, 1.5, 2, 1.5, 1])
    for bad in ("1:2", "1:2:1", "a:2:3", ""):
        with pytest.raises(ValueError):
            ramp(bad)


def test_scheduled_run_at_a_fixed_node_is_the_plain_run_and_a_ramp_survives(small):
    from ultmodel_jax.params import Params
    from ultmodel_jax.schedule import GainSchedule, simulate_scheduled
    from ultmodel_jax.simulation import simulate

    out, ds = small
    sch = GainSchedule.from_atlas(out)
    x0, phi = sch.nearest_cycle(4.8, 0.087)
    sp = np.tile([4.8, 0.087], (7, 1))
    sim, _ = simulate_scheduled(x0, Params(), sch, sp, phi_d0=phi)
    g = sch.gains_at(4.8, 0.087)
    plain = simulate(x0, Params(**g), Setpoints(4.8, 0.087), n_steps=6,
                     phi_d0=phi)
    np.testing.assert_allclose(np.asarray(sim.touchdown.state),
                               np.asarray(plain.touchdown.state), rtol=0, atol=1e-12)
    # a run of another length shares the program: its steps are the longer run's first
    from ultmodel_jax import schedule

    n = schedule.TRACES["simulate_scheduled"]
    short, _ = simulate_scheduled(x0, Params(), sch, sp[:4], phi_d0=phi)
    assert schedule.TRACES["simulate_scheduled"] == n
    assert int(short.steps_completed) == 3 and short.touchdown.state.shape == (4, 10)
    np.testing.assert_array_equal(np.asarray(short.touchdown.state),
                                  np.asarray(sim.touchdown.state)[:4])
    up_down = np.stack([np.r_[np.linspace(4.8, 5.0, 4), np.linspace(5.0, 4.8, 4)[1:]],
                        np.full(7, 0.087)], 1)
    sim, gains = simulate_scheduled(x0, Params(), sch, up_down, phi_d0=phi)
    assert int(sim.steps_completed) == 6 and int(sim.result) == 0
    # the touchdown law at touchdown k ran with entry k's gains and set-point
    td = np.asarray(sim.touchdown.state)
    k = 3
    law = gains[k][3] + gains[k][2] * (up_down[k, 0] - td[k, 5])
    np.testing.assert_allclose(float(sim.touchdown.phi_d[k]), law, rtol=1e-13)
    # the dense re-integration (animate, --dense-dt) with each entry's gains ends every
    # phase at the run's next event; with the first entry's gains throughout it does
    # not. (Both cells of this atlas have the seed's gains; a schedule whose node at
    # 5.0 m/s has c 5 % higher makes the entries differ.)
    import dataclasses

    from ultmodel_jax.schedule import GAINS
    from ultmodel_jax.simulation import dense_trajectory, phases

    g2 = sch.gains.copy()
    g2[1, 0, GAINS.index("c")] *= 1.05
    sim, gains = simulate_scheduled(x0, Params(), dataclasses.replace(sch, gains=g2),
                                    up_down, phi_d0=phi)
    assert len(phases(sim)) >= 8 and np.ptp(gains[:, GAINS.index("c")]) > 0
    per_step = [(Params(**dict(zip(GAINS, g, strict=True))), Setpoints(*sp_k))
                for g, sp_k in zip(gains, up_down, strict=True)]

    def phase_end_error(tr):
        ph = phases(sim)
        err = 0.0
        for (_, t1, _, _, st), nxt in zip(ph[:-1], ph[1:], strict=True):
            at = np.flatnonzero((tr.stance == st)  # the phase's last sample
                                & np.isclose(tr.t, t1, rtol=0, atol=1e-12))[-1]
            keep = [0, 1, 2, 3, 4, 5, 6, 9]  # the reset zeroes the foot's velocity
            err = max(err, float(np.max(np.abs(tr.state[at, keep] - nxt[2][keep]))))
        return err

    good = dense_trajectory(sim, dt=2e-3, per_step=per_step)
    wrong = dense_trajectory(sim, *per_step[0], dt=2e-3)
    assert phase_end_error(good) < 1e-7 < 1e-4 < phase_end_error(wrong)


def test_cli_simulate_with_a_schedule(small, capsys):
    from helpers import run_cli, strict_json

    out, _ = small
    code, so, _ = run_cli(["simulate", "--schedule", out, "--xd-des-ramp",
                           "4.8:5.0:3,5.0:4.8:3", "--l0-des", "0.087", "--json"], capsys)
    assert code == 0
    d = strict_json(so)
    assert d["start"] == "atlas_cycle" and d["steps_completed"] == 5
    np.testing.assert_allclose(d["schedule"]["xd_c_des"], [4.8, 4.9, 5.0, 4.9, 4.8, 4.8],
                               rtol=1e-15)
    code, so, _ = run_cli(["simulate", "--schedule", out, "--xd-des-ramp", "4.8:5.0:3",
                           "--l0-des", "0.087", "--steps", "2", "--dense-dt", "0.01",
                           "--json"], capsys)
    assert code == 0 and len(strict_json(so)["trajectory"]["t"]) > 50
    code, _, err = run_cli(["simulate", "--schedule", out, "--xd-des", "5.5",
                            "--l0-des", "0.087"], capsys)
    assert code == 2 and "xd_c_des=5.5 is outside the atlas grid" in err
    code, _, err = run_cli(["simulate", "--schedule", out + ".nope"], capsys)
    assert code == 2 and "no such atlas file" in err
    code, _, err = run_cli(["simulate", "--xd-des-ramp", "4.8:5:3"], capsys)
    assert code == 2 and "needs --schedule" in err


def test_figures_draw_an_atlas_and_plot_atlas_refuses_other_files(small, tmp_path, capsys):
    from helpers import run_cli, strict_json

    out, _ = small
    figs = tmp_path / "figs"
    code, so, err = run_cli(["figures", "--quick", "--only", "gait", "--out", str(figs),
                             "--atlas", out, "--json"], capsys)
    assert code == 0, err
    rep = strict_json(so)
    assert rep["atlas"]["certified"] == 2 and rep["atlas"]["cells"] == 2
    for name in ("atlas.png", "atlas_gains.png"):
        assert (figs / name).stat().st_size > 10_000
    code, _, err = run_cli(["figures", "--quick", "--out", str(figs), "--preset",
                            "paper"], capsys)
    assert code == 2 and "no certified cycle" in err
    code, so, _ = run_cli(["plot-atlas", out, "--out", str(tmp_path / "a.png")], capsys)
    assert code == 0 and (tmp_path / "a.png").exists()
    bad = tmp_path / "s.nc"
    bad.write_text("x")
    code, _, err = run_cli(["plot-atlas", str(bad), "--out", str(tmp_path / "b.png")],
                           capsys)
    assert code == 2 and "not a netCDF atlas" in err


def test_cycle_speed_is_one_program_for_all_values():
    from ultmodel_jax.cycles import TRACES
    from ultmodel_jax.tuning import cycle_speed

    pr = get("tuned_5.0_0.087")
    v = [cycle_speed(np.asarray(pr.z), pr.params(), Setpoints(*pr.setpoint))]
    n = TRACES["speed"]
    v.append(cycle_speed(np.asarray(pr.z), pr.params(), Setpoints(4.9, 0.087)))
    v.append(cycle_speed(np.asarray(pr.z) * 1.001, pr.params(), Setpoints(5.1, 0.09)))
    assert TRACES["speed"] == n  # new values never retrace (nor leak compiled code)
    assert len(set(v)) == 3 and all(np.isfinite(v))


def test_sweep_on_a_schedule_runs_each_cell_on_its_gains(small):
    from ultmodel_jax.params import Params
    from ultmodel_jax.schedule import GainSchedule
    from ultmodel_jax.sweep import steps_to_fall

    out, ds = small
    sch = GainSchedule.from_atlas(out)
    kw = dict(n_steps=12, lanes=4, chunk_per_device=4)
    axes = {"xd_c_des": [4.8, 4.9, 5.0, 5.2], "l0_des": [0.087]}
    got, _ = steps_to_fall(axes, schedule=sch, **kw)
    res = got["result"].values[:, 0]
    assert res[3] == Result.NOT_RUN and got.attrs["schedule_cells_outside"] == 1
    for i, xd in enumerate((4.8, 4.9, 5.0)):
        ref, _ = steps_to_fall({"xd_c_des": [xd], "l0_des": [0.087]},
                               Params(**sch.gains_at(xd, 0.087)), **kw)
        assert int(got["steps_to_fall"].values[i, 0]) == int(ref["steps_to_fall"][0, 0])
        assert res[i] == int(ref["result"].values[0, 0])
    with pytest.raises(ValueError, match="do not also sweep c"):
        steps_to_fall({"xd_c_des": [4.8], "c": [1000.0, 2000.0]}, schedule=sch, **kw)


def test_screen_cell_certifies_from_a_screened_box_and_certify_agrees(monkeypatch):
    # the screen pass end to end on a box of +-0.5 % around a certified gait's gains
    # (so that 8 samples find survivors): screen on the engine, Newton, tuning, then
    # the independent certification; its record equals `certify` run again
    from ultmodel_jax import screen

    pr = get(SEED)
    box = {n: (v * 0.995, v * 1.005, "linear") if v > 0 else (v - 1e-3, v + 1e-3,
                                                                 "linear")
           for n, v in pr.gains.items() if n in screen.DEFAULT_BOX}
    monkeypatch.setattr(screen, "DEFAULT_BOX", box)
    spec = A.AtlasSpec(xd_c_des=pr.setpoint[:1], l0_des=pr.setpoint[1:], seeds=(SEED,),
                       basin_lanes=4, screen=8, max_tune=5)
    rec = A.screen_cell(spec, pr.setpoint)
    assert rec["status"] == "certified" and rec["start"] == "screen"
    assert rec["screen"]["survivors"] >= 1 and rec["screen"]["cycles"] >= 1
    for n, (lo, hi, _) in box.items():  # the screened gains, then at most 5 steps
        assert lo * 0.8 <= rec["gains"][n] <= hi * 1.2 or abs(rec["gains"][n]) < 0.01
    again = A.certify(A._params(spec.params, rec["gains"]), Setpoints(*pr.setpoint),
                      z0=rec["z"], opts=spec.opts, drop=False)
    assert again["status"] == "certified"
    np.testing.assert_allclose(again["z"], rec["z"], atol=1e-9)


def test_a_stable_gait_that_falls_gets_robustness_steps_until_it_certifies(monkeypatch):
    # `_reach` with stand-ins for Newton, the speed, the tuning and the certification:
    # the end's gait is stable and on speed (so the plain tuning's convergence test is
    # met at once) but falls from -7.5 %; the robustness stage must take its steps in
    # rounds (each a fixed number of iterations, kept stable and on speed), certify
    # after each round, and stop at the first certified round, at `max_tune` steps, at
    # a round without an accepted step, or when the term cannot be evaluated
    import dataclasses
    import types

    from ultmodel_jax import cycles, tuning

    conv = cycles.CycleResult.CONVERGED
    monkeypatch.setattr(cycles, "find_limit_cycle", lambda p, s, th, z0, **kw:
                        types.SimpleNamespace(result=conv, z=np.asarray(z0),
                                              spectral_radius=0.5))
    monkeypatch.setattr(tuning, "cycle_speed", lambda z, p, s, th, o: s.xd_c_des)
    state = {}

    def tune(params, setpoints, thresholds, *, z0, objective, iterations=None,
             keep_certified=False, **kw):
        if objective.robustness == 0:  # the plain stage: its test is met, no step
            return types.SimpleNamespace(history=[], params=params, cycle_after=types.
                                         SimpleNamespace(result=conv, z=np.asarray(z0)))
        state["calls"].append((iterations, keep_certified))
        if state["raise"]:
            raise ValueError("the perturbed start falls within its hops")
        ok = state["accept"]
        return types.SimpleNamespace(
            history=[types.SimpleNamespace(accepted=ok)] * iterations,
            params=dataclasses.replace(params, c=float(params.c) + ok),
            cycle_after=types.SimpleNamespace(result=conv, z=np.asarray(z0)))

    def certify(params, setpoints, thresholds=None, *, z0, **kw):
        rounds = float(params.c) - 3000.0
        return {"status": "certified" if rounds >= state["need"] else "falls",
                "z": list(z0), "rounds": rounds, "gains": {"c": float(params.c)}}

    monkeypatch.setattr(tuning, "tune_gains", tune)
    monkeypatch.setattr(A, "certify", certify)
    start = {"gains": {"c": 3000.0}, "z": np.ones(9), "setpoint": (5.0, 0.087)}
    lines = []

    def run(need, max_tune=60, accept=True, fail=False):
        state.update(calls=[], need=need, accept=accept, **{"raise": fail})
        spec = A.AtlasSpec(xd_c_des=(4.8, 5.0), l0_des=(0.087,), seeds=(SEED,),
                           gains=("c",), max_tune=max_tune, subdivisions=1)
        return A._reach(spec, start, (4.8, 0.087), lines.append), state["calls"]

    rec, calls = run(need=3)
    assert rec["status"] == "certified" and rec["rounds"] == 3
    assert calls == [(A.ROBUST_ROUND, True)] * 3 and rec["tune_steps"] == 3 * A.ROBUST_ROUND
    rec, calls = run(need=9, max_tune=25)  # 10 + 10 + 5 steps, never certified
    assert rec["status"] == "falls" and rec["rounds"] == 0  # the record it started from
    assert [c[0] for c in calls] == [10, 10, 5] and rec["tune_steps"] == 25
    rec, calls = run(need=1, accept=False)  # no step accepted: one round only
    assert rec["status"] == "falls" and len(calls) == 1
    rec, calls = run(need=1, fail=True)
    assert rec["status"] == "falls" and len(calls) == 1
    assert "robustness tuning at (4.8, 0.087)" in lines[-1]


def test_the_screen_runs_once_on_each_cell_continuation_left(monkeypatch, tmp_path):
    # the atlas's screen pass: after the continuation passes, every uncertified cell
    # is screened once (`screen_cell`, faked here), its record is the cell's, and a
    # resumed run gives the same file
    calls = []
    real_cell = A._cell

    def cell(spec, i, j, starts, log):  # the cell at 4.8 fails by continuation
        if spec.xd_c_des[i] == 4.8:
            return {"status": "unstable", "start": starts[0]["from"] if starts else ""}
        return real_cell(spec, i, j, starts, log)

    def fake_screen(spec, setpoint, log=None):
        calls.append(tuple(setpoint))
        return {"status": "no_cycle", "tune_steps": 0, "start": "screen",
                "screen": {"survivors": 0, "cycles": 0}}

    monkeypatch.setattr(A, "_cell", cell)
    monkeypatch.setattr(A, "screen_cell", fake_screen)
    spec = A.AtlasSpec(**{**SPEC, "screen": 16})
    out = str(tmp_path / "s.nc")
    ds = A.atlas(spec, out)
    assert calls == [(4.8, 0.087)]
    assert ds["status"].values.ravel().tolist() == [A.CODE["no_cycle"], A.CODE["certified"]]
    assert json.loads(ds.attrs["starts"])["0,0"] == "screen"
    assert json.loads(ds.attrs["config"])["screen"] == {
        "samples": 16, "candidates": A.SCREEN_CANDIDATES}
    # a run interrupted after the screen's record was saved takes it on resuming
    parts = str(tmp_path / "r.nc.parts")
    os.makedirs(parts)
    A._write_json(os.path.join(parts, "meta.json"), spec.config())
    A._write_json(os.path.join(parts, "cell_0000_0000_001.json"), {
        "status": "no_cycle", "tune_steps": 0, "start": "screen",
        "screen": {"survivors": 0, "cycles": 0}, "i": 0, "j": 0, "wave": 1,
        "tried": ["cell 1,0", "screen"], "pass": 1})
    resumed = A.atlas(spec, str(tmp_path / "r.nc"))
    assert calls == [(4.8, 0.087)]  # not screened again
    for name in ("status", "z", "max_abs_multiplier", "basin_fraction", "max_drop"):
        np.testing.assert_array_equal(resumed[name].values, ds[name].values)
    assert resumed.attrs["starts"] == ds.attrs["starts"]


def _fake_job(spec, i, j, starts, log=None):
    """A stand-in for a cell's solve, deterministic in the cell and its starts: from a
    start the cell is certified or not by a hash, so the region grows in several
    passes and some cells need their second or third neighbour."""
    import zlib

    if starts is None:
        return {"status": "no_cycle", "start": "screen"}, ["screen"], []
    for s in starts:
        h = zlib.crc32(f"{i},{j},{s['from']}".encode())
        if h % 5 < 2:  # this start works: a certified cell carrying gains and cycle
            return ({"status": "certified", "gains": {"c": float(h % 97)},
                     "z": [float(i), float(j)], "max_abs_multiplier": (h % 89) / 100,
                     "start": s["from"]}, [s["from"] for s in starts], [])
    return ({"status": "falls" if starts else "no_start", "start": ""},
            [s["from"] for s in starts], [])


def _barrier_waves(spec):
    """Pass 0 as it ran before the scheduler: wave after wave, each from the records
    of the whole wave before (the reference)."""
    seeds = A.seed_cells(spec)
    dist = A.waves(spec.shape, seeds)
    records = {}
    for k in range(int(dist.max()) + 1):
        new = {}
        for i, j in zip(*np.nonzero(dist == k), strict=True):
            i, j = int(i), int(j)
            if k == 0:
                starts = [{"gains": get(n).gains, "z": get(n).z,
                           "setpoint": get(n).setpoint, "from": n} for n in seeds[(i, j)]]
            else:
                starts = A._starts_from(spec, [
                    records[c] for c in A._neighbours(i, j) if c in records
                    and dist[c] == k - 1 and records[c]["status"] == "certified"])
            rec, tried, _ = _fake_job(spec, i, j, starts)
            rec.update(i=i, j=j, tried=tried)
            rec["pass"] = 0
            new[(i, j)] = rec
        records.update(new)
    return records


def _barrier_passes(spec, records, q0, max_passes=None):
    """The passes as they ran before the scheduler: one whole pass after another, each
    from a snapshot of the records at the end of the pass before (the reference)."""
    q, n = q0, 0
    while max_passes is None or n < max_passes:
        snap = dict(records)
        new = {}
        for (i, j), r in sorted(snap.items()):
            if r["status"] == "certified":
                continue
            cand = [snap[c] for c in A._neighbours(i, j) if c in snap
                    and snap[c]["status"] == "certified"
                    and f"cell {c[0]},{c[1]}" not in r["tried"]]
            if cand:
                starts = A._starts_from(spec, cand)
                rec, tried, _ = _fake_job(spec, i, j, starts)
                rec.update(i=i, j=j, tried=r["tried"] + tried)
                rec["pass"] = q + 1
                new[(i, j)] = rec
        if not new:
            break
        q, n = q + 1, n + 1
        records.update(new)
    return records


@pytest.mark.parametrize("max_passes", [None, 2])
def test_waves_and_passes_start_cells_early_and_give_the_barrier_records(monkeypatch,
                                                                        max_passes):
    """The waves and continuation passes start a cell's task as soon as its neighbours
    have ended the wave or pass before; the records (statuses, starts tried, pass
    numbers) equal those of whole waves and passes run one after another."""
    monkeypatch.setattr(A, "_job", _fake_job)
    monkeypatch.setattr(A, "fill_drop", lambda spec, records, log=None: records)
    monkeypatch.setattr(A, "fill_basin", lambda spec, records, log=None: records)
    monkeypatch.setattr(A, "to_dataset", lambda spec, records: records)
    spec = A.AtlasSpec(xd_c_des=tuple(np.linspace(4.0, 5.4, 8)),
                       l0_des=tuple(np.linspace(0.06, 0.11, 6)))
    got = A.atlas(spec, max_passes=max_passes)
    # the reference: the barrier waves, then the barrier passes
    base = _barrier_waves(spec)
    alone = A.atlas(spec, max_passes=0)
    assert alone.keys() == base.keys()
    for c in base:
        for k in ("status", "tried", "pass", "start"):
            assert alone[c][k] == base[c][k], (c, k)
    ref = _barrier_passes(spec, {c: dict(r) for c, r in base.items()}, 0, max_passes)
    assert got.keys() == ref.keys()
    for c in ref:
        for k in ("status", "tried", "pass", "start"):
            assert got[c][k] == ref[c][k], (c, k)
    passes = [r["pass"] for r in got.values()]
    assert max(passes) >= (2 if max_passes else 3)  # several passes were needed
    assert sum(r["status"] == "certified" for r in got.values()) > sum(
        r["status"] == "certified" for r in base.values())
