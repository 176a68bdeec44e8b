"""headrecon.runner: keys, atomic folders, manifest, resume, faults; in-process and Ray."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from headrecon import runner as R
from headrecon.errors import InvalidInputError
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


def test_workers_without_ray_say_how_to_install_and_run_in_process(tmp_path, monkeypatch,
                                                                    caplog):
    monkeypatch.setattr(R, "ray_available", lambda: False)
    with caplog.at_level(logging.WARNING, logger="headrecon.runner"):
        got = dict(R.map_tasks(_jobs.square, [2], shared=0, runner=R.RunnerConfig(workers=2)))
    assert got[0].value == 4
    assert R.RAY_INSTALL_HINT in caplog.text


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
