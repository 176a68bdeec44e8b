"""detect -> fit -> ears -> regress on the committed example image (a synthetic person),
scored against its ground truth (``assets/example_synthetic.json``)."""

import json
from pathlib import Path

import numpy as np
import pytest

from headrecon.reconstruct import RegressorConfig, cached_regressor, reconstruct
from headrecon.synthetic import default_models

EXAMPLE = Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png"
TRUTH = EXAMPLE.with_suffix(".json")

pytestmark = pytest.mark.render


def truth_mesh():
    """The example's person, exact geometry on the dense ``test`` template (as
    scripts/make_example_image.py rendered it), and that template's landmarks."""
    from headrecon.synthetic import default_population, get_template

    t = json.loads(TRUTH.read_text())
    mesh = default_population().mesh(np.asarray(t["latent"]), t["template"],
                                     seed=int(t["residual_seed"]))
    return mesh, get_template(t["template"]).landmarks


def head_error_mm(mesh, model) -> float:
    """Mean distance (mm) of the ground truth's vertices to ``mesh`` after the
    evaluation's similarity alignment (:func:`headrecon.evaluation.reconstruction.
    head_errors`: landmarks, then trimmed similarity ICP)."""
    from headrecon.evaluation.reconstruction import head_errors

    truth, truth_lm = truth_mesh()
    return float(head_errors(mesh, model.landmarks, truth, truth_lm).mm.mean())


@pytest.fixture(scope="module")
def example(landmark_cache):
    """The embedded synthetic default (as `headrecon reconstruct` uses it, committed dense
    map) and the example reconstructed with lifted and with fitted ears."""
    model = default_models(landmark_cache).head_model
    reg = cached_regressor(model, RegressorConfig(), landmark_cache)
    rec = reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache)
    # the ablation: regress from the fitted model's own ears (same fit)
    fe = reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache, ears="fitted")
    return model, reg, rec, fe


def test_reconstruct_example_outputs(example):
    model, _, rec, fe = example
    assert rec.head.n_vertices == model.n_vertices
    assert rec.identity.shape == rec.fitted_identity.shape == (model.shape.n_components,)
    assert rec.expression.shape == (len(model.expression_names),)
    assert rec.expression_names == tuple(model.expression_names)
    params = rec.parameters()
    assert list(params["expression"]) == list(model.expression_names)
    np.testing.assert_array_equal(list(params["expression"].values()), rec.expression)
    # The example is rendered at yaw +20: the subject's right ear faces the camera.
    assert rec.ear_source == "lifted-right"
    assert set(rec.timings) >= {"detect", "fit", "ears", "regress"}
    assert (rec.std_mm >= 0).all()
    # The shipped calibration: the noisy regression, both ear sources; its ball radii.
    assert rec.method == "noisy" and rec.observation == "lifted+fitted"
    assert params["regression"] == {"method": "noisy", "observation": "lifted+fitted"}
    # the artifacts it used: the fit's dense map (the attention mesh's, shipped), the
    # regressor and the shipped calibration, all by the model's source id
    assert [a["kind"] for a in params["artifacts"]] == ["dense-map", "regressor", "noise"]
    assert {a["source_id"] for a in params["artifacts"]} == {model.info.source_id}
    assert params["uncertainty"] == "calibrated"
    assert fe.method == "noisy" and fe.observation == "fitted"
    assert rec.radius_mm.shape == (model.n_vertices, 2)
    assert (rec.radius_mm[:, 0] < rec.radius_mm[:, 1]).all()
    assert fe.ear_source == "model"
    # Both fit again with the detected ear points (the calibration's observations are of
    # that fit) and differ only in the ears the regressor is given.
    assert "refit" in rec.timings and "refit" in fe.timings
    np.testing.assert_allclose(fe.fitted.vertices, rec.fitted.vertices)
    assert not np.allclose(fe.head.vertices, rec.head.vertices)


