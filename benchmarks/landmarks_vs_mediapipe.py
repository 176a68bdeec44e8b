"""Do the converted networks agree with MediaPipe's own? (FRL London photos, 1350×1350)

MediaPipe 0.10.21 needs numpy < 2, so it runs in its own virtual environment, created by
this script on first use under the repository's ignored ``.cache/envs/mediapipe-0.10.21``
(``python -m venv`` + ``pip install mediapipe==0.10.21 'numpy<2' tflite-runtime``, by
``benchmarks/_envs.py``); the script talks to it through files.

Comparisons, so that crop-logic differences and network differences show separately:

1. end to end: MediaPipe's face mesh solution (``static_image_mode=True``,
   ``refine_landmarks=False``: the 468-point model) against ``headrecon.landmarks2d``,
   landmark distances in image px; and with ``refine_landmarks=True`` (the attention
   model, 478 points) against ``LandmarkerConfig(model="attention")``;
2. networks alone: the same input tensors (the ones headrecon built) through the original
   ``.tflite`` files in the TFLite interpreter and through the converted ONNX files (face
   mesh, short-range and full-range detectors);
3. full-range detection end to end: ``mp.solutions.face_detection`` with
   ``model_selection=1`` against ``DetectorConfig(model="full")``, on the photos and on
   copies shrunk to a quarter of their size (faces the
   full-range model is for) on a grey canvas twice the photo's size, box corners in image
   px.

Usage::

    .venv/bin/python benchmarks/landmarks_vs_mediapipe.py [--frl DIR] [--limit N]

Nothing computed on the photos is written outside a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import _envs

REPO = Path(__file__).resolve().parents[1]

WORKER = r'''
import json, sys
import numpy as np
from pathlib import Path
from PIL import Image
import mediapipe as mp
from tflite_runtime.interpreter import Interpreter

args = json.loads(sys.argv[1])
modules = Path(mp.__file__).parent / "modules"
def interp(rel):
    it = Interpreter(model_path=str(modules / rel)); it.allocate_tensors(); return it
det = interp("face_detection/face_detection_short_range.tflite")
full = interp("face_detection/face_detection_full_range_sparse.tflite")
mesh = interp("face_landmark/face_landmark.tflite")
def run(it, x):
    it.set_tensor(it.get_input_details()[0]["index"], x); it.invoke()
    return {d["name"]: it.get_tensor(d["index"]) for d in it.get_output_details()}
tensors = np.load(args["tensors"])
out = {}
for key, refine in (("mp", False), ("mpatt", True)):
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1,
                                         refine_landmarks=refine) as fm:
        for i, path in enumerate(args["images"]):
            img = np.asarray(Image.open(path).convert("RGB"))
            h, w = img.shape[:2]
            r = fm.process(img)
            if r.multi_face_landmarks:
                lm = r.multi_face_landmarks[0].landmark
                out[f"{key}_{i}"] = np.array([[p.x * w, p.y * h, p.z * w] for p in lm])
for i, path in enumerate(args["images"]):
    d = run(det, tensors[f"det_{i}"])
    out[f"tfl_det_boxes_{i}"] = d["regressors"]
    out[f"tfl_det_scores_{i}"] = d["classificators"]
    d = run(full, tensors[f"full_{i}"])
    out[f"tfl_full_boxes_{i}"] = d["Identity"]
    out[f"tfl_full_scores_{i}"] = d["Identity_1"]
    if f"mesh_{i}" in tensors:
        m = run(mesh, tensors[f"mesh_{i}"])
        out[f"tfl_mesh_{i}"] = m["conv2d_21"]
with mp.solutions.face_detection.FaceDetection(model_selection=1,
                                              min_detection_confidence=0.6) as fd:
    for key, path in args["canvases"].items():
        img = np.asarray(Image.open(path).convert("RGB"))
        h, w = img.shape[:2]
        r = fd.process(img)
        boxes = []
        for d in r.detections or []:
            b = d.location_data.relative_bounding_box
            boxes.append([b.xmin * w, b.ymin * h, (b.xmin + b.width) * w,
                          (b.ymin + b.height) * h])
        out["mpfull_" + key] = np.array(boxes).reshape(-1, 4)
np.savez(args["out"], **out)
'''

SHRINK = 4  # the full-range check's canvases: photo / 4 on a canvas twice the photo's size


def main() -> int:
    import cv2

    from headrecon.landmarks2d import (
        DetectorConfig,
        FaceDetector,
        FaceLandmarker,
        LandmarkerConfig,
        load_image,
    )
    from headrecon.landmarks2d.landmarker import roi_from_detection

    shared = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frl", default=str(shared / "frl-london"), help="FRL London folder")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--limit", type=int, default=0, help="first N photos only")
    args = ap.parse_args()

    images = sorted(Path(args.frl, "neutral_front").glob("*.jpg"))
    if args.limit:
        images = images[: args.limit]
    if not images:
        print(f"no photos under {args.frl}/neutral_front", file=sys.stderr)
        return 1
    py = _envs.venv("mediapipe-0.10.21", ["mediapipe==0.10.21", "numpy<2", "tflite-runtime"],
                    check=["mediapipe", "tflite_runtime"])
    det = FaceDetector(config=DetectorConfig(model="short"), cache=args.cache_dir)
    fdet = FaceDetector(config=DetectorConfig(model="full"), cache=args.cache_dir)
    # MediaPipe's static-image mode: one pass (headrecon's default adds a second and a
    # mirrored pass, which MediaPipe does not have)
    lmk = FaceLandmarker(config=LandmarkerConfig.single_pass(), cache=args.cache_dir)
    att = FaceLandmarker(config=LandmarkerConfig.single_pass(model="attention"),
                         cache=args.cache_dir)
    ours_att = {}

    tmpdir = tempfile.TemporaryDirectory()
    tmp = Path(tmpdir.name)
    ours, tensors, rois, mesh_onnx, det_onnx, full_onnx, full_boxes = {}, {}, {}, {}, {}, {}, {}
    canvases = {}
    for i, path in enumerate(images):
        img = load_image(path)
        x = det.preprocess(img)
        tensors[f"det_{i}"] = x
        det_onnx[i] = det.run_network(x)
        xf = fdet.preprocess(img)
        tensors[f"full_{i}"] = xf
        full_onnx[i] = fdet.run_network(xf)
        h, w = img.shape[:2]
        canvas = np.full((2 * h, 2 * w, 3), 200, np.uint8)
        small = cv2.resize(img, (w // SHRINK, h // SHRINK), interpolation=cv2.INTER_AREA)
        y0, x0 = (2 * h) // 3, w
        canvas[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
        cpath = tmp / f"canvas_{i}.png"  # lossless: both sides see the same pixels
        cv2.imwrite(str(cpath), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
        canvases[f"{i}"], canvases[f"{i}s"] = str(path), str(cpath)
        for tag, im in ((f"{i}", img), (f"{i}s", canvas)):
            full_boxes[tag] = np.array([f.box for f in fdet(im).faces]).reshape(-1, 4)
        res = det(img)
        if not res.found:
            continue
        face = lmk(img, res.faces[0])
        ours[i] = face.points
        fa = att(img, res.faces[0])
        ours_att[i] = np.concatenate([fa.points[:, :2], fa.iris])
        roi = roi_from_detection(res.faces[0], img.shape[:2], lmk.config.roi_scale)
        t = lmk.preprocess(img, roi)
        tensors[f"mesh_{i}"] = t
        rois[i] = roi
        mesh_onnx[i] = lmk.run_network(t)[0]

    with tmpdir:
        tpath, opath = Path(tmp, "tensors.npz"), Path(tmp, "mp.npz")
        np.savez(tpath, **tensors)
        job = {"images": [str(p) for p in images], "tensors": str(tpath), "out": str(opath),
               "canvases": canvases}
        env = dict(os.environ, GLOG_minloglevel="2", TF_CPP_MIN_LOG_LEVEL="3")
        subprocess.run([str(py), "-c", WORKER, json.dumps(job)], check=True, env=env,
                       stderr=subprocess.DEVNULL)
        mp_out = dict(np.load(opath))

    n = len(images)
    mp_found = [i for i in range(n) if f"mp_{i}" in mp_out]
    both = [i for i in mp_found if i in ours]
    print(f"photos: {n}; faces found by MediaPipe: {len(mp_found)}, by headrecon: {len(ours)}, "
          f"both: {len(both)}")
    if not both:
        return 1
    d_xy = np.concatenate([np.linalg.norm(ours[i][:, :2] - mp_out[f"mp_{i}"][:, :2], axis=1)
                           for i in both])
    d_z = np.concatenate([np.abs(ours[i][:, 2] - mp_out[f"mp_{i}"][:, 2]) for i in both])
    per_photo_max = [np.linalg.norm(ours[i][:, :2] - mp_out[f"mp_{i}"][:, :2], axis=1).max()
                     for i in both]
    print("\n1. end to end (MediaPipe face mesh solution vs headrecon), 468 points x "
          f"{len(both)} photos, image px:")
    print(f"   xy distance: max {d_xy.max():.4f}  mean {d_xy.mean():.4f}  "
          f"median {np.median(d_xy):.4f}  99th pct {np.percentile(d_xy, 99):.4f}")
    print(f"   per-photo max: worst {max(per_photo_max):.4f} (photo "
          f"{images[both[int(np.argmax(per_photo_max))]].name})")
    print(f"   |z| difference: max {d_z.max():.4f}  mean {d_z.mean():.4f}")
    print(f"   target <= 0.5 px: {'met' if d_xy.max() <= 0.5 else 'NOT met'}")
    both_att = [i for i in ours_att if f"mpatt_{i}" in mp_out]
    if both_att:
        da = np.stack([np.linalg.norm(ours_att[i] - mp_out[f"mpatt_{i}"][:, :2], axis=1)
                       for i in both_att])  # (n, 478)
        print(f"   attention model (refine_landmarks=True), {len(both_att)} photos: 468 points "
              f"max {da[:, :468].max():.4f} mean {da[:, :468].mean():.4f} px; "
              f"10 iris points max {da[:, 468:].max():.4f} px")

    # 2. networks alone, same input tensors
    dm = []
    dm_img = []
    for i in both:
        if f"tfl_mesh_{i}" not in mp_out:
            continue
        tfl = mp_out[f"tfl_mesh_{i}"].reshape(468, 3).astype(np.float64)
        diff = np.linalg.norm(mesh_onnx[i][:, :2] - tfl[:, :2], axis=1)
        dm.append(diff)
        dm_img.append(diff * rois[i].size[0] / lmk.config.input_size)
    dm, dm_img = np.concatenate(dm), np.concatenate(dm_img)
    db = np.concatenate([np.abs(det_onnx[i][0] - mp_out[f"tfl_det_boxes_{i}"][0]).ravel()
                         for i in range(n)])
    ds = np.concatenate([np.abs(det_onnx[i][1] - mp_out[f"tfl_det_scores_{i}"][0, :, 0])
                         for i in range(n)])
    print("\n2. networks alone (identical input tensors; TFLite interpreter vs onnxruntime):")
    print(f"   face mesh xy: max {dm.max():.5f}  mean {dm.mean():.5f} tensor px (192x192); "
          f"in image px: max {dm_img.max():.5f}  mean {dm_img.mean():.5f}")
    print(f"   detector raw box/keypoint outputs: max |diff| {db.max():.5f} input px (128x128); "
          f"logits: max |diff| {ds.max():.5f}")
    fb = np.concatenate([np.abs(full_onnx[i][0] - mp_out[f"tfl_full_boxes_{i}"][0]).ravel()
                         for i in range(n)])
    fs = np.concatenate([np.abs(full_onnx[i][1] - mp_out[f"tfl_full_scores_{i}"][0, :, 0])
                         for i in range(n)])
    print(f"   full-range detector raw outputs: max |diff| {fb.max():.5f} input px (192x192); "
          f"logits: max |diff| {fs.max():.5f}")

    print("\n3. full-range detection end to end (mp.solutions.face_detection, "
          "model_selection=1, vs DetectorConfig(model='full')):")
    for label, suffix in (("photos", ""), (f"photos / {SHRINK} on a 2x canvas", "s")):
        same, diffs, counts = 0, [], [0, 0]
        for i in range(n):
            a, b = full_boxes[f"{i}{suffix}"], mp_out[f"mpfull_{i}{suffix}"]
            counts[0] += len(a)
            counts[1] += len(b)
            if len(a) == len(b):
                same += 1
                if len(a):
                    diffs.append(np.abs(a[np.argsort(a[:, 0])] - b[np.argsort(b[:, 0])]).ravel())
        d = np.concatenate(diffs) if diffs else np.zeros(1)
        print(f"   {label}: faces found headrecon {counts[0]}, MediaPipe {counts[1]}; same "
              f"count on {same}/{n}; box corners max |diff| {d.max():.3f} px, "
              f"mean {d.mean():.3f} px")
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("landmarks_vs_mediapipe", main))
