"""Held-out FRL London points projected from fitted meshes: headrecon's fitter vs eos.

Both methods fit the Surrey Face Model (3448 vertices, 63 identity modes, 6 expression
blendshapes) to headrecon's detector on the FRL London neutral-front photos: eos 1.5.0's
``fit_shape_and_pose`` (scaled orthographic camera, 5 iterations, its defaults) to the
detector's iBUG-68, headrecon to the scheme of ``--landmarks`` (default ``dense``: the
468 face-mesh points through SFM's dense correspondence, built and refined on SFM renders
into the cache on first use by :func:`headrecon.fitting.dense.dense_map_for` — never on
these photos; ``ibug68``: the same iBUG-68 as eos). eos-py runs in a throw-away venv the
benchmark creates under ``.cache/envs/eos-py-1.5.0`` (``--eos-python`` to use another).

Errors are measured on FRL hand-placed points the fits never saw, normalised by the
inter-pupil distance (FRL points 0 and 1). FRL "left" is the image's left = the
subject's right. The correspondences, defined once and used for both methods:

* jaw and chin, FRL 125-133: distance from the point to the projected model jaw outline,
  the polyline through SFM's model contour vertices (``sfm_model_contours.json``: right
  contour top to chin, the chin vertex of iBUG 9, the left contour chin to top) — these
  are outline points that slide along the jaw, so a point-to-curve distance is the fair
  measure; FRL 129 (bottom centre of the chin) is also scored against the iBUG-9 vertex.
* nose: FRL 55 (bottom centre of the nose) ↔ iBUG 34's vertex; FRL 63 / 68 (lower outer
  nostrils, image left / right) ↔ iBUG 32 / 36.
* mouth corners: FRL 87 / 93 (image left / right) ↔ iBUG 49 / 55.

Run: ``.venv/bin/python benchmarks/fit_frl.py [--limit N] [--landmarks dense|ibug68]
[--landmarker mesh|attention] [--preset photos] [--set FIELD=VALUE]`` (``attention``:
both methods fit the detections of the face mesh with attention,
:class:`headrecon.landmarks2d.LandmarkerConfig`).
Prints a table of mean and median normalised errors per group (and the mean over groups
on each half of the photos), the per-image fit times and
``ratio to eos (same model): X`` (headrecon's fit time / eos's on the same photos).
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _data
import _envs
import _fitconfig

REPO = _data.REPO
SHARED = _data.SHARED
CACHE = Path(os.environ.get("HEADRECON_BENCH_CACHE", REPO / ".cache" / "bench"))
EOS_REQUIREMENTS = ["eos-py==1.5.0", "numpy"]


def eos_python(override: str | None) -> str:
    """The eos-py 1.5.0 interpreter (``override``, else the benchmark's own venv)."""
    if override:
        return override
    return str(_envs.venv("eos-py-1.5.0", EOS_REQUIREMENTS, check=["eos"]))

JAW = list(range(125, 134))
POINTS = {  # FRL point -> iBUG vertex
    "chin_129": (129, "ibug09"),
    "nose_bottom_55": (55, "ibug34"),
    "nostril_left_63": (63, "ibug32"),
    "nostril_right_68": (68, "ibug36"),
    "mouth_left_87": (87, "ibug49"),
    "mouth_right_93": (93, "ibug55"),
}


def read_tem(path: Path) -> np.ndarray:
    lines = path.read_text().split("\n")
    n = int(lines[0])
    return np.array([[float(v) for v in lines[1 + i].split()[:2]] for i in range(n)])


def frl_detections(photos: list[Path], cache, landmarker: str = "mesh"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detector iBUG-68 (N, 68, 2), face-mesh points (N, 468, 2) and image sizes per
    photo (NaN where no face), with the face mesh ``landmarker``
    (:class:`headrecon.landmarks2d.LandmarkerConfig`), cached in the benchmark cache (an
    ignored folder)."""
    from headrecon.landmarks2d import LandmarkerConfig, landmarks, load_image

    lcfg = LandmarkerConfig(model=landmarker)
    # keyed by what decides the points, so a change of the landmarker's passes re-detects
    out = CACHE / f"frl_detections_{lcfg.points_key}.npz"
    names = [p.name for p in photos]
    if out.exists():
        d = np.load(out)
        if list(d["names"]) == names:
            return d["landmarks"], d["mesh"], d["sizes"]
    lms, mesh, sizes = [], [], []
    for p in photos:
        img = load_image(p)
        faces = landmarks(img, landmarker_config=lcfg, cache=cache)
        lms.append(faces[0].ibug68 if faces else np.full((68, 2), np.nan))
        mesh.append(np.asarray(faces[0].points)[:, :2] if faces else np.full((468, 2), np.nan))
        sizes.append((img.shape[1], img.shape[0]))
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, names=np.array(names), landmarks=np.stack(lms), mesh=np.stack(mesh),
             sizes=np.array(sizes))
    return np.stack(lms), np.stack(mesh), np.array(sizes)


def frl_landmarks(photos: list[Path], cache) -> tuple[np.ndarray, np.ndarray]:
    """Detector iBUG-68 (N, 68, 2) and image sizes (N, 2) per photo (see
    :func:`frl_detections`)."""
    lms, _, sizes = frl_detections(photos, cache)
    return lms, sizes


def point_to_polyline(p: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


def score(projected: np.ndarray, tem: np.ndarray, outline_ids: np.ndarray,
          vid: dict[str, int]) -> dict[str, float]:
    ipd = float(np.linalg.norm(tem[0] - tem[1]))
    out = {}
    poly = projected[outline_ids]
    out["jaw_125_133"] = float(np.mean([point_to_polyline(tem[k], poly) for k in JAW])) / ipd
    for name, (k, ib) in POINTS.items():
        out[name] = float(np.linalg.norm(projected[vid[ib]] - tem[k])) / ipd
    return out


def main() -> None:
    from headrecon.landmarks2d.landmarker import LANDMARKER_MODELS

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--limit", type=int, default=None, help="first N photos only")
    ap.add_argument("--eos-python", default=None,
                    help="python of an env with eos-py 1.5.0 (default: made under .cache/envs)")
    ap.add_argument("--preset", choices=("photos",), default=None,
                    help="photos: as `headrecon fit --preset photos` "
                         "(headrecon.fitting.config.PRESETS: iBUG-68 of the attention mesh, "
                         "its FitConfig overrides before any --set)")
    ap.add_argument("--landmarks", choices=("dense", "ibug68"), default="dense")
    ap.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                    help="face mesh network of the detections both methods fit "
                         "(LandmarkerConfig.model; attention: refined eyes and lips)")
    ap.add_argument("--dense-map", default=None, metavar="NPZ",
                    help="a DenseMap file for SFM (default: dense_map_for the model)")
    ap.add_argument("--dense-points", default="all", choices=("all", "features"))
    ap.add_argument("--dense-jaw", type=int, default=0,
                    help="1: the face-oval points swapped for the dynamic iBUG jaw contour")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help=_fitconfig.HELP)
    ap.add_argument("--landmark-cache", default=os.environ.get("HEADRECON_CACHE"),
                    help="headrecon cache holding the converted landmark networks")
    ap.add_argument("--drop", default="", metavar="NAMES",
                    help="comma-separated iBUG landmarks (e.g. ibug28,ibug62) the headrecon "
                         "fit leaves out (eos always uses its mapping)")
    ap.add_argument("--dump", default=None, metavar="NPZ",
                    help="also save both methods' projected vertices, the detector "
                         "landmarks and the FRL points (for diagnosis)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.preset:
        from headrecon.fitting.config import PRESETS

        pre = PRESETS[args.preset]
        args.landmarks, args.landmarker = pre.landmarks, pre.landmarker
        args.set = pre.override_items() + args.set

    import torch

    from headrecon.fitting import FitConfig, FitTarget, fit
    from headrecon.io import load_sfm
    from headrecon.morphable import MorphableModel

    sfm_dir = SHARED / "sfm"
    photos = sorted((SHARED / "frl-london" / "neutral_front").glob("*_03.jpg"))[: args.limit]
    lms, mesh468, sizes = frl_detections(photos, args.landmark_cache, args.landmarker)
    ok = np.isfinite(lms).all((1, 2))
    photos = [p for p, k in zip(photos, ok, strict=True) if k]
    lms, mesh468, sizes = lms[ok], mesh468[ok], sizes[ok]
    tems = [read_tem(p.with_suffix(".tem")) for p in photos]

    model = load_sfm(sfm_dir)
    lm = model.landmarks
    vid = dict(zip(lm.names, lm.vertex_ids().tolist(), strict=True))
    right = [vid[n] for n in lm.names if n.startswith("contour_right_")]
    left = [vid[n] for n in lm.names if n.startswith("contour_left_")]
    if model.shape.mean[right[0], 1] < model.shape.mean[right[-1], 1]:
        right = right[::-1]
    if model.shape.mean[left[0], 1] < model.shape.mean[left[-1], 1]:
        left = left[::-1]
    outline = np.array(right + [vid["ibug09"]] + left[::-1])

    # --- eos
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(f"{tmp}/in.npz", landmarks=lms, sizes=sizes)
        subprocess.run([eos_python(args.eos_python), str(REPO / "benchmarks" / "_eos_runner.py"),
                        str(sfm_dir), f"{tmp}/in.npz", f"{tmp}/out.npz"], check=True)
        eos_out = dict(np.load(f"{tmp}/out.npz"))

    # --- headrecon
    from headrecon.landmarks2d import load_image

    layer = MorphableModel(model)
    over = {} if args.iterations is None else {"iterations": args.iterations}
    over.update(_fitconfig.overrides(args.set, ap))
    cfg = FitConfig(**over)
    if over:
        print(f"FitConfig overrides: {over}")
    from headrecon.landmarks import IBUG68

    drop = {n for n in args.drop.split(",") if n}
    if drop - set(IBUG68):
        ap.error(f"--drop: not iBUG-68 names: {sorted(drop - set(IBUG68))}")
    keep = [i for i, n in enumerate(IBUG68) if n not in drop]
    names = tuple(IBUG68[i] for i in keep)
    dmap = extra = None
    if args.landmarks == "dense":
        from headrecon.fitting.dense import DenseMap, dense_map_for_landmarker
        from headrecon.fitting.image import dense_target
        from headrecon.landmarks2d import LandmarkerConfig

        # the map refined on --landmarker's detections where the cache has one
        dmap = (DenseMap.load(args.dense_map) if args.dense_map else
                dense_map_for_landmarker(model, LandmarkerConfig(model=args.landmarker)))
        extra = dmap.landmarks()
        print(f"dense map: {dmap.source} (on {dmap.detector!r} detections), "
              f"{len(dmap.point_ids)} of 468 points")
    ours, secs = [], []
    fit(layer, FitTarget(lms[0], size=tuple(sizes[0])), config=cfg)  # warm-up
    for p, y, y468 in zip(photos, lms, mesh468, strict=True):
        img = load_image(p)
        target = (dense_target(y468, dmap, img, jaw_contour=bool(args.dense_jaw),
                               points=args.dense_points)
                  if dmap is not None
                  else FitTarget(y[keep], image=img, names=names))
        t0 = time.perf_counter()
        res = fit(layer, target, config=cfg, landmarks=extra)
        secs.append(time.perf_counter() - t0)
        ours.append(res.cameras[0].project(res.vertices[0])[0])

    rows = {"headrecon": [], "eos 1.5.0": []}
    for i, tem in enumerate(tems):
        rows["headrecon"].append(score(ours[i], tem, outline, vid))
        rows["eos 1.5.0"].append(score(eos_out["projected"][i], tem, outline, vid))
    if args.dump:
        np.savez(args.dump, names=np.array([p.name for p in photos]), detector=lms,
                 frl=np.stack(tems), headrecon=np.stack(ours),
                 eos=eos_out["projected"], outline=outline,
                 vertex_ids=np.array([vid[ib] for _, ib in POINTS.values()]))
    keys = list(rows["headrecon"][0])
    print(f"FRL London neutral_front, {len(photos)} photos, Surrey Face Model 3448; "
          f"face mesh {args.landmarker}; headrecon: detector {args.landmarks}, eos: "
          f"detector iBUG-68; error / "
          f"inter-pupil distance (mean | median)")
    print(f"{'point(s)':<20}" + "".join(f"{m:>24}" for m in rows))
    for k in keys + ["all"]:
        cells = []
        for m in rows:
            v = np.array([[r[kk] for kk in keys] for r in rows[m]]) if k == "all" else \
                np.array([r[k] for r in rows[m]])
            cells.append(f"{v.mean():10.4f} | {np.median(v):8.4f}")
        print(f"{k:<20}" + "".join(f"{c:>24}" for c in cells))
    wins = np.mean([np.mean([a[k] for k in keys]) < np.mean([b[k] for k in keys])
                    for a, b in zip(rows["headrecon"], rows["eos 1.5.0"], strict=True)])
    print(f"photos where headrecon's mean held-out error is lower: {100 * wins:.0f} %")
    half = len(photos) // 2
    for label, sl in (("first half", slice(0, half)), ("second half", slice(half, None))):
        cells = [np.mean([[r[k] for k in keys] for r in rows[m][sl]]) for m in rows]
        print(f"mean over groups, {label} ({len(rows['headrecon'][sl])} photos): "
              + ", ".join(f"{m} {c:.4f}" for m, c in zip(rows, cells, strict=True)))
    print(f"seconds per image (SFM): headrecon {np.mean(secs):.3f} (torch threads "
          f"{torch.get_num_threads()}), eos {np.mean(eos_out['seconds']):.3f}")
    print(f"ratio to eos (same model): {np.mean(secs) / np.mean(eos_out['seconds']):.2f}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("fit_frl", main))