def test_reconstruct_example_against_its_ground_truth(example):
    model, _, rec, fe = example
    err, err_fitted_ears = head_error_mm(rec.head, model), head_error_mm(fe.head, model)
    # Measured 2026-12-23 on the painted example (scripts/make_example_image.py), with the
    # second fit on the detected ear points and the calibration measured with it: 1.69 mm
    # (lifted ears, the default; 1.56 before the refit with the calibration of then) and
    # 1.83 mm from the fitted ears (1.95 before) — level with the mean head's 1.83 mm, so
    # the fitted-ears ablation is held to the bound only. A head put in the wrong frame, a
    # wrong ear or coefficient order, or an expression applied as identity gives errors
    # well above these bounds.
    assert err < 2.5, err
    assert err_fitted_ears < 2.5, err_fitted_ears


def test_reconstruct_example_beats_the_mean_head(example):
    # The default pipeline (lifted ears): 1.69 mm against the mean head's 1.83 mm
    # (2026-12-23; 1.56 mm before the second fit on the ear points, 2026-12-22). The
    # unpainted example before it gave 2.21 mm: the detector had no eyes or mouth to find
    # (scripts/make_example_image.py).
    model, _, rec, _ = example
    mean_err = head_error_mm(model.mesh(model.shape.mean), model)
    assert head_error_mm(rec.head, model) < mean_err


def test_reconstruct_rejects_unknown_ears(example, landmark_cache):
    from headrecon.errors import InvalidInputError

    model, reg, _, _ = example
    with pytest.raises(InvalidInputError, match="ears"):
        reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache, ears="both")


def test_reconstruct_with_the_attention_mesh_fits_its_points(example, landmark_cache):
    # landmarker_config reaches the fit: the attention mesh's points (refined eyes and lips)
    # give another fitted face and a head within the bound of the default's. Measured
    # 2026-12-22: 1.44 mm (the default mesh 1.56, the mean head 1.83; over the 150 views of
    # `evaluate reconstruction --all-yaws` attention and mesh score level, docs).
    from headrecon.landmarks2d import LandmarkerConfig

    model, reg, rec, _ = example
    att = reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache,
                      landmarker_config=LandmarkerConfig(model="attention"))
    moved = np.linalg.norm(att.fitted.vertices - rec.fitted.vertices, axis=1)
    assert moved.max() > 0.1  # mm
    assert head_error_mm(att.head, model) < 2.5


def test_cli_regression_choice_reaches_the_parameters(landmark_cache, tmp_path):
    from headrecon.cli.main import main

    out = tmp_path / "g"
    assert main(["reconstruct", str(EXAMPLE), "-o", str(out), "--regression", "gaussian",
                 "--cache-dir", str(landmark_cache)]) == 0
    params = json.loads((out / "parameters.json").read_text())
    assert params["regression"]["method"] == "gaussian"
    assert params["uncertainty"] == "uncalibrated"  # the σ of the noise-free conditional
    # never written under the name of a measured σ
    assert (out / "std_mm_uncalibrated.npy").exists() and not (out / "std_mm.npy").exists()
    assert params["std_mm"]["file"] == "std_mm_uncalibrated.npy"
    assert (out / "uncertainty_uncalibrated.ply").exists()
    assert params["dense_map"] == "refined"
    # the 3D viewer beside the files, carrying the same head and std
    from headrecon.io import read_mesh
    from headrecon.render.viewer import read_viewer_data

    view = read_viewer_data((out / "viewer.html").read_text(encoding="utf-8"))
    np.testing.assert_allclose(view["vertices"], read_mesh(out / "head.ply").vertices,
                               atol=1e-3)  # float32 in the page, mm
    np.testing.assert_allclose(view["std_mm"], np.load(out / "std_mm_uncalibrated.npy"))
    assert set(view["images"]) == {"photo", "overlay"} and "vertices_expression" in view
    # the resolved second-fit noise is recorded, and 0 turns the second fit off
    from headrecon.reconstruct.observe import EAR_REFIT_SIGMA

    cfg = json.loads((out / "reconstruct.config.json").read_text())["config"]
    assert cfg["ear_refit_sigma"] == EAR_REFIT_SIGMA and "refit" in params["timings_s"]
    off = tmp_path / "off"
    assert main(["reconstruct", str(EXAMPLE), "-o", str(off), "--ear-refit-sigma", "0",
                 "--cache-dir", str(landmark_cache)]) == 0
    off_params = json.loads((off / "parameters.json").read_text())
    assert "refit" not in off_params["timings_s"]
    # the shipped calibration: a measured σ, under its own name
    assert off_params["uncertainty"] == "calibrated" and (off / "std_mm.npy").exists()


