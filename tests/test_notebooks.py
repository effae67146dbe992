"""The notebooks run top to bottom (small settings: ULTMODEL_NOTEBOOK_QUICK=1).

The gain-tuning notebook, the longest, runs from `test_notebook_gain_tuning.py`, a
file of its own, so that pytest-xdist (`--dist loadfile`) can run it beside these."""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


OWN_FILE = ("gain_tuning.ipynb",)


def execute(name, tmp_path, monkeypatch):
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


@pytest.mark.parametrize("name", sorted(p.name for p in NB.glob("*.ipynb")
                                        if p.name not in OWN_FILE))
def test_notebook_executes(name, tmp_path, monkeypatch):
    execute(name, tmp_path, monkeypatch)
