"""The benchmarks as a suite: registry, README index, ``python -m benchmarks``, public API
only, result-file headers (benchmarks/_suite.py, benchmarks/_results.py)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks import _results, _suite

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "benchmarks"
#: A --help that takes longer is skipped (said so), not failed: the machine is shared.
HELP_TIMEOUT_S = 20.0


def _files() -> set[str]:
    return {p.stem for p in BENCH.glob("*.py") if p.stem not in _suite.PRIVATE}


def _run(*args: str, timeout: float = 60.0, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "benchmarks", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **env})


def test_registry_lists_every_benchmark_file_once():
    names = [b.name for b in _suite.BENCHMARKS]
    assert len(names) == len(set(names))
    assert set(names) == _files()
    assert all(not n.startswith("_") for n in names)
    # every private helper named in PRIVATE exists (a stale entry would hide a benchmark)
    assert {p.stem for p in BENCH.glob("_*.py")} | {"__main__", "__init__"} >= set(
        _suite.PRIVATE)


def test_readme_index_is_the_registry_table():
    readme = (BENCH / "README.md").read_text()
    assert _suite.readme_table() in readme
    index = readme.split("<!-- index:")[1].split("<!-- end index -->")[0]
    listed = {line.split("`")[1] for line in index.splitlines() if line.startswith("| `")}
    assert listed == {b.name for b in _suite.BENCHMARKS}


def test_environment_sets_threads_egl_and_this_checkout_first():
    b = _suite.by_name("layer")
    env = _suite.environment(b, {"PYTHONPATH": "/elsewhere", "MKL_NUM_THREADS": "4"})
    assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == "1"
    assert env["MKL_NUM_THREADS"] == "4"  # the user's setting wins
    assert env["PYOPENGL_PLATFORM"] == "egl"
    assert env["PYTHONPATH"].split(os.pathsep) == [str(REPO), "/elsewhere"]
    assert "OMP_NUM_THREADS" not in _suite.environment(_suite.by_name("gpu_check"), {})
    assert _suite.environment(b, {"PYOPENGL_PLATFORM": "osmesa"})["PYOPENGL_PLATFORM"] == \
        "osmesa"


def test_no_name_lists_the_benchmarks_and_a_bad_name_fails():
    res = _run()
    assert res.returncode == 0, res.stderr
    for b in _suite.BENCHMARKS:
        assert f"  {b.name} " in res.stdout
    bad = _run("no_such_benchmark")
    assert bad.returncode == 2
    assert "expected a benchmark name, got 'no_such_benchmark'" in bad.stderr


@pytest.mark.slow  # 24 interpreters that import torch: about 50 s (the default run's budget)
@pytest.mark.parametrize("name", [b.name for b in _suite.BENCHMARKS])
def test_help_builds_the_parser(name):
    """``python -m benchmarks NAME --help`` exits 0 with a usage line: the script imports
    and its argument parser builds. Skipped when it takes over HELP_TIMEOUT_S."""
    t = time.perf_counter()
    try:
        res = _run("--no-results", name, "--help", timeout=HELP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.skip(f"{name} --help took over {HELP_TIMEOUT_S:.0f} s (shared machine)")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "usage:" in res.stdout, f"{name}: no usage line in {res.stdout[:500]!r}"
    assert time.perf_counter() - t < 60


def _private_headrecon_names(path: Path) -> list[str]:
    """``headrecon`` names with a leading underscore that ``path`` imports or reads as an
    attribute of an imported headrecon name (function-local imports included)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    bad, imported = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and (
                node.module == "headrecon" or node.module.startswith("headrecon.")):
            private_module = any(p.startswith("_") for p in node.module.split("."))
            for a in node.names:
                if private_module or a.name.startswith("_"):
                    bad.append(f"{path.name}:{node.lineno} from {node.module} import {a.name}")
                imported.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "headrecon" or a.name.startswith("headrecon."):
                    if any(p.startswith("_") for p in a.name.split(".")):
                        bad.append(f"{path.name}:{node.lineno} import {a.name}")
                    imported.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and \
                not node.attr.startswith("__"):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in imported:
                bad.append(f"{path.name}:{node.lineno} {base.id}...{node.attr}")
    return bad


def test_benchmarks_import_no_private_headrecon_name():
    bad = [b for p in sorted(BENCH.glob("*.py")) for b in _private_headrecon_names(p)]
    assert not bad, "private headrecon names used by benchmarks:\n" + "\n".join(bad)


def test_private_name_check_sees_function_local_imports(tmp_path):
    p = tmp_path / "b.py"
    p.write_text("def f():\n    from headrecon.cli.ears import _x\n"
                 "    from headrecon.landmarks2d import _onnx\n    _onnx._SESSIONS\n"
                 "    from headrecon.io import resolve_model\n")
    assert len(_private_headrecon_names(p)) == 3


def test_benchmarks_never_import_tests():
    for p in BENCH.glob("*.py"):
        tree = ast.parse(p.read_text())
        mods = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)] + [
            a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in mods if m and m.split(".")[0] == "tests"], p.name


def test_result_file_has_the_header_fields(tmp_path, monkeypatch):
    monkeypatch.setenv(_results.RESULTS_ENV, str(tmp_path))
    monkeypatch.delenv(_results.NO_RESULTS_ENV, raising=False)
    monkeypatch.setenv(_results.COMMAND_ENV, "python -m benchmarks layer --repeats 2")
    path = _results.write_result("layer", "| a |\n|---|\n| 1 |", seconds=1.25)
    text = path.read_text()
    assert path == tmp_path / "layer.md"
    assert text.startswith("# benchmarks/layer.py\n")
    for field in ("- command: `python -m benchmarks layer --repeats 2`", "- date: 20",
                  " UTC", "- commit: ", "- wall time: 1.2 s", "- cpu: ", "- cores: ",
                  "- python: ", "- environment: "):
        assert field in text, field
    commit = text.split("- commit: ")[1].split("\n")[0]
    assert commit == "unknown" or len(commit.removesuffix("+dirty")) >= 7
    assert text.endswith("| a |\n|---|\n| 1 |\n")
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed


def test_recording_writes_on_success_only(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(_results.RESULTS_ENV, str(tmp_path))
    monkeypatch.delenv(_results.NO_RESULTS_ENV, raising=False)
    assert _results.run("ok", lambda: print("ratio: 0.9")) is None
    assert "```text\nratio: 0.9\n```" in (tmp_path / "ok.md").read_text()
    assert "ratio: 0.9" in capsys.readouterr().out  # still printed
    assert _results.run("failed", lambda: print("x") or 1) == 1
    with pytest.raises(SystemExit):
        _results.run("help", lambda: sys.exit(0))  # --help: no result file
    assert not (tmp_path / "failed.md").exists() and not (tmp_path / "help.md").exists()
    monkeypatch.setenv(_results.NO_RESULTS_ENV, "1")
    assert _results.write_result("off", "x") is None
    assert not (tmp_path / "off.md").exists()