def test_a_photometric_face_fit_runs_its_stage_once_in_the_fit_kept(landmark_cache, tmp_path,
                                                                     caplog):
    """`reconstruct --photometric` / `--set`: the first fit (which places the ear crops) is
    the landmark fit, the second fit with the ear points has the photometric stage; the
    regression looks for the calibration of these settings and, finding none for the
    synthetic default, stops before any work naming `headrecon models calibrate`; with
    ``--uncalibrated`` it regresses noise-free with a warning naming the fits' key."""
    import logging

    from headrecon.cli.main import main
    from headrecon.fitting import FitConfig
    from headrecon.landmarks2d import load_image
    from headrecon.reconstruct.observe import fit_face_and_ears

    model = default_models(landmark_cache).head_model
    cfg = FitConfig(iterations=3, photometric_weight=1000.0)
    got = fit_face_and_ears(load_image(EXAMPLE), model, fit_config=cfg, cache=landmark_cache)
    assert got.fit is not got.first and got.lifted is not None
    assert float(got.first.result.losses["photometric"][0]) == 0.0
    assert float(got.fit.result.losses["photometric"][0]) > 0.0

    out = tmp_path / "p"
    argv = ["reconstruct", str(EXAMPLE), "-o", str(out), "--set", "iterations=3",
            "--set", "photometric_weight=1000", "--cache-dir", str(landmark_cache)]
    assert main(argv) == 2  # no calibration for these fits: stopped before any work
    assert not out.exists() or not any(out.iterdir())
    with caplog.at_level(logging.WARNING):
        assert main([*argv, "--uncalibrated"]) == 0
    params = json.loads((out / "parameters.json").read_text())
    assert params["regression"]["method"] == "gaussian"
    assert "+fit-" in caplog.text and "noise-free" in caplog.text


def test_a_regressor_without_calibration_stops_before_the_fit(tmp_path, monkeypatch):
    """No silent degradation: a regressor with no noise calibration (and no noise-free
    method asked for by name) raises before the face is detected or fitted, naming the
    command that makes the calibration and the opt-in; ``uncalibrated=True`` is that
    opt-in."""
    from headrecon.errors import MissingArtifactError
    from headrecon.fitting import image as fitting_image

    model = default_models(tmp_path).head_model
    reg = cached_regressor(model, RegressorConfig(), tmp_path).with_noise(None)

    def no_detection(*_a, **_k):
        raise AssertionError("the detector ran: the check came too late")

    monkeypatch.setattr(fitting_image, "detect", no_detection, raising=False)
    monkeypatch.setattr("headrecon.landmarks2d.landmarks", no_detection)
    with pytest.raises(MissingArtifactError, match="headrecon models calibrate synthetic-head"
                       ".*uncalibrated=True") as e:
        reconstruct(np.zeros((64, 64, 3), np.uint8), model, regressor=reg, cache=tmp_path)
    assert e.value.kind == "noise"
    # opted in, it goes on to the detector (here: the stub)
    with pytest.raises(AssertionError, match="the detector ran"):
        reconstruct(np.zeros((64, 64, 3), np.uint8), model, regressor=reg, cache=tmp_path,
                    uncalibrated=True)
