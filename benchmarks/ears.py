"""Ear landmark accuracy: 2D detection and 3D lifting on renders, and 2D on FRL photos.

Renders (``--model``): random identities of a head model whose template carries the ear
landmarks (``synthetic-head``'s held-out test heads, or ICT-FaceKit with the procedural ear
landmarks: ``--model ict-facekit:DIR``), drawn with ``--seed`` (training used other seeds),
rendered at 640×480 (f = 1200 px, 900 mm: the ear is ~80 px tall) over a yaw grid with
random lighting, skin tone and background. Detection and lifting use the **ground-truth
camera and mesh** (this isolates the ear part), or with ``--fitted`` the camera and mesh
of :func:`headrecon.fitting.fit_image` on the render (detector landmarks; brows, eyes and
lips painted on the skin so the face detector sees a face) — then 3D errors are measured
after a rigid alignment of the fitted face to the true one (iBUG-68 landmarks), i.e. the
ear's placement relative to the face, which is what the head regressor consumes; the
depth lift (default) is compared with the rigid PnP-only lift ("3D rigid"). Reported per
yaw:

- 2D error of the detected points (mean over the points visible under the camera, px;
  and / the inter-ocular distance, here the 3D outer-eye-corner distance scaled to pixels
  at the head's depth, f · IOD / z, which does not shrink with yaw);
- 3D error of the lifted visible ear (mm, mean over its 20 points) and of the back-
  projected visible points, and of the mirrored ear (the other side) where it was mirrored.

FRL (``--frl DIR``): the 20 held-out people (``headrecon.ears.train.frl_split``); per ear
the crop is placed from the annotated points perturbed by a fixed 10 % shift and 15 %
enlargement (standing in for the fitted head's projection), then refined once as in
detection; error = mean distance of the 10 FRL points / the outer-eye-corner distance
(FRL points 18, 27).

Usage::

    .venv/bin/python benchmarks/ears.py --model ict-facekit:FaceXModel --ear-model ict
    .venv/bin/python benchmarks/ears.py --model synthetic-head --fitted --heads 4
    .venv/bin/python benchmarks/ears.py --frl ../shared/data/frl-london --ear-model frl
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

YAWS = (-60, -40, -20, -10, 0, 10, 20, 40, 60)


def _load_model(spec):
    from headrecon.ears import with_ear_landmarks
    from headrecon.io import load_ict_facekit, resolve_model

    if spec.startswith("ict-facekit:"):
        m = load_ict_facekit(spec.split(":", 1)[1])
    else:
        m = resolve_model(spec)
    if "ear_left_01" not in m.landmarks:
        m = with_ear_landmarks(m)
    return m


def _heads(args, model, g):
    """Test heads: the synthetic default's held-out individuals on the head template, or
    random identities of the model (drawn with --seed; training used other seeds)."""
    import torch

    if args.model == "synthetic-head":
        from headrecon.synthetic import default_models, head_mesh

        tests = default_models().test_heads
        for i in range(min(args.heads, len(tests))):
            yield head_mesh(tests.latents[i], "head").vertices
        return
    for _ in range(args.heads):
        c = torch.randn(model.shape.n_components, generator=g, dtype=torch.float64).numpy()
        yield model.shape.instance(c)


def _perturb_ears(model, v, spec, g):
    """The 'fitted' mesh: the true one with each ear (the model's ``ears`` region, split
    by side) turned by ``deg`` about a random axis through its centre and shifted by
    ``mm`` in a random direction: a stand-in for a fit that misplaces the ears."""
    import torch

    from headrecon.camera import axis_angle_to_matrix

    deg, mm = (float(x) for x in spec.split(","))
    ears = model.region("ears")
    cx = v[:, 0].mean()
    out = v.copy()
    for side in (1.0, -1.0):
        ids = ears[side * (v[ears, 0] - cx) > 0]
        a = torch.randn(3, generator=g, dtype=torch.float64).numpy()
        b = torch.randn(3, generator=g, dtype=torch.float64).numpy()
        R = np.asarray(axis_angle_to_matrix(a / np.linalg.norm(a) * np.radians(deg)))
        c = v[ids].mean(0)
        out[ids] = (v[ids] - c) @ R.T + c + mm * b / np.linalg.norm(b)
    return out


def renders(args) -> None:
    from headrecon.camera import Camera
    from headrecon.ears import (
        EarConfig,
        EarLandmarker,
        detect_ear_landmarks,
        ear_names,
        lift_ear_landmarks,
    )
    from headrecon.fitting import fit_image
    from headrecon.landmarks import IBUG68, IBUG_OUTER_EYE_CORNERS
    from headrecon.mesh import Mesh
    from headrecon.registration import rigid_procrustes
    from headrecon.render import Lighting, Renderer, sample_skin_tone, skin_colors
    from headrecon.render.ear_crops import random_background
    from headrecon.render.skin import face_feature_colors
    from headrecon.rng import make_generator

    model = _load_model(args.model)
    net = EarLandmarker(args.ear_model)
    g = make_generator(args.seed)
    skin = model.regions.get("skin")
    names = (ear_names("left"), ear_names("right"))
    rows: dict[int, list] = {y: [] for y in YAWS}
    t0 = time.perf_counter()
    with Renderer(640, 480) as r:
        for v in _heads(args, model, g):
            colors = skin_colors(len(v), sample_skin_tone(g), g, variation=0.04)
            if args.fitted:
                colors = face_feature_colors(v, model.landmarks, colors)
            full = Mesh(v, model.shape.faces, colors=colors)
            mesh = full.submesh(skin)[0] if skin is not None else full
            truth = np.stack([model.landmarks.subset(n).positions(v) for n in names])
            eyes = model.landmarks.subset(list(IBUG_OUTER_EYE_CORNERS)).positions(v)
            centre = v[skin].mean(0) if skin is not None else v.mean(0)
            for yaw in YAWS:
                cam = Camera.orbit(yaw, 0.0, 900.0, target=centre, focal_px=1200.0)
                res = r.render(mesh, cam, lighting=Lighting.random(g), background=(0, 0, 0))
                bg = random_background(480, 640, g)
                img = np.where(res.mask[..., None], res.color / 255.0, bg)
                img = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
                vf = _perturb_ears(model, v, args.perturb, g) if args.perturb else v
                align = None
                cam_true = cam
                if args.fitted:
                    try:
                        f = fit_image(img, model)
                    except Exception:  # noqa: BLE001 - no face: counted as a miss
                        rows[yaw].append(None)
                        continue
                    cam, vf = f.result.cameras[0], f.result.vertices[0]
                    ib = model.landmarks.subset(IBUG68)
                    align = rigid_procrustes(ib.positions(vf), ib.positions(v))
                det = detect_ear_landmarks(img, cam, model, vertices=vf, landmarker=net)
                z = cam_true.to_camera_frame(centre[None])[0, 2]
                iod_px = cam_true.fx * np.linalg.norm(eyes[0] - eyes[1]) / z
                gt2d = np.stack([cam_true.project(e).pixels for e in truth])
                if det.visible_ear is None:
                    rows[yaw].append(None)
                    continue
                lift = lift_ear_landmarks(det, cam, model, vertices=vf)
                rigid = lift_ear_landmarks(det, cam, model, vertices=vf,
                                           config=EarConfig(lift="rigid"))

                def to_true(p, align=align):
                    return p if align is None else align.apply(p)

                k = ("left", "right").index(det.visible_ear)
                vis = det.visible[k]
                e2 = np.linalg.norm(det.points[k, vis] - gt2d[k, vis], axis=1).mean()
                e3 = np.linalg.norm(to_true(lift.points[k]) - truth[k], axis=1).mean()
                er = np.linalg.norm(to_true(rigid.points[k]) - truth[k], axis=1).mean()
                eb = np.nanmean(np.linalg.norm(to_true(lift.backprojected[k, vis])
                                               - truth[k, vis], axis=1))
                e0 = np.linalg.norm(to_true(lift.fitted[k]) - truth[k], axis=1).mean()
                em = np.nan
                if lift.mirrored[1 - k]:
                    em = np.linalg.norm(to_true(lift.points[1 - k]) - truth[1 - k],
                                        axis=1).mean()
                rows[yaw].append((det.visible_ear, e2, e2 / iod_px, e3, eb, em, e0,
                                  int(det.detected.sum()), float(lift.correction_ok[k]), er))
    dt = time.perf_counter() - t0
    src = "held-out test heads" if args.model == "synthetic-head" else \
        f"random identities, seed {args.seed}"
    how = ("fitted camera + mesh (fit_image, detector landmarks); 3D after rigid "
           "alignment of the fitted face to the truth") if args.fitted \
        else "ground-truth camera + mesh"
    print(f"model {model.info.name!r}, {args.heads} heads ({src}), ear network "
          f"{net.path.name}; {how}; {dt:.0f} s")
    if args.perturb:
        print(f"fitted mesh = truth with each ear turned {args.perturb.split(',')[0]} deg "
              f"and shifted {args.perturb.split(',')[1]} mm (random axis/direction)")
    print(f"{'yaw':>5} {'ear':>6} {'2D px':>7} {'2D/IOD':>7} {'3D lift':>8} {'3D back':>8} "
          f"{'3D mirr':>8} {'3D fit':>7} {'ears det':>8} {'PnP used':>8} {'3D rigid':>8} "
          f"{'views':>6}")
    for yaw in YAWS:
        good = [x for x in rows[yaw] if x is not None]
        if not good:
            print(f"{yaw:>+5} {'none':>6}")
            continue
        sides = "/".join(sorted({x[0] for x in good}))
        a = np.array([x[1:] for x in good], dtype=float)
        print(f"{yaw:>+5} {sides:>6} {a[:, 0].mean():7.2f} {a[:, 1].mean():7.3f} "
              f"{a[:, 2].mean():8.2f} {np.nanmean(a[:, 3]):8.2f} "
              f"{(np.nanmean(a[:, 4]) if np.isfinite(a[:, 4]).any() else np.nan):8.2f} "
              f"{a[:, 5].mean():7.2f} {a[:, 6].mean():8.1f} {a[:, 7].mean():8.2f} "
              f"{a[:, 8].mean():8.2f} {len(good):>3}/{len(rows[yaw])}")
    print("3D lift = the lifted ear (PnP-corrected, then depth lift; 20 points, mm); "
          "3D back = back-projected visible points; 3D mirr = the other ear, mirrored (mm); "
          "3D fit = the fitted mesh's ear before lifting (0 with the true mesh); PnP used = "
          "fraction of visible ears whose rigid correction was applied; 3D rigid = the "
          "lift without the depth step; views = renders where an ear was lifted.")


def frl(args) -> None:
    from headrecon.ears import EarLandmarker, crop_from_points
    from headrecon.ears.train import frl_ear_points, frl_split, read_tem

    net = EarLandmarker(args.ear_model)
    _, test = frl_split(args.frl)
    errs = {"left": [], "right": []}
    for person in test:
        img, ears = frl_ear_points(args.frl, person)
        pts = read_tem(f"{args.frl}/neutral_front/{person}_03.tem")
        iod = np.linalg.norm(pts[18] - pts[27])
        for k, side in enumerate(("left", "right")):
            crop = crop_from_points(ears[k], side, shift=(0.1, -0.1), scale=1.15)
            for _ in range(2):
                pred = crop.to_image(net(crop.warp(img)[None])[0])
                crop = crop_from_points(pred, side)
            e = np.linalg.norm(pred[:10] - ears[k, :10], axis=1)
            errs[side].append(e / iod)
    print(f"FRL London, {len(test)} held-out people ({test[0]}..{test[-1]}), ear network "
          f"{net.path.name}: error / outer-eye-corner distance")
    print(f"{'ear (subject)':>14} {'mean':>7} {'median':>7} {'p90':>7}   per point (01..10)")
    for side in ("left", "right"):
        a = np.array(errs[side])
        per = " ".join(f"{x:.3f}" for x in a.mean(0))
        print(f"{side:>14} {a.mean():7.3f} {np.median(a.mean(1)):7.3f} "
              f"{np.percentile(a.mean(1), 90):7.3f}   {per}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--frl", default=None)
    ap.add_argument("--ear-model", default=None)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--fitted", action="store_true",
                    help="detect and lift with the fitted camera and mesh (fit_image)")
    ap.add_argument("--perturb", default=None,
                    help="DEG,MM: misplace the 'fitted' ears by this rotation and shift")
    args = ap.parse_args()
    if args.model:
        renders(args)
    if args.frl:
        frl(args)


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("ears", main))
