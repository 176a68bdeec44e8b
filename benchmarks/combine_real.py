"""The three combination methods on the real models, end to end.

Head model: ICT-FaceKit (``load_ict_facekit``), restricted to its ``skin`` region
(``head.marginal(head.region("skin"))``: 11,248 vertices, 100 modes; eyes, teeth and mouth
socket left out), which is also the combined template. Face model: the Surrey Face Model
3448 (``load_sfm``; 63 modes). Both from ``../shared/data`` (not committed).

The face-scan set (the paper's MeIn3D role, no public equivalent): ``--n-scans``
samples of the SFM (``scans_from_face_model``, seed 1), in the head frame.

Reported per method: build time (the shared ``prepare`` separately), peak memory
(``benchmarks/_memory``: RSS high-water mark over the build, after a reset, and the peak of
Python-tracked allocations), and generalization on held-out samples of each source model
over its own region:

* ICT: ``--n-test`` samples of the ICT skin model (seed 101) on the template; error over
  all template vertices after projection on the first k components;
* SFM: ``--n-test`` samples of the SFM (seed 102, in the head frame) mapped onto the
  template's face-covered vertices by ``setup.template_to_face``; the first k components
  are fitted to those vertices only (least squares) and the error is measured there.

Both source models are scored beside the combinations (each is exact on its own samples
with all its modes: a check of the protocol, not a result).

Run: ``.venv/bin/python -m benchmarks combine_real
[--n-scans 20] [--n-test 50] [--save-models DIR]``; writes
``.cache/bench/combine_real/combine_real.json``. ``--save-models`` also writes the head
model and the three combinations (with the ICT ear landmarks and expressions) as native
models, for ``headrecon evaluate reconstruction`` (never commit them: derived from
../shared/data).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

import _data
from _memory import measure

REPO = _data.REPO
SFM = _data.SHARED / "sfm"
KS = (5, 10, 15, 20, 40, 60, 80, 100)


def partial_generalization(shape, targets: np.ndarray, ids: np.ndarray, ks) -> list[float]:
    """Mean per-vertex error over ``ids`` of the least-squares fit of the first k modes to
    the targets' ``ids`` vertices (targets (N, len(ids), 3)), for each k; NaN where the
    model has fewer than k modes."""
    rows = (3 * ids[:, None] + np.arange(3)).reshape(-1)
    b = shape.basis[rows]  # (3R, K)
    d = (targets - shape.mean[ids]).reshape(len(targets), -1)  # (N, 3R)
    out = []
    for k in ks:
        if k > shape.n_components:
            out.append(float("nan"))
            continue
        bk = b[:, :k]
        # normal equations: k x k Gram (tall-matrix QR/SVD is slow on this machine)
        c = np.linalg.solve(bk.T @ bk + 1e-12 * np.eye(k), bk.T @ d.T)  # (k, N)
        rec = (bk @ c).T.reshape(targets.shape)
        err = np.linalg.norm(rec - d.reshape(targets.shape), axis=-1)
        out.append(float(err.mean()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ict", default=os.environ.get("HEADRECON_ICT"),
                    help="unpacked ICT-FaceKit FaceXModel/ folder (default: unpacked from "
                         "../shared/data into .cache/benchmarks)")
    ap.add_argument("--sfm", default=str(SFM))
    ap.add_argument("--n-scans", type=int, default=20)
    ap.add_argument("--n-random-heads", type=int, default=500)
    ap.add_argument("--n-test", type=int, default=50)
    ap.add_argument("--out", default=str(REPO / ".cache" / "bench" / "combine_real"))
    ap.add_argument("--methods", default="gp,reg,ref",
                    help="comma-separated subset of gp,reg,ref to build (ref needs gp; "
                         "it is built too)")
    ap.add_argument("--save-models", default="", metavar="DIR",
                    help="write ict-skin.npz and cfhm-{gp,reg,ref}.npz here")
    args = ap.parse_args()
    methods = set(args.methods.split(","))
    if methods - {"gp", "reg", "ref"}:
        ap.error(f"--methods: unknown {sorted(methods - {'gp', 'reg', 'ref'})}")
    if "ref" in methods:
        methods.add("gp")
    logging.basicConfig(level=logging.WARNING)

    from headrecon.atomic import atomic_write_text
    from headrecon.combine import (
        RegConfig,
        cfhm_gp,
        cfhm_ref,
        cfhm_reg,
        prepare,
        scans_from_face_model,
    )
    from headrecon.evaluation import generalization
    from headrecon.io import load_ict_facekit, load_sfm

    t_all = time.perf_counter()
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}", flush=True)
    ict = load_ict_facekit(_data.require_ict_dir(args.ict))
    from headrecon.ears import with_ear_landmarks

    head = with_ear_landmarks(ict.marginal(ict.region("skin"), name="ict-facekit-skin"))
    face = load_sfm(args.sfm)
    print(f"head {head.info.name}: {head.n_vertices} vertices, {head.shape.n_components} "
          f"modes; face {face.info.name}: {face.n_vertices} vertices, "
          f"{face.shape.n_components} modes", flush=True)
    report: dict = {"n_scans": args.n_scans, "n_random_heads": args.n_random_heads,
                    "n_test": args.n_test, "scan_set": f"{args.n_scans} SFM samples (seed 1)"}
    with measure() as m:
        setup = prepare(head, face)
    covered = np.nonzero(setup.template_face_mask)[0]
    report["prepare"] = m.as_dict()
    print(f"prepare: {m.seconds:.1f} s, rss peak {m.rss_mb:.0f} MB; the face covers "
          f"{len(covered)} of {head.n_vertices} template vertices", flush=True)
    scans = scans_from_face_model(setup.face, args.n_scans, torch.Generator().manual_seed(1))

    results, builds = {}, {}
    if "gp" in methods:
        with measure() as m:
            results["cfhm-gp"] = cfhm_gp(head, face, setup=setup)
        builds["cfhm-gp"] = m.as_dict()
    if "reg" in methods:
        with measure() as m:
            results["cfhm-reg"] = cfhm_reg(head, face, setup=setup, scans=scans,
                                           config=RegConfig(n_random_heads=args.n_random_heads),
                                           generator=torch.Generator().manual_seed(2))
        builds["cfhm-reg"] = m.as_dict()
    if "ref" in methods:
        with measure() as m:
            results["cfhm-ref"] = cfhm_ref(head, face, setup=setup, scans=scans,
                                           gp_model=results["cfhm-gp"].model)
        builds["cfhm-ref"] = {**m.as_dict(), "note": "given the CFHM-GP model built above"}
    for n, b in builds.items():
        rep = results[n].report
        extra = ""
        if n == "cfhm-reg":
            extra = (f" (stage 1 {rep['seconds_stage1']:.1f} s, {rep['seconds_per_scan']:.1f} "
                     f"s/scan; stage-1 held-out {rep['stage1_holdout']})")
        if n == "cfhm-ref":
            extra = f" (passes {[round(s, 1) for s in rep['seconds_per_pass']]} s)"
        print(f"{n}: {b['seconds']:.1f} s, rss peak {b['rss_mb']:.0f} MB, traced peak "
              f"{b['traced_mb']:.0f} MB, {results[n].model.shape.n_components} "
              f"components{extra}", flush=True)

    if args.save_models:
        from headrecon.io import save_model

        d = Path(args.save_models)
        save_model(head, d / "ict-skin.npz")
        for n, r in results.items():
            save_model(r.model, d / f"{n}.npz")
        print(f"saved the models in {d}", flush=True)

    # held-out samples of each source model
    ict_test = head.shape.sample(args.n_test, torch.Generator().manual_seed(101))
    sfm_test = setup.face.shape.sample(args.n_test, torch.Generator().manual_seed(102))
    sfm_on_tpl = np.stack([setup.template_to_face.apply(s)[covered] for s in sfm_test])
    models = {"ict-skin (head)": head, **{n: r.model for n, r in results.items()}}
    gen: dict = {}
    for n, mdl in models.items():
        ks = [k for k in KS if k <= mdl.shape.n_components]
        g_ict, _ = generalization(mdl.shape, ict_test, ks)
        gen[n] = {"ks": ks, "ict_samples_over_skin_mm": g_ict.tolist(),
                  "sfm_samples_over_face_mm": partial_generalization(
                      mdl.shape, sfm_on_tpl, covered, ks)}
    ks = [k for k in KS if k <= face.shape.n_components]
    g_sfm, _ = generalization(setup.face.shape, sfm_test, ks)
    gen["sfm (face, own template)"] = {"ks": ks, "sfm_samples_over_face_mm": g_sfm.tolist(),
                                       "ict_samples_over_skin_mm": None}
    report.update(builds=builds, reports={n: r.report for n, r in results.items()},
                  generalization=gen, seconds_total=time.perf_counter() - t_all)
    print(f"\ngeneralization (mean per-vertex mm) on {args.n_test} held-out samples of each "
          "source model over its own region")
    for n, row in gen.items():
        print(f"  {n:<26} k={row['ks']}")
        if row["ict_samples_over_skin_mm"] is not None:
            print("    ICT samples, skin  " + " ".join(
                f"{x:6.3f}" for x in row["ict_samples_over_skin_mm"]))
        print("    SFM samples, face  " + " ".join(
            f"{x:6.3f}" for x in row["sfm_samples_over_face_mm"]))
    out = Path(args.out)
    from headrecon.io.jsonable import dump_json

    atomic_write_text(out / "combine_real.json", dump_json(report) + "\n")
    print(f"wrote {out / 'combine_real.json'}; total {time.perf_counter() - t_all:.0f} s")
    print(json.dumps({n: {"seconds": b["seconds"], "rss_mb": b["rss_mb"]}
                      for n, b in builds.items()}))


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("combine_real", main))
