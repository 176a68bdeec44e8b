"""Add shape probes to the committed dense maps and noise calibrations that predate them.

The committed derived data are keyed by :meth:`headrecon.Model.digest`, a hash of the
float64 bytes, and the synthetic default is built from code on first use: on a CPU whose
SIMD kernels round differently (AVX-512 against AVX2) it gets another digest, and its
committed dense maps and noise calibration were not found (the fit fell back to the
unrefined map, the regression to the noise-free conditional). Files now also carry a
:class:`headrecon.model.ShapeProbe` (and a calibration the rows of its regressor's
face+ear basis), compared with a tolerance when no digest matches.

This script stamps the files written before that with the probes of the models as this
machine builds them. Before stamping a calibration it checks that the model is the one it
was measured for: the head model's residual variance on the calibration's own population
heads (seeds from its ``source``) must agree with the stored one to float32 precision.

Run once: ``.venv/bin/python scripts/stamp_probes.py`` (rewrites the files in
``headrecon/data/`` atomically; files that already have a probe are left as they are).
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "headrecon" / "data"


def _models() -> dict:
    """digest in the committed file names -> the model it was made for, as built here."""
    from headrecon.cli.ears import _ensure_ears
    from headrecon.io import resolve_model

    import _data  # the benchmarks' ICT-FaceKit unpacking from ../shared/data

    ict = _data.ict_model()
    return {"820d4510e1ecd504": resolve_model("synthetic-head"),
            "89ed372e9c4e3763": resolve_model("synthetic-face"),
            "43fcb42f988f6009": ict, "f41bbaa93d7fbb11": _ensure_ears(ict)}


def _check_residual(model, noise) -> float:
    """Max relative difference of the head model's residual variance on the calibration's
    population heads against the stored one (synthetic default only)."""
    from regression_noise import _heads

    m = re.search(r"seeds ([\d,]+), (\d+) each", noise.source)
    seeds, n = [int(s) for s in m.group(1).split(",")], int(m.group(2))
    truth = np.concatenate([_heads(model, n, s, None)[1] for s in seeds])
    p = model.shape.coefficients(truth)
    res2 = ((truth - model.shape.instance(p)) ** 2).sum(-1).mean(0)
    ref = noise.residual_var
    return float((np.abs(res2 - ref) / np.maximum(ref, 1e-12)).max())


def main() -> None:
    import sys

    sys.path.insert(0, str(REPO / "benchmarks"))
    from headrecon.fitting.dense import DenseMap, mean_probe
    from headrecon.model import ShapeProbe
    from headrecon.reconstruct import RegressorConfig, cached_regressor
    from headrecon.reconstruct.noise import features_probe, load_noise, save_noise

    models = _models()
    for path in sorted((DATA / "dense_maps").glob("*.npz")):
        m = DenseMap.load(path)
        if m.probe is not None:
            print(f"{path.name}: has a probe")
            continue
        model = models[m.model_digest]
        if len(m) and m.triangles.max() >= model.n_vertices:
            raise SystemExit(f"{path.name}: not a map of {model.info.name}")
        replace(m, probe=mean_probe(model)).save(path)
        print(f"{path.name}: stamped from {model.info.name} (digest here {model.digest()})")
    for path in sorted((DATA / "regression_noise").glob("*.npz")):
        noise = load_noise(path)
        if noise.probe is not None:
            print(f"{path.name}: has a probe")
            continue
        model = models[noise.model_digest]
        if noise.model_digest != model.digest():
            rel = _check_residual(model, noise)
            print(f"{path.name}: residual variance of {model.info.name} as built here "
                  f"agrees to {rel:.2g} (relative)")
            if rel > 1e-6:
                raise SystemExit(f"{path.name}: the model built here is not the one it was "
                                 f"measured for")
        reg = cached_regressor(model, RegressorConfig())
        save_noise(replace(noise, probe=ShapeProbe.of(model, modes=True),
                           features_probe=features_probe(reg)), path)
        print(f"{path.name}: stamped from {model.info.name} (digest here {model.digest()})")


if __name__ == "__main__":
    main()
