"""3D landmark error of :func:`headrecon.render.scan_landmarks` on scans with ground truth.

Scans:

* ``synthetic``: held-out test heads of the synthetic default
  (:func:`headrecon.synthetic.default_models`) on its dense ``test`` template (26,001
  vertices: another topology and resolution than the 5,761-vertex ``synthetic-head``
  model whose dense map and ear prior are used), the true landmarks being that template's
  ``ibug01..68`` and ``ear_*_01..20``;
* ``ict``: random identities of ICT-FaceKit (N(0, I)) when ``../shared/data`` has it, its
  68 iBUG vertices and its procedural ear landmarks
  (:func:`headrecon.ears.with_ear_landmarks`) as the truth.

Each scan gets a skin tone (:mod:`headrecon.render.skin`, eyebrows, eyes and lips painted
at its landmarks) or none (``--untextured``: rendered light grey), and a random pose:
a rotation uniform over SO(3) (any orientation, upside down included), a scale in
[0.85, 1.15] and a translation of N(0, 200 mm) per axis. Errors are 3D distances in the
scan's mm between the found and the true landmark; the detection rate counts scans with
``detected``. Printed: iBUG-68 (all, jaw 1-17, inner 18-68) and ear median / p90, the
detection rate and seconds per scan.

Usage::

    .venv/bin/python benchmarks/scan_landmarks.py [--models synthetic,ict] [--n 8]
        [--untextured] [--convention model|detector] [--seed 0]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time

import numpy as np


def random_pose(g):
    """(R (3, 3), scale, t (3,)) from a torch.Generator: R uniform on SO(3)."""
    from headrecon.rng import standard_normal, uniform

    q = standard_normal((4,), g)
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    s = float(0.85 + 0.3 * uniform((1,), g)[0])
    t = 200.0 * standard_normal((3,), g)
    return R, s, t


def synthetic_scans(n, g, untextured):
    """(name, vertices, faces, colors uint8 | None, truth {name: (3,)}) in the model frame."""
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors
    from headrecon.synthetic import default_models

    d = default_models()
    t = d.template("test")
    for i in range(min(n, len(d.test_heads))):
        mesh = d.test_head_mesh(i, "test")
        v = mesh.vertices
        col = None
        if not untextured:
            c = face_feature_colors(v, t.landmarks, skin_colors(len(v), sample_skin_tone(g)))
            col = np.rint(255 * c).astype(np.uint8)
        truth = dict(zip(t.landmarks.names, t.landmarks.positions(v), strict=True))
        yield f"test head {i}", v, mesh.faces, col, truth


def ict_scans(model, n, g, untextured):
    from headrecon.render import model_samples
    from headrecon.render.skin import face_feature_colors

    lm = model.landmarks
    skin = model.regions.get("skin")
    for i, s in enumerate(model_samples(model, n, generator=g)):
        v, f = s.mesh.vertices, s.mesh.faces
        if skin is not None:  # the outer surface only (no eyeballs, teeth, mouth socket)
            keep = np.zeros(len(v), bool)
            keep[skin] = True
            f = f[keep[f].all(1)]
        col = None
        if not untextured:
            c = face_feature_colors(v, lm, s.mesh.colors)
            col = np.rint(255 * c).astype(np.uint8)
        truth = dict(zip(lm.names, lm.positions(v), strict=True))
        yield f"ICT sample {i}", v, f, col, truth


def run(label, scans, model, args, cfg):
    from headrecon.landmarks import IBUG68
    from headrecon.render.scan_landmarks import scan_landmarks
    from headrecon.rng import make_generator

    gp = make_generator(args.seed + 1)
    err = {"ibug": [], "jaw": [], "inner": [], "ear": []}
    found, total, secs = 0, 0, []
    for name, v, f, col, truth in scans:
        R, s, t = random_pose(gp)
        vs = s * v @ R.T + t
        true = {k: s * R @ p + t for k, p in truth.items()}
        t0 = time.perf_counter()
        res = scan_landmarks(vs, f, col, model=model if args.convention == "model" else None,
                             config=cfg)
        secs.append(time.perf_counter() - t0)
        total += 1
        found += res.detected
        e = {k: float(np.linalg.norm(res.points[k] - true[k])) for k in res.points
             if k in true}
        ib = [e[k] for k in IBUG68 if k in e]
        err["ibug"] += ib
        err["jaw"] += [e[k] for k in IBUG68[:17] if k in e]
        err["inner"] += [e[k] for k in IBUG68[17:] if k in e]
        ears = [x for k, x in e.items() if k.startswith("ear_")]
        err["ear"] += ears
        print(f"  {name}: detected {res.detected} {res.reason} | iBUG median "
              f"{np.median(ib) if ib else float('nan'):.2f} mm ({len(ib)}), ears "
              f"{np.median(ears) if ears else float('nan'):.2f} mm ({len(ears)}), "
              f"{secs[-1]:.1f} s", flush=True)
    print(f"{label}: detection rate {found}/{total} = {found / max(total, 1):.2f}; "
          f"{np.median(secs):.1f} s per scan (median)")
    for k, title in (("ibug", "iBUG-68"), ("jaw", "  jaw 1-17"), ("inner", "  inner 18-68"),
                     ("ear", "ears (40)")):
        x = np.asarray(err[k])
        if len(x):
            print(f"  {title:14s} median {np.median(x):6.2f} mm  p90 "
                  f"{np.percentile(x, 90):6.2f} mm  (n = {len(x)})")
        else:
            print(f"  {title:14s} none found")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="synthetic,ict")
    ap.add_argument("--n", type=int, default=8, help="scans per model")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--untextured", action="store_true", help="no colours (light grey)")
    ap.add_argument("--convention", choices=("model", "detector"), default="model",
                    help="correct the iBUG points to the model's landmarks through its "
                         "dense map (default) or keep the detector's")
    ap.add_argument("--no-ears", action="store_true")
    ap.add_argument("--contour-max-yaw", type=float, default=None)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from headrecon.io import resolve_model
    from headrecon.render.scan_landmarks import ScanLandmarkConfig
    from headrecon.rng import make_generator

    kw = {}
    if args.contour_max_yaw is not None:
        kw["contour_max_yaw_deg"] = args.contour_max_yaw
    cfg = ScanLandmarkConfig(ears=not args.no_ears, **kw)
    print(f"scan landmarks: {args.n} scans per model, seed {args.seed}, "
          f"{'untextured' if args.untextured else 'skin colours'}, convention "
          f"{args.convention}, {os.cpu_count()} CPU cores")
    models = args.models.split(",")
    if "synthetic" in models:
        g = make_generator(args.seed)
        run("synthetic default (test heads, test template)",
            synthetic_scans(args.n, g, args.untextured), resolve_model("synthetic-head"),
            args, cfg)
    if "ict" in models:
        from headrecon.ears import with_ear_landmarks

        import _data  # benchmarks/_data.py (the script's folder is on sys.path)

        ict = _data.ict_model()
        if ict is None:
            print("ICT-FaceKit: ../shared/data/ict-facekit missing, skipped")
        else:
            ict = with_ear_landmarks(ict)
            g = make_generator(args.seed)
            run("ICT-FaceKit samples", ict_scans(ict, args.n, g, args.untextured), ict,
                args, cfg)
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("scan_landmarks", main))
