"""``headrecon complete``: a face mesh in, the outputs of ``reconstruct`` out, for each way
the input's landmarks are found."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.io import read_mesh, write_mesh
from headrecon.mesh import Mesh
from headrecon.registration import SurfaceIndex
from headrecon.synthetic import default_models

OUTPUTS = ("head.obj", "head.ply", "std_mm.npy", "observed.npy", "uncertainty.ply",
           "parameters.json", "turntable.png", "viewer.html", "complete.config.json")


@pytest.fixture(scope="module")
def face(tmp_path_factory):
    d = default_models()
    f = d.test_head_mesh(0, "face")
    root = tmp_path_factory.mktemp("complete-cli")
    path = write_mesh(f, root / "face.obj")
    return d, f, path


def test_complete_a_face_in_the_face_models_topology(face, tmp_path, capsys):
    d, f, path = face
    rc = main(["complete", str(path), "-o", str(tmp_path / "out"), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["landmark_source"] == "topology of synthetic-face"
    for name in OUTPUTS:
        assert (tmp_path / "out" / name).is_file(), name
    head = read_mesh(tmp_path / "out" / "head.obj")
    assert head.n_vertices == d.head_model.n_vertices
    observed = np.load(tmp_path / "out" / "observed.npy")
    # the kept face lies on the input (OBJ text keeps ~1e-6 mm)
    dist = SurfaceIndex(f.vertices, f.faces).query(head.vertices[observed]).distances
    assert dist.max() < 1e-3
    params = json.loads((tmp_path / "out" / "parameters.json").read_text())
    assert params["units"] == "mm" and params["observed_vertices"] == int(observed.sum())


def test_complete_with_a_landmark_file_in_metres(face, tmp_path, capsys):
    d, f, _ = face
    mesh = write_mesh(Mesh(f.vertices / 1000, f.faces[::-1].copy()), tmp_path / "m.ply")
    lm = d.face_model.landmarks.positions(f.vertices) / 1000
    rows = "\n".join(",".join(f"{x:.9f}" for x in p) for p in lm)
    (tmp_path / "lm.csv").write_text("x,y,z\n" + rows + "\n")
    rc = main(["complete", str(mesh), "-o", str(tmp_path / "out"),
               "--landmarks", str(tmp_path / "lm.csv")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "units: m (x1000 to mm" in text
    head = read_mesh(tmp_path / "out" / "head.ply")
    observed = np.load(tmp_path / "out" / "observed.npy")
    # mm, in the input's frame: the kept face is on the input face scaled to mm (float32
    # PLY of a mesh in metres: ~1e-5 mm)
    dist = SurfaceIndex(f.vertices, f.faces).query(head.vertices[observed]).distances
    assert observed.sum() > 900 and dist.max() < 0.01


def test_bad_inputs_are_refused_with_a_message(face, tmp_path, capsys):
    _, _, path = face
    rc = main(["complete", str(path), "-o", str(tmp_path / "o"), "--noise-mm", "0"])
    assert rc == 2 and "noise_mm" in capsys.readouterr().err
    (tmp_path / "bad.pts").write_text("version: 1\nn_points: 3\n{\n1 2 3\n4 5 6\n7 8 9\n}\n")
    rc = main(["complete", str(path), "-o", str(tmp_path / "o"),
               "--landmarks", str(tmp_path / "bad.pts")])
    err = capsys.readouterr().err
    assert rc == 2 and "expected 68, 51, 40 or 108 unnamed points" in err and "Traceback" not in err


def test_an_observation_kind_that_does_not_fit_the_mesh_is_refused(face, tmp_path, capsys):
    """--observation mediapipe needs a MediaPipe mesh, image-fit a known topology; both
    are refused before any calibration is measured."""
    d, f, path = face
    rc = main(["complete", str(path), "-o", str(tmp_path / "o"), "--observation", "mediapipe"])
    err = capsys.readouterr().err
    assert rc == 2 and "needs a MediaPipe face mesh" in err and "Traceback" not in err
    lm = d.face_model.landmarks.positions(f.vertices)
    (tmp_path / "lm.csv").write_text(
        "x,y,z\n" + "\n".join(",".join(f"{x:.6f}" for x in p) for p in lm) + "\n")
    rc = main(["complete", str(path), "-o", str(tmp_path / "o"), "--observation",
               "image-fit", "--landmarks", str(tmp_path / "lm.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "needs a mesh in a known model's topology" in err
    rc = main(["complete", str(path), "-o", str(tmp_path / "o"), "--calibration-views", "3"])
    assert rc == 2 and "--calibration-views" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_raw_scan_without_landmarks_is_landmarked_on_renders(tmp_path, capsys,
                                                               landmark_cache):
    """No landmark file, no known topology: the scan landmarking finds the face on renders
    of a textured raw face scan; the completed head beats the mean head (tolerance: the
    benchmark's 1.53 against 1.82 mm over five heads; here one head, a 10 % margin)."""
    import torch

    from headrecon.errors import DependencyError
    from headrecon.evaluation.reconstruction import head_errors
    from headrecon.render import Renderer
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors
    from headrecon.rng import make_generator
    from headrecon.synthetic import get_template
    from headrecon.synthetic.scans import ScanConfig, make_scan

    try:
        Renderer(8, 8).close()
    except DependencyError as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    d = default_models()
    t = get_template("head")
    truth = d.test_head_mesh(3, "head")
    colors = face_feature_colors(truth.vertices, t.landmarks,
                                 skin_colors(truth.n_vertices, sample_skin_tone(make_generator(3))))
    cfg = ScanConfig(views=((-50.0, 0.0), (0.0, 10.0), (50.0, 0.0)), hair_probability=0.0,
                     shoulders_probability=0.0, cap_probability=0.0)
    s = make_scan(truth.vertices, truth.faces, colors=colors, landmarks=t.landmarks, config=cfg,
                  generator=torch.Generator().manual_seed(3))
    path = write_mesh(Mesh(s.vertices, s.faces, colors=s.colors), tmp_path / "scan.ply")
    rc = main(["complete", str(path), "-o", str(tmp_path / "out"), "--json",
               "--cache-dir", str(landmark_cache)])
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["landmark_source"].startswith("scan landmarking")
    head = read_mesh(tmp_path / "out" / "head.ply")
    model = d.head_model
    gt = Mesh(s.truth.vertices, truth.faces)
    err = head_errors(head, model.landmarks, gt, model.landmarks).mm.mean()
    base = head_errors(model.template, model.landmarks, gt, model.landmarks).mm.mean()
    assert err < 0.9 * base


def test_a_mediapipe_mesh_is_completed_with_its_measured_noise(tmp_path, capsys,
                                                                landmark_cache):
    """The detector's MediaPipe mesh of the example render: by default its kind's noise is
    measured on renders (10 here, stored in the cache and reused) and the mesh kept only
    where such meshes are within 1 mm of the truth. The head is far better than the same
    mesh taken as a surface (measured 1.92 against 3.16 mm) but, on this person at yaw
    20°, not better than the mean head (1.83 mm; the benchmark's five frontal heads: 1.68
    against 1.82): asserted as measured, so that a change either way is seen."""
    from headrecon.errors import DependencyError
    from headrecon.evaluation.reconstruction import head_errors
    from headrecon.landmarks2d import landmarks, load_image
    from headrecon.landmarks2d.maps import canonical_face_mesh
    from headrecon.render import Renderer

    try:
        Renderer(8, 8).close()
    except DependencyError as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    from pathlib import Path

    image = load_image(Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png")
    found = landmarks(image, cache=landmark_cache)[0]
    path = write_mesh(Mesh(found.points, canonical_face_mesh().faces), tmp_path / "mp.obj")
    rc = main(["complete", str(path), "-o", str(tmp_path / "out"), "--json",
               "--calibration-views", "10", "--cache-dir", str(landmark_cache)])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["noise"].startswith("mediapipe: 10 of 10 renders")
    assert summary["observed"] < 0.2 * summary["conditioned"]
    params = json.loads((tmp_path / "out" / "parameters.json").read_text())
    kept = params["face_deviation_mm"]["kept_max"]
    assert kept is None or kept < 1.0
    # scored against the example's person (scripts/make_example_image.py, yaw 20°)
    from headrecon.synthetic import default_population, get_template

    root = Path(__file__).resolve().parents[2]
    t = json.loads((root / "assets" / "example_synthetic.json").read_text())
    truth = default_population().mesh(np.asarray(t["latent"]), t["template"],
                                      seed=int(t["residual_seed"]))
    lm = get_template(t["template"]).landmarks
    model = default_models().head_model
    head = read_mesh(tmp_path / "out" / "head.ply")
    err = head_errors(head, model.landmarks, truth, lm).mm.mean()
    base = head_errors(model.template, model.landmarks, truth, lm).mm.mean()
    from headrecon.fitting.dense import dense_map_for
    from headrecon.reconstruct.complete import CompleteConfig, complete_head, mediapipe_landmarks

    mlm, sp = mediapipe_landmarks(found.points, dense_map_for(model, cache_dir=landmark_cache))
    surface = complete_head(model, found.points, canonical_face_mesh().faces, mlm,
                            surface_points=sp, config=CompleteConfig(units="similarity"))
    err_surface = head_errors(surface.head, model.landmarks, truth, lm).mm.mean()
    assert err < 0.7 * err_surface and err < 1.15 * base
