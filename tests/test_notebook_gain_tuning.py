"""The gain-tuning notebook runs top to bottom (small settings; see test_notebooks.py)."""

from test_notebooks import execute


def test_gain_tuning_notebook_executes(tmp_path, monkeypatch):
    execute("gain_tuning.ipynb", tmp_path, monkeypatch)
