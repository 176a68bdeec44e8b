"""Full heads from the FRL London photos: how many reconstruct, and how well the predicted
head's outline and ears land on the hand-placed points (issue: full head from one image).

For each neutral-front photo (70 people, ``../shared/data/frl-london``) and each model
(``--models``, head models with ear landmarks and expressions, e.g. those written by
``benchmarks/combine_real.py --save-models``), :func:`headrecon.reconstruct` runs as
``headrecon reconstruct`` does, with the ear network ``--ear-model`` (``default``: the
packaged network fine-tuned on the FRL training people; ``synthetic``: the synthetic-only
one, which has seen no photo). Then, with the fitted camera:

* **head outline**: the predicted head with the fitted expression is rendered (mask only);
  for each hand-placed head-oval point (FRL 146–156: earlobes, beside the ears, temples,
  top of the head) the distance to the nearest pixel of the mask's outer contour, and the
  signed version (+ when the point lies outside the predicted head — hair makes the real
  outline larger than a bald head's);
* **ears**: the predicted head's ear landmarks 01–10 of each ear projected into the photo,
  against the 10 hand-placed points per ear (FRL 109–124, 185–188); both ears are scored
  when the photo is frontal;
* as a reference, the same ear error of the fitted model's own ears (before regression).

Errors are normalised by the hand-placed outer-eye-corner distance (FRL points 18 and 27,
as in ``benchmarks/ears.py``); pixels are reported too. "Reconstructed without error"
counts photos for which the pipeline returned a finite head. Every figure is given over
all photos and over the 20 people held out of the ear network's fine-tuning
(``headrecon.ears.train.frl_split``; the other 50 photos were its training data, so only
the held-out row measures the default network on unseen ears).

Run: ``.venv/bin/python -m benchmarks reconstruct_frl
--models M... [--ear-model default|synthetic]
[--regression noisy|gaussian] [--landmarker mesh|attention] [--photos 70] [--out DIR]
[--cache-dir DIR]``. Never commit its
outputs (derived from ../shared/data).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FRL = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data")) / \
    "frl-london"
OVAL = tuple(range(146, 157))


def outline_distances(mask: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unsigned, signed) distance of ``points`` (N, 2) to the outer contour of ``mask``
    (+ outside the mask)."""
    import cv2

    m = (mask > 0).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.full(len(points), np.inf), np.full(len(points), np.inf)
    c = max(contours, key=cv2.contourArea)
    d = np.array([cv2.pointPolygonTest(c, (float(x), float(y)), True) for x, y in points])
    return np.abs(d), -d  # pointPolygonTest is + inside


