"""Milliseconds per photo on the CPU: face detection + 468-point mesh (onnxruntime).

Runs on the FRL London 1350×1350 photos when present (else on a synthetic 1350×1350
image with a drawn face-like pattern, which only times the pipeline: it may find no
face). Reports the median over repeats, split into detection and landmarks, for the
onnxruntime default thread count and for one thread, with the landmarker's default
(second and mirrored pass) and with MediaPipe's single pass, and their ratio.

Usage::

    .venv/bin/python benchmarks/landmarks.py [--frl DIR] [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    from headrecon.landmarks2d import (
        DetectorConfig,
        FaceDetector,
        FaceLandmarker,
        LandmarkerConfig,
        load_image,
    )

    shared = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frl", default=str(shared / "frl-london"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--photos", type=int, default=10)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()

    paths = sorted(Path(args.frl, "neutral_front").glob("*.jpg"))[: args.photos]
    images = [load_image(p) for p in paths]
    if not images:
        print("FRL photos not found: timing a synthetic 1350x1350 image")
        images = [np.random.default_rng(0).integers(0, 256, (1350, 1350, 3), dtype=np.uint8)]
    print(f"{len(images)} photo(s) of {images[0].shape[1]}x{images[0].shape[0]}, "
          f"{args.repeats} repeats, {os.cpu_count()} CPU cores")
    for threads in (0, 1):
        det = FaceDetector(config=DetectorConfig(threads=threads), cache=args.cache_dir)
        meshes = {"single pass": FaceLandmarker(
                      config=LandmarkerConfig.single_pass(threads=threads),
                      cache=args.cache_dir),
                  "default (3 passes)": FaceLandmarker(config=LandmarkerConfig(
                      threads=threads), cache=args.cache_dir)}
        res = det(images[0])  # warm-up: session creation
        for lmk in meshes.values():
            if res.found:
                lmk(images[0], res.faces[0])
        t_det, t_lmk = [], {k: [] for k in meshes}
        for _ in range(args.repeats):
            for img in images:
                t0 = time.perf_counter()
                res = det(img)
                t_det.append(time.perf_counter() - t0)
                for name, lmk in meshes.items():
                    t1 = time.perf_counter()
                    for face in res.faces:
                        lmk(img, face)
                    t_lmk[name].append(time.perf_counter() - t1)
        d = 1e3 * np.median(t_det)
        label = "onnxruntime default threads" if threads == 0 else "1 thread"
        for name, ts in t_lmk.items():
            m = 1e3 * np.median(ts)
            print(f"  {label:<28} detection {d:6.1f} ms + landmarks ({name}) {m:6.1f} ms = "
                  f"{d + m:6.1f} ms per photo (median)")
        ratio = np.median(t_lmk["default (3 passes)"]) / np.median(t_lmk["single pass"])
        print(f"  {label:<28} landmarks, default / single pass: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("landmarks", main))
