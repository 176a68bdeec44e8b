"""The paper's intrinsic evaluation (Sec. 4, Fig. 5) on the synthetic default.

Models, all on the synthetic head template (5,761 vertices):

* ``head``: the synthetic head model alone (LYHM's role; 300 people, face detail low-passed);
* ``cfhm-reg``, ``cfhm-gp``, ``cfhm-ref``: the three combinations of that head model with
  the synthetic face model (LSFM's role; 500 other people), all from one ``prepare`` setup.

The face-scan set (the paper's MeIn3D role; no public equivalent) is ``--n-scans`` *new*
synthetic individuals drawn with ``headrecon.synthetic.sample_individuals`` from a
``torch.Generator`` seeded with ``--scan-seed`` (default 20190; the default build draws its
300 + 500 + 60 head/face/test people from seed 0, a different stream; the script checks
that no scan person coincides with any of them). Each scan is the person's exact face on
the dense *face* template (full detail and idiosyncratic residual), i.e. a registered
face scan, moved into the head frame. Their true heads are known, so the per-scan
reconstructions of CFHM-reg and CFHM-ref are scored too.

Evaluation: the 60 held-out test heads of the default on the head template (exact
geometry, never seen by any model). Generalization over the whole head and over the
``face_inner``, ``face`` and ``cranium`` regions; specificity against the test heads
(``--samples``, 5,000 as in the paper); compactness. Table at 20, 40 and 60 components.

Bespoke models (Fig. 5b): CFHM-ref rebuilt from the scans of one population group
(``headrecon.combine.bespoke_models``) against the global CFHM-ref, and a control built
from a random subset of the same size (so sample size is not mistaken for specialisation),
on the test heads of that group.

CFHM-reg's registrations (``--reg-stages transfer/transfer,nicp/nicp``): each STAGE1/STAGE3
pair is built and scored side by side (stage 1: the face template onto each random head by
barycentric transfer or NICP; stage 3: the head template onto each merged mesh by transfer
or the paper's NICP with centre-of-mass weights and ear landmarks).

Run: ``.venv/bin/python -m benchmarks combine_synthetic
[--n-scans 100] [--samples 5000] [--reg-stages transfer/transfer]
[--out .cache/bench/combine_synthetic]``. Writes
``intrinsic.json``, ``intrinsic.png``, ``bespoke.json``, ``bespoke.png`` there.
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

REPO = Path(__file__).resolve().parents[1]

TABLE_KS = (20, 40, 60)
REGIONS = ("face_inner", "face", "cranium")


def _parse_ks(text: str) -> list[int]:
    a, b, *c = (int(x) for x in text.split(":"))
    return list(range(a, b + 1, c[0] if c else 1))


def _errors(recon: np.ndarray, truth: np.ndarray, model) -> dict:
    d = np.linalg.norm(recon - truth, axis=-1)  # (N, V) mm
    out = {"whole_mm": float(d.mean())}
    for r in REGIONS:
        out[f"{r}_mm"] = float(d[:, model.region(r)].mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-scans", type=int, default=100)
    ap.add_argument("--scan-seed", type=int, default=20190)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--components", default="5:80:5")
    ap.add_argument("--n-random-heads", type=int, default=500)
    ap.add_argument("--reg-stages", default="transfer/transfer",
                    help="CFHM-reg variants STAGE1/STAGE3 (transfer or nicp), comma-separated; "
                         "the first is 'cfhm-reg' (the one CFHM-ref and the bespoke models "
                         "are compared with), the others 'cfhm-reg[STAGE1/STAGE3]'")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", default=str(REPO / ".cache" / "bench" / "combine_synthetic"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    variants = [tuple(v.split("/")) for v in args.reg_stages.split(",") if v]
    if not variants or any(len(v) != 2 or not set(v) <= {"transfer", "nicp"}
                           for v in variants):
        raise SystemExit(f"--reg-stages: expected STAGE1/STAGE3 items of transfer|nicp, got "
                         f"{args.reg_stages!r}")

    from headrecon.atomic import atomic_write_text
    from headrecon.combine import (
        RegConfig,
        bespoke_model,
        bespoke_models,
        cfhm_gp,
        cfhm_ref,
        cfhm_reg,
        prepare,
        scans_from_meshes,
    )
    from headrecon.evaluation import evaluate_intrinsic, generalization
    from headrecon.evaluation.plots import plot_intrinsic
    from headrecon.synthetic import default_models, sample_individuals

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, "
          f"torch threads {torch.get_num_threads()}", flush=True)
    t = time.perf_counter()
    d = default_models(args.cache_dir)
    head, face = d.head_model, d.face_model
    print(f"synthetic default: head {head.n_vertices} v / {head.shape.n_components} comps, "
          f"face {face.n_vertices} v / {face.shape.n_components} comps, "
          f"{len(d.test_heads)} test heads ({time.perf_counter() - t:.1f} s)", flush=True)
    if args.scan_seed == d.config.seed:
        raise SystemExit("--scan-seed must differ from the default build's seed")

    t = time.perf_counter()
    setup = prepare(head, face)
    t_setup = time.perf_counter() - t
    print(f"prepare: {t_setup:.1f} s; face covers {int(setup.template_face_mask.sum())} "
          "template vertices", flush=True)

    # --- the face-scan set: new people, exact faces on the face template
    people = sample_individuals(args.n_scans, torch.Generator().manual_seed(args.scan_seed))
    known = np.concatenate([d.head_individuals.latents, d.face_individuals.latents,
                            d.test_heads.latents])
    gap = np.sqrt(((people.latents[:, None] - known[None]) ** 2).sum(-1)).min()
    assert gap > 1e-6, "a scan person coincides with a training/test person"
    faces_v = d.population.individuals(people, "face")
    faces_v = np.stack([setup.head_from_face.apply(v) for v in faces_v])
    groups = [f"group{int(g)}" for g in people.labels.group]
    scans = scans_from_meshes(setup.face, faces_v, labels=groups,
                              names=[f"scan{i:03d}" for i in range(args.n_scans)])
    scan_truth = d.population.individuals(people, "head")  # their true heads
    print(f"scans: {args.n_scans} new synthetic people (seed {args.scan_seed}; nearest "
          f"training/test person {gap:.2f} latent units away), faces on the 'face' template",
          flush=True)

    results = {}
    t = time.perf_counter()
    results["cfhm-gp"] = cfhm_gp(head, face, setup=setup)
    print(f"cfhm-gp: {time.perf_counter() - t:.1f} s", flush=True)
    reg_names = []
    for i, (s1, s3) in enumerate(variants):
        name = "cfhm-reg" if i == 0 else f"cfhm-reg[{s1}/{s3}]"
        reg_names.append(name)
        t = time.perf_counter()
        results[name] = cfhm_reg(head, face, setup=setup, scans=scans,
                                 config=RegConfig(n_random_heads=args.n_random_heads,
                                                  stage1=s1, stage3=s3),
                                 generator=torch.Generator().manual_seed(1))
        rep = results[name].report
        print(f"{name} (stage 1 {s1}, stage 3 {s3}): {time.perf_counter() - t:.1f} s (stage 1 "
              f"{rep['seconds_stage1']:.1f} s, {rep['seconds_per_scan']:.2f} s/scan); "
              f"stage-1 holdout {rep['stage1_holdout']}", flush=True)
    t = time.perf_counter()
    results["cfhm-ref"] = cfhm_ref(head, face, setup=setup, scans=scans,
                                   gp_model=results["cfhm-gp"].model)
    rep = results["cfhm-ref"].report
    print(f"cfhm-ref: {time.perf_counter() - t:.1f} s (passes {rep['seconds_per_pass']})",
          flush=True)

    recon_err = {}
    for name in (*reg_names, "cfhm-ref"):
        recon_err[name] = _errors(results[name].reconstructions, scan_truth, head)
    mean_err = _errors(np.broadcast_to(head.shape.mean, scan_truth.shape), scan_truth, head)
    recon_err["head-mean (baseline)"] = mean_err
    p_h = head.shape.coefficients(scan_truth)
    recon_err["head model projection of the truth"] = _errors(
        head.shape.instance(p_h), scan_truth, head)
    print("per-scan reconstructions vs the scan people's true heads (mean per-vertex mm):")
    for k, v in recon_err.items():
        print(f"  {k:<38}" + "  ".join(f"{a} {b:.3f}" for a, b in v.items()))

    # --- intrinsic evaluation
    test = d.test_head_vertices("head")
    ks = _parse_ks(args.components)
    regions = {r: head.region(r) for r in REGIONS}
    models = {"head": head, **{n: r.model for n, r in results.items()}}
    curves = []
    t = time.perf_counter()
    for name in ("head", *reg_names, "cfhm-gp", "cfhm-ref"):
        m = models[name]
        kk = [k for k in ks if k <= m.shape.n_components]
        curves.append(evaluate_intrinsic(m.shape, test, kk, name=name, regions=regions,
                                         n_samples=args.samples,
                                         generator=torch.Generator().manual_seed(0)))
        print(f"  evaluated {name} ({m.shape.n_components} comps) "
              f"{time.perf_counter() - t:.0f} s", flush=True)
    table = {c.name: [c.at(k) for k in TABLE_KS if k in c.ks] for c in curves}
    print(f"\nintrinsic evaluation on {len(test)} held-out heads, {args.samples} "
          "specificity samples (mm; compactness = variance share)")
    w = max(10, max(map(len, table)) + 1)
    hdr = f"{'model':<{w}}{'k':>4}{'compact':>9}{'gen':>8}" + "".join(
        f"{'gen ' + r:>15}" for r in REGIONS) + f"{'spec':>8}"
    print(hdr)
    for name, rows in table.items():
        for row in rows:
            print(f"{name:<{w}}{row['k']:>4}{row['compactness']:>9.3f}"
                  f"{row['generalization_mm']:>8.3f}"
                  + "".join(f"{row[f'generalization_{r}_mm']:>15.3f}" for r in REGIONS)
                  + f"{row['specificity_mm']:>8.3f}")
    plot_intrinsic(curves, out / "intrinsic.png",
                   title=f"synthetic default: {len(test)} held-out heads, "
                         f"{args.n_scans} synthetic face scans")

    # --- bespoke models by group (Fig. 5b)
    t = time.perf_counter()
    ref = results["cfhm-ref"]
    bespoke = bespoke_models(ref, groups)
    rng = np.random.default_rng(0)
    test_groups = d.test_heads.labels.group
    bes_rows = []
    for g, bm in bespoke.items():
        gi = int(g.removeprefix("group"))
        tg = test[test_groups == gi]
        n_sub = bm.info.extra["bespoke"]["n_scans"]
        ctrl_ids = rng.choice(args.n_scans, n_sub, replace=False)
        ctrl = bespoke_model(ref, ctrl_ids, label=f"random{n_sub}")
        kk = [k for k in (1, 2, 5, 10, 15, 20, 25, 30) if k <= bm.shape.n_components]
        row = {"group": g, "n_scans": n_sub, "n_test": int(len(tg)), "ks": kk}
        for name, m in (("bespoke", bm), ("global cfhm-ref", ref.model),
                        ("random subset", ctrl), ("head", head)):
            gen, _ = generalization(m.shape, tg, kk)
            face_gen, _ = generalization(m.shape, tg, kk, vertex_ids=head.region("face"))
            row[name] = {"whole_mm": gen.tolist(), "face_mm": face_gen.tolist()}
        bes_rows.append(row)
    print(f"\nbespoke CFHM-ref by group ({time.perf_counter() - t:.0f} s): generalization "
          "(mm, whole head) on that group's test heads")
    for row in bes_rows:
        print(f"  {row['group']} ({row['n_scans']} scans, {row['n_test']} test heads) k="
              f"{row['ks']}")
        for name in ("bespoke", "random subset", "global cfhm-ref", "head"):
            print(f"    {name:<16}" + " ".join(f"{x:6.3f}" for x in row[name]["whole_mm"]))
    _plot_bespoke(bes_rows, out / "bespoke.png")

    result = {
        "description": "intrinsic evaluation of the synthetic head model and the three "
                       "CFHMs on the synthetic default's held-out heads (head template)",
        "reg_stages": {n: {"stage1": a, "stage3": b}
                       for n, (a, b) in zip(reg_names, variants, strict=True)},
        "scan_set": f"{args.n_scans} new synthetic people (sample_individuals, seed "
                    f"{args.scan_seed}; the default build draws from seed {d.config.seed}), "
                    "exact faces on the face template (MeIn3D's role)",
        "n_test": int(len(test)), "samples": args.samples, "regions": list(REGIONS),
        "seconds": {"prepare": t_setup,
                    **{n: r.report["seconds"] for n, r in results.items()},
                    "total": time.perf_counter() - t_all},
        "reports": {n: r.report for n, r in results.items()},
        "scan_reconstruction_errors": recon_err,
        "table": table,
        "curves": [c.to_dict() for c in curves],
    }
    from headrecon.io.jsonable import dump_json

    atomic_write_text(out / "intrinsic.json", dump_json(result) + "\n")
    atomic_write_text(out / "bespoke.json", json.dumps(bes_rows, indent=1) + "\n")
    print(f"\nwrote {out}/intrinsic.json, intrinsic.png, bespoke.json, bespoke.png; total "
          f"{time.perf_counter() - t_all:.0f} s")


def _plot_bespoke(rows: list[dict], path: Path) -> None:
    from headrecon.evaluation.plots import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 3.6), squeeze=False)
    for ax, row in zip(axes[0], rows, strict=True):
        for name in ("bespoke", "random subset", "global cfhm-ref", "head"):
            ax.plot(row["ks"], row[name]["whole_mm"], marker="o", ms=3, label=name)
        ax.set(title=f"{row['group']} ({row['n_test']} test heads)",
               xlabel="number of components", ylabel="generalization (mm)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("combine_synthetic", main))
