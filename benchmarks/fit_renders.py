"""Fitting accuracy on renders with known parameters.

For each model, heads with random expressions (1-3 blendshapes, weights U(0.3, 1)), skin
tones and lighting, rendered with headrecon.render (pyrender) at yaw -20..+20 deg
(pitch 0), 640x480, focal 960 px, with brows, eyes and lips painted on the skin at the
head's landmarks (``headrecon.render.skin.face_feature_colors``, as a scan's texture
shows them); the fitter starts from a focal 10 % too long. The heads:

* synthetic default: its **held-out test heads** on the face template (people neither
  model was built from, with the population's per-person detail), so the oracle is not 0;
* ICT-FaceKit: random identities of the full model (N(0, I), 100 modes) fitted with the
  model **truncated to its first ``--ict-fit-components`` modes** (default 50), so the
  truth lies outside the fitting model's span and the oracle is not 0.

Two landmark schemes (``--landmarks``), each from two sources:

* ``ibug68``: the model's iBUG-68 landmarks; ``gt``: projected from the known mesh with
  the known camera, the jaw points as the silhouette vertices of their contour lines
  (what an annotator marks; :func:`headrecon.fitting.model_landmarks_2d`); ``det``: the
  detector's iBUG-68 on the render;
* ``dense``: the detector's 468 face-mesh points through the model's dense
  correspondence (:func:`headrecon.fitting.dense.dense_map_for`, with its measured
  per-point covariances); ``gt``: the map's points projected from the known mesh;
  ``det``: the detector's 468 points on the render.

``gt`` measures fitting error alone, ``det`` landmark error plus fitting error. The
dense maps were refined on renders of other samples (other seeds) than these.

Figures: pose error (geodesic angle between fitted and true head rotations, deg);
face-region shape error (mean per-vertex distance in mm over the model's narrow face
region, after similarity alignment, Umeyama 1991) of the fit and, as the floor, of the
**oracle** (the ground truth projected onto the fitted model's span — identity plus
expressions — by least squares after the same alignment: the best the model can do) and
of the mean shape (the baseline); expression
recovery: RMSE of the blendshape weights, their Pearson correlation over all frames, and
the expression part's vertex error (mean distance between Σ w_fit b and Σ w_true b over
the face region, mm).

Models: the synthetic default's face model with its face expressions
(``headrecon.synthetic.default_models()``; the procedural test face of
``tests/fitting/_face.py`` stands in where that package is missing, and the table says
so) and ICT-FaceKit with its 53 ARKit expressions (the native import cached by the io
tests, or ``--ict``).

Run: ``.venv/bin/python benchmarks/fit_renders.py [--heads 2] [--landmarks dense,ibug68]
[--landmarker mesh|attention]``
(ICT-FaceKit is unpacked from ``../shared/data`` into ``.cache/benchmarks`` on first use).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import os
import sys

import numpy as np

import _data
import _fitconfig


def out_face_size(y: np.ndarray) -> float:
    """√ of the area of the landmarks' bounding box (the fitter's face size), pixels."""
    ext = y.max(0) - y.min(0)
    return float(np.sqrt(max(ext[0] * ext[1], 1e-6)))


def similarity_align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` moved by the least-squares similarity onto ``dst`` (Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a ** 2).sum()
    return s * a @ R.T + md


def face_ids(model) -> np.ndarray:
    for r in ("ict_narrow_face", "face"):
        if r in model.regions:
            return np.asarray(model.regions[r])
    return np.arange(model.n_vertices)


def _random_expression(names, g) -> dict:
    from headrecon.rng import uniform

    u = uniform((1 + 2 * len(names),), g)
    k = 1 + int(u[0] * 3) % 3
    pick = np.argsort(u[1:1 + len(names)])[:k]
    return {names[i]: float(0.3 + 0.7 * u[1 + len(names) + j]) for j, i in enumerate(pick)}


def synthetic_heads(d, n, g, first=0):
    """(mesh, expression weights) of held-out test heads ``first .. first + n - 1`` on the
    face template, each with a random expression."""
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors

    names = d.face_expressions().names
    t = d.template("face")
    for i in range(first, min(first + n, len(d.test_heads))):
        w = _random_expression(names, g)
        mesh = d.test_head_mesh(i, "face", expression_weights=w)
        c = face_feature_colors(mesh.vertices, t.landmarks,
                                skin_colors(mesh.n_vertices, sample_skin_tone(g)))
        yield mesh.with_colors(c), w


def model_heads(model, n, g):
    """(mesh, expression weights) of n random identities of ``model``, painted."""
    from headrecon.render import model_samples
    from headrecon.render.skin import face_feature_colors

    for s in model_samples(model, n, expressions="random", generator=g):
        c = face_feature_colors(s.mesh.vertices, model.landmarks, s.mesh.colors)
        yield s.mesh.with_colors(c), dict(s.expression)


def load_models(args):
    """(name, fitting model, heads(n, g) generator function, model of the dense map)."""
    from headrecon.io import load_model

    out = []
    from headrecon.synthetic import default_models

    if "synthetic" in args.models.split(","):
        d = default_models()
        face = d.face_model
        if face.expressions is None:
            face = face.replace(expressions=d.face_expressions())
        out.append(("synthetic-face (held-out heads)", face,
                    lambda n, g, d=d: synthetic_heads(d, n, g, args.first_head), face))
    full = None
    if "ict" in args.models.split(","):
        full = load_model(args.ict) if args.ict else _data.ict_model()
    if full is not None:
        k = min(args.ict_fit_components, full.shape.n_components)
        fitm = full.replace(shape=full.shape.truncate(k))
        out.append((f"ICT-FaceKit (fit {k} of {full.shape.n_components} modes)", fitm,
                    lambda n, g, full=full: model_heads(full, n, g), full))
    elif "ict" in args.models.split(","):
        print("ICT-FaceKit: ../shared/data/ict-facekit missing (or --ict), skipped")
    return out


def with_error_modes(model, dmap, args):
    """``dmap`` with ``args.error_modes`` detector-error modes measured on calibration
    renders of ``model`` (:mod:`headrecon.render.calibration`, its default seed)."""
    from headrecon.fitting.dense import error_modes, error_variance_shares
    from headrecon.render.calibration import (
        CalibrationConfig,
        calibration_iter,
        calibration_observations,
    )

    cfg = CalibrationConfig(n_renders=args.error_renders)
    obs = calibration_observations(calibration_iter(model, cfg, dense_map=dmap,
                                                    cache=args.landmark_cache))
    out = error_modes(dmap, obs, args.error_modes)
    share = ", ".join(f"{k}: {100 * v:.0f} %" for k, v in error_variance_shares(dmap, obs).items())
    n = int(np.isfinite(obs.points[:, dmap.point_ids]).all((1, 2)).sum())
    print(f"{model.info.name}: {args.error_modes} error modes from {n} of "
          f"{args.error_renders} calibration renders (seed {cfg.seed}); share of the "
          f"detector error variance in the first k directions: {share}")
    return out


def learned_correction(model, dmap, lcfg, vcfg, n, metric, cache):
    """The fit correction of ``model``'s fits with ``vcfg`` on ``lcfg``'s detections,
    learned on ``n`` calibration renders (cached)."""
    from tqdm import tqdm

    from benchmarks.experiments.fit_correction import (
        build_correction,
        correction_data,
        learn_correction,
    )
    from headrecon.reconstruct.noise import observation_key
    from headrecon.render.calibration import CalibrationConfig, calibration_iter

    key = observation_key(lcfg, vcfg)

    def learn():
        cal = CalibrationConfig(n_renders=n, landmarker=lcfg)
        with tqdm(total=n, desc=f"correction renders ({model.info.name})") as bar:
            data = correction_data(model, calibration_iter(model, cal, dense_map=dmap,
                                                           cache=cache),
                                   fit_config=vcfg, dense_map=dmap,
                                   progress=lambda k: bar.update(1))
        return learn_correction(data, model_digest=model.digest(), fit_key=key,
                                expression_names=tuple(model.expression_names),
                                metric=metric, source=f"{n} calibration renders (seed "
                                f"{cal.seed})")

    # the artifact store: keyed by the model's source id, the fits' key and the renders
    corr = build_correction(model, key, learn, cache, settings={"n_renders": n})
    h = corr.heldout
    print(f"{model.info.name}: fit correction from {corr.n_renders} renders, ridges "
          f"{corr.ridges}; cross-validated on them: pose {h['pose_deg'][0]:.2f} -> "
          f"{h['pose_deg'][1]:.2f} deg, face coefficient error {h['coefficients'][0]:.2f} "
          f"-> {h['coefficients'][1]:.2f} mm RMS")
    return corr


def main() -> None:
    from headrecon.landmarks2d.landmarker import LANDMARKER_MODELS

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--heads", type=int, default=2, help="identities per model")
    ap.add_argument("--first-head", type=int, default=0,
                    help="first synthetic test head (a validation set: e.g. 4, with --seed 1)")
    ap.add_argument("--yaws", default="-20,-10,0,10,20")
    ap.add_argument("--ict", default=None, help="native ICT-FaceKit .npz")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--ict-fit-components", type=int, default=50,
                    help="identity modes of the ICT model that is fitted (renders use all)")
    ap.add_argument("--landmark-cache", default=os.environ.get("HEADRECON_CACHE"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                    help="face mesh network of the detections (LandmarkerConfig.model; "
                         "default mesh, the default of reconstruct; headrecon fit's default "
                         "is attention)")
    ap.add_argument("--map-landmarker", choices=LANDMARKER_MODELS, default=None,
                    help="use the dense maps refined on this face mesh's detections "
                         "(default: --landmarker's; committed for both)")
    ap.add_argument("--models", default="synthetic,ict",
                    help="models to run, comma-separated (synthetic, ict)")
    ap.add_argument("--dense-jaw", type=int, default=0,
                    help="1: dense targets swap the face-oval points for the dynamic iBUG jaw "
                         "contour (headrecon.fitting.image.dense_target); 0: all mesh points")
    ap.add_argument("--dense-points", default="all", choices=("all", "features"))
    ap.add_argument("--error-modes", type=int, default=0, metavar="K",
                    help="give the dense maps K correlated detector-error modes "
                         "(headrecon.fitting.dense.error_modes) measured on --error-renders "
                         "calibration renders of each model (seed 1217, the maps' own); 0: "
                         "the maps as they are")
    ap.add_argument("--error-renders", type=int, default=100)
    ap.add_argument("--landmarks", default="dense,ibug68",
                    help="landmark schemes to run, comma-separated (dense, ibug68)")
    ap.add_argument("--variant", action="append", default=[], metavar="FIELD=VALUE[,...]",
                    help="also fit every target with the config plus these overrides "
                         "(repeatable; rows tagged [FIELD=VALUE,...]): variants compared on "
                         "the same renders and detections")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help=_fitconfig.HELP)
    ap.add_argument("--known-expression", action="store_true",
                    help="also fit every target with the true expression held (rows tagged "
                         "[known expression]: the model's mean carries the render's "
                         "blendshape offsets and the fit has no expression unknowns): how "
                         "much of the error is identity-expression confusion")
    ap.add_argument("--correction-renders", type=int, default=0, metavar="N",
                    help="also score every detector fit corrected by a fit correction "
                         "(benchmarks/experiments/fit_correction.py) learned on N calibration "
                         "renders of the fitting model's own samples "
                         "(headrecon.render.calibration, seed 1217: other heads and poses "
                         "than these renders), fitted with "
                         "the same settings; rows tagged +corr; an artifact of the cache's "
                         "store per model, settings and N (kind fit-correction)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    import torch

    from headrecon.camera import Camera, matrix_to_axis_angle
    from headrecon.fitting import FitConfig, FitTarget, fit, model_landmarks_2d
    from headrecon.fitting.dense import dense_map_for
    from headrecon.fitting.image import dense_target
    from headrecon.landmarks import IBUG68
    from headrecon.landmarks2d import LandmarkerConfig, landmarks
    from headrecon.morphable import MorphableModel
    from headrecon.render import Lighting, Renderer
    from headrecon.rng import make_generator

    lcfg = LandmarkerConfig(model=args.landmarker)

    yaws = [float(y) for y in args.yaws.split(",")]
    W, H, F = 640, 480, 960.0
    over = {} if args.iterations is None else {"iterations": args.iterations}
    over.update(_fitconfig.overrides(args.set, ap))
    cfg = FitConfig(focal_px=1.1 * F, **over)
    if over:
        print(f"FitConfig overrides: {over}")
    configs = {"": cfg}
    for v in args.variant:
        extra = _fitconfig.overrides([x for x in v.split(",") if x], ap)
        configs[f" [{v}]"] = dataclasses.replace(cfg, **extra)
    known = " [known expression]"
    if args.known_expression:
        configs[known] = cfg
    rows = []
    with Renderer(W, H, supersample=3) as r:
        schemes = [x for x in args.landmarks.split(",") if x]
        for name, model, heads, map_model in load_models(args):
            g = make_generator(args.seed)
            map_key = LandmarkerConfig(model=args.map_landmarker or args.landmarker).points_key
            dmap = (dense_map_for(map_model, detector=map_key) if "dense" in schemes
                    else None)
            if dmap is not None and dmap.detector != map_key:
                raise SystemExit(f"{name}: no dense map refined on {map_key!r} detections; "
                                 f"run `headrecon models dense-map MODEL --landmarker "
                                 f"{args.map_landmarker or args.landmarker}` first")
            if dmap is not None and args.error_modes:
                dmap = with_error_modes(map_model, dmap, args)
            if dmap is not None:
                print(f"{name}: dense map {dmap.source} (refined on {dmap.detector!r} "
                      f"detections), {len(dmap.point_ids)} of 468 points")
            layer = MorphableModel(model)
            fid = face_ids(model)
            names = model.expression_names
            Bexp = model.expressions.offsets if model.expressions is not None else None
            A = layer.basis_t.double().numpy().T  # (3V, P)
            A_face = A.reshape(model.n_vertices, 3, -1)[fid].reshape(-1, A.shape[1])
            mean_face = model.shape.mean[fid]
            res_by_src: dict[str, list] = {f"{sc}/{src}{tag}": [] for sc in schemes
                                           for src in ("gt", "det") for tag in configs}
            corrections = {}
            if args.correction_renders and dmap is not None:
                # the metric: the face rows' Gram matrix (coefficient error -> mm^2 / vertex)
                metric = A_face.T @ A_face / len(fid)
                for tag, vcfg in configs.items():
                    if tag == known:
                        continue
                    corrections[tag] = learned_correction(model, dmap, lcfg, vcfg,
                                                          args.correction_renders, metric,
                                                          args.landmark_cache)
                    res_by_src[f"dense/det{tag} +corr"] = []
            for mesh, expression in heads(args.heads, g):
                v_true = mesh.vertices
                w_true = np.array([expression.get(n, 0.0) for n in names])
                fv = v_true[fid]
                centre = (fv.max(0) + fv.min(0)) / 2
                radius = float(np.linalg.norm(fv - centre, axis=1).max())
                from headrecon.camera import distance_to_fit

                dist = distance_to_fit(radius, F, H, 0.8)
                # oracle: least squares onto the span after similarity alignment
                coef, *_ = np.linalg.lstsq(A_face, (fv - mean_face).reshape(-1), rcond=None)
                oracle = (mean_face.reshape(-1) + A_face @ coef).reshape(-1, 3)
                oracle_err = np.linalg.norm(similarity_align(oracle, fv) - fv, axis=1).mean()
                mean_err = np.linalg.norm(similarity_align(mean_face, fv) - fv, axis=1).mean()
                layer_known = None
                if args.known_expression:
                    held = model.instance(np.zeros(model.shape.n_components),
                                          w_true if Bexp is not None else None)
                    layer_known = MorphableModel(model.replace(
                        shape=dataclasses.replace(model.shape, mean=held), expressions=None))
                for yaw in yaws:
                    cam = Camera.orbit(yaw, 0.0, dist, centre, F, W, H)
                    img = r.render(mesh, cam, lighting=Lighting.random(g)).color
                    gt68 = model_landmarks_2d(model, v_true, cam, IBUG68)
                    faces = landmarks(img, landmarker_config=lcfg, cache=args.landmark_cache)
                    srcs = {}
                    if "ibug68" in schemes:
                        srcs["ibug68/gt"] = (FitTarget(gt68, image=img), None)
                        if faces:
                            srcs["ibug68/det"] = (
                                FitTarget(np.asarray(faces[0].ibug68), image=img), None)
                    if dmap is not None:
                        pts = np.full((468, 2), np.nan)
                        pts[dmap.point_ids] = cam.project(dmap.positions(v_true))[0]
                        if faces:  # the detector's face size for the gt covariances too
                            pts_all = np.asarray(faces[0].points)[:, :2].copy()
                            pts_all[dmap.point_ids] = pts[dmap.point_ids]
                        else:
                            pts_all = np.where(np.isnan(pts), np.nanmean(pts, 0), pts)
                        srcs["dense/gt"] = (dense_target(pts_all, dmap, img, jaw=gt68[:17],
                                                         jaw_contour=bool(args.dense_jaw),
                                                         points=args.dense_points),
                                            dmap.landmarks())
                        if faces:
                            srcs["dense/det"] = (dense_target(faces[0], dmap, img,
                                                              jaw_contour=bool(args.dense_jaw),
                                                         points=args.dense_points),
                                                 dmap.landmarks())
                    for (src0, (target, extra)), (tag, vcfg) in itertools.product(
                            srcs.items(), configs.items()):
                        y = target.landmarks
                        fitted = fit(layer_known if tag == known else layer, target,
                                     config=vcfg, landmarks=extra)
                        scored = [(src0 + tag, fitted)]
                        if src0 == "dense/det" and tag in corrections:  # the same fit, corrected
                            scored.append((src0 + tag + " +corr",
                                           corrections[tag].apply(fitted, model)))
                        for src, out in scored:
                            Rf = out.cameras[0].R
                            rvec = np.degrees(np.asarray(matrix_to_axis_angle(Rf @ cam.R.T)))
                            pose = float(np.linalg.norm(rvec))
                            vf = out.vertices[0][fid]
                            shape = np.linalg.norm(similarity_align(vf, fv) - fv, axis=1).mean()
                            w_fit = w_true if tag == known else out.expression[0]
                            if Bexp is not None and len(names):
                                dexp = np.einsum("e,evd->vd", w_fit - w_true, Bexp[:, fid])
                                expr_v = np.linalg.norm(dexp, axis=1).mean()
                            else:
                                expr_v = np.nan
                            res_by_src[src].append(dict(
                                yaw=yaw, pose=pose, rvec=rvec, shape=shape,
                                lm_err=((y - gt68) / out_face_size(y)) if src0 == "ibug68/det"
                                else None, oracle=oracle_err,
                                mean=mean_err,
                                w_fit=w_fit, w_true=w_true, expr_v=expr_v))
            for src, lst in res_by_src.items():
                if not lst:
                    rows.append((name, src, 0, None))
                    continue
                rows.append((name, src, len(lst), lst))
    print(f"renders {W}x{H}, f={F:.0f} px (fit starts at {1.1 * F:.0f}), yaws {yaws}, "
          f"{args.heads} heads per model, random expressions, skin and lighting")
    hdr = (f"{'model':<28}{'landmarks':>11}{'n':>4}{'pose deg':>16}{'shape mm':>16}{'oracle':>8}"
           f"{'mean shp':>9}{'w RMSE':>8}{'w corr':>7}{'expr mm':>8}")
    print(hdr)
    for name, src, n, lst in rows:
        if not lst:
            print(f"{name[:27]:<28}{src:>11}{0:>4}   (detector found no face)")
            continue
        pose = np.array([x["pose"] for x in lst])
        shape = np.array([x["shape"] for x in lst])
        wf = np.concatenate([x["w_fit"] for x in lst])
        wt = np.concatenate([x["w_true"] for x in lst])
        rmse = float(np.sqrt(((wf - wt) ** 2).mean())) if wf.size else np.nan
        corr = float(np.corrcoef(wf, wt)[0, 1]) if wf.size and wf.std() > 0 else np.nan
        print(f"{name[:27]:<28}{src:>11}{n:>4}{pose.mean():>8.2f} ±{pose.std():5.2f}"
              f"{shape.mean():>8.2f} ±{shape.std():5.2f}"
              f"{np.mean([x['oracle'] for x in lst]):>8.3f}"
              f"{np.mean([x['mean'] for x in lst]):>9.2f}{rmse:>8.3f}{corr:>7.2f}"
              f"{np.nanmean([x['expr_v'] for x in lst]):>8.2f}")
        mean_shape = np.mean([x["mean"] for x in lst])
        print(f"{'':<32}face shape / mean shape: {shape.mean() / mean_shape:.2f}")
        by_yaw = {y: np.mean([x["pose"] for x in lst if x["yaw"] == y]) for y in yaws}
        print(f"{'':<32}pose by yaw: " + ", ".join(f"{y:+.0f}: {v:.2f}"
                                                    for y, v in by_yaw.items()))
        rv = np.mean([x["rvec"] for x in lst], 0)
        print(f"{'':<32}mean rotation error about camera x (pitch) / y / z: "
              f"{rv[0]:+.2f} / {rv[1]:+.2f} / {rv[2]:+.2f} deg")
        if src == "ibug68/det":
            e = np.stack([x["lm_err"] for x in lst])  # (n, 68, 2) / face size
            mean_e = e.mean(0)
            norm = np.linalg.norm(mean_e, axis=1)
            print(f"{'':<32}detector - model landmarks, mean |error| / face size "
                  f"{np.linalg.norm(e, axis=2).mean():.3f}")
            for label, ids in (("jaw 1-17", np.arange(17)), ("inner 18-68", np.arange(17, 68))):
                worst = ids[np.argsort(-norm[ids])[:6]]
                print(f"{'':<32}  largest mean offsets (x, y), {label}: "
                      + ", ".join(f"{IBUG68[k]} ({mean_e[k, 0]:+.3f}, {mean_e[k, 1]:+.3f})"
                                  for k in worst))
    _ = torch


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("fit_renders", main))
