"""Full heads from the FRL London photos: how many reconstruct, and how well the predicted
head's outline and ears land on the hand-placed points (issue: full head from one image).

For each neutral-front photo (70 people, ``../shared/data/frl-london``) and each model
(``--models``, head models with ear landmarks and expressions, e.g. those written by
``benchmarks/combine_real.py --save-models``), :func:`headrecon.reconstruct` runs as
``headrecon reconstruct`` does (the default, synthetic-only ear network, so no photo was
seen in training). Then, with the fitted camera:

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
counts photos for which the pipeline returned a finite head.

Run: ``OPENBLAS_NUM_THREADS=1 PYOPENGL_PLATFORM=egl .venv/bin/python
benchmarks/reconstruct_frl.py --models M... [--photos 70] [--out DIR]``. Never commit its
outputs (derived from ../shared/data).
"""

from __future__ import annotations

import argparse
import json
import os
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
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--photos", type=int, default=70)
    ap.add_argument("--out", default=str(REPO / ".cache" / "bench" / "reconstruct_frl"))
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()

    from headrecon.cli.ears import _ensure_ears
    from headrecon.ears.definitions import FRL_EAR_INDICES
    from headrecon.ears.train import read_tem
    from headrecon.io import resolve_model
    from headrecon.landmarks2d import load_image
    from headrecon.reconstruct import cached_regressor, reconstruct
    from headrecon.render import Renderer

    photos = sorted((FRL / "neutral_front").glob("*_03.jpg"))[: args.photos]
    if not photos:
        raise SystemExit(f"no photos under {FRL / 'neutral_front'}")
    report = {"photos": len(photos), "normaliser": "outer-eye-corner distance (FRL 18-27)",
              "models": {}}
    for spec in args.models:
        model = _ensure_ears(resolve_model(spec, args.cache_dir))
        name = model.info.name
        reg = cached_regressor(model, cache=args.cache_dir)
        ear_names = {s: [f"ear_{s}_{i:02d}" for i in range(1, 11)] for s in ("left", "right")}
        ok, oval, oval_signed, ears, ears_fit, oval_px, ears_px, fails = ([] for _ in range(8))
        renderer = None
        for k, photo in enumerate(photos):
            pts = read_tem(photo.with_suffix(".tem"))
            eye = float(np.linalg.norm(pts[18] - pts[27]))
            img = load_image(photo)
            try:
                rec = reconstruct(img, model, regressor=reg, cache=args.cache_dir,
                                  name=photo.name)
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
        row = {"reconstructed": len(ok), "failed": fails,
               "fraction_reconstructed": len(ok) / len(photos)}
        if ok:
            oval, oval_signed, ears, ears_fit = map(np.array, (oval, oval_signed, ears, ears_fit))
            row.update(
                oval_mean=float(oval.mean()), oval_median=float(np.median(oval)),
                oval_signed_mean=float(oval_signed.mean()),
                oval_per_point=oval.mean(0).tolist(), oval_px_mean=float(np.mean(oval_px)),
                ears_mean=float(ears.mean()),
                ears_left_mean=float(ears[:, 0].mean()), ears_right_mean=float(ears[:, 1].mean()),
                ears_px_mean=float(np.mean(ears_px)),
                ears_fitted_model_mean=float(ears_fit.mean()),
            )
        report["models"][name] = row
    out = Path(args.out)
    from headrecon.atomic import atomic_write_text

    atomic_write_text(out / "reconstruct_frl.json", json.dumps(report, indent=1) + "\n")
    print(f"\nFRL London, {len(photos)} neutral photos; errors / outer-eye-corner distance")
    print(f"{'model':<22}{'recon':>8}{'oval':>8}{'signed':>8}{'oval px':>9}{'ears':>8}"
          f"{'ear L':>8}{'ear R':>8}{'ears px':>9}{'fit ears':>9}")
    for n, r in report["models"].items():
        if not r["reconstructed"]:
            print(f"{n:<22}{r['fraction_reconstructed']:>8.2f}  (none)")
            continue
        print(f"{n:<22}{r['fraction_reconstructed']:>8.2f}{r['oval_mean']:>8.3f}"
              f"{r['oval_signed_mean']:>8.3f}{r['oval_px_mean']:>9.1f}{r['ears_mean']:>8.3f}"
              f"{r['ears_left_mean']:>8.3f}{r['ears_right_mean']:>8.3f}{r['ears_px_mean']:>9.1f}"
              f"{r['ears_fitted_model_mean']:>9.3f}")
    print(f"wrote {out / 'reconstruct_frl.json'}")


if __name__ == "__main__":
    main()
