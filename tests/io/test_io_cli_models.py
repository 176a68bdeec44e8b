"""``headrecon models import / info / export`` end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from headrecon.cli.main import main
from headrecon.io import load_model, read_mesh


def test_import_ict_then_info_json(ict_dir, tmp_path, capsys):
    from headrecon.reconstruct import check_reconstruct_model

    cache = tmp_path / "cache"
    assert main(["models", "import", "ict-facekit", str(ict_dir), "--cache-dir",
                 str(cache)]) == 0
    out = cache / "models" / "ict-facekit.npz"
    text = capsys.readouterr().out
    assert "26719" in text and str(out) in text
    assert (out.parent / "ict-facekit.import.config.json").exists()  # config beside output
    # `models info NAME --json` in a fresh interpreter, as a user would run it: the cached
    # name resolves as `--model ict-facekit` does
    r = subprocess.run([sys.executable, "-m", "headrecon.cli.main", "models", "info",
                        "ict-facekit", "--cache-dir", str(cache), "--json"],
                       capture_output=True, text=True, check=True)
    s = json.loads(r.stdout)
    # 68 iBUG + 2 x 20 ear landmarks (added at import by headrecon.ears.with_ear_landmarks)
    assert (s["vertices"], s["components"], s["expressions"], s["landmarks"]) == (
        26719, 100, 53, 108)
    assert {"face", "face_inner", "cranium", "ears", "neck"} <= set(s["regions"])
    # what `headrecon reconstruct --model ict-facekit` needs, as imported
    check_reconstruct_model(load_model(out))


def test_import_sfm_default_goes_to_cache(sfm_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HEADRECON_CACHE", str(tmp_path / "envcache"))
    assert main(["models", "import", "sfm", str(sfm_dir), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["output"] == str(tmp_path / "envcache" / "models" / "sfm.npz")
    assert s["components"] == 63
    # --cache-dir wins over the environment; --name sets the file and model name
    assert main(["models", "import", "sfm", str(sfm_dir), "--cache-dir", str(tmp_path / "c"),
                 "--name", "surrey"]) == 0
    m = load_model(tmp_path / "c" / "models" / "surrey.npz")
    assert m.info.name == "surrey"


def test_import_lsfm_with_scale_and_export(tmp_path, rng, capsys):
    n, k = 8, 2
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    mean = rng.normal(size=3 * n)
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [5, 6, 7]])
    src = tmp_path / "lsfm.mat"
    scipy.io.savemat(src, {"mean": mean, "components": q.T, "eigenvalues": [4.0, 1.0],
                           "trilist": faces})
    out = tmp_path / "l.npz"
    assert main(["models", "import", "lsfm", str(src), "-o", str(out), "--scale", "10"]) == 0
    m = load_model(out)
    np.testing.assert_allclose(m.shape.mean, mean.reshape(-1, 3) * 10)
    np.testing.assert_allclose(m.shape.variances, [400.0, 100.0])
    obj = tmp_path / "inst.obj"
    assert main(["models", "export", str(out), "-o", str(obj), "--coefficients", "1,-2"]) == 0
    np.testing.assert_allclose(read_mesh(obj).vertices, m.shape.instance([1.0, -2.0]), atol=0)


def test_import_errors_exit_2_with_message(tmp_path, capsys):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x01\x00\x00\x00garbage")
    assert main(["models", "import", "sfm", str(bad), "-o", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert "bad.bin" in err and "truncated" in err
    assert not (tmp_path / "x.npz").exists()
    assert main(["models", "import", "ict-facekit", str(tmp_path)]) == 2
    assert "FaceXModel" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["models", "import", "obj", str(tmp_path)])
    assert main(["models", "import", "sfm", str(bad), "--n-shape", "3", "-o",
                 str(tmp_path / "x.npz")]) == 2
    assert "--n-shape: only for format flame" in capsys.readouterr().err


def test_import_headrecon_needs_only_torch_and_numpy():
    code = ("import sys, headrecon, headrecon.io; "
            "bad = [m for m in ('scipy', 'h5py', 'trimesh', 'cv2', 'pyrender', 'onnxruntime') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


# ------------------------------------------------------------------------------ export
@pytest.fixture
def native_model(tmp_path, rng):
    from headrecon import Blendshapes, LandmarkSet, Model, PCAModel
    from headrecon.io import save_model

    n, k = 10, 3
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    faces = np.array([[i, i + 1, i + 2] for i in range(n - 2)])
    m = Model(shape=PCAModel(rng.normal(size=(n, 3)) * 30, q, np.array([9.0, 4.0, 1.0]), faces),
              expressions=Blendshapes(("smile",), rng.normal(size=(1, n, 3))),
              landmarks=LandmarkSet.from_vertex_ids({"nose": 4, "chin": 9}))
    return m, save_model(m, tmp_path / "m.npz")


@pytest.mark.parametrize("fmt, suffix", [("native", ".npz"), ("statismo", ".h5"),
                                         ("eos", ".bin")])
def test_export_model_formats_by_suffix_and_flag(tmp_path, native_model, capsys, fmt, suffix):
    from headrecon.io import import_model, load_model

    m, src = native_model
    out = tmp_path / f"out{suffix}"
    assert main(["models", "export", str(src), "-o", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["format"], s["output"], s["components"]) == (fmt, str(out), 3)
    back = {"native": load_model, "statismo": lambda p: import_model("statismo", p),
            "eos": lambda p: import_model("sfm", p)}[fmt](out)
    tol = 0 if fmt == "native" else 1e-4  # statismo and eos store float32 (|x| ~ 100 mm)
    np.testing.assert_allclose(back.shape.mean, m.shape.mean, atol=tol, rtol=0)
    np.testing.assert_allclose(back.shape.scaled_basis, m.shape.scaled_basis, atol=tol * 10)
    if fmt != "statismo":  # statismo holds one PCA model only
        assert back.expression_names == ("smile",)
    if fmt == "eos":
        assert dict(zip(back.landmarks.names, back.landmarks.vertex_ids().tolist(),
                        strict=True)) == {"nose": 4, "chin": 9}
    assert (tmp_path / "out.export.config.json").exists()
    # an explicit --format wins over the suffix (native files must be .npz)
    other = tmp_path / "explicit.dat"
    rc = main(["models", "export", str(src), "-o", str(other), "--format", fmt])
    if fmt == "native":
        assert rc == 2 and ".npz" in capsys.readouterr().err
    else:
        assert rc == 0 and other.stat().st_size > 0


def test_export_resolves_cached_names(tmp_path, native_model, monkeypatch, capsys):
    import shutil

    from headrecon.io import import_model

    _, src = native_model
    monkeypatch.setenv("HEADRECON_CACHE", str(tmp_path / "cache"))
    (tmp_path / "cache" / "models").mkdir(parents=True)
    shutil.copy(src, tmp_path / "cache" / "models" / "mine.npz")
    assert main(["models", "export", "mine", "-o", str(tmp_path / "mine.bin")]) == 0
    assert import_model("sfm", tmp_path / "mine.bin").n_vertices == 10
    assert main(["models", "export", "nosuch", "-o", str(tmp_path / "x.bin")]) == 2
    assert "nosuch" in capsys.readouterr().err and not (tmp_path / "x.bin").exists()


def test_export_errors_are_clear_and_leave_no_file(tmp_path, native_model, capsys):
    _, src = native_model
    assert main(["models", "export", str(src), "-o", str(tmp_path / "m.xyz")]) == 2
    err = capsys.readouterr().err
    assert "'.xyz'" in err and "--format" in err
    assert main(["models", "export", str(src), "-o", str(tmp_path / "m.h5"),
                 "--coefficients", "1"]) == 2
    assert "--format mesh" in capsys.readouterr().err
    keep = tmp_path / "keep.bin"
    keep.write_bytes(b"old")
    # eos class versions are fixed by the writer; a model eos cannot hold is refused
    # before anything is written: here a model file that does not load
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    assert main(["models", "export", str(bad), "-o", str(keep)]) == 2
    assert "bad.npz" in capsys.readouterr().err and keep.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npz", "keep.bin", "m.npz"]


def test_import_says_when_the_basis_was_re_decomposed(tmp_path, rng, capsys):
    import h5py

    n = 8
    u = rng.normal(size=(3 * n, 2))  # not orthonormal: scalismo/statismo use it as it is
    with h5py.File(tmp_path / "s.h5", "w") as f:
        f["version/majorVersion"], f["version/minorVersion"] = 0, 9
        f["representer/points"] = rng.normal(size=(3, n))
        f["representer"].attrs["datasetType"] = "POLYGON_MESH"
        f["representer/cells"] = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]]).T
        f["model/mean"] = rng.normal(size=3 * n)
        f["model/pcaBasis"], f["model/pcaVariance"] = u, [2.0, 1.0]
        f["model/noiseVariance"] = 0.5
    assert main(["models", "import", "statismo", str(tmp_path / "s.h5"), "-o",
                 str(tmp_path / "s.npz")]) == 0
    text = capsys.readouterr().out
    assert "version 0.9" in text and "noiseVariance 0.5" in text
    assert "not orthonormal in the file" in text and "thin SVD" in text


def test_models_commands_refuse_unusable_outputs_before_any_work(tmp_path, native_model,
                                                                 capsys, monkeypatch):
    import os

    _, src = native_model
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    # the source does not exist: an error about the output proves it was checked first
    missing = tmp_path / "no-such-model.mat"
    cases = [
        (["models", "import", "lsfm", str(missing), "-o", str(a_file / "m.npz")],
         "got an existing file"),
        (["models", "import", "lsfm", str(missing), "-o", str(tmp_path)],
         "got an existing folder"),
        (["models", "export", str(missing), "-o", str(a_file / "x" / "m.obj")],
         "got an existing file"),
        (["models", "build", str(missing), "-o", str(a_file / "m.npz")],
         "got an existing file"),
        (["models", "show", str(missing), "-o", str(tmp_path)], "got an existing folder"),
        (["models", "show", str(missing), "-o", str(tmp_path / "sheet.txt")],
         "expected a .png file name, got .txt"),
        (["models", "dense-map", str(missing), "-o", str(a_file / "d.npz")],
         "got an existing file"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "no-such-model" not in err, (argv, err)
    # a folder that cannot be written (simulated: the tests may run as root)
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m, *a, **k: Path(p) != ro and real(p, m))
    assert main(["models", "export", str(src), "-o", str(ro / "m.obj")]) == 2
    assert "not writable" in capsys.readouterr().err
    assert not list(ro.iterdir())


def test_info_reports_per_vertex_sd_in_mm(capsys):
    from headrecon.model import Model
    from headrecon.pca import PCAModel

    # three vertices, one mode moving only vertex 0 by 3 mm at 1 sd: the per-vertex sd is
    # 3 mm there and 0 elsewhere (RMS 3/sqrt(3)), where sqrt(lambda) says only 3
    basis = np.zeros((6, 1))
    basis[0, 0] = 1.0
    shape = PCAModel(np.zeros((3, 3)) + np.eye(3), np.vstack([basis, np.zeros((3, 1))]),
                     np.array([9.0]), np.array([[0, 1, 2]]))
    s = Model(shape=shape).summary()
    assert s["mode_vertex_sd_mm"][0]["max"] == pytest.approx(3.0)
    assert s["mode_vertex_sd_mm"][0]["rms"] == pytest.approx(3.0 / np.sqrt(3))
    assert s["vertex_sd_mm"]["max"] == pytest.approx(3.0)
    assert main(["models", "info", "synthetic-head"]) == 0
    text = capsys.readouterr().out
    assert "per-vertex sd at 1 sd of modes 1..5 (mm, RMS over vertices / max)" in text
    assert "explained variance by the first k modes" in text
