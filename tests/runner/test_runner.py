"""headrecon.runner: keys, atomic folders, manifest, resume, faults; in-process and Ray."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from headrecon import runner as R
from headrecon.errors import DependencyError, HeadreconError, InvalidInputError
from tests.runner import _jobs


def _inputs(root: Path, texts: dict[str, str]) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)
    for name, t in texts.items():
        (root / name).write_text(t)
    return sorted(root / n for n in texts)


def _job(tmp_path: Path, prefix: str = ">") -> R.Job:
    logs = tmp_path / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    return R.Job(name="toy", run=_jobs.run, config={"prefix": prefix, "log_dir": str(logs)},
                 shared=_jobs.shared, setup=_jobs.setup, suffixes=(".txt",))


def _outputs(out: Path) -> dict[str, str]:
    return {p.parent.name: p.read_text() for p in sorted(out.glob("*/out.txt"))}


def test_expand_inputs_takes_files_folders_and_patterns(tmp_path):
    files = _inputs(tmp_path / "in", {"a.txt": "a", "b.txt": "b", "c.dat": "c"})
    assert R.expand_inputs([tmp_path / "in"], (".txt",)) == files[:2]
    assert R.expand_inputs([str(tmp_path / "in" / "*.dat"), files[0], files[0]],
                           (".txt",)) == [files[2], files[0]]
    # a missing file is an input (recorded as failed later); an empty pattern is an error
    assert R.expand_inputs([tmp_path / "nope.txt"]) == [tmp_path / "nope.txt"]
    with pytest.raises(InvalidInputError, match="no match"):
        R.expand_inputs([str(tmp_path / "in" / "*.png")])
    with pytest.raises(InvalidInputError, match="expected a folder with files"):
        R.expand_inputs([tmp_path / "in"], (".png",))


def test_task_key_changes_with_input_and_config():
    k = R.task_key("fit", "abc", {"iterations": 5})
    assert k == R.task_key("fit", "abc", {"iterations": 5})
    assert k != R.task_key("fit", "abd", {"iterations": 5})
    assert k != R.task_key("fit", "abc", {"iterations": 6})
    assert k != R.task_key("reconstruct", "abc", {"iterations": 5})


def test_replace_folder_swaps_a_complete_folder_in(tmp_path):
    final, tmp = tmp_path / "f", tmp_path / "t"
    final.mkdir()
    (final / "old.txt").write_text("old")
    tmp.mkdir()
    (tmp / "new.txt").write_text("new")
    R.replace_folder(tmp, final)
    assert sorted(p.name for p in final.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_in_process_batch_records_every_input_and_resumes(tmp_path):
    files = _inputs(tmp_path / "in", {"a.txt": "alpha", "b.txt": "corrupt", "c.txt": "gamma"})
    missing = tmp_path / "in" / "gone.txt"
    out = tmp_path / "out"
    seen = []
    s = R.run_batch(_job(tmp_path), [*files, missing], out, progress=seen.append)
    assert s.counts == {"ok": 2, "failed": 2, "skipped": 0}
    assert len(seen) == 4
    assert _outputs(out) == {"a": ">ALPHA", "c": ">GAMMA"}
    by_input = {Path(r.input).name: r for r in s.records}
    assert "expected text without 'corrupt'" in by_input["b.txt"].error
    assert "gone.txt" in by_input["gone.txt"].error
    # a failed task leaves neither its folder nor its temporary folder
    assert sorted(p.name for p in out.iterdir()) == ["a", "c", R.MANIFEST]
    lines = R.read_manifest(out / R.MANIFEST)
    assert [x["status"] for x in lines].count("ok") == 2 and len(lines) == 4
    assert json.loads((out / "a" / R.TASK_FILE).read_text())["key"] == by_input["a.txt"].key
    # the shared object is built once on the driver, the context once per process
    logs = tmp_path / "logs"
    assert len(list(logs.glob("shared-*"))) == 1 and len(list(logs.glob("setup-*"))) == 1

    # rerun: finished inputs are skipped, failed ones are tried again
    (files[1]).write_text("beta")
    s2 = R.run_batch(_job(tmp_path), [*files, missing], out)
    assert [r.status for r in s2.records] == ["skipped", "ok", "skipped", "failed"]
    assert _outputs(out)["b"] == ">BETA"
    # a changed configuration is a different key; --force redoes everything
    s3 = R.run_batch(_job(tmp_path, prefix="#"), files, out)
    assert s3.counts["ok"] == 3 and _outputs(out)["a"] == "#ALPHA"
    s4 = R.run_batch(_job(tmp_path, prefix="#"), files, out, R.RunnerConfig(force=True))
    assert s4.counts["ok"] == 3
    assert len(R.read_manifest(out / R.MANIFEST)) == 4 + 4 + 3 + 3


def test_same_stem_in_two_folders_gets_two_output_folders(tmp_path):
    a = _inputs(tmp_path / "x", {"p.txt": "one"})
    b = _inputs(tmp_path / "y", {"p.txt": "two"})
    s = R.run_batch(_job(tmp_path), [*a, *b], tmp_path / "out")
    folders = {Path(r.output).name for r in s.records}
    assert len(folders) == 2 and all(f.startswith("p-") for f in folders)


def test_map_tasks_records_an_exception_and_goes_on():
    got = dict(R.map_tasks(_jobs.square, [1, -2, 3], shared=10))
    assert got[0].value == 11 and got[2].value == 19
    assert got[1].status == "failed" and "expected item >= 0, got -2" in got[1].error


@pytest.mark.parametrize("runner", [R.RunnerConfig(workers=1), R.RunnerConfig(workers=2),
                                    R.RunnerConfig(address="127.0.0.1:1")],
                         ids=["workers1", "workers2", "address"])
def test_asking_for_ray_without_it_stops_before_any_work(tmp_path, monkeypatch, runner):
    """No quiet fallback: workers >= 1 or an address without Ray raise the install command
    from the call itself (map_tasks) and before inputs or shared objects (run_batch)."""
    monkeypatch.setattr(R, "ray_available", lambda: False)
    calls = []
    with pytest.raises(DependencyError, match=re.escape(R.RAY_INSTALL_HINT)) as err:
        R.map_tasks(calls.append, [1, 2], runner=runner)
    assert "asks for Ray" in str(err.value) and not calls
    assert isinstance(err.value, HeadreconError)
    files = _inputs(tmp_path / "in", {"a.txt": "alpha"})
    with pytest.raises(DependencyError, match=re.escape(R.RAY_INSTALL_HINT)):
        R.run_batch(_job(tmp_path), files, tmp_path / "out", runner)
    assert not (tmp_path / "out").exists()
    assert not list((tmp_path / "logs").glob("shared-*"))  # the shared objects: not built


def test_in_process_needs_no_ray(monkeypatch):
    monkeypatch.setattr(R, "ray_available", lambda: False)
    got = dict(R.map_tasks(_jobs.square, [2, 3], shared=1))
    assert got[0].value == 5 and got[1].value == 10
    R.require_ray(R.RunnerConfig())  # nothing asked: nothing raised


def test_runner_config_rejects_bad_values():
    with pytest.raises(InvalidInputError, match="workers"):
        R.RunnerConfig(workers=-1)
    with pytest.raises(InvalidInputError, match="threads"):
        R.RunnerConfig(threads=0)




def test_final_folder_and_is_batch(tmp_path):
    assert R.final_folder(tmp_path / ".photo.jpg.v2.tmp-1a2b3c4d") == tmp_path / "photo.jpg.v2"
    assert R.final_folder(tmp_path / "plain") == tmp_path / "plain"
    (tmp_path / "a.png").write_bytes(b"x")
    assert not R.is_batch([str(tmp_path / "a.png")])
    assert not R.is_batch([str(tmp_path / "missing.png")])
    assert R.is_batch([str(tmp_path)])
    assert R.is_batch([str(tmp_path / "*.png")])
    assert R.is_batch([str(tmp_path / "a.png"), str(tmp_path / "a.png")])


@pytest.mark.parametrize("ci", [True, False], ids=["ci", "elsewhere"])
def test_a_ray_test_without_ray_fails_in_ci_and_skips_elsewhere(monkeypatch, ci):
    """The Ray tests' guard (tests/conftest.py ``needs_ray``) is the shared-data one."""
    import sys

    from tests import conftest

    monkeypatch.setattr(conftest, "IN_CI", ci)
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    outcome = pytest.fail.Exception if ci else pytest.skip.Exception
    with pytest.raises(outcome, match=re.escape(R.RAY_INSTALL_HINT)):
        conftest.require_ray()


def test_worker_env_sets_every_thread_count_and_puts_this_headrecon_first(monkeypatch):
    import headrecon

    monkeypatch.setenv("PYTHONPATH", "/elsewhere")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    env = R.worker_env(3)
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
        assert env[v] == "3"
    root = str(Path(headrecon.__file__).resolve().parents[1])
    assert env["PYTHONPATH"].split(":") == [root, "/elsewhere"]
    assert env["PYOPENGL_PLATFORM"] == "egl"
