"""Face detection rate and iBUG-68 accuracy by head yaw, per detector configuration.

Heads rendered with headrecon.render (pyrender, EGL or OSMesa), 640x480, focal 960 px,
the face filling ~80 % of the image height, random skin tone and lighting, with brows,
eyes and lips painted on the skin at the head's landmarks
(``headrecon.render.skin.face_feature_colors``, as ``benchmarks/fit_renders.py`` does),
at yaw 0, ±15, ±30, ±45, ±60, ±75, ±90 deg (pitch 0):

* synthetic default: its held-out test heads on the full ``head`` template (with ears),
  neutral expression;
* ICT-FaceKit, where ``../shared/data/ict-facekit/FaceXModel.tar.xz`` is present (unpacked
  and imported once into the ignored ``.cache/benchmarks/``, as the tests do): random
  identities (N(0, I)) with random expressions, painted.

For each configuration (``DetectorConfig(model=...)``: ``short``, ``full``, ``auto``; and
``auto+att``: ``auto`` with ``LandmarkerConfig(model="attention")``) the script runs
``headrecon.landmarks2d.landmarks`` on each render and reports

* detection rate: renders where the largest face returned is the face (its iBUG-68
  points err by less than a quarter of the face size on average; correct ones err by
  0.02-0.09, misplaced ones, seen at ±90°, by ~0.5); any other detection counts as a
  miss and is listed as a wrong face;
* landmark error where detected: mean distance between the detector's iBUG-68 points and
  the ground truth (the mesh's landmarks projected with the known camera, the jaw points
  1-8 and 10-17 as the silhouette-most vertices of their contour lines, what an annotator
  marks: ``headrecon.fitting.model_landmarks_2d``), divided by the face size (√ of the
  area of the true points' bounding box), over all 68 points and over the inner 51
  (18-68). At large yaw the far half of the face is hidden; its true points are still the
  projections of the hidden mesh points, so the error there measures how well the
  detector guesses them.

Usage::

    .venv/bin/python benchmarks/detection_yaw.py [--heads 5] [--mediapipe] [--overlays DIR]

``--mediapipe`` adds MediaPipe 0.10.21's own face mesh solution (``mp-468``:
``refine_landmarks=False``; ``mp-478``: ``True``, the attention model) as a reference,
run in the venv ``benchmarks/_envs.py`` makes under ``.cache/envs``.

``--overlays DIR`` writes the renders with the detections drawn (box, 468 points, iBUG-68
in red, ground truth in blue). Nothing is written elsewhere except the ICT import cache.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tarfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
CACHE = REPO / ".cache" / "benchmarks"
YAWS = (-90, -75, -60, -45, -30, -15, 0, 15, 30, 45, 60, 75, 90)
W, H, F = 640, 480, 960.0
# A face whose iBUG-68 points are off by this fraction of the face size on average is not
# the face (correct detections err by 0.02-0.09 at every yaw; misplaced ones by ~0.5).
WRONG = 0.25


def ict_model(archive: Path):
    """ICT-FaceKit from its archive, unpacked and imported once into ``.cache/benchmarks``."""
    import hashlib

    import headrecon.io
    from headrecon.io import load_ict_facekit, load_model, save_model

    # keyed by the importer's source, as tests/conftest.py does, so a changed importer
    # re-imports
    src = Path(headrecon.io.__file__).parent
    h = hashlib.sha1()
    for name in ("ict.py", "mesh_io.py", "_common.py", "native.py"):
        if (src / name).exists():
            h.update((src / name).read_bytes())
    native = CACHE / f"ict-facekit-{h.hexdigest()[:12]}.npz"
    if native.exists():
        return load_model(native)
    out = CACHE / "ict-facekit"
    if not (out / ".complete").exists():
        out.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tar:
            tar.extractall(out, filter="data")
        (out / ".complete").touch()
    model = load_ict_facekit(out / "FaceXModel")
    save_model(model, native)
    return model


def face_size(y: np.ndarray) -> float:
    """√ of the area of the bounding box of (68, 2) points, px."""
    ext = np.nanmax(y, 0) - np.nanmin(y, 0)
    return float(np.sqrt(max(ext[0] * ext[1], 1e-6)))


def synthetic_heads(n: int, g):
    """(name, model giving landmarks and contours, mesh) of held-out synthetic heads."""
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors
    from headrecon.synthetic import default_models

    d = default_models()
    t = d.template("head")
    for i in range(min(n, len(d.test_heads))):
        mesh = d.test_head_mesh(i, "head")
        c = face_feature_colors(mesh.vertices, t.landmarks,
                                skin_colors(mesh.n_vertices, sample_skin_tone(g)))
        yield d.head_model, mesh.with_colors(c)


def ict_heads(model, n: int, g):
    from headrecon.render import model_samples
    from headrecon.render.skin import face_feature_colors

    for s in model_samples(model, n, expressions="random", generator=g):
        c = face_feature_colors(s.mesh.vertices, model.landmarks, s.mesh.colors)
        yield model, s.mesh.with_colors(c)


MP_WORKER = r'''
import json, sys
import numpy as np
from PIL import Image
import mediapipe as mp

job = json.loads(sys.argv[1])
out = {}
for key, refine in (("plain", False), ("refined", True)):
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1,
                                         refine_landmarks=refine) as fm:
        for i, path in enumerate(job["images"]):
            img = np.asarray(Image.open(path).convert("RGB"))
            h, w = img.shape[:2]
            r = fm.process(img)
            if r.multi_face_landmarks:
                lm = r.multi_face_landmarks[0].landmark
                out[f"{key}_{i}"] = np.array([[p.x * w, p.y * h, p.z * w] for p in lm])
np.savez(job["out"], **out)
'''


def run_mediapipe(images: list[np.ndarray]) -> dict[str, list]:
    """MediaPipe's face mesh solution (its short-range detector, static image mode) on
    ``images``: {"plain": 468-point, "refined": 478-point (attention model)} lists of
    (P, 3) px arrays or None."""
    import json
    import subprocess
    import tempfile

    from PIL import Image

    import _envs

    py = _envs.venv("mediapipe-0.10.21", ["mediapipe==0.10.21", "numpy<2", "tflite-runtime"],
                    check=["mediapipe", "tflite_runtime"])
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for i, img in enumerate(images):
            paths.append(str(Path(tmp, f"{i}.png")))
            Image.fromarray(img).save(paths[-1])
        out = Path(tmp, "out.npz")
        env = dict(os.environ, GLOG_minloglevel="2", TF_CPP_MIN_LOG_LEVEL="3")
        subprocess.run([str(py), "-c", MP_WORKER, json.dumps({"images": paths,
                                                              "out": str(out)})],
                       check=True, env=env, stderr=subprocess.DEVNULL)
        d = dict(np.load(out))
    return {k: [d.get(f"{k}_{i}") for i in range(len(images))] for k in ("plain", "refined")}


def draw(img: np.ndarray, faces, truth: np.ndarray, label: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(img.copy())
    for x, y in truth:
        if np.isfinite(x):
            cv2.circle(out, (int(round(x)), int(round(y))), 3, (0, 80, 255), -1)
    for f in faces[:1]:
        x0, y0, x1, y1 = (int(round(v)) for v in f.box)
        cv2.rectangle(out, (x0, y0), (x1, y1), (255, 200, 0), 1)
        for x, y in f.points[:, :2]:
            cv2.circle(out, (int(round(x)), int(round(y))), 1, (0, 255, 0), -1)
        for x, y in f.ibug68:
            cv2.circle(out, (int(round(x)), int(round(y))), 2, (255, 0, 0), -1)
    cv2.putText(out, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--heads", type=int, default=5, help="heads per model")
    ap.add_argument("--yaws", type=float, nargs="+", default=list(YAWS))
    ap.add_argument("--configs", nargs="+", default=["short", "full", "auto", "auto+att"],
                    choices=["short", "full", "auto", "auto+att", "short+att", "full+att"],
                    help="detector model; +att: the attention face mesh "
                         "(LandmarkerConfig(model='attention'))")
    ap.add_argument("--no-ict", action="store_true", help="synthetic default only")
    ap.add_argument("--mediapipe", action="store_true",
                    help="also MediaPipe 0.10.21's own face mesh, without (mp-468) and with "
                         "(mp-478, face_landmark_with_attention) refine_landmarks, in the "
                         "env benchmarks/_envs.py makes under .cache/envs")
    ap.add_argument("--overlays", default=None, help="write annotated renders here")
    ap.add_argument("--landmark-cache", default=os.environ.get("HEADRECON_CACHE"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from headrecon.camera import Camera, distance_to_fit
    from headrecon.fitting import model_landmarks_2d
    from headrecon.landmarks import IBUG68
    from headrecon.landmarks2d import DetectorConfig, LandmarkerConfig, landmarks
    from headrecon.render import Lighting, Renderer
    from headrecon.rng import make_generator

    sets = [("synthetic default", lambda n, g: synthetic_heads(n, g))]
    archive = SHARED / "ict-facekit" / "FaceXModel.tar.xz"
    if args.no_ict:
        pass
    elif archive.exists():
        t0 = time.perf_counter()
        ict = ict_model(archive)
        print(f"ICT-FaceKit loaded in {time.perf_counter() - t0:.1f} s")
        sets.append(("ICT-FaceKit", lambda n, g, m=ict: ict_heads(m, n, g)))
    else:
        print(f"ICT-FaceKit: {archive} not found, skipped")
    overlays = Path(args.overlays) if args.overlays else None
    if overlays:
        overlays.mkdir(parents=True, exist_ok=True)
    # renders[set] -> list of (head, yaw, image, truth (68, 2))
    renders: dict[str, list] = {}
    with Renderer(W, H, supersample=3) as r:
        for set_name, heads in sets:
            g = make_generator(args.seed)
            lst = renders.setdefault(set_name, [])
            for h, (model, mesh) in enumerate(heads(args.heads, g)):
                lm = model.landmarks
                pts = lm.subset([n for n in IBUG68 if n in lm]).positions(mesh.vertices)
                centre = (pts.max(0) + pts.min(0)) / 2
                # the iBUG points span brow to chin; the face (forehead included) is ~1.3x
                radius = 1.3 * float(np.linalg.norm(pts - centre, axis=1).max())
                dist = distance_to_fit(radius, F, H, 0.8)
                for yaw in args.yaws:
                    cam = Camera.orbit(yaw, 0.0, dist, centre, F, W, H)
                    img = r.render(mesh, cam, lighting=Lighting.random(g)).color
                    lst.append((h, yaw, img, model_landmarks_2d(model, mesh.vertices, cam,
                                                                IBUG68)))

    def score(ibug: np.ndarray | None, truth: np.ndarray) -> tuple:
        """(detected, error 68, error inner 51, false positive)."""
        if ibug is None:
            return (False, np.nan, np.nan, False)
        size = face_size(truth)
        e = np.linalg.norm(ibug - truth, axis=1) / size
        if float(np.nanmean(e)) >= WRONG:
            return (False, np.nan, np.nan, True)
        return (True, float(np.nanmean(e)), float(np.nanmean(e[17:])), False)

    names = list(args.configs) + (["mp-468", "mp-478"] if args.mediapipe else [])
    # results[set][config][yaw] -> list of score tuples
    results = {s: {c: {y: [] for y in args.yaws} for c in names} for s in renders}
    secs: dict[str, list[float]] = {c: [] for c in args.configs}
    for set_name, lst in renders.items():
        for h, yaw, img, truth in lst:
            for c in args.configs:
                t0 = time.perf_counter()
                det_model, _, att = c.partition("+")
                faces = landmarks(img, detector_config=DetectorConfig(model=det_model),
                                  landmarker_config=LandmarkerConfig(
                                      model="attention" if att else "mesh"),
                                  cache=args.landmark_cache)
                secs[c].append(time.perf_counter() - t0)
                row = score(np.asarray(faces[0].ibug68) if faces else None, truth)
                results[set_name][c][yaw].append(row)
                if overlays is not None:
                    import cv2

                    tag = f"{set_name.split()[0]}_{h}_yaw{yaw:+04.0f}_{c}"
                    vis = draw(img, faces, truth, f"{tag} found={row[0]}")
                    cv2.imwrite(str(overlays / f"{tag}.png"),
                                cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
    if args.mediapipe:
        from headrecon.landmarks2d import mesh_to_ibug68

        mp_points = run_mediapipe([x[2] for lst in renders.values() for x in lst])
        k = 0
        for set_name, lst in renders.items():
            for _h, yaw, _img, truth in lst:
                for c, key in (("mp-468", "plain"), ("mp-478", "refined")):
                    pts = mp_points[key][k]
                    ibug = None if pts is None else mesh_to_ibug68(pts[:468, :2])
                    results[set_name][c][yaw].append(score(ibug, truth))
                k += 1
    print(f"\nrenders {W}x{H}, f = {F:.0f} px, pitch 0, {args.heads} heads per model; "
          f"{os.cpu_count()} CPU cores")
    for set_name, res in results.items():
        print(f"\n{set_name}: detection rate by yaw (deg)")
        print(f"{'config':<9}" + "".join(f"{y:>6.0f}" for y in args.yaws) + "   all")
        for c in names:
            rows = [res[c][y] for y in args.yaws]
            rates = [np.mean([x[0] for x in rr]) for rr in rows]
            allr = np.mean([x[0] for rr in rows for x in rr])
            print(f"{c:<9}" + "".join(f"{v:>6.2f}" for v in rates) + f"{allr:>6.2f}")
            fp = sum(x[3] for rr in rows for x in rr)
            if fp:
                print(f"{'':<9}wrong faces (largest face off the head): {fp}")
        for key, label in ((1, "all 68"), (2, "inner 18-68")):
            print(f"{set_name}: iBUG-68 error / face size where detected, {label}")
            print(f"{'config':<9}" + "".join(f"{y:>6.0f}" for y in args.yaws) + "   all")
            for c in names:
                rows = [res[c][y] for y in args.yaws]
                vals = [[x[key] for x in rr if x[0]] for rr in rows]
                cells = "".join(f"{np.mean(v):>6.3f}" if v else f"{'-':>6}" for v in vals)
                flat = [x for v in vals for x in v]
                print(f"{c:<9}{cells}{np.mean(flat) if flat else np.nan:>6.3f}")
    print("\nseconds per render (detection + landmarks, median): " + ", ".join(
        f"{c} {np.median(s):.3f}" for c, s in secs.items()))
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("detection_yaw", main))
