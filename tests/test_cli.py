"""The CLI as a user runs it: `ultmodel simulate --json` schema, the gait figure and the
animation files, and clear errors for bad input (exit code 2, message names the
parameter)."""

import subprocess
import sys

import numpy as np
import pytest
from helpers import run_cli, strict_json


def test_simulate_json_schema(capsys):
    code, out, _ = run_cli(["simulate", "--start", "upright", "--steps", "5", "--json",
                            "--dense-dt", "0.01"], capsys)
    assert code == 0
    d = strict_json(out)
    assert {"steps_completed", "result", "events", "trajectory"} <= set(d)
    assert isinstance(d["steps_completed"], int)
    assert d["result"] in ("completed", "trunk_tilt", "trunk_low", "moving_backwards")
    kinds = [e["kind"] for e in d["events"]]
    assert kinds[:2] == ["touchdown", "liftoff"]
    for e in d["events"]:
        assert set(e) == {"kind", "t", "state", "phi_d"} and len(e["state"]) == 10
    ts = [e["t"] for e in d["events"]]
    assert ts == sorted(ts)
    tr = d["trajectory"]
    assert len(tr["t"]) == len(tr["state"]) == len(tr["phase"]) > 10
    assert set(tr["phase"]) == {"flight", "stance"}
    assert np.all(np.diff(tr["t"]) >= 0)
    # the dense trajectory passes through the events (to solver tolerance)
    td = d["events"][0]
    i = tr["t"].index(td["t"])
    np.testing.assert_allclose(tr["state"][i][:7], td["state"][:7], atol=1e-7)


def test_simulate_set_and_state(capsys):
    state = "[0.0, 1.06860388, 0.32491914, 0.05, 0.18930624, 1.86269904, 0.0, " \
            "1.86269904, 0.0, -1.13173128]"
    code, out, _ = run_cli(["simulate", "--state", state, "--set", "c=3800", "--xd-des",
                            "2.5", "--l0-des", "0.05", "--steps", "10", "--json"], capsys)
    d = strict_json(out)
    assert code == 0 and d["parameters"]["c"] == 3800.0
    assert d["steps_completed"] >= 3 and d["trajectory"] is None


@pytest.mark.parametrize("args,words", [
    (["--set", "m_c=-1"], "'m_c' must be > 0"),
    (["--set", "foo=1"], "unknown parameter 'foo'"),
    (["--set", "k"], "NAME=VALUE"),
    (["--l0-des", "1.5"], "'l0_des' must be in [0, l0)"),
    (["--state", "[1, 2]"], "10 finite numbers"),
    (["--steps", "0"], "--steps must be >= 1"),
])
def test_bad_input_is_a_clear_error(capsys, args, words):
    code, _, err = run_cli(["simulate", *args], capsys)
    assert code == 2
    assert words in err


def test_gait_and_animate_write_files(tmp_path, capsys):
    png = tmp_path / "gait.png"
    code, _, _ = run_cli(["gait", "--out", str(png), "--steps", "1"], capsys)
    assert code == 0 and png.stat().st_size > 20000
    gif = tmp_path / "hop.gif"
    code, out, _ = run_cli(["animate", "--out", str(gif), "--steps", "1", "--fps", "5",
                            "--json"], capsys)
    assert code == 0 and gif.stat().st_size > 5000 and strict_json(out)["frames"] > 3
    code, _, err = run_cli(["animate", "--out", str(tmp_path / "x.avi"), "--steps", "1"],
                           capsys)
    assert code == 2 and ".gif" in err


