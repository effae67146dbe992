"""The notebooks run top to bottom (small settings: ULTMODEL_NOTEBOOK_QUICK=1).

The gain-tuning notebook, the longest, runs from `test_notebook_gain_tuning.py`, a
file of its own, so that pytest-xdist (`--dist loadfile`) can run it beside these."""

import pytest
from helpers import NB, execute_notebook

OWN_FILE = ("gain_tuning.ipynb",)


@pytest.mark.parametrize("name", sorted(p.name for p in NB.glob("*.ipynb")
                                        if p.name not in OWN_FILE))
def test_notebook_executes(name, tmp_path, monkeypatch):
    execute_notebook(name, tmp_path, monkeypatch)
