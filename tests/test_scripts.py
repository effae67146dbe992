"""The scripts under `sweeps/` import what exists: each name a script imports from a
sibling script or from the package is defined there (read from the source, nothing
run). The scripts themselves run minutes each and are not run by the suite; a name
that moved away broke `sweeps/accuracy.py` unnoticed once."""

import ast
import importlib
import pathlib

import pytest

SWEEPS = pathlib.Path(__file__).resolve().parent.parent / "sweeps"
SCRIPTS = sorted(SWEEPS.glob("*.py"))


def _top_level_names(path: pathlib.Path) -> set:
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {t.id for t in targets if isinstance(t, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def _imports(path: pathlib.Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, [a.name for a in node.names]


def test_there_are_scripts_to_check():
    assert len(SCRIPTS) >= 20 and (SWEEPS / "benchmark.py") in SCRIPTS


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_every_name_a_script_imports_is_defined(script):
    missing = []
    for module, names in _imports(script):
        sibling = SWEEPS / f"{module}.py"
        if sibling.exists():
            defined = _top_level_names(sibling)
            missing += [f"{module}.{n}" for n in names if n not in defined]
        elif module.split(".")[0] == "ultmodel_jax":
            mod = importlib.import_module(module)
            for n in names:
                if not hasattr(mod, n):
                    try:
                        importlib.import_module(f"{module}.{n}")
                    except ImportError:
                        missing.append(f"{module}.{n}")
    assert missing == []
