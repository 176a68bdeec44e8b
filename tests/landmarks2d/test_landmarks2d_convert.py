"""The tflite -> ONNX converter: small hand-built graphs against an independent torch
implementation, the MediaPipe graphs against the NumPy reference, and the set-up step."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from headrecon.errors import FileFormatError
from headrecon.landmarks2d.convert import MODELS, setup_landmark_models
from headrecon.landmarks2d.tflite_graph import (
    Graph,
    Op,
    Tensor,
    evaluate_numpy,
    graph_to_onnx,
    read_tflite,
    same_padding,
)


def _run_onnx(model, inputs):
    import onnxruntime as ort

    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return dict(zip([o.name for o in sess.get_outputs()], sess.run(None, inputs), strict=True))


def test_same_padding_matches_tensorflow_rule():
    # TF "SAME": out = ceil(in / s), total = max((out - 1) s + k - in, 0), extra pad after.
    assert same_padding(128, 3, 2) == (0, 1)
    assert same_padding(128, 5, 1) == (2, 2)
    assert same_padding(7, 2, 2) == (0, 1)
    assert same_padding(8, 2, 2) == (0, 0)


def _toy_graph(rng) -> Graph:
    """input (1, 9, 9, 3) -> SAME conv s2 + RELU -> channel PAD -> depthwise VALID -> PRELU
    -> ADD -> MAX_POOL SAME -> RESHAPE (1, -1, 4) -> CONCATENATION with itself."""
    f = np.float32
    t = [
        Tensor("x", (1, 9, 9, 3)),
        Tensor("w1", (4, 3, 3, 3), rng.normal(size=(4, 3, 3, 3)).astype(f)),
        Tensor("b1", (4,), rng.normal(size=4).astype(f)),
        Tensor("c1", (1, 5, 5, 4)),
        Tensor("pads", (4, 2), np.array([[0, 0], [1, 1], [1, 1], [0, 2]], np.int32)),
        Tensor("p1", (1, 7, 7, 6)),
        Tensor("w2", (1, 3, 3, 6), rng.normal(size=(1, 3, 3, 6)).astype(f)),
        Tensor("b2", (6,), rng.normal(size=6).astype(f)),
        Tensor("d1", (1, 5, 5, 6)),
        Tensor("alpha", (1, 1, 6), rng.uniform(0.1, 0.5, size=(1, 1, 6)).astype(f)),
        Tensor("r1", (1, 5, 5, 6)),
        Tensor("s1", (1, 5, 5, 6)),
        Tensor("m1", (1, 3, 3, 6)),
        Tensor("rs", (1, 9, 6)),
        Tensor("out", (1, 18, 6)),
    ]
    ops = [
        Op("CONV_2D", (0, 1, 2), (3,), {"padding": "SAME", "stride": (2, 2),
                                         "dilation": (1, 1), "activation": "RELU"}),
        Op("PAD", (3, 4), (5,)),
        Op("DEPTHWISE_CONV_2D", (5, 6, 7), (8,), {"padding": "VALID", "stride": (1, 1),
                                                  "dilation": (1, 1), "activation": None,
                                                  "depth_multiplier": 1}),
        Op("PRELU", (8, 9), (10,)),
        Op("ADD", (10, 8), (11,), {"activation": None}),
        Op("MAX_POOL_2D", (11,), (12,), {"padding": "SAME", "stride": (2, 2),
                                         "kernel": (2, 2), "activation": None}),
        Op("RESHAPE", (12,), (13,)),
        Op("CONCATENATION", (13, 13), (14,), {"axis": 1, "activation": None}),
    ]
    return Graph(tuple(t), tuple(ops), (0,), (14,))


def _toy_torch(g: Graph, x: np.ndarray) -> np.ndarray:
    """The toy graph written directly in torch (NCHW), independently of both evaluators."""
    T = {t.name: torch.from_numpy(t.data.astype(np.float64)) for t in g.tensors
         if t.data is not None and t.data.dtype.kind == "f"}
    h = torch.from_numpy(x.astype(np.float64)).permute(0, 3, 1, 2)
    h = F.pad(h, (1, 1, 1, 1))  # SAME for 9 -> 5 with k 3, s 2: (1, 1) on each axis
    h = F.relu(F.conv2d(h, T["w1"].permute(0, 3, 1, 2), T["b1"], stride=2))
    h = F.pad(h, (1, 1, 1, 1, 0, 2))
    d = F.conv2d(h, T["w2"].permute(3, 0, 1, 2), T["b2"], groups=6)
    p = F.prelu(d, T["alpha"].reshape(6))
    s = p + d
    m = F.max_pool2d(F.pad(s, (0, 1, 0, 1), value=-np.inf), 2, 2)
    r = m.permute(0, 2, 3, 1).reshape(1, 9, 6)
    return torch.cat([r, r], dim=1).numpy()


def test_toy_graph_onnx_and_numpy_match_torch(rng):
    g = _toy_graph(rng)
    x = rng.normal(size=(1, 9, 9, 3)).astype(np.float32)
    want = _toy_torch(g, x)
    ref = evaluate_numpy(g, {"x": x})["out"]
    got = _run_onnx(graph_to_onnx(g, name="toy"), {"x": x})["out"]
    # float32 through ~60-term sums of O(1) values: 1e-4 is ~100 ulp of the outputs.
    np.testing.assert_allclose(ref, want, atol=1e-5)
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_read_tflite_rejects_other_bytes():
    with pytest.raises(FileFormatError, match="TFL3"):
        read_tflite(b"\x00" * 64, "junk.tflite")


@pytest.mark.parametrize("name", list(MODELS))
def test_converted_models_match_numpy_reference(name, tflite_graphs, landmark_cache, rng):
    import onnx

    g = tflite_graphs[name]
    model = onnx.load(str(landmark_cache / "landmarks" / f"{name}.onnx"))
    (iname, shape), = g.input_shapes().items()
    lo = -1.0 if name.startswith("face_detection") else 0.0
    x = rng.uniform(lo, 1.0, size=shape).astype(np.float32)
    ref = evaluate_numpy(g, {iname: x})
    got = _run_onnx(model, {iname: x})
    for out_name, r in ref.items():
        # Outputs reach ~150 (pixel coordinates, logits); float32 over ~30 layers gives
        # differences ~1e-5 relative: 1e-3 absolute + 1e-5 relative is well above that and
        # far below anything visible (1/1000 of an input pixel).
        np.testing.assert_allclose(got[out_name], r, atol=1e-3, rtol=1e-5)


def test_setup_is_idempotent_and_keeps_the_licence(landmark_cache, mediapipe_wheel, tmp_path):
    folder = landmark_cache / "landmarks"
    assert "Apache License" in (folder / "LICENSE-mediapipe.txt").read_text()
    notice = (folder / "NOTICE").read_text()
    assert "MediaPipe 0.10.21" in notice and "Apache" in notice
    manifest = json.loads((folder / "manifest.json").read_text())
    assert set(manifest["models"]) == set(MODELS)
    again = setup_landmark_models(landmark_cache, wheel=mediapipe_wheel)
    assert not again.converted

    # A damaged output is detected (hash) and rebuilt, bit-for-bit the same.
    cache = tmp_path / "c"
    first = setup_landmark_models(cache, wheel=mediapipe_wheel)
    assert first.converted
    blob = first.detector.read_bytes()
    first.detector.write_bytes(blob[:100])
    rebuilt = setup_landmark_models(cache, wheel=mediapipe_wheel)
    assert rebuilt.converted and rebuilt.detector.read_bytes() == blob


def test_setup_rejects_bad_wheels(tmp_path, mediapipe_wheel):
    not_zip = tmp_path / "mediapipe-0.10.21-x.whl"
    not_zip.write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match="wheel"):
        setup_landmark_models(tmp_path / "c1", wheel=not_zip)

    # A wheel whose detector model was altered: the pinned SHA-256 catches it.
    bad = tmp_path / "altered.whl"
    with zipfile.ZipFile(mediapipe_wheel) as src, zipfile.ZipFile(bad, "w") as dst:
        for name in MODELS.values():
            data = src.read(name.member)
            dst.writestr(name.member, data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(FileFormatError, match="SHA-256"):
        setup_landmark_models(tmp_path / "c2", wheel=bad)


def test_densify_expands_csr_and_block_sparse_tensors():
    from headrecon.landmarks2d.tflite_graph import densify

    dense = np.array([[0, 2, 0, 3], [0, 0, 0, 0], [5, 0, 0, 7]], np.float32)
    # Rows dense, columns CSR (the layout of the full-range detector's weights).
    seg = np.array([0, 2, 2, 4])
    idx = np.array([1, 3, 0, 3])
    vals = np.array([2, 3, 5, 7], np.float32)
    got = densify(vals, dense.shape, [0, 1], [], [("dense", 3, None, None),
                                                  ("csr", 0, seg, idx)])
    np.testing.assert_array_equal(got, dense)
    # Traversal column-major: dimension 1 first (dense, 4), then rows as CSR.
    seg_c = np.array([0, 1, 2, 2, 4])
    idx_c = np.array([2, 0, 0, 2])
    got = densify(np.array([5, 2, 3, 7], np.float32), dense.shape, [1, 0], [],
                  [("dense", 4, None, None), ("csr", 0, seg_c, idx_c)])
    np.testing.assert_array_equal(got, dense)
    # 2x2 blocks over a (2, 4) matrix: block rows dense (1), block columns CSR, then the
    # two dense in-block dimensions; only the block holding (0, 2), (1, 3) is stored.
    m = np.array([[0, 0, 1, 0], [0, 0, 0, 4]], np.float32)
    got = densify(np.array([1, 0, 0, 4], np.float32), m.shape, [0, 1, 2, 3], [0, 1],
                  [("dense", 1, None, None), ("csr", 0, np.array([0, 1]), np.array([1])),
                   ("dense", 2, None, None), ("dense", 2, None, None)])
    np.testing.assert_array_equal(got, m)
    with pytest.raises(FileFormatError, match="stored values"):
        densify(vals[:3], dense.shape, [0, 1], [], [("dense", 3, None, None),
                                                    ("csr", 0, seg, idx)])


def _resize_d2s_graph(rng, align_corners: bool, half_pixel: bool) -> Graph:
    """input (1, 3, 5, 8) -> RESIZE_BILINEAR to (6, 10) -> DEPTH_TO_SPACE(2) -> (12, 20, 2)."""
    t = [
        Tensor("x", (1, 3, 5, 8)),
        Tensor("size", (2,), np.array([6, 10], np.int32)),
        Tensor("r", (1, 6, 10, 8)),
        Tensor("out", (1, 12, 20, 2)),
    ]
    ops = [
        Op("RESIZE_BILINEAR", (0, 1), (2,), {"align_corners": align_corners,
                                             "half_pixel_centers": half_pixel}),
        Op("DEPTH_TO_SPACE", (2,), (3,), {"block_size": 2}),
    ]
    return Graph(tuple(t), tuple(ops), (0,), (3,))


def _resize_1d_reference(n_in: int, n_out: int, align_corners: bool, half_pixel: bool):
    """(n_out, n_in) interpolation matrix written from TFLite's reference kernel
    (``ComputeInterpolationValues``): src = (o + 0.5)·s − 0.5 (half pixel) or o·s,
    s = (in − 1)/(out − 1) with align_corners else in/out; lower = max(floor, 0),
    upper = min(ceil, in − 1)."""
    s = (n_in - 1) / (n_out - 1) if align_corners else n_in / n_out
    M = np.zeros((n_out, n_in))
    for o in range(n_out):
        src = (o + 0.5) * s - 0.5 if half_pixel else o * s
        lo, hi = max(math.floor(src), 0), min(math.ceil(src), n_in - 1)
        M[o, lo] += 1 - (src - lo)
        M[o, hi] += src - lo
    return M


@pytest.mark.parametrize("align_corners,half_pixel", [(False, True), (True, False),
                                                      (False, False)])
def test_resize_bilinear_and_depth_to_space_match_tensorflow_rules(rng, align_corners,
                                                                   half_pixel):
    g = _resize_d2s_graph(rng, align_corners, half_pixel)
    x = rng.normal(size=(1, 3, 5, 8)).astype(np.float32)
    My = _resize_1d_reference(3, 6, align_corners, half_pixel)
    Mx = _resize_1d_reference(5, 10, align_corners, half_pixel)
    r = np.einsum("oh,pw,nhwc->nopc", My, Mx, x.astype(np.float64))
    # TF depth_to_space (NHWC): out[h*2 + i, w*2 + j, c] = in[h, w, (i*2 + j)*2 + c]
    want = np.zeros((1, 12, 20, 2))
    for i in range(2):
        for j in range(2):
            for c in range(2):
                want[0, i::2, j::2, c] = r[0, :, :, (i * 2 + j) * 2 + c]
    ref = evaluate_numpy(g, {"x": x})["out"]
    got = _run_onnx(graph_to_onnx(g, name="rd"), {"x": x})["out"]
    np.testing.assert_allclose(ref, want, atol=1e-5)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_setup_adds_the_full_range_detector_to_an_older_cache(mediapipe_wheel, tmp_path,
                                                              capsys):
    """A cache made before the full-range model existed (its manifest and files lack it)
    is completed by the next set-up; the other outputs come out bit-for-bit the same, and
    a second run (here through the CLI) does nothing."""
    from headrecon.cli.main import main

    cache = tmp_path / "c"
    first = setup_landmark_models(cache, wheel=mediapipe_wheel)
    assert first.detector_full.name == "face_detection_full_range_sparse.onnx"
    blobs = {p: p.read_bytes() for p in (first.detector, first.landmarker, first.detector_full)}
    manifest_path = first.folder / "manifest.json"
    m = json.loads(manifest_path.read_text())
    del m["models"]["face_detection_full_range_sparse"]
    manifest_path.write_text(json.dumps(m))
    first.detector_full.unlink()
    again = setup_landmark_models(cache, wheel=mediapipe_wheel)
    assert again.converted
    assert {p: p.read_bytes() for p in blobs} == blobs
    assert "face_detection_full_range_sparse" in json.loads(manifest_path.read_text())["models"]
    assert main(["setup-landmarks", "--json", "--cache-dir", str(cache),
                 "--wheel", str(mediapipe_wheel)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["converted"] is False and out["detector_full"].endswith(".onnx")


def test_landmarks_to_transform_matrix_frames_the_rotated_subset():
    from headrecon.landmarks2d.tflite_graph import landmarks_to_transform_matrix

    # A 20 x 8 rectangle centred at (30, 40), rotated by 0.3 rad; the "left" and "right"
    # landmarks lie on its long axis, so the crop is aligned with it.
    t = 0.3
    R = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    local = np.array([[-10, -4], [10, -4], [10, 4], [-10, 4], [-5, 0], [5, 0], [0, 2.0]])
    pts = local @ R.T + [30.0, 40.0]
    lm = np.concatenate([pts, np.zeros((len(pts), 1))], 1)[None]
    m = landmarks_to_transform_matrix(lm, left_rotation_idx=4, right_rotation_idx=5,
                                      subset_idxs=(0, 1, 2, 3, 6), output_width=16,
                                      output_height=16, scale_x=1.5, scale_y=2.0)[0]

    def to_input(x, y):
        return m[:2, :2] @ [x, y] + m[:2, 3]

    np.testing.assert_allclose(to_input(8, 8), [30, 40], atol=1e-9)  # crop centre
    # the crop's x axis runs along the rectangle, 1.5 x 20 long; its y axis 2 x 8
    np.testing.assert_allclose(to_input(16, 8) - to_input(0, 8), R @ [30, 0], atol=1e-9)
    np.testing.assert_allclose(to_input(8, 16) - to_input(8, 0), R @ [0, 16], atol=1e-9)
    np.testing.assert_allclose(m[2:], [[0, 0, 1, 0], [0, 0, 0, 1]])


def test_transform_tensor_bilinear_samples_cell_centres_and_zeroes_outside(rng):
    from headrecon.landmarks2d.tflite_graph import transform_tensor_bilinear

    x = rng.normal(size=(1, 6, 7, 3))
    eye = np.eye(4)[None]
    # identity: cell (X, Y) reads the input at (X + 1/2) - 1/2 = X exactly
    np.testing.assert_allclose(transform_tensor_bilinear(x, eye, 6, 7), x)
    shift = eye.copy()
    shift[0, 0, 3], shift[0, 1, 3] = 0.5, 2.0  # half a cell right, two down
    out = transform_tensor_bilinear(x, shift, 6, 7)
    np.testing.assert_allclose(out[0, :4, :6], 0.5 * (x[0, 2:, :6] + x[0, 2:, 1:]))
    assert (out[0, 4:] == 0).all() and (out[0, :, 6] == 0).all()  # mapped outside: zero


def _attention_ops_graph(rng) -> Graph:
    """landmarks (1, 12, 3) -> matrix -> crop of features (1, 9, 9, 4) -> (1, 5, 5, 4);
    the matrix also moves points (1, 3, 2)."""
    t = [
        Tensor("lm", (1, 12, 3)),
        Tensor("feat", (1, 9, 9, 4)),
        Tensor("pts", (1, 3, 2)),
        Tensor("mat", (1, 4, 4)),
        Tensor("crop", (1, 5, 5, 4)),
        Tensor("moved", (1, 3, 2)),
        Tensor("b", (4,), np.array([0, 1, 1, 0], np.int32)),
        Tensor("e", (4,), np.array([1, 5, 4, 4], np.int32)),
        Tensor("s", (4,), np.array([1, 2, 1, 1], np.int32)),
        Tensor("sliced", (1, 2, 3, 4)),
    ]
    opts = {"left_rotation_idx": 2, "right_rotation_idx": 7, "subset_idxs": (0, 3, 5, 8, 11),
            "output_width": 5, "output_height": 5, "scale_x": 1.5, "scale_y": 1.5,
            "target_rotation_radians": 0.0}
    ops = [
        Op("CUSTOM:Landmarks2TransformMatrix", (0,), (3,), opts),
        Op("CUSTOM:TransformTensorBilinear", (1, 3), (4,), {"output_height": 5,
                                                            "output_width": 5}),
        Op("CUSTOM:TransformLandmarks", (2, 3), (5,), {}),
        Op("STRIDED_SLICE", (4, 6, 7, 8), (9,)),
    ]
    return Graph(tuple(t), tuple(ops), (0, 1, 2), (3, 5, 9))


def test_mediapipe_custom_ops_onnx_match_numpy(rng):
    g = _attention_ops_graph(rng)
    lm = np.concatenate([rng.uniform(1, 7, size=(1, 12, 2)), rng.normal(size=(1, 12, 1))],
                        2).astype(np.float32)
    feats = rng.normal(size=(1, 9, 9, 4)).astype(np.float32)
    pts = rng.uniform(0, 5, size=(1, 3, 2)).astype(np.float32)
    inputs = {"lm": lm, "feat": feats, "pts": pts}
    ref = evaluate_numpy(g, inputs)
    got = _run_onnx(graph_to_onnx(g, name="mp_ops"), inputs)
    for k in ("mat", "moved", "sliced"):
        np.testing.assert_allclose(got[k], ref[k], atol=1e-4, err_msg=k)
    assert np.abs(ref["sliced"]).max() > 0  # the crop reads the features