def main() -> None:
    from headrecon.landmarks2d.landmarker import LANDMARKER_MODELS

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--photos", type=int, default=70)
    ap.add_argument("--out", default=str(REPO / ".cache" / "bench" / "reconstruct_frl"))
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--ear-model", default="default",
                    help="ear network (headrecon.ears.EarConfig.network): default (fine-tuned "
                    "on the FRL training people), synthetic, a cache name or .onnx")
    ap.add_argument("--regression", choices=("noisy", "gaussian"), default=None,
                    help="the regression map (headrecon reconstruct --regression; default: "
                         "the regressor's, noisy where a calibration is found)")
    ap.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                    help="face mesh of the fit (headrecon reconstruct --landmarker); the "
                         "noise calibration of that landmarker is used")
    ap.add_argument("--photometric", action="store_true",
                    help="the fit's photometric stage (headrecon reconstruct --photometric), "
                         "with the noise calibration measured on such fits")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="FitConfig override of the fit (headrecon reconstruct --set)")
    args = ap.parse_args()

    from headrecon.ears import EarConfig, ensure_ear_landmarks
    from headrecon.ears.definitions import FRL_EAR_INDICES
    from headrecon.ears.train import frl_split, read_tem
    from headrecon.fitting import pipeline_fit_config
    from headrecon.io import resolve_model
    from headrecon.landmarks2d import LandmarkerConfig, load_image
    from headrecon.reconstruct import cached_regressor, reconstruct
    from headrecon.reconstruct.noise import observation_key
    from headrecon.render import Renderer

    photos = sorted((FRL / "neutral_front").glob("*_03.jpg"))[: args.photos]
    if not photos:
        raise SystemExit(f"no photos under {FRL / 'neutral_front'}")
    _, held_out = frl_split(FRL)
    ear_config = EarConfig(network=args.ear_model)
    lcfg = LandmarkerConfig(model=args.landmarker)
    fcfg = pipeline_fit_config(photometric=args.photometric, overrides=args.set)
    report = {"photos": len(photos), "normaliser": "outer-eye-corner distance (FRL 18-27)",
              "ear_model": args.ear_model, "regression": args.regression or "default",
              "landmarker": lcfg.points_key, "fit_key": observation_key(lcfg, fcfg),
              "ear_network_held_out_people": list(held_out),
              "models": {}}
    for spec in args.models:
        model = ensure_ear_landmarks(resolve_model(spec, args.cache_dir))
        name = model.info.name
        reg = cached_regressor(model, cache=args.cache_dir,
                               detector=observation_key(lcfg, fcfg))
        ear_names = {s: [f"ear_{s}_{i:02d}" for i in range(1, 11)] for s in ("left", "right")}
        ok, oval, oval_signed, ears, ears_fit, oval_px, ears_px, fails = ([] for _ in range(8))
        renderer = None
        for k, photo in enumerate(photos):
            pts = read_tem(photo.with_suffix(".tem"))
            eye = float(np.linalg.norm(pts[18] - pts[27]))
            img = load_image(photo)
            try:
                rec = reconstruct(img, model, regressor=reg, cache=args.cache_dir,
                                  name=photo.name, ear_config=ear_config,
                                  landmarker_config=lcfg, method=args.regression,
                                  fit_config=fcfg)
            except Exception as e:  # noqa: BLE001 - counted and reported
                fails.append(f"{photo.name}: {e}")
                continue
            if not np.isfinite(rec.head.vertices).all():
                fails.append(f"{photo.name}: non-finite head")
                continue
            ok.append(photo.name)
            h, w = img.shape[:2]
            if renderer is None or renderer.width != w or renderer.height != h:
                if renderer is not None:
                    renderer.close()
                renderer = Renderer(w, h)
            res = renderer.render(rec.head_expression, rec.camera)
            d, sd = outline_distances(res.mask, pts[list(OVAL)])
            oval.append(d / eye)
            oval_signed.append(sd / eye)
            oval_px.append(d)
            per_side, per_side_fit, per_px = [], [], []
            for side in ("left", "right"):
                truth = pts[list(FRL_EAR_INDICES[side])]
                lm = model.landmarks.subset(ear_names[side])
                p, _ = rec.camera.project(lm.positions(rec.head_expression.vertices))
                q, _ = rec.camera.project(lm.positions(rec.fitted.vertices))
                e = np.linalg.norm(p - truth, axis=1)
                per_side.append(e / eye)
                per_px.append(e)
                per_side_fit.append(np.linalg.norm(q - truth, axis=1) / eye)
            ears.append(per_side)
            ears_px.append(per_px)
            ears_fit.append(per_side_fit)
            print(f"  {name} {k + 1}/{len(photos)} {photo.name}: oval {np.mean(d) / eye:.3f}, "
                  f"ears {np.mean(per_side):.3f} (fit {np.mean(per_side_fit):.3f}), "
                  f"{rec.ear_source}", flush=True)
        if renderer is not None:
            renderer.close()
        held = np.array([p.split("_")[0] in held_out for p in ok], dtype=bool)
        n_held = sum(p.name.split("_")[0] in held_out for p in photos)
        arrays = [np.array(a) for a in (oval, oval_signed, ears, ears_fit, oval_px, ears_px)]
        for key, sel, total in (("", np.ones(len(ok), bool), len(photos)),
                                (" held-out", held, n_held)):
            row = {"reconstructed": int(sel.sum()), "photos": total,
                   "fraction_reconstructed": float(sel.sum()) / max(total, 1)}
            if not key:
                row["failed"] = fails
            if sel.any():
                o, osg, e, ef, opx, epx = (a[sel] for a in arrays)
                row.update(
                    oval_mean=float(o.mean()), oval_median=float(np.median(o)),
                    oval_signed_mean=float(osg.mean()),
                    oval_per_point=o.mean(0).tolist(), oval_px_mean=float(opx.mean()),
                    ears_mean=float(e.mean()),
                    ears_left_mean=float(e[:, 0].mean()), ears_right_mean=float(e[:, 1].mean()),
                    ears_px_mean=float(epx.mean()),
                    ears_fitted_model_mean=float(ef.mean()),
                )
            report["models"][name + key] = row
    out = Path(args.out)
    from headrecon.atomic import atomic_write_text

    atomic_write_text(out / "reconstruct_frl.json", json.dumps(report, indent=1) + "\n")
    print(f"\nFRL London, {len(photos)} neutral photos (ear network {args.ear_model!r}; "
          f"'held-out': the {len(held_out)} people {held_out[0]}..{held_out[-1]} it was not "
          f"fine-tuned on); errors / outer-eye-corner distance")
    print(f"{'model':<30}{'recon':>8}{'oval':>8}{'signed':>8}{'oval px':>9}{'ears':>8}"
          f"{'ear L':>8}{'ear R':>8}{'ears px':>9}{'fit ears':>9}")
    for n, r in report["models"].items():
        if not r["reconstructed"]:
            print(f"{n:<30}{r['reconstructed']:>4}/{r['photos']:<3}  (none)")
            continue
        print(f"{n:<30}{r['reconstructed']:>4}/{r['photos']:<3}{r['oval_mean']:>8.3f}"
              f"{r['oval_signed_mean']:>8.3f}{r['oval_px_mean']:>9.1f}{r['ears_mean']:>8.3f}"
              f"{r['ears_left_mean']:>8.3f}{r['ears_right_mean']:>8.3f}{r['ears_px_mean']:>9.1f}"
              f"{r['ears_fitted_model_mean']:>9.3f}")
    print(f"wrote {out / 'reconstruct_frl.json'}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("reconstruct_frl", main))
