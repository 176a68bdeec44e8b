"""``headrecon models calibrate`` end to end: renders, fits, checkpoints, kill and resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
VIEWS = 6
# A regressor seed no shipped calibration has, so the calibration is computed here.
SEED = "7"


def _cache(landmark_cache: Path, root: Path) -> Path:
    """A cache of its own (its own artifact store) sharing the converted networks and the
    synthetic default of ``landmark_cache`` (read only)."""
    cache = root / "cache"
    cache.mkdir()
    for name in ("landmarks", "synthetic"):
        if (landmark_cache / name).exists():
            (cache / name).symlink_to((landmark_cache / name).resolve())
    return cache


def _cmd(cache: Path) -> list[str]:
    return [sys.executable, "-m", "headrecon", "-v", "models", "calibrate", "synthetic-head",
            "--views", str(VIEWS), "--seed", SEED, "--cache-dir", str(cache), "--json"]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def _run(cache: Path) -> dict:
    out = subprocess.run(_cmd(cache), capture_output=True, text=True, env=_env(), timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return {**json.loads(out.stdout), "log": out.stderr}


@pytest.mark.slow
@pytest.mark.render
def test_calibrate_killed_midway_resumes_with_only_the_missing_views(tmp_path,
                                                                      landmark_cache):
    """A 6-view calibration killed (SIGKILL) once its first view is checkpointed and run
    again: the rerun reads the checkpointed views, renders and fits only the others, and
    writes the calibration an uninterrupted run writes (each view has its own render
    seed, so a view's image does not depend on which views a run renders; the fits run
    single-threaded on the same machine, so the numbers agree to float rounding)."""
    from headrecon.reconstruct.noise import load_noise

    cache = _cache(landmark_cache, tmp_path)
    whole = _run(cache)
    assert whole["computed"] == VIEWS and whole["reused"] == 0 and not whole["existing"]
    reference = load_noise(whole["output"])
    assert reference.n_views == VIEWS
    assert not any((cache / "artifacts" / "noise-work").glob("*/view-*.npz"))  # cleaned up
    # the same call again finds it and computes nothing
    again = _run(cache)
    assert again["existing"] and again["computed"] == 0 and again["output"] == whole["output"]

    # forget the calibration (the regressor stays), then calibrate again and kill it
    shutil.rmtree(cache / "artifacts" / "noise")
    proc = subprocess.Popen(_cmd(cache), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=_env(), start_new_session=True)
    work = cache / "artifacts" / "noise-work"
    deadline = time.monotonic() + 600
    while not list(work.glob("*/view-*.npz")):
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    done = len(list(work.glob("*/view-*.npz")))
    assert 1 <= done < VIEWS
    # nothing final was written: no record (a torn temporary file at most)
    assert not list((cache / "artifacts" / "noise").glob("[0-9a-f]*.json"))

    resumed = _run(cache)
    assert resumed["reused"] == done and resumed["computed"] == VIEWS - done
    assert f"resuming: {done} of {VIEWS} calibration views" in resumed["log"]
    assert resumed["output"] == whole["output"]
    got = load_noise(resumed["output"])
    assert got.default == reference.default and got.n_views == VIEWS
    for name in reference.cov:
        np.testing.assert_allclose(got.bias[name], reference.bias[name], rtol=1e-6,
                                   atol=1e-9)
        np.testing.assert_allclose(got.cov[name], reference.cov[name], rtol=1e-6,
                                   atol=1e-12)
        np.testing.assert_allclose(got.variance_scale[name], reference.variance_scale[name],
                                   rtol=1e-5)
    np.testing.assert_allclose(got.residual_var, reference.residual_var, rtol=1e-5)
