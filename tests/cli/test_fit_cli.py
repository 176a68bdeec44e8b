"""``headrecon fit`` end to end on an FRL photo (needs the landmark networks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from headrecon.cli.main import main
from headrecon.io import save_model
from tests.fitting._face import face_model


def test_fit_cli_writes_mesh_parameters_overlay_and_config(tmp_path, frl_dir, capsys,
                                                          landmark_cache):
    from headrecon.landmarks2d import find_landmark_models

    cache = landmark_cache
    find_landmark_models(cache)
    model_path = tmp_path / "face.npz"
    save_model(face_model(rows=30, cols=34, n_identity=6), model_path)
    out = tmp_path / "out"
    rc = main(["fit", str(frl_dir / "neutral_front" / "001_03.jpg"), "--model", str(model_path),
               "-o", str(out), "--set", "iterations=5", "--dense-map", "initial",
               "--cache-dir", str(cache), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    params = json.loads((out / "fit.json").read_text())
    assert set(params["expression"]) == {"jawOpen", "smile", "browUp"}
    assert len(params["identity"]) == 6 and len(params["sh_lighting"]) == 9
    assert np.isfinite(summary["landmark_rmse_px"]) and summary["landmark_rmse_px"] < 60
    assert (out / "fit.ply").stat().st_size > 0
    assert (out / "overlay.png").stat().st_size > 0
    cfg = json.loads((out / "fit.config.json").read_text())
    assert cfg["command"] == "fit" and cfg["config"]["fit_config"]["iterations"] == 5


def test_fit_cli_landmarker_attention_fits_the_attention_mesh(tmp_path, frl_dir,
                                                             landmark_cache):
    """``--landmarker attention``: the detections are the attention mesh's (its refined
    eyes and lips move the iBUG-68 targets), recorded in fit.json."""
    from headrecon.landmarks2d import find_landmark_models

    find_landmark_models(landmark_cache)
    model_path = tmp_path / "face.npz"
    save_model(face_model(rows=30, cols=34, n_identity=6), model_path)
    photo = str(frl_dir / "neutral_front" / "001_03.jpg")
    targets = {}
    for mesh in ("mesh", "attention"):
        out = tmp_path / mesh
        rc = main(["fit", photo, "--model", str(model_path), "-o", str(out), "--landmarks",
                   "ibug68", "--landmarker", mesh, "--set", "iterations=0", "--no-overlay",
                   "--cache-dir", str(landmark_cache)])
        assert rc == 0
        params = json.loads((out / "fit.json").read_text())
        assert params["detector"]["landmarker"] == mesh
        targets[mesh] = np.asarray(params["landmarks"]["target_px"])
    moved = np.linalg.norm(targets["attention"] - targets["mesh"], axis=1)
    assert moved.max() > 0.5  # px: the refined points are not the plain mesh's
    assert np.median(moved) < 10.0  # the same face, the same landmark order


def test_fit_cli_reports_a_missing_input_with_exit_code_2(tmp_path, capsys):
    rc = main(["fit", "nothing.jpg", "--model", str(tmp_path / "none.npz"), "-o",
               str(tmp_path)])
    assert rc == 2
    assert "error" in capsys.readouterr().err


def test_fit_cli_photos_preset_and_set_overrides(tmp_path, frl_dir, landmark_cache, capsys):
    """``--preset photos`` fits the attention mesh's iBUG-68 with the FRL-chosen FitConfig
    overrides; an explicit ``--set`` wins over the preset's, a flag over its scheme; a bad
    ``--set`` fails before any output is written."""
    from headrecon.cli.fit import PRESET_NAMES
    from headrecon.fitting.config import PHOTO_OVERRIDES, PRESETS
    from headrecon.landmarks2d import find_landmark_models

    assert PRESET_NAMES == tuple(PRESETS)

    find_landmark_models(landmark_cache)
    model_path = tmp_path / "face.npz"
    save_model(face_model(rows=30, cols=34, n_identity=6), model_path)
    photo = str(frl_dir / "neutral_front" / "001_03.jpg")
    base = [photo, "--model", str(model_path), "--no-overlay", "--cache-dir",
            str(landmark_cache)]
    out = tmp_path / "photos"
    assert main(["fit", *base, "-o", str(out), "--preset", "photos", "--set",
                 "robust_scale=2.5"]) == 0
    params = json.loads((out / "fit.json").read_text())
    assert params["landmark_scheme"] == "ibug68" and params["artifacts"] == []
    assert params["detector"]["landmarker"] == "attention"
    fc = json.loads((out / "fit.config.json").read_text())["config"]["fit_config"]
    assert fc["robust_scale"] == 2.5  # the user's --set after the preset's
    for k in ("noise_passes", "contour_sigma", "sliding_factor"):
        assert fc[k] == PHOTO_OVERRIDES[k]
    out2 = tmp_path / "dense"
    capsys.readouterr()
    # this test model has no refined dense map: stopped before any work, naming the
    # command that builds it, unless the unrefined NICP map is asked for
    assert main(["fit", *base, "-o", str(out2), "--preset", "photos", "--landmarks",
                 "dense"]) == 2
    err = capsys.readouterr().err
    assert "headrecon models dense-map" in err and "--dense-map initial" in err
    assert not out2.exists()
    assert main(["fit", *base, "-o", str(out2), "--preset", "photos", "--landmarks",
                 "dense", "--dense-map", "initial"]) == 0
    dense = json.loads((out2 / "fit.json").read_text())
    assert dense["landmark_scheme"] == "dense" and dense["dense_map"] == "initial"
    # the dense map it used is listed
    (art,) = dense["artifacts"]
    assert art["kind"] == "dense-map-initial" and Path(art["path"]).is_file()
    # the default preset's photometric stage, and a named flag wins over it
    from headrecon.fitting.config import RENDER_OVERRIDES

    for extra, steps in (([], RENDER_OVERRIDES["iterations"]), (["--set", "iterations=0"], 0)):
        out3 = tmp_path / f"renders{len(extra)}"
        assert main(["fit", *base, "-o", str(out3), "--photometric-weight", "7",
                     "--dense-map", "initial", *extra]) == 0
        fc = json.loads((out3 / "fit.config.json").read_text())["config"]["fit_config"]
        assert (fc["iterations"], fc["photometric_weight"]) == (steps, 7.0), fc
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert main(["fit", *base, "-o", str(bad), "--set", "noise_passes=lots"]) == 2
    assert "noise_passes" in capsys.readouterr().err and not bad.exists()


def test_cli_landmarker_choices_are_the_landmarkers():
    """The CLI's --landmarker choices, kept without importing the landmark package, are
    the face meshes LandmarkerConfig accepts."""
    from headrecon.cli._common import LANDMARKER_MODELS as CLI
    from headrecon.landmarks2d.landmarker import LANDMARKER_MODELS, LandmarkerConfig

    assert CLI == LANDMARKER_MODELS
    for m in LANDMARKER_MODELS:
        assert LandmarkerConfig(model=m).model == m
