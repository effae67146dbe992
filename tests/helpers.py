"""Helpers shared by the tests (imported as `helpers`: tests/ is on `sys.path`)."""

import json
import os
import pathlib

import numpy as np

from ultmodel_jax.cli import main
from ultmodel_jax.simulation import event_list  # noqa: F401  (re-exported)

# A start that hops several steps before it falls, at c = 3800 Nm/rad and
# (xd_c_des, l0_des) = (2.5, 0.05): found by a random search of starts around the
# upright start (it completes 4 steps, then moves backwards at a touchdown).
MULTI_STEP_START = np.array([0.0, 1.06860388, 0.32491914, 0.05, 0.18930624, 1.86269904,
                             0.0, 1.86269904, 0.0, -1.13173128])


def devices_flags(n):
    """`{"XLA_FLAGS": ...}` for a subprocess: the suite's flags (conftest) with `n` host
    devices, so that its programs' cache keys are the tests' (a CPU program's key names
    no device)."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    return {"XLA_FLAGS": " ".join([f"--xla_force_host_platform_device_count={n}", *flags])}



def strict_json(text):
    """Parse a command's `--json` output as strict JSON: the NaN and Infinity tokens
    that Python's `json` writes for non-finite floats are refused."""
    def refuse(token):
        raise ValueError(f"non-JSON token {token} in a command's JSON output")

    return json.loads(text, parse_constant=refuse)


def run_cli(args, capsys):
    """`(exit code, stdout, stderr)` of `ultmodel ARGS` run in this process."""
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


#: gains tuned at the paper's point (5.0, 0.087) by `ultmodel tune` (docs/tuning.md),
#: rounded: a gain set whose cycle is stable
TUNED = {"c": 1776.118, "b": 104.6454, "K": 0.171497, "phi0": 1.301825,
         "d_vpp": 0.16170, "delta": 0.554725, "b_leg": 640.6224}
#: its apex point (docs/tuning/tune_screen_5.0_0.087.json, `z_after`, rounded)
TUNED_Z = (1.0846885, 0.2392489, 0.0974057, -0.0674573, 5.0719047, 7.1046143,
           0.6930872, 1.0670369, 1.2748198)


#: the notebooks' folder
NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


def execute_notebook(name, tmp_path, monkeypatch):
    """Run a notebook of `notebooks/` top to bottom on its quick settings."""
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("ULTMODEL_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(NB / name, as_version=4)
    # a cell that raises makes `execute` raise (CellExecutionError): the test fails
    NotebookClient(nb, timeout=900, kernel_name="python3", allow_errors=False,
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    code = [c for c in nb.cells if c.cell_type == "code" and c.source.strip()]
    assert code and all(c.execution_count is not None for c in code)
    # figures are shown inline (no backend forced by the package)
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {})
               for c in code for o in c.get("outputs", []))


def assert_events_match(sim, ref, ref_result, tol):
    """`simulate`'s run `sim` against a reference run (`reference_model.simulate_ref`:
    its events and final result label): the same result, the same event sequence, and
    every event's time, state and `phi_d` within `tol` (absolute). Returns the run's
    events (`event_list`)."""
    from ultmodel_jax.results import Result

    got = event_list(sim)
    assert Result(int(sim.result)).label == ref_result
    assert [e[0] for e in got] == [e[0] for e in ref]
    for (kind, t, x, pd), (_, tr, xr, pdr) in zip(got, ref, strict=True):
        assert abs(t - tr) <= tol, (kind, t, tr)
        np.testing.assert_allclose(x, xr, rtol=0, atol=tol, err_msg=kind)
        assert abs(pd - pdr) <= tol
    return got
