"""The documentation: the site builds in strict mode (no broken link or reference), the
README is a front door whose first commands are the ones CI runs, and the commands and
Python examples in the README and the docs run as printed (the cheap ones) or at least
parse (all of them)."""

import contextlib
import io
import os
import pathlib
import re
import shlex
import shutil
import subprocess
import sys

import pytest

from ultmodel_jax.cli import build_parser, main

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks(path, lang):
    """The fenced code blocks of `path` whose info string is `lang`."""
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), re.S | re.M)


def sh_commands():
    """Every command line in a ```sh block of the README and the docs."""
    out = []
    for page in PAGES:
        for block in blocks(page, "sh"):
            for line in block.splitlines():
                line = line.split(" #")[0].strip()
                for cmd in line.split(" && "):
                    if cmd:
                        out.append((page.name, cmd))
    return out


def _mkdocs(config, site):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f",
                           str(config), "-d", str(site)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def test_site_builds_in_strict_mode(tmp_path):
    r = _mkdocs(ROOT / "mkdocs.yml", tmp_path / "site")
    assert r.returncode == 0, r.stdout + r.stderr
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    for name in ("steps_to_fall", "find_limit_cycle", "tune_gains", "simulate"):
        assert name in api  # the reference is generated from the docstrings


def test_strict_build_fails_on_a_broken_link(tmp_path):
    # the check above can fail: the same site with one dead link and one dead anchor
    docs = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", docs)
    with open(docs / "cli.md", "a") as f:
        f.write("\n[dead](no_such_page.md) [dead anchor](model.md#no-such-section)\n")
    cfg = (ROOT / "mkdocs.yml").read_text().replace("docs_dir: docs",
                                                     f"docs_dir: {docs}")
    (tmp_path / "mkdocs.yml").write_text(cfg)
    r = _mkdocs(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert r.returncode != 0
    assert "no_such_page.md" in r.stdout + r.stderr


def test_readme_is_a_front_door_and_ci_runs_its_test_command():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    head = text.split("A differentiable", 1)[0]
    main_cmd, test_cmd = [ln.strip() for ln in head.splitlines() if ln.startswith("    ")]
    assert "ultmodel sweep" in main_cmd and main_cmd.startswith("python3 -m venv")
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd.split(" && ", 2)[2] in ci  # the install and pytest part, verbatim
    assert "shared/" not in text  # a clone has no ../shared


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_pages_stand_alone(page):
    text = page.read_text()
    assert "shared/" not in text and "spec section" not in text


def test_every_printed_command_parses():
    parser = build_parser()
    cmds = sh_commands()
    assert len(cmds) >= 8
    for page, cmd in cmds:
        argv = shlex.split(cmd)
        assert argv[0] == "ultmodel", (page, cmd)
        try:
            parser.parse_args(argv[1:])
        except SystemExit:  # argparse prints the reason
            pytest.fail(f"{page}: does not parse: {cmd}")


# The commands that run in seconds once compiled (one simulate program, one Newton
# program; every other command of the docs is a sweep, a tuning run or the figures).
CHEAP = ("simulate", "fixed-point")


@pytest.mark.slow
def test_cheap_commands_run_as_printed(capsys):
    ran = 0
    for page, cmd in sh_commands():
        argv = shlex.split(cmd)[1:]
        if argv[0] in CHEAP:
            assert main(argv) == 0, (page, cmd, capsys.readouterr().err)
            ran += 1
    assert ran >= 4
    out = capsys.readouterr().out
    assert "stable" in out


def _run_python(code):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(compile(code, "<docs>", "exec"), {"__name__": "__docs__"})
    return buf.getvalue()


def test_every_python_example_compiles():
    for page in PAGES:
        for code in blocks(page, "python"):
            compile(code, page.name, "exec")


@pytest.mark.slow
def test_readme_python_quick_start_prints_what_it_says():
    (code,) = blocks(ROOT / "README.md", "python")
    out = _run_python(code).splitlines()
    claimed = re.search(r"print\(cycle.stable.*#\s*(.*)$", code, re.M).group(1)
    assert out[-1] == claimed  # the comment in the README is this run's output
    steps, label = out[0].split()
    assert int(steps) >= 0 and label


@pytest.mark.slow
def test_simulate_page_example_runs():
    (code,) = blocks(ROOT / "docs" / "simulate.md", "python")
    out = _run_python(code)
    assert out.strip()
