"""Landmark accuracy on the FRL London photos against their hand-placed points.

Detection rate on ``neutral_front`` (70 photos with points) and ``smiling_front`` (30, no
points), and the normalised mean error (distance / inter-pupil distance, FRL points 0 and
1) per point group. In the FRL point names "left" is the image's left (the subject's
right); this was checked on a photo overlay.

Correspondences (FRL index -> ours):
    eye corners    18, 22, 23, 27  -> iBUG 37, 40, 43, 46
    pupils         0, 1            -> centroids of the mesh's eye contours (the 468-point
                                      mesh has no iris points); with ``--landmarker
                                      attention`` the iris centres (points 468, 473)
    nose tip       mean(54, 60)    -> iBUG 31 ("sides of the tip, most bulbous part")
    subnasale      55              -> iBUG 34
    mouth corners  87, 93          -> iBUG 49, 55
    chin           129             -> iBUG 9

Usage::

    .venv/bin/python benchmarks/landmarks_frl_accuracy.py [--frl DIR] [--landmarker attention]

Nothing computed on the photos is written.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def read_tem(path: Path) -> np.ndarray:
    """(N, 2) points of an FRL ``.tem`` file (first line: the count)."""
    lines = path.read_text().split("\n")
    n = int(lines[0].strip())
    return np.array([[float(v) for v in lines[1 + i].split()[:2]] for i in range(n)])


def groups(tem: np.ndarray, ibug: np.ndarray, eyes: np.ndarray) -> dict[str, tuple]:
    """group -> (reference (K, 2), ours (K, 2))."""
    return {
        "eye corners": (tem[[18, 22, 23, 27]], ibug[[36, 39, 42, 45]]),
        "pupils": (tem[[0, 1]], eyes),
        "nose tip": (tem[[54, 60]].mean(0, keepdims=True), ibug[[30]]),
        "subnasale": (tem[[55]], ibug[[33]]),
        "mouth corners": (tem[[87, 93]], ibug[[48, 54]]),
        "chin": (tem[[129]], ibug[[8]]),
    }


def main() -> int:
    from headrecon.landmarks2d import LandmarkerConfig, landmarks, load_image
    from headrecon.landmarks2d.maps import mesh_eye_centres

    shared = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
    from headrecon.landmarks2d.landmarker import LANDMARKER_MODELS

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frl", default=str(shared / "frl-london"))
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                    help="face mesh model (LandmarkerConfig.model)")
    ap.add_argument("--single-pass", action="store_true",
                    help="MediaPipe's single pass (LandmarkerConfig.single_pass()) instead "
                         "of the default three")
    args = ap.parse_args()
    frl = Path(args.frl)
    lcfg = (LandmarkerConfig.single_pass if args.single_pass
            else LandmarkerConfig)(model=args.landmarker)

    neutral = sorted((frl / "neutral_front").glob("*.jpg"))
    smiling = sorted((frl / "smiling_front").glob("*.jpg"))
    errs: dict[str, list[np.ndarray]] = {}
    px: dict[str, list[np.ndarray]] = {}
    found_n = found_s = multi = 0
    ipds = []
    for path in neutral:
        faces = landmarks(load_image(path), landmarker_config=lcfg, cache=args.cache_dir)
        multi += len(faces) > 1
        if not faces:
            continue
        found_n += 1
        f = faces[0]
        tem = read_tem(path.with_suffix(".tem"))
        ipd = np.linalg.norm(tem[0] - tem[1])
        ipds.append(ipd)
        eyes = f.iris[[0, 5]] if f.iris is not None else mesh_eye_centres(f.points[:, :2])
        for name, (ref, ours) in groups(tem, f.ibug68, eyes).items():
            d = np.linalg.norm(ref - ours, axis=1)
            errs.setdefault(name, []).append(d / ipd)
            px.setdefault(name, []).append(d)
    for path in smiling:
        found_s += bool(landmarks(load_image(path), landmarker_config=lcfg,
                                  cache=args.cache_dir))

    print(f"landmarker: {args.landmarker}")
    print(f"detection rate: neutral_front {found_n}/{len(neutral)}, smiling_front "
          f"{found_s}/{len(smiling)}; photos with more than one face: {multi}")
    print(f"inter-pupil distance: mean {np.mean(ipds):.1f} px (1350x1350 photos)\n")
    print(f"{'group':<15}{'points':>7}{'NME mean':>10}{'median':>9}{'max':>8}"
          f"{'mean px':>9}")
    allv = []
    for name in errs:
        e = np.concatenate(errs[name])
        allv.append(e)
        print(f"{name:<15}{len(e):>7}{e.mean():>10.4f}{np.median(e):>9.4f}{e.max():>8.4f}"
              f"{np.concatenate(px[name]).mean():>9.2f}")
    e = np.concatenate(allv)
    print(f"{'all':<15}{len(e):>7}{e.mean():>10.4f}{np.median(e):>9.4f}{e.max():>8.4f}")
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("landmarks_frl_accuracy", main))
