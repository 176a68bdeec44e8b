"""Batch input of ``fit``, ``landmarks`` and ``reconstruct``: a folder with a good photo,
a corrupt file and a photo without a face (needs the landmark networks)."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.io import save_model
from headrecon.runner import MANIFEST, read_manifest
from tests.fitting._face import face_model

EXAMPLE = Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png"


def _photos(root: Path, copies: int = 1) -> Path:
    from PIL import Image

    root.mkdir(parents=True)
    for i in range(copies):
        shutil.copy(EXAMPLE, root / f"face{i}.png")
    (root / "corrupt.png").write_bytes(EXAMPLE.read_bytes()[:2000])
    Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(root / "noface.png")
    (root / "notes.txt").write_text("not an image: a folder contributes image files only")
    return root


def _status(out: Path) -> dict[str, str]:
    return {Path(r["input"]).name: r["status"] for r in read_manifest(out / MANIFEST)}


@pytest.fixture(scope="module")
def face_npz(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("batch-model") / "face.npz"
    save_model(face_model(rows=30, cols=34, n_identity=6), path)
    return path


def test_fit_folder_records_each_failure_and_resumes(tmp_path, face_npz, landmark_cache,
                                                     capsys):
    photos = _photos(tmp_path / "in")
    out = tmp_path / "out"
    # the test face model has no refined dense map: its unrefined one, asked for
    argv = ["fit", str(photos), "--model", str(face_npz), "-o", str(out), "--set", "iterations=3",
            "--no-overlay", "--dense-map", "initial", "--cache-dir", str(landmark_cache)]
    assert main(argv + ["--json"]) == 1  # some inputs failed
    summary = json.loads(capsys.readouterr().out)
    assert summary["counts"] == {"ok": 1, "failed": 2, "skipped": 0}
    records = {Path(r["input"]).name: r for r in read_manifest(out / MANIFEST)}
    assert set(records) == {"face0.png", "corrupt.png", "noface.png"}
    assert "corrupt" in records["corrupt.png"]["error"] or "truncated" in \
        records["corrupt.png"]["error"]
    assert "expected a face" in records["noface.png"]["error"]
    ok = records["face0.png"]
    assert ok["output"] == str(out / "face0") and ok["seconds"]["task"] > 0
    assert ok["summary"]["mesh"] == str(out / "face0" / "fit.ply")
    params = json.loads((out / "face0" / "fit.json").read_text())
    assert len(params["identity"]) == 6
    # only finished folders, no temporary ones
    assert sorted(p.name for p in out.iterdir()) == ["face0", MANIFEST]

    # the rerun skips the finished photo; --force redoes it with the same result
    assert main(argv) == 1
    assert [r["status"] for r in read_manifest(out / MANIFEST)[3:]].count("skipped") == 1
    assert main(argv + ["--force"]) == 1
    again = json.loads((out / "face0" / "fit.json").read_text())
    np.testing.assert_allclose(again["identity"], params["identity"], atol=1e-6)


def test_landmarks_pattern_writes_json_and_overlay(tmp_path, landmark_cache, capsys):
    photos = _photos(tmp_path / "in")
    out = tmp_path / "out"
    rc = main(["landmarks", str(photos / "*.png"), "-o", str(out), "--cache-dir",
               str(landmark_cache)])
    assert rc == 1  # the corrupt file failed; no face is a result of `landmarks`, not an error
    assert _status(out) == {"corrupt.png": "failed", "face0.png": "ok", "noface.png": "ok"}
    lm = json.loads((out / "face0" / "landmarks.json").read_text())
    assert lm["found"] and len(lm["faces"][0]["ibug68"]) == 68
    assert not json.loads((out / "noface" / "landmarks.json").read_text())["found"]
    assert (out / "face0" / "overlay.png").stat().st_size > 0


def test_fit_single_photo_keeps_its_layout(tmp_path, face_npz, landmark_cache):
    out = tmp_path / "one"
    assert main(["fit", str(EXAMPLE), "--model", str(face_npz), "-o", str(out),
                 "--set", "iterations=2", "--no-overlay", "--dense-map", "initial",
                 "--cache-dir", str(landmark_cache)]) == 0
    assert (out / "fit.json").exists() and not (out / MANIFEST).exists()


def test_fit_rejects_an_unknown_device(tmp_path, face_npz, landmark_cache, capsys):
    rc = main(["fit", str(EXAMPLE), "--model", str(face_npz), "-o", str(tmp_path / "x"),
               "--device", "tpu", "--cache-dir", str(landmark_cache)])
    assert rc == 2 and "device" in capsys.readouterr().err


def test_fit_on_two_ray_workers_equals_serial(needs_ray, tmp_path, face_npz, landmark_cache):
    photos = _photos(tmp_path / "in", copies=3)
    base = ["--model", str(face_npz), "--set", "iterations=3", "--no-overlay", "--dense-map",
            "initial", "--cache-dir", str(landmark_cache)]
    assert main(["fit", str(photos), "-o", str(tmp_path / "serial"), *base]) == 1
    assert main(["fit", str(photos), "-o", str(tmp_path / "par"), "--workers", "2", *base]) == 1
    assert _status(tmp_path / "par") == _status(tmp_path / "serial")
    for i in range(3):
        a = json.loads((tmp_path / "serial" / f"face{i}" / "fit.json").read_text())
        b = json.loads((tmp_path / "par" / f"face{i}" / "fit.json").read_text())
        np.testing.assert_allclose(b["identity"], a["identity"], atol=1e-6)
        np.testing.assert_allclose(b["camera"]["t"], a["camera"]["t"], atol=1e-6)


def test_reconstruct_folder_writes_a_viewer_per_head_and_an_index(tmp_path, landmark_cache):
    """Each finished folder has its viewer.html; index.html beside the manifest links to it
    and lists the failed inputs with their errors, also after a rerun that skips."""
    photos = _photos(tmp_path / "in")
    out = tmp_path / "out"
    argv = ["reconstruct", str(photos), "-o", str(out), "--cache-dir", str(landmark_cache)]
    assert main(argv) == 1  # the corrupt file and the photo without a face failed
    assert _status(out) == {"face0.png": "ok", "corrupt.png": "failed",
                            "noface.png": "failed"}
    assert (out / "face0" / "viewer.html").stat().st_size > 0
    index = (out / "index.html").read_text(encoding="utf-8")
    assert '<a href="face0/viewer.html">' in index and 'src="face0/turntable.png"' in index
    assert "1 done, 2 failed" in index
    errors = {Path(r["input"]).name: r["error"] for r in read_manifest(out / MANIFEST)}
    assert "expected a face" in errors["noface.png"]
    for name in ("noface.png", "corrupt.png"):
        assert f"<td>{photos / name}</td>" in index and html.escape(errors[name]) in index
    assert main(argv) == 1  # face0 skipped: still in the grid
    assert "1 done, 2 failed" in (out / "index.html").read_text(encoding="utf-8")
