"""headrecon.runner on Ray (needs ray: skipped without it, failed under CI=true; see
tests/conftest.py ``needs_ray``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from headrecon import runner as R
from tests.runner.test_runner import _inputs, _job, _outputs

pytestmark = pytest.mark.usefixtures("needs_ray")


def test_two_workers_match_serial_survive_a_dead_worker_and_resume(tmp_path):
    texts = {f"{i:02d}.txt": f"text {i}" for i in range(6)}
    texts["07.txt"] = "corrupt"
    texts["08.txt"] = "die now"
    files = _inputs(tmp_path / "in", texts)
    sentinel = Path(str(files[-1]) + ".sentinel")
    sentinel.touch()

    serial = R.run_batch(_job(tmp_path / "s"), files[:-1], tmp_path / "serial")
    s = R.run_batch(_job(tmp_path / "p"), files, tmp_path / "par", R.RunnerConfig(workers=2))
    by = {Path(r.input).name: r for r in s.records}
    assert s.counts == {"ok": 6, "failed": 2, "skipped": 0}
    assert "corrupt" in by["07.txt"].error
    assert by["08.txt"].status == "failed" and "Error" in by["08.txt"].error
    assert _outputs(tmp_path / "par") == _outputs(tmp_path / "serial")
    assert serial.counts["ok"] == 6
    # the dead worker's half-written folder never became an output folder
    assert not (tmp_path / "par" / "08").exists()
    assert not list((tmp_path / "par").glob(".*"))  # nor left a temporary folder
    # setup ran once per worker process, not once per task
    pids = {r.worker["pid"] for r in s.records if r.worker}
    n_setup = len(list((tmp_path / "p" / "logs").glob("setup-*")))
    assert 1 <= n_setup <= len(pids) + 1 < 6
    assert len(list((tmp_path / "p" / "logs").glob("shared-*"))) == 1

    sentinel.unlink()
    again = R.run_batch(_job(tmp_path / "p"), files, tmp_path / "par",
                        R.RunnerConfig(workers=2))
    st = {Path(r.input).name: r.status for r in again.records}
    assert st.pop("08.txt") == "ok" and st.pop("07.txt") == "failed"
    assert set(st.values()) == {"skipped"}
    assert _outputs(tmp_path / "par")["08"] == ">DIE NOW"
