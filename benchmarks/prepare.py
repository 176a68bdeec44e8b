"""``headrecon models prepare`` on models it has never seen, against the truth.

Stand-ins for a user's LYHM head model and LSFM face model, built from ICT-FaceKit (read
from ``../shared/data``): its outer surface (``skin``) remeshed by one 1-to-4 midpoint
subdivision (about 45k vertices), the vertex order shuffled, the mean moved to a random
sample of the model plus a smooth random warp that no mode of ICT-FaceKit explains
(:func:`headrecon.registration.testing.stand_in_model`), 60 modes. The head is written in
the LYHM ``.mat`` layout, its ``face`` region cut as the face model in the LSFM layout —
neither with landmarks or regions. The truth (ICT's 68 iBUG vertices, the project's 20
ear points per ear from :func:`headrecon.ears.with_ear_landmarks`, ICT's regions), carried
through the same remeshing, is kept aside.

Each stand-in is imported (``headrecon models import``) and prepared (``headrecon models
prepare``, timed, without the picture sheet unless ``--sheet``) once per reference, in a
subprocess as a user runs it, each in a fresh cache (the face detector's networks and the
imported models linked from the user's), so that its artifacts — the refined dense map and,
for the head, the regressor — are built, not reused. With ``--calibrate`` the head is
prepared once more, in another fresh cache, with ``--calibrate`` (the noise calibration
too). Printed: mean / max landmark error for the inner iBUG points (18–68), the jaw (1–17)
and the ear points, in mm on the stand-in's mean; the regions' agreement with the truth
(intersection over union); the prepare wall time and its steps.

The prepared models and their caches stay under ``--out`` (``NAME.REF.prepared.npz``,
``cache-NAME-REF[-calibrated]/``): ``benchmarks/reconstruct_frl.py --models
OUT/head.ict.prepared.npz --cache-dir OUT/cache-head-ict-calibrated`` reconstructs the FRL
photos with the prepared head; ``OUT/head.truth.npz`` is the head stand-in with the truth's
landmarks and regions, for the same run with the annotations exact.

Usage (from the repository root, the repo's venv)::

    .venv/bin/python -m benchmarks prepare [--references synthetic-head,ict]
        [--seed 3] [--warp-mm 6] [--sheet] [--calibrate] [--out .cache/benchmarks/prepare]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _write_lyhm(path: Path, model) -> None:
    import scipy.io

    s = model.shape
    scipy.io.savemat(path, {"shp": {"mu": s.mean.reshape(-1), "eigVec": s.basis,
                                    "eigVal": s.variances},
                            "faces": s.faces + 1})  # LYHM: 1-based


def _write_lsfm(path: Path, model) -> None:
    import scipy.io

    s = model.shape
    scipy.io.savemat(path, {"mean": s.mean.reshape(-1), "components": s.basis.T,
                            "eigenvalues": s.variances, "trilist": s.faces})  # 0-based


def _write_flame(path: Path, model) -> None:
    """FLAME's ``.npz`` layout (metres): ``shapedirs`` = the scaled identity modes, then the
    expression offsets (one column per blendshape)."""
    s = model.shape
    n = s.n_vertices
    cols = [s.scaled_basis.reshape(n, 3, -1)]
    if model.expressions is not None:
        cols.append(np.moveaxis(model.expressions.offsets, 0, -1))
    np.savez(path, v_template=s.mean / 1000.0, f=s.faces,
             shapedirs=np.concatenate(cols, axis=2) / 1000.0)


def _run(args: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "headrecon", *args], capture_output=True,
                       text=True, env={**os.environ, "OMP_NUM_THREADS":
                                       os.environ.get("OMP_NUM_THREADS", "2")})
    if r.returncode:
        raise SystemExit(f"headrecon {' '.join(args)} failed:\n{r.stderr}")
    return time.perf_counter() - t0, r.stdout


def _fresh_cache(path: Path) -> Path:
    """An empty headrecon cache at ``path`` with the user's face-detector networks and
    imported models linked in (nothing else: every artifact is built anew)."""
    import shutil

    from headrecon.cache import cache_dir

    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    for sub in ("landmarks", "models"):
        if (cache_dir() / sub).exists():
            (path / sub).symlink_to(cache_dir() / sub)
    return path


def _steps(report: dict) -> str:
    parts = [f"transfer {report['seconds']:.0f} s"]
    names = {"dense_map": "dense map", "regressor": "regressor", "noise": "calibration"}
    parts += [f"{names[k]} {v['seconds']:.0f} s" for k, v in report.get("artifacts", {}).items()]
    return ", ".join(parts)


def _errors(prepared, truth) -> dict:
    """Landmark errors (mm) and region IoU of a prepared model against the truth model
    (same vertices)."""
    mean = prepared.shape.mean
    got = dict(zip(prepared.landmarks.names, prepared.landmarks.positions(mean), strict=True))
    want = dict(zip(truth.landmarks.names, truth.landmarks.positions(mean), strict=True))
    groups = {"inner iBUG 18-68": [f"ibug{i:02d}" for i in range(18, 69)],
              "jaw iBUG 1-17": [f"ibug{i:02d}" for i in range(1, 18)],
              "ears": [n for n in want if n.startswith("ear_")]}
    out = {}
    for g, names in groups.items():
        names = [n for n in names if n in want]
        if not names:
            continue
        e = np.array([np.linalg.norm(got[n] - want[n]) for n in names if n in got])
        out[g] = {"mean_mm": float(e.mean()) if e.size else None,
                  "max_mm": float(e.max()) if e.size else None,
                  "carried": int(e.size), "of": len(names)}
    iou = {}
    for k, ids in prepared.regions.items():
        if k in truth.regions:
            a, b = set(ids.tolist()), set(truth.regions[k].tolist())
            iou[k] = len(a & b) / max(len(a | b), 1)
    out["region_iou"] = iou
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--references", default="synthetic-head,ict",
                   help="comma separated: synthetic-head, ict (ICT-FaceKit itself, with "
                   "its ear points)")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--sigma", type=float, default=1.0, help="sd of the mean's change")
    p.add_argument("--warp-mm", type=float, default=6.0, help="size of the smooth warp")
    p.add_argument("--components", type=int, default=60)
    p.add_argument("--sheet", action="store_true", help="also draw the picture sheets")
    p.add_argument("--stand-ins", default="head,face",
                   help="comma separated: head (LYHM .mat), face (LSFM .mat), head-flame "
                   "(the head with all --flame-components modes and ICT-FaceKit's 53 "
                   "expressions, as a FLAME .npz: a stand-in with ICT-FaceKit's capacity)")
    p.add_argument("--flame-components", type=int, default=100)
    p.add_argument("--calibrate", action="store_true",
                   help="also time the head's prepare with --calibrate (its noise "
                   "calibration: minutes)")
    p.add_argument("--out", default=str(REPO / ".cache" / "benchmarks" / "prepare"))
    args = p.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from headrecon.ears import with_ear_landmarks
    from headrecon.io import load_model, save_model
    from headrecon.landmarks import LandmarkSet
    from headrecon.registration.testing import stand_in_model

    import _data  # benchmarks/_data.py

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ict = _data.ict_model()
    if ict is None:
        raise SystemExit(f"needs {_data.SHARED / 'ict-facekit' / 'FaceXModel.tar.xz'}")
    ict = with_ear_landmarks(ict)
    ref_path = out / "ict-reference.npz"
    save_model(ict, ref_path)
    skin = ict.marginal(ict.region("skin"), name="ict-skin")
    head = stand_in_model(skin, seed=args.seed, sample_sigma=args.sigma, warp_mm=args.warp_mm,
                          n_components=args.components, name="stand-in-head")
    face = head.marginal(head.region("face"), name="stand-in-face")
    # the truth beside the stand-ins (never given to prepare): a prepare of it keeps its own
    # landmarks and regions and builds its artifacts, which separates what the transfer
    # costs from what the stand-in's population costs (benchmarks/reconstruct_frl.py)
    save_model(head, out / "head.truth.npz")
    empty = {"landmarks": LandmarkSet.empty(), "regions": {}}
    _write_lyhm(out / "head_lyhm.mat", head.replace(**empty))
    _write_lsfm(out / "face_lsfm.mat", face.replace(**empty))
    print(f"stand-ins: head {head.n_vertices} vertices (LYHM .mat), face {face.n_vertices} "
          f"vertices (LSFM .mat), {args.components} modes, seed {args.seed}, warp "
          f"{args.warp_mm} mm")
    refs = {"synthetic-head": "synthetic-head", "ict": str(ref_path)}
    results = {"config": vars(args), "runs": []}
    stand_ins = [("lyhm", "head", head), ("lsfm", "face", face)]
    if "head-flame" in args.stand_ins.split(","):
        flame = stand_in_model(skin, seed=args.seed, sample_sigma=args.sigma,
                               warp_mm=args.warp_mm, n_components=args.flame_components,
                               name="stand-in-head-flame", expressions=True)
        _write_flame(out / "head-flame_flame.npz", flame.replace(**empty))
        stand_ins.append(("flame", "head-flame", flame))
    for fmt, name, truth in stand_ins:
        if name not in args.stand_ins.split(","):
            continue
        imported = out / f"{name}.npz"
        ext = "npz" if fmt == "flame" else "mat"
        extra = (["--n-shape", str(truth.shape.n_components)] if fmt == "flame" else [])
        _run(["models", "import", fmt, str(out / f"{name}_{fmt}.{ext}"), "-o", str(imported),
              *extra])
        for ref in args.references.split(","):
            target = out / f"{name}.{ref}.prepared.npz"
            runs = ([False, True] if args.calibrate and name.startswith("head")
                    else [False])
            for calibrate in runs:
                cache = _fresh_cache(out / f"cache-{name}-{ref}"
                                     f"{'-calibrated' if calibrate else ''}")
                sec, text = _run(["models", "prepare", str(imported), "-o", str(target),
                                  "--reference", refs[ref], "--cache-dir", str(cache),
                                  "--json", *([] if args.sheet else ["--no-sheet"]),
                                  *(["--calibrate"] if calibrate else [])])
                report = json.loads(text)
                prepared = load_model(target)
                err = _errors(prepared, truth)
                results["runs"].append({"stand_in": name, "format": fmt, "reference": ref,
                                        "calibrate": calibrate, "prepare_wall_s": sec,
                                        "steps_s": {"transfer": report["seconds"], **{
                                            k: v["seconds"] for k, v in
                                            report.get("artifacts", {}).items()}},
                                        **err})
                lm = "; ".join(f"{g} {v['mean_mm']:.2f} / {v['max_mm']:.2f} mm "
                               f"({v['carried']}/{v['of']})" for g, v in err.items()
                               if g != "region_iou" and v["mean_mm"] is not None)
                iou = ", ".join(f"{k} {v:.2f}" for k, v in err["region_iou"].items())
                print(f"{name} ({fmt}) <- {ref}{' --calibrate' if calibrate else ''}: {lm}\n"
                      f"    region IoU {iou}; prepare {sec:.1f} s wall (subprocess, "
                      f"includes start-up; {_steps(report)})")
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"results: {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("prepare", main))
