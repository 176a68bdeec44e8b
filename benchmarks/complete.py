"""``headrecon complete`` on held-out heads with known geometry, beside ``reconstruct``.

Per held-out head of the synthetic default (exact geometry, in no model's training set),
one frontal render (the evaluation's renderer, painted features) and these inputs:

* ``mediapipe``: the face mesh the detector gives for the render (468 points, pixels and
  MediaPipe's relative depth: units unknown, the similarity's scale is taken), completed
  with the measured noise of such meshes (``headrecon complete``'s default for them:
  :mod:`headrecon.reconstruct.complete_noise`, 40 renders of calibration heads, not
  these); ``mediapipe as a surface``: the same mesh with 2 mm isotropic noise, all kept;
* ``surrey``: a Surrey Face Model 3448 fit of the render (``fit_image``, iBUG-68, the
  eos topology; needs ``--sfm DIR``, skipped without it), completed with the measured
  noise of such fits (``--observation image-fit``); ``surrey as a surface`` likewise;
* ``face-model``: the head's exact face in the synthetic face model's topology (an ideal
  fit in another model's topology);
* ``scan``: a raw synthetic face scan (three frontal range views, noise, holes, random
  pose and scale) with its landmarks *detected* by the scan landmarking (renders,
  detector, back-projection);

each completed with the head model (``complete_head``), and ``reconstruct`` of the same
render. Scored as the project's evaluation scores heads
(:func:`headrecon.evaluation.reconstruction.head_errors`: similarity alignment, distance
of each ground-truth vertex of the 26,001-vertex test template to the nearest point of the
result, mm; also over the test template's face and cranium), against the mean head's.
The calibrations' time is printed once (they are stored and reused).
Also: the error of the posterior mean alone (no kept
face, ``post.``), the vertices kept from the input (``kept``; with a measured noise only
where that kind of input is within 1 mm of the truth), the kept face's largest distance
to the input (mm), the mean distance of
the input's points to the completed head where it was kept (``in->out``: detail the
model's resolution cannot carry) and the time of the completion alone.

Run: ``.venv/bin/python -m benchmarks complete
[--heads 5] [--sfm /path/to/sfm] [--noise-sweep]``. Prints a table (also written to
``benchmarks/results/complete.md``); ``--json FILE`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _scan_input(truth, landmarks, i, model, cache):
    import torch

    from headrecon.render.scan_landmarks import ScanLandmarkConfig, scan_landmarks
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors
    from headrecon.rng import make_generator
    from headrecon.synthetic.scans import ScanConfig, make_scan

    cfg = ScanConfig(views=((-50.0, 0.0), (0.0, 10.0), (50.0, 0.0)), hair_probability=0.0,
                     shoulders_probability=0.0, cap_probability=0.0)
    # a textured scan, as a real one (the painted brows, eyes and lips of the renders)
    colors = face_feature_colors(truth.vertices, landmarks, skin_colors(
        truth.n_vertices, sample_skin_tone(make_generator(i))))
    s = make_scan(truth.vertices, truth.faces, colors=colors, landmarks=landmarks, config=cfg,
                  generator=torch.Generator().manual_seed(1000 + i))
    col = np.rint(255 * np.clip(s.colors, 0, 1)).astype(np.uint8)
    res = scan_landmarks(s.vertices, s.faces, col, model=model,
                         config=ScanLandmarkConfig(ears=False), cache=cache)
    if not res.detected:
        return s, None
    return s, {k: np.asarray(v) for k, v in res.points.items() if k.startswith("ibug")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--heads", type=int, default=5)
    ap.add_argument("--model", default="synthetic-head")
    ap.add_argument("--sfm", default=None, help="Surrey Face Model folder (sfm_shape_3448.bin)")
    ap.add_argument("--no-reconstruct", action="store_true")
    ap.add_argument("--noise-sweep", action="store_true",
                    help="also the face-model and mediapipe inputs at noise 1, 2, 3 mm")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from headrecon.evaluation.reconstruction import head_errors, synthetic_head_test_set
    from headrecon.fitting.dense import dense_map_for
    from headrecon.io import resolve_model
    from headrecon.landmarks2d import landmarks as detect
    from headrecon.landmarks2d.maps import canonical_face_mesh
    from headrecon.mesh import Mesh
    from headrecon.reconstruct.complete import (
        CompleteConfig,
        complete_head,
        mediapipe_landmarks,
        topology_landmarks,
    )
    from headrecon.render import render_test_views
    from headrecon.synthetic import default_models

    SIMILARITY = CompleteConfig(units="similarity")  # pixels: never guessed as a unit
    d = default_models(args.cache_dir)
    model = resolve_model(args.model, args.cache_dir)
    tests = synthetic_head_test_set(args.heads, args.cache_dir)
    views = render_test_views(tests, yaws=(0.0,))
    dmap = dense_map_for(model, cache_dir=args.cache_dir)
    tri = canonical_face_mesh().faces
    sfm = None
    if args.sfm:
        from headrecon.io import load_sfm

        sfm = load_sfm(args.sfm)

    from headrecon.reconstruct.complete_noise import (
        calibrate_input_noise,
        image_fit_input,
        mediapipe_input,
    )
    from headrecon.render import render_head_images

    calibrated = {}
    for name, (make, settings) in (("mediapipe", mediapipe_input(model, args.cache_dir)),
                                   *((("surrey", image_fit_input(sfm, args.cache_dir)),)
                                     if sfm is not None else ())):
        t = time.perf_counter()
        calibrated[name] = calibrate_input_noise(model, make, settings,
                                                 render_views=render_head_images,
                                                 cache=args.cache_dir)
        n = calibrated[name]
        print(f"noise of {name} inputs: {n.source}; {time.perf_counter() - t:.1f} s (stored: "
              f"0 s when reused); median bias {np.median(np.abs(n.bias_mm[n.observed()])):.2f}"
              f" mm, spread {np.median(n.sd_mm[n.observed()]):.2f} mm; within 1 mm of the "
              f"truth at {int((n.rms_mm <= 1.0).sum())} of {int(n.observed().sum())} "
              f"vertices", flush=True)

    regions = {r: tests.regions[r] for r in ("face", "cranium") if r in tests.regions}
    by_region: dict[tuple, dict] = {}

    def score(mesh, i, truth=None, key=None):
        truth = tests.meshes[i] if truth is None else truth
        mm = head_errors(mesh, model.landmarks, truth, tests.landmarks).mm
        if key is not None:
            by_region[key] = {r: float(mm[ids].mean()) for r, ids in regions.items()}
        return float(mm.mean())

    rows: dict[str, list] = {}

    def add(kind, i, err, res=None, seconds=None, post=None):
        rows.setdefault(kind, []).append({
            "head": i, "error_mm": err, "posterior_only_mm": post,
            "region_error_mm": by_region.get((kind, i), {}),
            "kept_max_mm": None if res is None else res.face_deviation_mm["kept_max"],
            "input_to_output_mm": None if res is None
            else res.face_deviation_mm["input_to_output_mean"],
            "observed": None if res is None else res.n_observed,
            "units": None if res is None else res.units, "seconds": seconds})

    def run(kind, i, v, f, lm, truth=None, sp=None, cfg=None, noise=None):
        t = time.perf_counter()
        res = complete_head(model, v, f, lm, surface_points=sp, config=cfg, noise=noise)
        dt = time.perf_counter() - t
        add(kind, i, score(res.head, i, truth, (kind, i)), res, dt,
            score(model.mesh(res.model_from_input.inverse().apply(
                res.posterior_head.vertices)), i, truth))

    for view in views:
        i = view.head
        add("mean head", i, score(model.template, i, key=("mean head", i)))
        faces = detect(view.image, cache=args.cache_dir)
        if faces:
            lm, sp = mediapipe_landmarks(faces[0].points, dmap)
            run("mediapipe", i, faces[0].points, tri, lm, sp=sp, cfg=SIMILARITY,
                noise=calibrated["mediapipe"])
            run("mediapipe as a surface", i, faces[0].points, tri, lm, sp=sp, cfg=SIMILARITY)
        if sfm is not None:
            from headrecon.fitting.image import fit_image

            fit = fit_image(view.image, sfm, landmarks="ibug68", cache=args.cache_dir)
            v = fit.result.vertices[0]
            slm = topology_landmarks(v, sfm.faces, sfm)
            run("surrey", i, v, sfm.faces, slm, noise=calibrated["surrey"])
            run("surrey as a surface", i, v, sfm.faces, slm)
        face = d.test_head_mesh(i, "face")
        run("face-model", i, face.vertices, face.faces,
            topology_landmarks(face.vertices, face.faces, d.face_model))
        scan, lm = _scan_input(tests.meshes[i], tests.landmarks, i, model, args.cache_dir)
        if lm is not None:
            run("scan", i, scan.vertices, scan.faces, lm,
                truth=Mesh(scan.truth.vertices, tests.meshes[i].faces))
        if args.noise_sweep:
            for noise in (1.0, 3.0):
                cfg = CompleteConfig(noise_mm=noise)
                mcfg = CompleteConfig(noise_mm=noise, units="similarity")
                run(f"face-model noise {noise:g}", i, face.vertices, face.faces,
                    topology_landmarks(face.vertices, face.faces, d.face_model), cfg=cfg)
                if faces:
                    mlm, msp = mediapipe_landmarks(faces[0].points, dmap)
                    run(f"mediapipe noise {noise:g}", i, faces[0].points, tri, mlm, sp=msp,
                        cfg=mcfg)
        if not args.no_reconstruct:
            from headrecon.reconstruct import reconstruct

            t = time.perf_counter()
            rec = reconstruct(view.image, model, cache=args.cache_dir)
            add("reconstruct", i, score(rec.head, i, key=("reconstruct", i)), None,
                time.perf_counter() - t)
        print(f"head {i}: " + ", ".join(f"{k} {v[-1]['error_mm']:.2f}" for k, v in rows.items()
                                        if v and v[-1]["head"] == i), flush=True)

    print(f"\n{len(views)} held-out heads of the synthetic default, frontal renders; "
          f"mean per-vertex error (test template, similarity-aligned), mm")
    print(f"{'input':<24}{'n':>3}{'error':>8}{'face':>7}{'cranium':>9}{'post.':>7}"
          f"{'kept':>6}{'kept max':>10}{'in->out':>9}{'s':>7}")
    for kind, rs in rows.items():
        e = np.mean([r["error_mm"] for r in rs])
        po = [r["posterior_only_mm"] for r in rs if r["posterior_only_mm"] is not None]
        km = [r["kept_max_mm"] for r in rs if r["kept_max_mm"] is not None
              and np.isfinite(r["kept_max_mm"])]
        kept = [r["observed"] for r in rs if r["observed"] is not None]
        io = [r["input_to_output_mm"] for r in rs if r["input_to_output_mm"] is not None]
        s = [r["seconds"] for r in rs if r["seconds"] is not None]
        fe = np.mean([r["region_error_mm"].get("face", np.nan) for r in rs])
        ce = np.mean([r["region_error_mm"].get("cranium", np.nan) for r in rs])
        print(f"{kind:<24}{len(rs):>3}{e:>8.2f}{fe:>7.2f}{ce:>9.2f}"
              f"{(f'{np.mean(po):.2f}' if po else '-'):>7}"
              f"{(f'{np.mean(kept):.0f}' if kept else '-'):>6}"
              f"{(f'{max(km):.1e}' if km else '-'):>10}"
              f"{(f'{np.mean(io):.2f}' if io else '-'):>9}"
              f"{(f'{np.mean(s):.2f}' if s else '-'):>7}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    import sys

    import _results

    sys.exit(_results.run("complete", main))
