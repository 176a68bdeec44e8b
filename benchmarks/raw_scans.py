"""Raw scans end to end: synthetic scans with ground truth -> ``headrecon register
--template`` -> registration error, failure detection, throughput, and models built from
the registrations against models built from the true meshes.

Steps (each prints its figures):

1. A calibration set (``--calib-n`` good scans, seed ``--calib-seed``) and a benchmark set
   (``--n`` good and ``--broken`` broken scans, seed ``--seed``) of the synthetic default's
   population heads, written by ``headrecon synthetic scans`` (skin colours from
   headrecon.render.skin).
2. Landmarks, one JSON per scan (the form ``headrecon register --landmarks`` reads):
   ``--landmarks auto`` runs :func:`headrecon.render.scan_landmarks.scan_landmarks` on each
   scan (renders, face detector + 468-point mesh, ear network, depth back-projection,
   fusion; corrected to the model's landmarks); ``--landmarks truth``: the true positions
   plus Gaussian noise of ``--landmark-noise`` mm per axis. Prints ``landmark error mm``
   (mean 3D distance to the truth over the good scans' landmarks, head mm) of those used.
3. ``headrecon register CALIB --template synthetic-head``; the failure thresholds are set
   from its statistics alone (:func:`headrecon.registration.quality.calibrate_rules`:
   prediction bounds at ``--level``, never below the worst good value plus
   ``--margin``) and written to ``OUT/rules.json``; ``--calibrate-only`` stops here.
4. ``headrecon register BENCH --template synthetic-head --quality OUT/rules.json
   --workers W``. Prints ``registration error mm: X`` (mean per-vertex distance of the
   registered template to the true correspondence, in the head's mm (the scan's scale
   divided out), over the truly observed vertices: the headline), the same over all
   vertices, per kind of broken scan whether it was caught, ``failure recall: X`` and
   ``failure precision: Y`` (positives: the broken scans; the good scans are the
   negatives).
5. Throughput: the first ``--timing-scans`` good scans registered again (``--force``) on 1
   and on 2 Ray workers: ``scans per minute`` from each command's wall time (Ray's start
   included); with ``--landmarks auto`` end to end (``register`` without ``--landmarks``
   finds each scan's landmarks itself).
6. A model from the registered good scans that passed (similarity GPA + PCA,
   :func:`headrecon.registration.build_model`) against one from the same heads' true
   meshes: generalization and specificity (:mod:`headrecon.evaluation.intrinsic`) on the
   synthetic default's held-out heads, side by side.
7. With ``../shared/data`` present (benchmarks/_data.py): ICT-FaceKit gets its own
   calibration (``--ict-calib-n`` samples, seed ``--calib-seed``, scanned, landmarked and
   registered onto ICT-FaceKit's template; thresholds ``OUT/ict-rules.json``: those of the
   synthetic head model reject ICT-FaceKit's good scans), then ``--ict-n`` samples (seed
   ``--seed``) and ``--ict-broken`` broken ones registered with those thresholds:
   registration error, how many good ones pass, which broken ones are caught.

Run (from the repository root): ``.venv/bin/python benchmarks/raw_scans.py [--n 10]
[--broken 8] [--calib-n 16] [--level 0.95] [--timing-scans 4] [--ict-n 2] [--ict-calib-n 4]
[--ict-broken 0] [--ict-rules RULES.json] [--landmarks auto|truth] [--out DIR]
[--skip synthetic,timing,model,ict]``
(``--skip synthetic``: the ICT-FaceKit step alone, e.g. in a second process beside a
``--skip ict`` run). Measured cost on the shared 2-core machine (2026-12-20,
load 3-6, docs/scans.md): ``--n 6 --broken 8 --calib-n 6 --timing-scans 2 --ict-n 2``
took 25 min, of which the 2 ICT-FaceKit registrations 12 min (26,719-vertex template);
``--n 8 --broken 8 --calib-n 8 --skip timing,ict`` took 14.6 min (load 2-4.5);
per synthetic scan ~10-13 s of landmarks and ~10 s of registration. 2026-12-22 (load
2-4.8): ``--n 10 --broken 8 --calib-n 16 --skip timing,ict`` 8.8 min beside
``--skip synthetic,timing,model --ict-n 2 --ict-calib-n 4`` 18.3 min (~170 s per
ICT-FaceKit registration). Everything is
written under ``--out`` (default a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _data


def _cli(*argv: str) -> int:
    from headrecon.cli.main import main

    return main([str(a) for a in argv])


def _scan_set(out: Path, n: int, broken: int, seed: int, model: str) -> list[dict]:
    rc = _cli("synthetic", "scans", "-o", out, "--n", n, "--broken", broken, "--seed", seed,
              "--model", model)
    if rc != 0:
        raise SystemExit(f"headrecon synthetic scans failed ({rc})")
    return json.loads((out / "truth" / "index.json").read_text())["scans"]


def _landmarks(out: Path, index: list[dict], kind: str, noise: float, seed: int,
               model_spec: str = "synthetic-head") -> dict:
    """Write one landmark JSON per scan (``out/landmarks/NAME.json``, the form
    ``headrecon register --landmarks`` reads) and score the landmarks on the good scans.

    ``truth``: the true positions plus N(0, ``noise``^2) per axis. ``auto``:
    :func:`headrecon.render.scan_landmarks.scan_landmarks` on each scan, corrected to the
    model's convention; a scan without a face gets an empty file (register then rejects
    it). Errors are 3D distances in the head's mm (the scan's scale divided out) over the
    landmarks found that the truth has.
    """
    from headrecon.io import read_mesh, resolve_model

    (out / "landmarks").mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    model = None
    if kind == "auto":
        from headrecon.render.scan_landmarks import scan_landmarks

        model = resolve_model(model_spec)
    errs: dict[str, list[float]] = {"all": [], "ibug": [], "inner": [], "ear": []}
    per_scan, secs, found, good = [], [], 0, 0
    for r in index:
        truth = json.loads((out / "truth" / f"{r['name']}.landmarks.json").read_text())
        if kind == "auto":
            scan = read_mesh(out / "scans" / f"{r['name']}.ply")
            col = (None if scan.colors is None
                   else np.rint(255 * np.clip(scan.colors, 0, 1)).astype(np.uint8))
            t0 = time.perf_counter()
            res = scan_landmarks(scan.vertices, scan.faces, col, model=model)
            secs.append(time.perf_counter() - t0)
            points = res.to_json_dict()
            detected = res.detected
        else:
            points = {n: (np.asarray(p) + rng.normal(0.0, noise, 3)).tolist()
                      for n, p in truth.items()}
            detected = True
        (out / "landmarks" / f"{r['name']}.json").write_text(json.dumps(points))
        if r["broken"] is not None:
            continue
        good += 1
        found += detected
        scale = float(np.load(out / "truth" / f"{r['name']}.npz")["scale"])
        e = {n: float(np.linalg.norm(np.asarray(points[n]) - truth[n])) / scale
             for n in points if n in truth}
        errs["all"] += list(e.values())
        errs["ibug"] += [x for n, x in e.items() if n.startswith("ibug")]
        errs["inner"] += [x for n, x in e.items() if n.startswith("ibug") and int(n[4:]) > 17]
        errs["ear"] += [x for n, x in e.items() if n.startswith("ear_")]
        per_scan.append(float(np.mean(list(e.values()))) if e else float("nan"))
    summary = {"kind": kind, "mean_mm": float(np.mean(errs["all"])) if errs["all"]
               else float("nan"), "per_scan_mm": per_scan, "detected": found, "good": good,
               "seconds_per_scan": float(np.median(secs)) if secs else None}
    for k, x in errs.items():
        if x:
            summary[f"{k}_median_mm"] = float(np.median(x))
            summary[f"{k}_p90_mm"] = float(np.percentile(x, 90))
    return summary


def _print_landmarks(label: str, s: dict, noise: float) -> None:
    if s["kind"] == "truth":
        print(f"{label} landmarks: true positions + N(0, {noise} mm^2) per axis")
    else:
        print(f"{label} landmarks: automatic (headrecon.render.scan_landmarks, model "
              f"convention), a face on {s['detected']}/{s['good']} good scans, "
              f"{s['seconds_per_scan']:.1f} s per scan (median over all scans)")
        parts = [f"{k} median {s[f'{k}_median_mm']:.2f} / p90 {s[f'{k}_p90_mm']:.2f}"
                 for k in ("ibug", "inner", "ear") if f"{k}_median_mm" in s]
        print("  " + "; ".join(parts) + " mm (inner: iBUG 18-68)")
    print(f"landmark error mm: {s['mean_mm']:.2f}  ({label}: mean over the good scans' "
          f"landmarks, head mm)")


def _register(scans: Path, out: Path, template: str, *extra, files: bool = True) -> float:
    """``headrecon register SCANS --template``, with the landmark files beside ``scans``
    (``files``) or without ``--landmarks`` (register finds them itself); wall seconds."""
    t = time.perf_counter()
    lm = (["--landmarks", "-", str(scans.parent / "landmarks" / "{stem}.json")] if files
          else [])
    rc = _cli("register", scans, "--template", template, "-o", out, *lm, *extra)
    if rc != 0:
        print(f"  (register exited {rc}: some scan raised an error; see the report)")
    return time.perf_counter() - t


def _rows(out: Path) -> dict[str, dict]:
    rep = json.loads((out / "report.json").read_text())
    return {Path(r["scan"]).stem: r for r in rep["scans"]}


def _errors(set_dir: Path, reg_dir: Path, index: list[dict]) -> tuple[list, list, dict]:
    from headrecon.io import read_mesh

    rows = _rows(reg_dir)
    obs, allv, meshes = [], [], {}
    for r in index:
        if r["broken"] is not None:
            continue
        row = rows[r["name"]]
        if row["output"] is None:
            continue
        tr = np.load(set_dir / "truth" / f"{r['name']}.npz")
        reg = read_mesh(row["output"]).vertices
        e = np.linalg.norm(reg - tr["vertices"], axis=1) / float(tr["scale"])
        obs.append(float(e[tr["observed"]].mean()))
        allv.append(float(e.mean()))
        meshes[r["name"]] = (reg, row["status"])
    return obs, allv, meshes


def _intrinsic(reg_meshes, true_meshes, faces, test, ks):
    from headrecon.evaluation.intrinsic import generalization, specificity
    from headrecon.registration import build_model, procrustes

    out = {}
    for name, meshes in (("registered scans", reg_meshes), ("true meshes", true_meshes)):
        m = build_model(np.stack(meshes), faces, align=True, scale=True)
        mean = m.shape.mean
        t = np.stack([procrustes(x, mean, scale=True).apply(x) for x in test])
        k = [k for k in ks if k <= m.shape.n_components]
        import torch

        g, _ = generalization(m.shape, t, k)
        s, _ = specificity(m.shape, t, k, n_samples=500,
                           generator=torch.Generator().manual_seed(0))
        out[name] = {"ks": k, "generalization_mm": g.tolist(), "specificity_mm": s.tolist()}
    return out


def _good_statistics(reg_dir: Path) -> list:
    """Statistics of every registration in ``reg_dir`` (a calibration set's: all good)."""
    from headrecon.registration.quality import QualityStatistics

    return [QualityStatistics(**r["statistics"]) for r in _rows(reg_dir).values()
            if r["statistics"] is not None]


def _synthetic(args, root: Path, results: dict, work: list, skip: set) -> None:
    """Steps 1-6: calibration and benchmark sets of the synthetic default."""
    from headrecon.registration.quality import calibrate_rules

    # 1-3: calibration
    cal = root / "calibration"
    t0 = time.perf_counter()
    cal_index = _scan_set(cal, args.calib_n, 0, args.calib_seed, "synthetic-head")
    print(f"calibration set: {len(cal_index)} good scans (seed {args.calib_seed}) in "
          f"{time.perf_counter() - t0:.0f} s")
    t0 = time.perf_counter()
    cal_lm = _landmarks(cal, cal_index, args.landmarks, args.landmark_noise, args.calib_seed)
    _print_landmarks(f"calibration ({time.perf_counter() - t0:.0f} s)", cal_lm,
                     args.landmark_noise)
    secs = _register(cal / "scans", cal / "registered", "synthetic-head", *work)
    stats = _good_statistics(cal / "registered")
    rules = calibrate_rules(stats, margin=args.margin, level=args.level or None,
                            source=f"calibrated on {len(stats)} scans, seed {args.calib_seed}")
    (root / "rules.json").write_text(json.dumps(rules.to_dict(), indent=1))
    cal_obs, cal_all, _ = _errors(cal, cal / "registered", cal_index)
    print(f"calibration: {len(stats)} registrations in {secs:.0f} s; registration error over "
          f"observed vertices {np.mean(cal_obs):.2f} mm; thresholds: "
          + ", ".join(f"{k} {v:.3g}" for k, v in rules.to_dict().items()
                      if isinstance(v, float)))
    results["rules"] = rules.to_dict()
    if args.calibrate_only:
        return

    # 4: benchmark
    bench = root / "benchmark"
    index = _scan_set(bench, args.n, args.broken, args.seed, "synthetic-head")
    print(f"benchmark set: {args.n} good + {args.broken} broken scans (seed {args.seed}), "
          f"{np.mean([r['n_vertices'] for r in index]):.0f} scan vertices on average")
    t0 = time.perf_counter()
    lm = _landmarks(bench, index, args.landmarks, args.landmark_noise, args.seed)
    _print_landmarks(f"benchmark ({time.perf_counter() - t0:.0f} s)", lm, args.landmark_noise)
    secs = _register(bench / "scans", bench / "registered", "synthetic-head", "--quality",
                     root / "rules.json", *work)
    obs, allv, meshes = _errors(bench, bench / "registered", index)
    print(f"registered {len(index)} scans in {secs:.0f} s")
    print(f"registration error mm: {np.mean(obs):.2f}  (headline: mean over the good scans of "
          f"the mean over truly observed vertices; per scan {np.round(obs, 2).tolist()})")
    print(f"registration error over all vertices mm: {np.mean(allv):.2f}")
    rows = _rows(bench / "registered")
    tp = fp = fn = 0
    per_kind: dict[str, list] = {}
    for r in index:
        failed = rows[r["name"]]["status"] == "failed"
        if r["broken"] is None:
            fp += failed
            if failed:
                print(f"  false alarm {r['name']}: {rows[r['name']]['failure_reasons']}")
        else:
            tp += failed
            fn += not failed
            per_kind.setdefault(r["broken"], []).append(failed)
    for k, v in per_kind.items():
        print(f"  broken '{k}': {sum(v)}/{len(v)} caught")
    recall = tp / max(tp + fn, 1)
    precision = tp / max(tp + fp, 1)
    print(f"failure recall: {recall:.2f}")
    print(f"failure precision: {precision:.2f}")
    results.update(landmarks=lm, calibration_landmarks=cal_lm,
                   landmark_error_mm=lm["mean_mm"], registration_error_mm=float(np.mean(obs)),
                   registration_error_all_mm=float(np.mean(allv)), per_scan_observed_mm=obs,
                   failure_recall=recall, failure_precision=precision,
                   per_kind={k: [int(x) for x in v] for k, v in per_kind.items()},
                   register_seconds=secs)

    # 5: throughput
    if "timing" not in skip and args.timing_scans > 0:
        sub = root / "timing" / "scans"
        sub.mkdir(parents=True, exist_ok=True)
        (root / "timing" / "landmarks").mkdir(exist_ok=True)
        good = [r["name"] for r in index if r["broken"] is None][:args.timing_scans]
        for nm in good:
            (sub / f"{nm}.ply").write_bytes((bench / "scans" / f"{nm}.ply").read_bytes())
            (root / "timing" / "landmarks" / f"{nm}.json").write_bytes(
                (bench / "landmarks" / f"{nm}.json").read_bytes())
        speed = {}
        # auto: end to end (register finds the landmarks itself); truth: given the files
        auto = args.landmarks == "auto"
        what = "landmarks + registration" if auto else "registration, landmark files given"
        for w in (1, 2):
            s = _register(sub, root / "timing" / f"w{w}", "synthetic-head", "--workers", w,
                          "--force", "--sheet", 0, files=not auto)
            speed[w] = 60.0 * len(good) / s
            print(f"scans per minute on {w} worker{'s' if w > 1 else ''}: {speed[w]:.2f} "
                  f"({what}; {len(good)} scans in {s:.0f} s, Ray's start included)")
        results["scans_per_minute"] = speed

    # 6: models from registrations against models from the truth
    if "model" not in skip:
        from headrecon.synthetic import default_models

        d = default_models()
        truth_heads = []
        reg_heads = []
        for r in index:
            if r["broken"] is None and r["name"] in meshes and meshes[r["name"]][1] == "ok":
                tr = np.load(bench / "truth" / f"{r['name']}.npz")
                truth_heads.append(tr["vertices"])
                reg_heads.append(meshes[r["name"]][0])
        if len(reg_heads) >= 3:
            test = d.test_head_vertices("head")
            ks = [1, 2, 3, 5, len(reg_heads) - 1]
            res = _intrinsic(reg_heads, truth_heads, d.head_model.faces, test,
                             sorted(set(ks)))
            print(f"models from {len(reg_heads)} registered scans vs the same heads' true "
                  f"meshes (similarity GPA + PCA; {len(test)} held-out heads; 500 samples):")
            print("| k | generalization mm (registered) | generalization mm (true) | "
                  "specificity mm (registered) | specificity mm (true) |")
            a, b = res["registered scans"], res["true meshes"]
            for i, k in enumerate(a["ks"]):
                print(f"| {k} | {a['generalization_mm'][i]:.2f} | {b['generalization_mm'][i]:.2f}"
                      f" | {a['specificity_mm'][i]:.2f} | {b['specificity_mm'][i]:.2f} |")
            results["intrinsic"] = res
        else:
            print("models: fewer than 3 registrations passed; no comparison")


def _ict(args, root: Path, results: dict) -> None:
    """Step 7: ICT-FaceKit samples, with thresholds calibrated on ICT-FaceKit scans."""
    from headrecon.io import save_model
    from headrecon.registration.quality import calibrate_rules

    model = _data.ict_model()
    if model is None:
        print("ICT-FaceKit: ../shared/data missing; skipped")
        return
    path = root / "ict-facekit.npz"
    save_model(model, path)
    # its own calibration: thresholds of the synthetic head model reject ICT-FaceKit's
    # good scans (another template, another span); --ict-rules reuses one
    rules_path = Path(args.ict_rules) if args.ict_rules else root / "ict-rules.json"
    if args.ict_rules:
        print(f"ICT-FaceKit thresholds from {rules_path}")
    else:
        cal = root / "ict-calibration"
        cal_index = _scan_set(cal, args.ict_calib_n, 0, args.calib_seed, str(path))
        cal_lm = _landmarks(cal, cal_index, args.landmarks, args.landmark_noise,
                            args.calib_seed, str(path))
        _print_landmarks("ICT-FaceKit calibration", cal_lm, args.landmark_noise)
        secs = _register(cal / "scans", cal / "registered", str(path), "--sheet", 0)
        stats = _good_statistics(cal / "registered")
        co, ca, _ = _errors(cal, cal / "registered", cal_index)
        results["ict_calibration"] = {"observed_mm": co, "all_mm": ca, "seconds": secs,
                                      "landmarks": cal_lm}
        if len(stats) >= 3:
            rules = calibrate_rules(stats, margin=args.margin, level=args.level or None,
                                    source=f"ICT-FaceKit, calibrated on {len(stats)} scans, "
                                    f"seed {args.calib_seed}")
            rules_path.write_text(json.dumps(rules.to_dict(), indent=1))
            print(f"ICT-FaceKit calibration: {len(stats)} registrations in {secs:.0f} s; "
                  f"registration error over observed vertices {np.mean(co):.2f} mm; "
                  "thresholds: " + ", ".join(f"{k} {v:.3g}" for k, v in rules.to_dict().items()
                                             if isinstance(v, float)))
            results["ict_rules"] = rules.to_dict()
        else:
            rules_path = None
            print(f"ICT-FaceKit calibration: only {len(stats)} registrations; built-in "
                  "thresholds")
    ict = root / "ict"
    ict_index = _scan_set(ict, args.ict_n, args.ict_broken, args.seed, str(path))
    ict_lm = _landmarks(ict, ict_index, args.landmarks, args.landmark_noise, args.seed,
                        str(path))
    _print_landmarks("ICT-FaceKit", ict_lm, args.landmark_noise)
    q = ["--quality", rules_path] if rules_path else []
    secs = _register(ict / "scans", ict / "registered", str(path), "--sheet", 0, *q)
    o, a, _ = _errors(ict, ict / "registered", ict_index)
    rows = _rows(ict / "registered")
    print(f"ICT-FaceKit samples ({args.ict_n} good + {args.ict_broken} broken scans, "
          f"{model.n_vertices}-vertex template, {secs:.0f} s)" + (
              f": registration error over observed vertices {np.mean(o):.2f} mm (per scan "
              f"{np.round(o, 2).tolist()}), over all {np.mean(a):.2f} mm" if o else ""))
    passed, per_kind = 0, {}
    for r in ict_index:
        failed = rows[r["name"]]["status"] == "failed"
        if r["broken"] is None:
            passed += not failed
            if failed:
                print(f"  ICT-FaceKit good scan rejected {r['name']}: "
                      f"{rows[r['name']]['failure_reasons']}")
        else:
            per_kind.setdefault(r["broken"], []).append(failed)
    for k, v in per_kind.items():
        print(f"  ICT-FaceKit broken '{k}': {sum(v)}/{len(v)} caught")
    which = "built in" if rules_path is None else f"from {rules_path.name}"
    if args.ict_n:
        print(f"ICT-FaceKit good scans passing: {passed}/{args.ict_n} (thresholds {which})")
    results["ict"] = {"observed_mm": o, "all_mm": a, "seconds": secs, "landmarks": ict_lm,
                      "passed": passed, "n": args.ict_n,
                      "per_kind": {k: [int(x) for x in v] for k, v in per_kind.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10, help="good benchmark scans")
    ap.add_argument("--broken", type=int, default=8, help="broken benchmark scans")
    ap.add_argument("--calib-n", type=int, default=16,
                    help="good calibration scans (the built-in QualityRules come from 16)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calib-seed", type=int, default=1000)
    ap.add_argument("--landmarks", choices=("auto", "truth"), default="auto",
                    help="automatic landmarks (default) or the truth plus noise")
    ap.add_argument("--landmark-noise", type=float, default=1.0, help="mm per axis")
    ap.add_argument("--margin", type=float, default=0.25, help="calibration margin")
    ap.add_argument("--level", type=float, default=0.95,
                    help="calibration: probability that a new good scan passes every rule "
                    "(prediction bound, calibrate_rules); 0: the worst-good bound alone")
    ap.add_argument("--workers", type=int, default=0, help="workers of the main runs")
    ap.add_argument("--timing-scans", type=int, default=4)
    ap.add_argument("--ict-n", type=int, default=2, help="ICT-FaceKit benchmark scans")
    ap.add_argument("--ict-calib-n", type=int, default=4,
                    help="ICT-FaceKit calibration scans (its own thresholds; >= 3)")
    ap.add_argument("--ict-broken", type=int, default=0, help="ICT-FaceKit broken scans")
    ap.add_argument("--ict-rules", default=None, metavar="RULES.json",
                    help="ICT-FaceKit thresholds of an earlier run (no ICT calibration)")
    ap.add_argument("--calibrate-only", action="store_true")
    ap.add_argument("--skip", default="",
                    help="comma list of synthetic (steps 1-6), timing, model, ict")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    skip = {s for s in args.skip.split(",") if s}
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="raw_scans-"))
    root.mkdir(parents=True, exist_ok=True)
    results: dict = {"args": vars(args)}
    print(f"output: {root}")
    work = ["--workers", args.workers] if args.workers else []

    if "synthetic" not in skip:
        _synthetic(args, root, results, work, skip)
    if args.calibrate_only:
        (root / "results.json").write_text(json.dumps(results, indent=1, default=str))
        return 0
    if "ict" not in skip and args.ict_n + args.ict_broken > 0:
        _ict(args, root, results)

    (root / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print(f"results: {root / 'results.json'}")
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("raw_scans", main))
