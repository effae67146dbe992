"""`ultmodel figures --quick`: every figure file and a paper-vs-model report whose numbers
agree with the package computed independently here."""

import json

import numpy as np
import pytest
from helpers import strict_json

import ultmodel_jax as u
from ultmodel_jax.cli import main
from ultmodel_jax.cycles import find_limit_cycle
from ultmodel_jax.figures import STABLE_GUESS

FILES = ("gait.png", "sweep.png", "sweep_stable.png", "fixed_points.png",
         "perturbation.png", "poincare.png", "report.txt", "report.json")


@pytest.mark.slow
def test_figures_quick(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["figures", "--quick", "--out", str(out), "--json"]) == 0
    rep = strict_json(capsys.readouterr().out)
    for f in FILES:
        assert (out / f).stat().st_size > 1000, f
    claims = rep["claims"]
    assert len(claims) == 7
    assert all(c["paper"] and c["model"] for c in claims)
    # the report's stable-cycle numbers are the package's
    c = find_limit_cycle(u.Params(c=3800.0, d_vpp=0.1), u.Setpoints(2.5, 0.05),
                         z0=STABLE_GUESS)
    poincare = claims[-1]["model"]
    assert f"(cycle {c.z[4]:.3f})" in poincare
    assert json.loads((out / "report.json").read_text()) == rep
    text = (out / "report.txt").read_text()
    assert "paper: both stable" in text
    assert np.isfinite(rep["seconds"])


def test_figures_bad_selection(tmp_path, capsys):
    assert main(["figures", "--out", str(tmp_path), "--only", "poincare,bogus"]) == 2
    err = capsys.readouterr().err
    assert "unknown figure(s) ['bogus']" in err and "sweep_stable" in err


@pytest.mark.slow
def test_fixed_point_cli_finds_the_cycle_at_the_papers_point(capsys):
    # `fixed-point` without a guess runs the wide multi-start (`find_cycles`): at the
    # paper's point (5.0, 0.087), Table I gains, it finds a cycle (the narrow sampler it
    # used before found none there with its default starts). 17 starts, as the
    # figures' search above (the starts run one by one through Newton's one program,
    # so any number shares it); with so few starts a seed may find none, which must
    # then be said plainly (exit 3).
    from ultmodel_jax.return_maps import return_map

    found = None
    for seed in range(8):
        code = main(["fixed-point", "--starts", "17", "--seed", str(seed), "--json"])
        d = strict_json(capsys.readouterr().out)
        assert code in (0, 3)
        if code == 3:
            assert d["result"] == "no_cycle_found" and d["z"] is None
            assert sum(d["failures"].values()) == 17
            continue
        found = d
        break
    assert found is not None, "no cycle from 8 x 17 wide starts"
    assert found["result"] == "converged" and found["section"] == "apex"
    z = np.asarray(found["z"])
    r = return_map("apex")(z, u.Params(), u.Setpoints(5.0, 0.087), u.Thresholds(),
                           u.SolverOptions())
    assert np.max(np.abs(np.asarray(r.z) - z)) <= 1e-9
    assert found["spectral_radius"] > 1.0  # spec section 7: no stable gait, Table I
    # its trunk inclination over the period (rad), as the posture module measures it
    from ultmodel_jax.posture import cycle_posture

    po = cycle_posture(z, u.Params(), u.Setpoints(5.0, 0.087)).as_json()
    assert found["posture"] == pytest.approx(po, abs=1e-12)
    assert found["posture"]["min_theta"] < found["posture"]["mean_theta"] < \
        found["posture"]["max_theta"]
