"""Seconds per image of the fitter on ICT-FaceKit, on FRL London photos.

Model: ICT-FaceKit (26,719 vertices, 100 identity modes, 53 expressions), unpacked from
``../shared/data`` into ``.cache/benchmarks`` on first use. Photos: the first
``--photos`` FRL London neutral-front images with headrecon's detector (cached by
:func:`fit_frl.frl_detections`); landmarks ``--landmarks`` (default dense: the 468
face-mesh points through ICT's dense correspondence); default ``FitConfig``. The time
covers the fit only (landmarks given; image upload included), after one warm-up fit.
The same model against eos on the same photos is ``benchmarks/fit_frl.py`` (SFM, the model
eos ships: ``ratio to eos (same model)``).

On a shared machine the wall time depends on the load (with 2 torch threads per process,
OpenMP spin-waits make concurrent jobs far slower), so the process CPU time and the load
average are printed as well.

Run: ``.venv/bin/python benchmarks/fit.py [--photos 10] [--threads 2]``. Prints
``seconds per image: X``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from fit_frl import frl_detections

import _data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photos", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--landmarks", choices=("dense", "ibug68"), default="dense")
    ap.add_argument("--landmark-cache", default=os.environ.get("HEADRECON_CACHE"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from headrecon.fitting import FitConfig, FitTarget, fit
    from headrecon.fitting.dense import dense_map_for
    from headrecon.fitting.image import dense_target
    from headrecon.landmarks import IBUG68
    from headrecon.landmarks2d import load_image
    from headrecon.morphable import MorphableModel

    import _fitconfig

    model = _data.ict_model()
    frl = _data.shared("frl-london", "neutral_front")
    if model is None or frl is None:
        sys.exit("needs ../shared/data/ict-facekit and ../shared/data/frl-london")
    layer = MorphableModel(model)
    photos = sorted(frl.glob("*_03.jpg"))
    lms, mesh, sizes = frl_detections(photos, args.landmark_cache)
    keep = [i for i in range(len(photos)) if np.isfinite(lms[i]).all()][: args.photos]
    images = [load_image(photos[i]) for i in keep]
    cfg = FitConfig(**_fitconfig.overrides(args.set, ap))
    dmap = dense_map_for(model) if args.landmarks == "dense" else None
    extra = None if dmap is None else dmap.landmarks()

    def target(i, img):
        if dmap is not None:
            return dense_target(mesh[i], dmap, img)
        return FitTarget(lms[i], image=img, names=IBUG68)

    fit(layer, target(keep[0], images[0]), config=cfg, landmarks=extra)  # warm-up
    secs, cpu = [], []
    for i, img in zip(keep, images, strict=True):
        t0, c0 = time.perf_counter(), time.process_time()
        fit(layer, target(i, img), config=cfg, landmarks=extra)
        secs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    load = os.getloadavg()[0]
    print(f"model: ICT-FaceKit: {model.n_vertices} vertices, {layer.n_identity} identity, "
          f"{layer.n_expressions} expressions; {len(keep)} FRL photos 1350x1350; "
          f"landmarks {args.landmarks}; LM steps <= {cfg.lm_iterations}, photometric steps "
          f"{cfg.iterations}; torch threads {torch.get_num_threads()}; load average "
          f"{load:.1f}")
    print(f"per image (s): min {min(secs):.3f}, median {np.median(secs):.3f}, "
          f"max {max(secs):.3f}; process CPU time per image {np.mean(cpu):.3f}")
    print(f"seconds per image: {np.mean(secs):.3f}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("fit", main))
