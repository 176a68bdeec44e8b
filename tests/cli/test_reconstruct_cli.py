"""``headrecon reconstruct``: unusable inputs and outputs are refused before any work."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from headrecon.cli.main import main

EXAMPLE = Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png"


def _model_without_ears(tmp_path):
    from headrecon import LandmarkSet, Model, PCAModel
    from headrecon.io import save_model

    rng = np.random.default_rng(0)
    n = 80
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, 2)))
    faces = np.array([[i, i + 1, i + 2] for i in range(n - 2)])
    lms = LandmarkSet.from_vertex_ids({f"ibug{i:02d}": i - 1 for i in range(1, 69)})
    m = Model(PCAModel(rng.normal(size=(n, 3)) * 50, q, np.array([4.0, 1.0]), faces),
              landmarks=lms, regions={"face_inner": np.arange(60)})
    return save_model(m, tmp_path / "noears.npz")


def test_reconstruct_refuses_an_existing_file_as_output_folder(tmp_path, capsys):
    a_file = tmp_path / "out"
    a_file.write_text("x")
    # the model does not exist either: the output is checked first
    rc = main(["reconstruct", str(EXAMPLE), "-o", str(a_file), "--model", "no-such-model"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "expected a folder, got an existing file" in err and "Traceback" not in err
    rc = main(["reconstruct", str(EXAMPLE), "-o", str(a_file / "sub"), "--model", "x"])
    assert rc == 2 and "got an existing file" in capsys.readouterr().err


def test_reconstruct_refuses_an_unwritable_output_folder(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m, *a, **k: Path(p) != ro and real(p, m))
    for out in (ro, ro / "new"):
        assert main(["reconstruct", str(EXAMPLE), "-o", str(out), "--model", "x"]) == 2
        assert "not writable" in capsys.readouterr().err
    assert not list(ro.iterdir())


def test_reconstruct_names_missing_ear_landmarks_before_building_the_regressor(
        tmp_path, capsys, monkeypatch):
    import headrecon.reconstruct as rec_pkg

    def no_regressor(*a, **k):  # pragma: no cover - reached only if the check is late
        raise AssertionError("the regressor was built before the model was checked")

    monkeypatch.setattr(rec_pkg, "cached_regressor", no_regressor)
    path = _model_without_ears(tmp_path)
    out = tmp_path / "out"
    assert main(["reconstruct", str(EXAMPLE), "-o", str(out), "--model", str(path)]) == 2
    err = capsys.readouterr().err
    assert "ear_left_01" in err and "with_ear_landmarks" in err
    assert not out.exists()
    assert main(["reconstruct", str(EXAMPLE), "-o", str(out), "--model", "no-such-model",
                 "--ear-model", str(tmp_path / "none.onnx")]) == 2
    assert "none.onnx" in capsys.readouterr().err and not out.exists()


def test_reconstruct_refuses_a_negative_or_nan_ear_refit_noise_before_any_work(tmp_path, capsys):
    out = tmp_path / "out"
    for bad in ("-0.01", "nan"):
        # the model does not exist: the noise is checked before it is looked up
        rc = main(["reconstruct", str(EXAMPLE), "-o", str(out), "--model", "no-such-model",
                   "--ear-refit-sigma", bad])
        assert rc == 2
        err = capsys.readouterr().err
        assert "--ear-refit-sigma" in err and "Traceback" not in err
    assert not out.exists()


def test_pipeline_photometric_fit_holds_the_image_scale_and_takes_set_after_it():
    """`--photometric` of the pipeline is the renders preset's stage with focal length and
    distance held (a calibration is keyed by these settings); `--set` applies after it;
    neither flag: the default fit (None)."""
    import argparse

    from headrecon.cli._common import add_fit_settings_flags, pipeline_fit_config
    from headrecon.fitting.config import RENDER_OVERRIDES, FitConfig

    ap = argparse.ArgumentParser()
    add_fit_settings_flags(ap)
    assert pipeline_fit_config(ap.parse_args([])) is None
    cfg = pipeline_fit_config(ap.parse_args(["--photometric"]))
    assert cfg == FitConfig(**RENDER_OVERRIDES, photometric_hold=("focal", "distance"))
    cfg = pipeline_fit_config(ap.parse_args(["--photometric", "--set", "photometric_hold=none",
                                             "--set", "iterations=50"]))
    assert cfg.photometric_hold == () and cfg.iterations == 50
    assert pipeline_fit_config(ap.parse_args(["--set", "noise_passes=1"])) == FitConfig(
        noise_passes=1)
