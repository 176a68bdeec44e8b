"""``headrecon models prepare`` keeps the prepared model in the artifact store: two
processes preparing the same model at once build it once and write the same output."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from headrecon.io import load_model, save_model
from headrecon.landmarks import LandmarkSet

from ..helpers import random_model


def _slow_prepare(log: Path):
    """A stand-in for the transfer (the store's locking, not the transfer, is under test):
    half a second of work, one line in ``log`` per build, iBUG points on three vertices."""
    from headrecon.prepare import PreparedModel

    def prepare(model, reference, **_):
        with open(log, "a") as fh:
            fh.write("built\n")
        time.sleep(0.5)
        lm = LandmarkSet.from_vertex_ids([("ibug31", 0), ("ibug37", 1), ("ibug46", 2)])
        report = {"model": "mine", "kind": "head", "reference": "mine", "seconds": 0.5,
                  "frame": {"up": "+y", "forward": "+z", "scale": 1.0,
                            "extent_mm": [100.0, 100.0, 20.0]},
                  "transfer": {"coarse_rms_mm": 0.0, "nicp_residual_mm": 0.0,
                               "scale_target_per_reference": 1.0, "coarse_alignment": "test",
                               "dropped_landmarks": [], "far_landmarks": []},
                  "landmarks": {"ibug": {"transferred": 3}}, "regions": {},
                  "expression_space": "test", "expression_bounds": None}
        return PreparedModel(model.replace(landmarks=lm), None, report)

    return prepare


def _run(src: str, out: str, cache: str, log: str) -> None:
    import headrecon.prepare
    from headrecon.cli.main import main

    headrecon.prepare.prepare_model = _slow_prepare(Path(log))
    rc = main(["models", "prepare", src, "-o", out, "--reference", src, "--no-detect",
               "--no-sheet", "--no-artifacts", "--cache-dir", cache])
    assert rc == 0


def test_two_processes_preparing_one_model_build_it_once(tmp_path):
    model = random_model(np.random.default_rng(3))
    src = tmp_path / "mine.npz"
    save_model(model, src)
    log, cache = tmp_path / "builds.log", tmp_path / "cache"
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_run, args=(str(src), str(tmp_path / f"out{i}.npz"),
                                            str(cache), str(log))) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert log.read_text().count("built") == 1  # the second waited and reused the first's
    store = cache / "artifacts" / "prepared-model"
    payloads = sorted(p.name for p in store.glob("*.npz"))
    assert len(payloads) == 1 and not list(store.glob(".*"))  # no temporary left
    a, b = (load_model(tmp_path / f"out{i}.npz") for i in range(2))
    assert a.landmarks.names == b.landmarks.names == ("ibug31", "ibug37", "ibug46")
    np.testing.assert_array_equal(a.shape.mean, b.shape.mean)
    assert a.info.source_id == b.info.source_id
    # a third run finds it in the store and says so
    _run(str(src), str(tmp_path / "out2.npz"), str(cache), str(log))
    assert log.read_text().count("built") == 1


def test_prepare_without_the_detector_stops_before_any_work(tmp_path, capsys):
    # the dense map prepare builds is refined on face detections: without the converted
    # networks it stops at once, naming the set-up command and the opt-outs, writing nothing
    from headrecon.cli.main import main

    model = random_model(np.random.default_rng(4))
    src = tmp_path / "mine.npz"
    save_model(model, src)
    cache = tmp_path / "empty-cache"
    out = tmp_path / "out.npz"
    assert main(["models", "prepare", str(src), "-o", str(out), "--cache-dir",
                 str(cache)]) == 2
    err = capsys.readouterr().err
    assert "headrecon setup-landmarks" in err
    assert not out.exists() and not (cache / "artifacts").exists()
