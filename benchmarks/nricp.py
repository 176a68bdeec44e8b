"""headrecon's optimal-step NICP against ``trimesh.registration.nricp_amberg``.

The same registration problem, solved by both in one run: the synthetic ground-truth
problem of the tests (:func:`headrecon.registration.testing.registration_problem`: an open
head-shaped patch
registered onto a different, finer meshing of the same surface under a smooth
non-rigid deformation and a similarity), with the same landmarks and the same start
(the source pre-aligned to the target landmarks by a similarity Procrustes fit, so both
start from the same place). Each method runs with its own default schedule (trimesh:
4 steps; headrecon: 8 steps).

Residuals are measured identically for both results, by exact closest points: the mean
distance to the target surface over the source vertices whose true position lies on the
target (``surface``), and the mean distance to the known true positions (``truth``).

    .venv/bin/python benchmarks/nricp.py [--size small|medium|large] [--superlu]

BLAS runs single-threaded (``OPENBLAS_NUM_THREADS=1`` unless already set) for both: on a
busy 2-core machine the two OpenBLAS thread pools (numpy's and the system one CHOLMOD
links) contend, which doubled headrecon's time in our measurements.

Prints ``speedup over trimesh nricp_amberg: X`` (target >= 3) and both residuals.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy/scipy load OpenBLAS

import numpy as np  # noqa: E402

from headrecon.registration import (  # noqa: E402
    NICPConfig,
    cholmod_available,
    closest_point_on_surface,
    nricp,
    procrustes,
)
from headrecon.registration.testing import registration_problem  # noqa: E402

SIZES = {"small": (3, 4), "medium": (4, 5), "large": (5, 6)}


def residuals(vertices, pb, inside) -> tuple[float, float]:
    d = closest_point_on_surface(vertices, pb["target"]).distances
    e = np.linalg.norm(vertices - pb["truth"], axis=1)
    return float(d[inside].mean()), float(e[inside].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=sorted(SIZES), default="medium")
    ap.add_argument("--superlu", action="store_true", help="also time the SuperLU fallback")
    args = ap.parse_args()
    import trimesh
    from trimesh.registration import nricp_amberg

    pb = registration_problem(*SIZES[args.size])
    src, tgt = pb["source"], pb["target"]
    lm, lm_pos = pb["source_landmarks"], pb["target_landmarks"]
    start = procrustes(src.vertices[lm], lm_pos).apply(src.vertices)
    inside = pb["source_sphere"][:, 2] > -0.07  # true position lies on the target
    print(f"source {src.n_vertices} vertices, target {tgt.n_vertices} vertices "
          f"({tgt.n_faces} faces), {len(lm)} landmarks; cholmod: {cholmod_available()}")
    print(f"start (landmark similarity): surface {residuals(start, pb, inside)[0]:.3f} mm, "
          f"truth {residuals(start, pb, inside)[1]:.3f} mm")

    runs = [("cholmod" if cholmod_available() else "superlu")]
    if args.superlu and runs[0] != "superlu":
        runs.append("superlu")
    ours = {}
    for solver in runs:
        cfg = NICPConfig(initial_alignment="none", solver=solver)
        t0 = time.perf_counter()
        res = nricp(start, src.faces, tgt.vertices, tgt.faces, source_landmarks=lm,
                    target_landmarks=lm_pos, config=cfg)
        ours[solver] = (time.perf_counter() - t0, res)

    src_tm = trimesh.Trimesh(start, src.faces, process=False)
    tgt_tm = trimesh.Trimesh(tgt.vertices, tgt.faces, process=False)
    t0 = time.perf_counter()
    out_tm = nricp_amberg(src_tm, tgt_tm, source_landmarks=lm, target_positions=lm_pos)
    t_tm = time.perf_counter() - t0

    s_tm, e_tm = residuals(out_tm, pb, inside)
    print(f"trimesh nricp_amberg: {t_tm:8.2f} s   surface residual {s_tm:.4f} mm   "
          f"truth error {e_tm:.4f} mm")
    for solver, (t, res) in ours.items():
        s, e = residuals(res.vertices, pb, inside)
        print(f"headrecon nricp ({solver}): {t:8.2f} s   surface residual {s:.4f} mm   "
              f"truth error {e:.4f} mm   ({res.n_iterations} iterations)")
    t_best, res_best = ours[runs[0]]
    print(f"residuals (surface, mm): headrecon {residuals(res_best.vertices, pb, inside)[0]:.4f}"
          f"  trimesh {s_tm:.4f}")
    print(f"speedup over trimesh nricp_amberg: {t_tm / t_best:.2f}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("nricp", main))
