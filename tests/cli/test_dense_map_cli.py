"""``headrecon models dense-map`` end to end (renders + the landmark networks)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main


@pytest.mark.slow
@pytest.mark.render
def test_dense_map_cli_refines_and_reports_held_out_error(tmp_path, capsys, landmark_cache):
    """A short calibration (10 renders, 6 held out) of the synthetic face model: the map
    is written where dense_map_for looks, refined, for this model, and on the held-out
    renders the refined map's median error is below the initial map's (measured with 80
    renders: 0.025 -> 0.016 face sizes; 10 renders already move the eyebrows, whose
    initial error is the largest); with ``--error-modes 3`` the map also carries the
    detector's correlated error modes."""
    from headrecon.fitting.dense import DenseMap, dense_map_for
    from headrecon.io.resolve import resolve_model

    cache = landmark_cache
    rc = main(["models", "dense-map", "synthetic-face", "--renders", "10", "--held-out", "6",
               "--error-modes", "3", "--cache-dir", str(cache), "-o", str(tmp_path / "map.npz"),
               "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    model = resolve_model("synthetic-face", cache)
    dm = DenseMap.load(tmp_path / "map.npz")
    assert dm.refined and s["source_id"] == model.info.source_id
    dm.check_model(model)  # its shape probe is this model's
    assert s["kept"] == len(dm) and s["kept"] + s["dropped"] == 468
    assert s["faces_found"] >= 8 and s["held_out"]["faces_found"] >= 5
    h = s["held_out"]
    assert h["refined"]["all"]["median_face"] < h["initial"]["all"]["median_face"]
    assert h["refined"]["right_eyebrow"]["median_face"] < h["initial"]["right_eyebrow"][
        "median_face"]
    assert (tmp_path / "map.dense-map.config.json").exists()
    # the shipped map is what dense_map_for returns for this model, not the -o file
    assert dense_map_for(model, cache_dir=cache).source.startswith("refined on 80")
    assert np.isfinite(dm.covariance).all()
    # --error-modes: the detector's correlated error, measured on the same renders
    assert s["error_modes"] == 3 and dm.modes.shape == (len(dm), 2, 3)
    assert np.isfinite(dm.modes).all() and np.isfinite(dm.mode_covariance).all()


@pytest.mark.slow
@pytest.mark.render
def test_dense_map_cli_refines_on_the_attention_mesh(tmp_path, capsys, landmark_cache):
    """``--landmarker attention``: the calibration renders run through the attention face
    mesh, and the map records its detections' key (what dense_map_for_landmarker
    matches)."""
    from headrecon.fitting.dense import DenseMap
    from headrecon.landmarks2d import LandmarkerConfig

    rc = main(["models", "dense-map", "synthetic-face", "--renders", "6", "--landmarker",
               "attention", "--cache-dir", str(landmark_cache), "-o",
               str(tmp_path / "att.npz"), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    dm = DenseMap.load(tmp_path / "att.npz")
    key = LandmarkerConfig(model="attention").points_key
    assert dm.refined and dm.detector == key == s["detector"]
    assert s["faces_found"] >= 5

