"""Gain presets: each one is certified at its set-point, re-verified here from its own
numbers (Newton anew, multipliers, speed, the 100-step perturbed run), and its gains
are the ones recorded in the docs/tuning result it names."""

import json
import os

import numpy as np
import pytest

from ultmodel_jax.atlas import certify
from ultmodel_jax.params import Params, Setpoints
from ultmodel_jax.presets import PRESETS, get

HERE = os.path.dirname(__file__)
CERTIFIED = [n for n, p in PRESETS.items() if p.setpoint is not None]


def test_paper_preset_is_table_one():
    assert Params.preset("paper") == Params()
    assert get("paper").setpoint is None and get("paper").z is None


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown preset 'nope'; allowed: paper"):
        Params.preset("nope")


@pytest.mark.parametrize("name", CERTIFIED)
def test_preset_gains_are_the_recorded_ones(name):
    pr = get(name)
    path = os.path.join(HERE, "..", pr.source.split("; ")[-1])
    if path.endswith(".nc"):  # a cell of an atlas file (the atlas's screen)
        import xarray as xr

        with xr.open_dataset(path) as ds:
            cell = ds.sel(xd_c_des=pr.setpoint[0], l0_des=pr.setpoint[1])
            assert bool(cell.certified)
            gains = {k: float(cell[f"gain_{k}"]) for k in ds.attrs["tuned_gains"].split()}
            z = [float(v) for v in cell.z.values]
    else:
        with open(path) as f:
            d = json.load(f)
        rec = d["bound"]["final"] if "bound" in d else d
        gains = rec.get("gains", rec.get("gains_after"))
        z = list(rec.get("z", rec.get("z_after")))
    assert gains == pr.gains
    assert z == list(pr.z)
    p = Params.preset(name)
    for k, v in pr.gains.items():
        assert float(getattr(p, k)) == v
    assert float(p.m_c) == float(Params().m_c)  # the body stays Table I's


@pytest.mark.parametrize("name", CERTIFIED)
def test_preset_is_certified_at_its_setpoint(name):
    pr = get(name)
    rec = certify(pr.params(), Setpoints(*pr.setpoint), z0=np.asarray(pr.z),
                  robustness=False)
    assert rec["status"] == "certified", rec
    assert rec["residual"] <= 1e-9
    assert rec["max_abs_multiplier"] <= 0.9
    assert abs(rec["speed_error"]) <= 0.02
    assert rec["perturbed_steps"] == 100
    np.testing.assert_allclose(rec["z"], pr.z, atol=1e-8)


def test_cli_preset_sets_the_gains_and_set_overrides(capsys):
    from helpers import run_cli, strict_json

    code, out, _ = run_cli(["simulate", "--preset", "upright_5.0_0.087", "--set",
                            "c=4000", "--steps", "1", "--json"], capsys)
    assert code == 0
    d = strict_json(out)["parameters"]
    pr = get("upright_5.0_0.087")
    assert d["c"] == 4000.0 and d["b_leg"] == pr.gains["b_leg"]
    assert d["delta"] == pr.gains["delta"] and d["m_c"] == 80.0
    code, _, err = run_cli(["simulate", "--preset", "nope"], capsys)
    assert code == 2 and "--preset: unknown preset 'nope'; allowed: paper" in err
