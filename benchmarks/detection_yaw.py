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

For each detector configuration (``DetectorConfig(model=...)``: ``short``, ``full``,
``auto``) the script runs ``headrecon.landmarks2d.landmarks`` on each render and reports

* detection rate: renders where the largest face returned lies on the head (its iBUG-68
  centroid within half a face size of the true one; any other detection counts as a miss
  and is listed as a false positive);
* landmark error where detected: mean distance between the detector's iBUG-68 points and
  the ground truth (the mesh's landmarks projected with the known camera, the jaw points
  1-8 and 10-17 as the silhouette-most vertices of their contour lines, what an annotator
  marks: ``headrecon.fitting.model_landmarks_2d``), divided by the face size (√ of the
  area of the true points' bounding box), over all 68 points and over the inner 51
  (18-68). At large yaw the far half of the face is hidden; its true points are still the
  projections of the hidden mesh points, so the error there measures how well the
  detector guesses them.

Usage::

    .venv/bin/python benchmarks/detection_yaw.py [--heads 3] [--overlays DIR]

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
    ap.add_argument("--heads", type=int, default=3, help="heads per model")
    ap.add_argument("--yaws", type=float, nargs="+", default=list(YAWS))
    ap.add_argument("--configs", nargs="+", default=["short", "full", "auto"],
                    choices=["short", "full", "auto"])
    ap.add_argument("--no-ict", action="store_true", help="synthetic default only")
    ap.add_argument("--overlays", default=None, help="write annotated renders here")
    ap.add_argument("--landmark-cache", default=os.environ.get("HEADRECON_CACHE"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from headrecon.camera import Camera, distance_to_fit
    from headrecon.fitting import model_landmarks_2d
    from headrecon.landmarks import IBUG68
    from headrecon.landmarks2d import DetectorConfig, landmarks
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
    configs = {c: DetectorConfig(model=c) for c in args.configs}
    # results[set][config][yaw] -> list of (detected, err68, err_inner, false_positive)
    results: dict = {}
    secs: dict[str, list[float]] = {c: [] for c in configs}
    with Renderer(W, H, supersample=3) as r:
        for set_name, heads in sets:
            g = make_generator(args.seed)
            res = results.setdefault(set_name, {c: {y: [] for y in args.yaws} for c in configs})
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
                    v = mesh.vertices
                    truth = model_landmarks_2d(model, v, cam, IBUG68)
                    size = face_size(truth)
                    tc = np.nanmean(truth, 0)
                    for c, cfg in configs.items():
                        t0 = time.perf_counter()
                        faces = landmarks(img, detector_config=cfg, cache=args.landmark_cache)
                        secs[c].append(time.perf_counter() - t0)
                        row = (False, np.nan, np.nan, False)
                        if faces:
                            det = np.asarray(faces[0].ibug68)
                            on_head = np.linalg.norm(det.mean(0) - tc) < 0.5 * size
                            if on_head:
                                e = np.linalg.norm(det - truth, axis=1) / size
                                row = (True, float(np.nanmean(e)), float(np.nanmean(e[17:])),
                                       False)
                            else:
                                row = (False, np.nan, np.nan, True)
                        res[c][yaw].append(row)
                        if overlays is not None:
                            tag = f"{set_name.split()[0]}_{h}_yaw{yaw:+04.0f}_{c}"
                            vis = draw(img, faces, truth, f"{tag} found={row[0]}")
                            import cv2

                            cv2.imwrite(str(overlays / f"{tag}.png"),
                                        cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
    print(f"\nrenders {W}x{H}, f = {F:.0f} px, pitch 0, {args.heads} heads per model; "
          f"{os.cpu_count()} CPU cores")
    for set_name, res in results.items():
        print(f"\n{set_name}: detection rate by yaw (deg)")
        print(f"{'config':<8}" + "".join(f"{y:>6.0f}" for y in args.yaws) + "   all")
        for c in configs:
            rows = [res[c][y] for y in args.yaws]
            rates = [np.mean([x[0] for x in rr]) for rr in rows]
            allr = np.mean([x[0] for rr in rows for x in rr])
            print(f"{c:<8}" + "".join(f"{v:>6.2f}" for v in rates) + f"{allr:>6.2f}")
            fp = sum(x[3] for rr in rows for x in rr)
            if fp:
                print(f"{'':<8}false positives (largest face off the head): {fp}")
        for key, label in ((1, "all 68"), (2, "inner 18-68")):
            print(f"{set_name}: iBUG-68 error / face size where detected, {label}")
            print(f"{'config':<8}" + "".join(f"{y:>6.0f}" for y in args.yaws) + "   all")
            for c in configs:
                rows = [res[c][y] for y in args.yaws]
                vals = [[x[key] for x in rr if x[0]] for rr in rows]
                cells = "".join(f"{np.mean(v):>6.3f}" if v else f"{'-':>6}" for v in vals)
                flat = [x for v in vals for x in v]
                print(f"{c:<8}{cells}{np.mean(flat) if flat else np.nan:>6.3f}")
    print("\nseconds per render (detection + landmarks, median): " + ", ".join(
        f"{c} {np.median(s):.3f}" for c, s in secs.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
