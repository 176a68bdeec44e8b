"""Time and peak memory of CFHM-GP and of one CFHM-reg stage on the full ICT template.

Head model: ICT-FaceKit, all 26,719 vertices (skin, eyes, mouth socket, teeth...; not the
skin marginal), 100 identity modes. Face model: the Surrey Face Model 3448 (63 modes).
Both from ``../shared/data`` (not committed; see ``data/README.md``).

Measured, each in this one process with the peak reset before it (``benchmarks/_memory``:
``rss`` = resident-set high-water mark over the step, which includes what was already
resident, ``traced`` = Python-tracked allocations above the start):

* ``prepare``: face-to-head alignment, NICP of the SFM mean onto the ICT mean, template
  location, nose weights (the setup every method shares);
* ``gp``: :func:`headrecon.combine.cfhm_gp` given the setup (the blended PSD factor, its
  orthonormalisation and the PCA model; Sec. 3.2). Targets: < 2 min and < 4 GB;
* ``reg stage 1``: the regression ``W_hf`` from ``n_r`` random heads (Sec. 3.1 stage 1);
* ``reg stage 2+3, one scan``: predict, merge (NICP) and place on the template, for one
  face-model sample, with stage 3 by transfer (the default for face-topology scans) and by
  NICP onto the merged mesh (the paper's; ``--stage3-nicp``).

Run: ``.venv/bin/python -m benchmarks combine [--ict DIR]
[--sfm DIR] [--n-random-heads 500] [--stage3-nicp]``. Prints ``gp seconds: X`` and
``gp peak memory MB: Y`` (Y = the RSS high-water mark during the GP step).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

import torch

import _data
from _memory import measure

REPO = _data.REPO
SFM = _data.SHARED / "sfm"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ict", default=os.environ.get("HEADRECON_ICT"),
                    help="unpacked ICT-FaceKit FaceXModel/ folder (default: unpacked from "
                         "../shared/data into .cache/benchmarks)")
    ap.add_argument("--sfm", default=str(SFM))
    ap.add_argument("--n-random-heads", type=int, default=500)
    ap.add_argument("--stage3-nicp", action="store_true",
                    help="also time stage 3 as an NICP onto the merged mesh")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from headrecon.combine import RegConfig, cfhm_gp, prepare, scans_from_face_model
    from headrecon.combine.reg import cfhm_reg_iter, fit_head_from_face
    from headrecon.io import load_ict_facekit, load_sfm

    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, "
          f"torch threads {torch.get_num_threads()}", flush=True)
    head = load_ict_facekit(_data.require_ict_dir(args.ict))
    face = load_sfm(args.sfm)
    print(f"head {head.info.name}: {head.n_vertices} vertices, {head.shape.n_components} "
          f"modes; face {face.info.name}: {face.n_vertices} vertices, "
          f"{face.shape.n_components} modes", flush=True)
    out = {}
    with measure() as m:
        setup = prepare(head, face)
    out["prepare"] = m.as_dict()
    print(f"prepare: {m.seconds:.1f} s, rss peak {m.rss_mb:.0f} MB; face covers "
          f"{int(setup.template_face_mask.sum())} template vertices", flush=True)
    with measure() as m:
        gp = cfhm_gp(head, face, setup=setup)
    out["gp"] = {**m.as_dict(), "components": gp.model.shape.n_components,
                 "orthonormality_error": gp.model.shape.orthonormality_error()}
    gp_m = m
    print(f"gp: {m.seconds:.1f} s, rss peak {m.rss_mb:.0f} MB (resident before "
          f"{m.rss_before_mb:.0f} MB), traced peak {m.traced_mb:.0f} MB, "
          f"{gp.model.shape.n_components} components", flush=True)
    del gp

    g = torch.Generator().manual_seed(0)
    cfg = RegConfig(n_random_heads=args.n_random_heads)
    with measure() as m:
        stage1 = fit_head_from_face(setup, cfg, g)
    out["reg_stage1"] = {**m.as_dict(), "n_random_heads": args.n_random_heads,
                         "holdout": stage1.holdout_rmse}
    print(f"reg stage 1 (n_r={args.n_random_heads}): {m.seconds:.1f} s, rss peak "
          f"{m.rss_mb:.0f} MB, traced {m.traced_mb:.0f} MB; held-out {stage1.holdout_rmse}",
          flush=True)
    scans = scans_from_face_model(setup.face, 1, torch.Generator().manual_seed(1))
    variants = [("transfer", cfg)]
    if args.stage3_nicp:
        variants.append(("nicp", RegConfig(n_random_heads=args.n_random_heads, stage3="nicp")))
    for name, c in variants:
        with measure() as m:
            for _ in cfhm_reg_iter(setup, scans, stage1, c):
                pass
        out[f"reg_stage23_one_scan_{name}"] = m.as_dict()
        print(f"reg stage 2+3, one scan, stage 3 by {name}: {m.seconds:.1f} s, rss peak "
              f"{m.rss_mb:.0f} MB, traced {m.traced_mb:.0f} MB", flush=True)
    print(json.dumps(out, indent=1, default=float))
    print(f"gp seconds: {gp_m.seconds:.2f}")
    print(f"gp peak memory MB: {gp_m.rss_mb:.0f}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("combine", main))