def test_module_entry_point():
    r = subprocess.run([sys.executable, "-m", "ultmodel_jax", "--version"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip()


def test_sweep_and_plot_sweep(tmp_path, capsys):
    out = str(tmp_path / "s.nc")
    code, stdout, _ = run_cli(["sweep", "--xd-des", "4:5:2", "--l0-des", "0.05:0.1:2",
                               "--axis", "K=0.1,0.2", "--steps", "3", "--lanes", "4",
                               "--solver", "Dopri5", "--out", out, "--json"], capsys)
    assert code == 0
    d = strict_json(stdout)
    assert d["cells"] == 8 and 0 <= d["stats"]["lane_efficiency"] <= 1
    from ultmodel_jax.sweep import open_sweep

    ds = open_sweep(out)
    assert ds.steps_to_fall.dims == ("xd_c_des", "l0_des", "K")
    assert ds.xd_c_des.attrs["units"] == "m/s"
    assert ds.attrs["solver_solver"] == "Dopri5" and ds.attrs["solver_rtol"] == 1e-9
    png = tmp_path / "s.png"
    code, _, _ = run_cli(["plot-sweep", out, "--out", str(png), "--isel", "K=1"], capsys)
    assert code == 0 and png.stat().st_size > 10000
    # several files side by side, each panel titled with its gains (the README's main
    # job: the paper's map next to a tuned one)
    import matplotlib.image
    import matplotlib.pyplot as plt

    from ultmodel_jax.presets import get
    from ultmodel_jax.sweep_plot import gains_label, plot_sweeps

    tuned = ds.copy()
    tuned.attrs.update({f"param_{n}": v for n, v in get("tuned_5.0_0.087").gains.items()})
    assert gains_label(ds) == "gains: Table I"  # (K, an axis, left out)
    assert gains_label(tuned) == "gains: preset tuned_5.0_0.087"
    other = ds.copy()
    other.attrs["param_c"] = 3800.0
    assert gains_label(other) == "gains: Table I but c = 3800"
    fig = plot_sweeps([ds, tuned], {"K": 1})
    titles = [a.get_title() for a in fig.axes if a.get_title()]
    assert len(titles) == 2 and "gains: Table I\n" in titles[0]
    assert "gains: preset tuned_5.0_0.087" in titles[1]
    plt.close(fig)
    out2, png2 = str(tmp_path / "tuned.nc"), tmp_path / "two.png"
    tuned.to_netcdf(out2)
    code, _, _ = run_cli(["plot-sweep", out, out2, "--out", str(png2), "--isel", "K=1"],
                         capsys)
    one, two = matplotlib.image.imread(png), matplotlib.image.imread(png2)
    assert code == 0 and two.shape[1] == 2 * one.shape[1] and two.shape[0] == one.shape[0]
    code, _, err = run_cli(["sweep", "--xd-des", "5:4:3", "--out", out], capsys)
    assert code == 2 and "xd_c_des" in err
    code, _, err = run_cli(["sweep", "--rtol", "-1", "--out", out], capsys)
    assert code == 2 and "'rtol' must be a float > 0" in err
    code, _, err = run_cli(["plot-sweep", str(tmp_path / "none.nc"), "--out", str(png)],
                           capsys)
    assert code == 2 and "no such sweep file" in err


# ---------------------------------------------------------------- failures (issue 16)


_strict_json = strict_json


def test_json_has_no_nan_anywhere():
    from ultmodel_jax.cli import dumps

    text = dumps({"a": float("nan"), "b": [1.0, float("inf"), np.float64("-inf")],
                  "c": np.array([np.nan, 2.0]), "d": np.int32(3), "e": np.bool_(True)})
    assert _strict_json(text) == {"a": None, "b": [1.0, None, None], "c": [None, 2.0],
                                  "d": 3, "e": True}


def test_simulate_json_is_strict_and_an_invalid_start_exits_non_zero(capsys):
    # the foot below the ground: an invalid start, exit 3, JSON still strict
    state = "[0.0, 1.0, 0.3, -0.05, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0]"
    code, out, _ = run_cli(["simulate", "--state", state, "--steps", "2", "--json"],
                           capsys)
    assert code == 3
    d = _strict_json(out)
    assert d["result"] == "invalid_start" and d["steps_completed"] == 0
    code, _, err = run_cli(["simulate", "--state", state, "--steps", "2"], capsys)
    assert code == 3 and "start state is invalid" in err


@pytest.mark.parametrize("cmd", [
    ["sweep", "--out", "/proc/x.nc"],
    ["gait", "--out", "/proc/x.png"],
    ["animate", "--out", "/nonexistent-dir/x.gif"],
    ["plot-sweep", "some.nc", "--out", "/proc/x.png"],
    ["figures", "--out", "/proc/figs"],
])
def test_unwritable_output_is_an_error_before_any_work(cmd, capsys):
    code, _, err = run_cli(cmd, capsys)
    assert code == 2 and "--out" in err and "Traceback" not in err


@pytest.mark.parametrize("content,words", [
    (None, "no such sweep file"),
    (b"hello, not a netcdf file\n", "not a netCDF sweep file"),
    ("truncated", "not a netCDF sweep file"),
])
def test_plot_sweep_bad_files_are_clear_errors(tmp_path, content, words, capsys):
    path = tmp_path / "in.nc"
    if content == "truncated":
        import xarray as xr

        xr.Dataset({"a": ("x", np.arange(1000.0))}).to_netcdf(path, engine="scipy")
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif content is not None:
        path.write_bytes(content)
    code, _, err = run_cli(["plot-sweep", str(path), "--out", str(tmp_path / "o.png")],
                           capsys)
    assert code == 2 and words in err and "Traceback" not in err
    assert "netcdf4" not in err.lower()


def test_sweep_summary_says_which_programs_were_compiled_and_which_loaded():
    # with several devices one compiles and the others load what it stored: the last
    # line said only "programs loaded from the cache (2)" after a cold run
    from ultmodel_jax.cli import _programs_text

    assert _programs_text({"programs_compiled": 2, "programs_loaded": 2}) == (
        "; programs: 2 compiled, 2 loaded from the cache")
    assert _programs_text({"programs_compiled": 0, "programs_loaded": 4}) == (
        "; programs: 4 loaded from the cache")
    assert _programs_text({"programs_compiled": 2, "programs_loaded": 0}) == (
        "; programs: 2 compiled")
    assert _programs_text({"programs_compiled": 0, "programs_loaded": 0}) == ""


def test_sweep_refuses_to_clobber_another_result(tmp_path, capsys):
    out = tmp_path / "s.nc"
    out.write_bytes(b"a file the user cares about")
    code, _, err = run_cli(["sweep", "--out", str(out), "--xd-des", "2:3:2", "--l0-des",
                            "0.05", "--steps", "1"], capsys)
    assert code == 2 and "--force" in err
    assert out.read_bytes() == b"a file the user cares about"


def test_fixed_point_without_a_cycle_says_so(monkeypatch, capsys):
    # the search's failure path (the search itself: test_figures.py): no cycle from N
    # starts is a plain message with the commonest reason, exit 3, and strict JSON
    # with nulls, not a "result"
    from ultmodel_jax import cycles

    monkeypatch.setattr(cycles, "_search", lambda *a, **k: (
        [], {"trunk_tilt": 5, "newton_not_converged": 3}))
    code, out, err = run_cli(["fixed-point", "--xd-des", "3.0", "--l0-des", "0.05",
                              "--section", "touchdown", "--starts", "8"], capsys)
    assert code == 3 and out == ""
    assert "no limit cycle found at xd_c_des=3, l0_des=0.05 from 8" in err
    assert "most starts ended with trunk_tilt (5 of 8;" in err
    assert "Traceback" not in err
    code, out, _ = run_cli(["fixed-point", "--starts", "8", "--json"], capsys)
    d = _strict_json(out)
    assert code == 3 and d["result"] == "no_cycle_found"
    assert d["z"] is None and d["spectral_radius"] is None and d["stable"] is False
    assert d["residual"] is None and d["failures"]["trunk_tilt"] == 5


@pytest.mark.parametrize("cmd,words", [
    (["gait", "--out", "g.txt"], "must end in one of"),
    (["animate", "--out", "a.png"], ".gif, .mp4"),
])
def test_unknown_output_format_is_an_error_before_any_work(cmd, words, capsys):
    code, _, err = run_cli(cmd, capsys)
    assert code == 2 and words in err and "Traceback" not in err


def test_a_range_that_starts_with_a_minus_sign_is_a_value_not_an_option():
    from ultmodel_jax.cli import _join_ranges, build_parser

    argv = ["atlas", "--posture", "0:0.26", "--posture-range", "-0.2967:0.5236",
            "--xd-des", "5"]
    args = build_parser().parse_args(_join_ranges(argv))
    assert args.posture_range == "-0.2967:0.5236" and args.posture == "0:0.26"
    with pytest.raises(SystemExit):  # argparse alone reads the value as an option
        build_parser().parse_args(argv)
    args = build_parser().parse_args(_join_ranges(["tune", "--posture", "-0.1:0.2"]))
    assert args.posture == "-0.1:0.2"
    # an option after it is left alone (argparse then says the value is missing)
    assert _join_ranges(["tune", "--posture", "--json"]) == ["tune", "--posture", "--json"]


def test_lane_defaults_of_the_cli_are_the_runners():
    # the CLI spells its lane defaults out (it builds its parser without the engine);
    # they are the runner's, which the sweep, the atlas's basin runs and the screen use
    import inspect

    from ultmodel_jax import screen
    from ultmodel_jax.atlas import AtlasSpec
    from ultmodel_jax.cli import build_parser
    from ultmodel_jax.runner import DEFAULT_LANES

    parser = build_parser()
    assert parser.parse_args(["sweep"]).lanes == DEFAULT_LANES
    assert parser.parse_args(["atlas", "--out", "a.nc"]).basin_lanes == DEFAULT_LANES
    assert AtlasSpec.__dataclass_fields__["basin_lanes"].default == DEFAULT_LANES
    for f in (screen.screen_gains, screen.screen_and_tune):
        assert inspect.signature(f).parameters["lanes"].default == DEFAULT_LANES
