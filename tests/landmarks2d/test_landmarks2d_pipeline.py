"""Detection and landmarks on real photos (FRL London), input variants, bad files, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.errors import FileFormatError, InvalidInputError
from headrecon.landmarks2d import (
    DetectorConfig,
    FaceDetector,
    detect_faces,
    landmarks,
    load_image,
)
from headrecon.landmarks2d.maps import mesh_eye_centres

PHOTOS = ("001_03", "041_03", "129_03")


def _tem(path):
    lines = path.read_text().split("\n")
    return np.array([[float(v) for v in lines[1 + i].split()[:2]]
                     for i in range(int(lines[0]))])


@pytest.fixture(scope="module")
def frl_images(frl_dir):
    return {n: load_image(frl_dir / "neutral_front" / f"{n}.jpg") for n in PHOTOS}


@pytest.mark.parametrize("name", PHOTOS)
def test_one_face_with_landmarks_near_the_hand_placed_points(name, frl_dir, frl_images,
                                                             landmark_cache):
    image = frl_images[name]
    det = detect_faces(image, cache=landmark_cache)
    assert det.found and len(det.faces) == 1 and det.faces[0].score > 0.8
    faces = landmarks(image, cache=landmark_cache)
    assert len(faces) == 1
    f = faces[0]
    assert f.points.shape == (468, 3) and f.ibug68.shape == (68, 2)
    tem = _tem(frl_dir / "neutral_front" / f"{name}.tem")
    ipd = np.linalg.norm(tem[0] - tem[1])
    # FRL "left" is the image's left = the subject's right (iBUG 37-42).
    ref = tem[[18, 22, 23, 27, 87, 93, 0, 1]]
    ours = np.concatenate([f.ibug68[[36, 39, 42, 45, 48, 54]],
                           mesh_eye_centres(f.points[:, :2])])
    err = np.linalg.norm(ref - ours, axis=1) / ipd
    # Over all 70 photos these points err by 0.02-0.04 IPD on average and at most 0.08
    # (benchmarks/landmarks_frl_accuracy.py); 0.1 IPD (~20 px) fails on a wrong face,
    # a left/right swap or a crop/projection bug, not on annotation noise.
    assert err.max() < 0.1, err
    # the detector's eye keypoints lie between the eye corners
    kp = det.faces[0].keypoints
    assert np.linalg.norm(kp[0] - tem[0]) / ipd < 0.15
    assert np.linalg.norm(kp[1] - tem[1]) / ipd < 0.15


def test_no_face_is_a_typed_empty_result(landmark_cache, rng):
    for image in (np.zeros((480, 640, 3), np.uint8),
                  rng.integers(0, 256, size=(300, 200, 3), dtype=np.uint8)):
        res = detect_faces(image, cache=landmark_cache)
        assert not res.found and res.faces == () and len(res) == 0
        assert res.image_size == image.shape[:2]
        assert landmarks(image, cache=landmark_cache) == []


def test_grey_rgba_and_exif_inputs_give_the_same_landmarks(frl_images, landmark_cache,
                                                           tmp_path):
    from PIL import Image

    rgb = frl_images["001_03"]
    ref = landmarks(rgb, cache=landmark_cache)[0].points
    # RGBA: alpha is dropped -> identical.
    rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(landmarks(rgba, cache=landmark_cache)[0].points, ref)
    # Greyscale (H, W) is the grey image as RGB -> identical to that; and, the colour
    # being gone, within a few px of the colour result (the mesh moves ~1-2 px).
    grey = np.asarray(Image.fromarray(rgb).convert("L"))
    g2 = landmarks(grey, cache=landmark_cache)[0].points
    np.testing.assert_array_equal(
        g2, landmarks(np.repeat(grey[..., None], 3, 2), cache=landmark_cache)[0].points)
    assert np.linalg.norm(g2[:, :2] - ref[:, :2], axis=1).mean() < 3.0
    # EXIF orientation 6 ("rotate 90° clockwise to display"): stored rotated, shown upright.
    stored = np.ascontiguousarray(np.rot90(rgb, k=1))  # 90° counter-clockwise
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "rotated.png"  # lossless, so upright pixels are exactly the original
    Image.fromarray(stored).save(path, exif=exif)
    upright = load_image(path)
    np.testing.assert_array_equal(upright, rgb)
    np.testing.assert_array_equal(landmarks(upright, cache=landmark_cache)[0].points, ref)


def test_several_faces_largest_first_any_image_size(frl_images, landmark_cache):
    import cv2

    big = cv2.resize(frl_images["001_03"], (600, 600), interpolation=cv2.INTER_AREA)
    small = cv2.resize(frl_images["041_03"], (420, 420), interpolation=cv2.INTER_AREA)
    canvas = np.full((640, 1100, 3), 200, np.uint8)  # landscape: letterboxed
    canvas[20:620, 20:620] = big
    canvas[110:530, 660:1080] = small
    res = detect_faces(canvas, cache=landmark_cache)
    assert len(res.faces) == 2
    assert res.faces[0].area > res.faces[1].area
    assert res.faces[0].box[2] < 620 and res.faces[1].box[0] > 640
    faces = landmarks(canvas, cache=landmark_cache)
    assert len(faces) == 2 and faces[0].points[:, 0].max() < 640 < faces[1].points[:, 0].min()


def test_bad_files_and_arrays_raise_domain_errors(tmp_path, frl_dir, landmark_cache):
    text = tmp_path / "notes.jpg"
    text.write_text("not an image")
    with pytest.raises(FileFormatError, match="notes.jpg"):
        load_image(text)
    data = (frl_dir / "neutral_front" / "001_03.jpg").read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(FileFormatError, match="cut.jpg"):
        load_image(cut)
    with pytest.raises(FileFormatError, match="missing.png"):
        load_image(tmp_path / "missing.png")
    det = FaceDetector(config=DetectorConfig(), cache=landmark_cache)
    with pytest.raises(InvalidInputError, match="uint8"):
        det(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(InvalidInputError, match="shape"):
        det(np.zeros((10, 10, 2), np.uint8))


def test_missing_models_say_how_to_get_them(tmp_path):
    from headrecon.errors import ModelNotFoundError

    with pytest.raises(ModelNotFoundError, match="setup-landmarks"):
        FaceDetector(cache=tmp_path)


def test_cli_landmarks_json_and_overlay(frl_dir, landmark_cache, tmp_path, capsys):
    from headrecon.cli.main import main

    photo = frl_dir / "neutral_front" / "001_03.jpg"
    before = photo.read_bytes()
    overlay = tmp_path / "out" / "overlay.png"
    rc = main(["landmarks", str(photo), "--json", "-o", str(overlay),
               "--cache-dir", str(landmark_cache)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["found"] and len(out["faces"]) == 1
    assert np.asarray(out["faces"][0]["ibug68"]).shape == (68, 2)
    assert overlay.exists() and (overlay.parent / "landmarks.config.json").exists()
    assert load_image(overlay).shape == (1350, 1350, 3)
    assert photo.read_bytes() == before
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n")
    assert main(["landmarks", str(bad), "--cache-dir", str(landmark_cache)]) == 2
    assert "bad.png" in capsys.readouterr().err


def test_importing_the_package_loads_no_runtime_libraries():
    import subprocess
    import sys

    code = ("import sys, headrecon, headrecon.landmarks2d; "
            "bad = {'onnxruntime', 'cv2', 'PIL', 'tflite'} & set(sys.modules); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_auto_falls_back_to_full_range_only_when_short_range_finds_nothing(monkeypatch,
                                                                          landmark_cache,
                                                                          frl_images):
    import cv2

    # A face a twelfth of the image side: beyond the short-range model, within the
    # full-range one (which MediaPipe trained for faces up to ~5 m away).
    small = cv2.resize(frl_images["001_03"], (200, 200), interpolation=cv2.INTER_AREA)
    canvas = np.full((1600, 1600, 3), 200, np.uint8)
    canvas[700:900, 900:1100] = small
    short = detect_faces(canvas, config=DetectorConfig(model="short"), cache=landmark_cache)
    full = detect_faces(canvas, config=DetectorConfig(model="full"), cache=landmark_cache)
    auto = detect_faces(canvas, config=DetectorConfig(model="auto"), cache=landmark_cache)
    assert not short.found and full.found and auto.network == "full"
    np.testing.assert_array_equal(auto.faces[0].box, full.faces[0].box)
    b = auto.faces[0].box
    assert 900 < (b[0] + b[2]) / 2 < 1100 and 700 < (b[1] + b[3]) / 2 < 900
    faces = landmarks(canvas, detector_config=DetectorConfig(model="auto"),
                      cache=landmark_cache)
    assert len(faces) == 1 and faces[0].points.shape == (468, 3)
    assert faces[0].ibug68.shape == (68, 2)
    assert (900 < faces[0].ibug68[:, 0]).all() and (faces[0].ibug68[:, 0] < 1100).all()

    # Where the short-range model finds the face, auto is the short-range result and the
    # full-range network is never run.
    photo = frl_images["001_03"]
    det = FaceDetector(config=DetectorConfig(model="auto"), cache=landmark_cache)
    calls = []
    real = det.detect
    monkeypatch.setattr(det, "detect", lambda img, net: calls.append(net) or real(img, net))
    res = det(photo)
    ref = detect_faces(photo, config=DetectorConfig(model="short"), cache=landmark_cache)
    assert calls == ["short"] and res.network == "short"
    np.testing.assert_array_equal(res.faces[0].box, ref.faces[0].box)
    calls.clear()
    assert not det(np.zeros((64, 64, 3), np.uint8)).found and calls == ["short", "full"]


def test_detector_config_rejects_unknown_models():
    with pytest.raises(InvalidInputError, match="short, full, auto"):
        DetectorConfig(model="long")
    with pytest.raises(InvalidInputError, match="min_score"):
        DetectorConfig(min_score=1.5)


def test_auto_landmarks_fall_back_when_the_mesh_rejects_the_short_range_face(
        monkeypatch, landmark_cache, frl_images):
    """At ~75° yaw the short-range model can return a box the face mesh then rejects
    (presence < 0.5); ``landmarks`` with ``model="auto"`` then tries the full-range one."""
    import cv2

    import headrecon.landmarks2d as l2d
    from headrecon.landmarks2d import FaceDetection

    small = cv2.resize(frl_images["001_03"], (200, 200), interpolation=cv2.INTER_AREA)
    canvas = np.full((1600, 1600, 3), 200, np.uint8)
    canvas[700:900, 900:1100] = small
    cfg = DetectorConfig(model="auto")
    det = l2d._detector(str(landmark_cache), cfg)
    real = det.detect
    blank = FaceDetection(box=np.array([100.0, 100.0, 300.0, 300.0]),
                          keypoints=np.array([[160.0, 170], [240, 170], [200, 200],
                                              [200, 240], [120, 180], [280, 180]]),
                          score=0.9)  # on the empty grey background
    monkeypatch.setattr(det, "detect",
                        lambda img, net: (blank,) if net == "short" else real(img, net))
    faces = landmarks(canvas, detector_config=cfg, cache=landmark_cache)
    assert len(faces) == 1 and 900 < faces[0].ibug68[:, 0].mean() < 1100
    short_only = landmarks(canvas, detector_config=DetectorConfig(model="short"),
                           cache=landmark_cache)
    assert short_only == []


def test_attention_mesh_keeps_the_face_mesh_order_and_finds_the_pupils(frl_dir, frl_images,
                                                                      landmark_cache):
    from headrecon.landmarks2d import LandmarkerConfig

    name = "001_03"
    plain = landmarks(frl_images[name], cache=landmark_cache)[0]
    att = landmarks(frl_images[name], landmarker_config=LandmarkerConfig(model="attention"),
                    cache=landmark_cache)[0]
    assert att.points.shape == (468, 3) and att.ibug68.shape == (68, 2)
    assert att.iris.shape == (10, 2) and plain.iris is None
    tem = _tem(frl_dir / "neutral_front" / f"{name}.tem")
    ipd = np.linalg.norm(tem[0] - tem[1])  # ~200 px
    # Same order: every point near the plain mesh's (a permutation would put points across
    # the face, ~0.5 IPD away); the networks differ, so the points do by a few px.
    d = np.linalg.norm(att.points[:, :2] - plain.points[:, :2], axis=1) / ipd
    assert np.median(d) < 0.04 and d.max() < 0.12, (np.median(d), d.max())
    # iris centres (468 and 473) on the hand-placed pupils (FRL 0 = the image's left)
    err = np.linalg.norm(att.iris[[0, 5]] - tem[[0, 1]], axis=1) / ipd
    assert err.max() < 0.05, err


def test_landmarker_config_rejects_unknown_models():
    from headrecon.landmarks2d import LandmarkerConfig

    with pytest.raises(InvalidInputError, match="mesh.*attention"):
        LandmarkerConfig(model="iris")


def test_cli_landmarks_detector_and_mesh_choices(frl_dir, landmark_cache, capsys):
    from headrecon.cli.main import main

    photo = str(frl_dir / "neutral_front" / "001_03.jpg")
    assert main(["landmarks", photo, "--json", "--mesh", "attention", "--detector", "full",
                 "--cache-dir", str(landmark_cache)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["faces"]) == 1 and np.asarray(out["faces"][0]["iris"]).shape == (10, 2)
    assert main(["landmarks", photo, "--json", "--cache-dir", str(landmark_cache)]) == 0
    assert "iris" not in json.loads(capsys.readouterr().out)["faces"][0]


def test_the_mirrored_pass_makes_the_points_mirror_equivariant(frl_images, landmark_cache):
    """With ``mirror`` the points are the mean of a pass on the image and one on its mirror
    image, so (for the mirrored detection) the mirrored photo's points are the photo's,
    mirrored and re-indexed — up to the warp's fixed-point rounding, which is not mirror
    symmetric. A wrong index map or pixel convention breaks this by pixels."""
    from headrecon.landmarks2d import FaceLandmarker, LandmarkerConfig
    from headrecon.landmarks2d.detector import FaceDetection
    from headrecon.landmarks2d.maps import mesh_mirror_indices

    image = frl_images["001_03"]
    w = image.shape[1]
    det = detect_faces(image, cache=landmark_cache).faces[0]
    kp = det.keypoints.copy()
    kp[:, 0] = w - 1 - kp[:, 0]
    kp[[0, 1]] = kp[[1, 0]]  # the eyes swap sides
    box = det.box.copy()
    box[[0, 2]] = w - 1 - det.box[[2, 0]]
    mdet = FaceDetection(box, kp, det.score)
    cfg = LandmarkerConfig(second_pass=False, mirror=True)
    mesh = FaceLandmarker(config=cfg, cache=landmark_cache)
    a = mesh(image, det).points[:, :2]
    b = mesh(np.ascontiguousarray(image[:, ::-1]), mdet).points[:, :2]
    b = b[mesh_mirror_indices()]
    b[:, 0] = w - 1 - b[:, 0]
    d = np.linalg.norm(a - b, axis=1)
    assert d.max() < 0.5, d.max()
    # without the mirrored pass the network alone is far from equivariant
    single = FaceLandmarker(config=LandmarkerConfig(second_pass=False, mirror=False),
                            cache=landmark_cache)
    c = single(np.ascontiguousarray(image[:, ::-1]), mdet).points[:, :2][mesh_mirror_indices()]
    c[:, 0] = w - 1 - c[:, 0]
    assert np.linalg.norm(single(image, det).points[:, :2] - c, axis=1).max() > 2.0


def test_second_and_mirrored_passes_stay_near_the_hand_placed_points(frl_dir, frl_images,
                                                                    landmark_cache):
    from headrecon.landmarks2d import LandmarkerConfig

    name = "041_03"
    tem = _tem(frl_dir / "neutral_front" / f"{name}.tem")
    ipd = np.linalg.norm(tem[0] - tem[1])
    one = landmarks(frl_images[name], cache=landmark_cache,
                    landmarker_config=LandmarkerConfig(second_pass=False, mirror=False))[0]
    three = landmarks(frl_images[name], cache=landmark_cache)[0]
    d = np.linalg.norm(three.points[:, :2] - one.points[:, :2], axis=1) / ipd
    assert 0 < np.median(d) < 0.03, np.median(d)  # the passes move points by pixels
    assert three.presence > 0.5


def test_cli_landmarks_single_pass_is_the_mediapipe_pass(frl_dir, frl_images, landmark_cache,
                                                        capsys):
    from headrecon.cli.main import main
    from headrecon.landmarks2d import LandmarkerConfig

    photo = str(frl_dir / "neutral_front" / "001_03.jpg")
    assert main(["landmarks", photo, "--json", "--single-pass",
                 "--cache-dir", str(landmark_cache)]) == 0
    got = np.array(json.loads(capsys.readouterr().out)["faces"][0]["points"])
    one = landmarks(frl_images["001_03"], cache=landmark_cache,
                    landmarker_config=LandmarkerConfig(second_pass=False, mirror=False))[0]
    np.testing.assert_allclose(got, one.points, atol=1e-6)
    three = landmarks(frl_images["001_03"], cache=landmark_cache)[0]
    assert np.abs(three.points[:, :2] - got[:, :2]).max() > 0.5
