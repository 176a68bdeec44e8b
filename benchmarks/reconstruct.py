"""Seconds per image of the whole pipeline: detect → fit → ears → regress (paper Sec. 5).

Images: the committed example (``assets/example_synthetic.png``) and ``--views`` renders of
the synthetic default's held-out heads at yaws from −20° to +20° (the evaluation's
renders). Model: ``--model`` (default the embedded ``synthetic-head``; any head model with
ear landmarks and expressions, e.g. the ICT-FaceKit skin model written by
``benchmarks/combine_real.py --save-models``). Each image goes through
:func:`headrecon.reconstruct` exactly as ``headrecon reconstruct`` runs it (outputs not
written). The regressor is built once per model and cached; its build time is printed
separately (it is not a per-image cost). The first image pays for loading the networks and
is reported apart; ``seconds per image`` is the mean over the others.

Run: ``.venv/bin/python -m benchmarks reconstruct [--threads 2]
[--model M] [--views 10]``. Prints ``seconds per image: X`` and the time per stage.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="synthetic-head")
    ap.add_argument("--views", type=int, default=10, help="rendered test heads (besides the "
                    "example image)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from headrecon.ears import ensure_ear_landmarks
    from headrecon.evaluation.reconstruction import synthetic_head_test_set
    from headrecon.io import resolve_model
    from headrecon.landmarks2d import load_image
    from headrecon.reconstruct import RegressorConfig, cached_regressor, reconstruct
    from headrecon.render import render_test_views

    print(f"cpus {os.cpu_count()}, torch threads {args.threads}, load average "
          f"{os.getloadavg()[0]:.1f}", flush=True)
    model = ensure_ear_landmarks(resolve_model(args.model, args.cache_dir))
    print(f"model {model.info.name}: {model.n_vertices} vertices, {model.shape.n_components} "
          f"identity modes, {len(model.expression_names)} expressions", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        cached_regressor(model, RegressorConfig(), tmp)
        build = time.perf_counter() - t
        t = time.perf_counter()
        reg = cached_regressor(model, RegressorConfig(), tmp)
        load = time.perf_counter() - t
    print(f"regressor build (once per model, 10,000 heads): {build:.2f} s; from the cache: "
          f"{load:.3f} s", flush=True)

    images = [("example", load_image(REPO / "assets" / "example_synthetic.png"))]
    if args.views:
        tests = synthetic_head_test_set(args.views, args.cache_dir)
        for v in render_test_views(tests, seed=1):
            images.append((f"{tests.names[v.head]}@{v.yaw_deg:+.0f}", v.image))
    rows = []
    for name, img in images:
        t = time.perf_counter()
        try:
            rec = reconstruct(img, model, regressor=reg, cache=args.cache_dir, name=name)
        except Exception as e:  # noqa: BLE001 - a failed image is reported, not fatal
            print(f"  {name}: failed ({e})", flush=True)
            continue
        total = time.perf_counter() - t
        rows.append((name, total, rec.timings))
        stages = ", ".join(f"{k} {v:.2f}" for k, v in rec.timings.items())
        print(f"  {name}: {total:.2f} s ({stages})", flush=True)
    if len(rows) < 2:
        raise SystemExit("fewer than two images reconstructed")
    cold, warm = rows[0], rows[1:]
    stages = sorted({k for _, _, tm in warm for k in tm}, key=list(warm[0][2]).index)
    print(f"first image (loads the networks): {cold[1]:.2f} s")
    print("time per stage (mean, s): " + ", ".join(
        f"{k} {np.mean([tm.get(k, 0.0) for _, _, tm in warm]):.3f}" for k in stages))
    print(f"images: {len(warm)} after the first; failed: {len(images) - len(rows)}")
    print(f"seconds per image: {np.mean([r[1] for r in warm]):.3f}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("reconstruct", main))
