"""The gain-tuning notebook runs top to bottom (small settings; see test_notebooks.py)."""

from helpers import execute_notebook


def test_gain_tuning_notebook_executes(tmp_path, monkeypatch):
    execute_notebook("gain_tuning.ipynb", tmp_path, monkeypatch)
