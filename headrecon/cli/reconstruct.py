"""``headrecon reconstruct PHOTO|DIR|GLOB ... -o DIR``: the full head from photos.

One photo writes its outputs into DIR; a folder, a pattern or several photos write one
folder per photo under DIR and a ``manifest.jsonl`` (:mod:`headrecon.runner`), in this
process or on Ray (``--workers N``, ``--address``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import (
    LANDMARKER_MODELS,
    add_batch_flags,
    add_cache_flag,
    add_dense_map_flag,
    add_device_flag,
    add_ear_refit_flag,
    add_fit_settings_flags,
    add_json_flag,
    as_typed,
    batch_config,
    check_device,
    check_output_dir,
    dump_json,
    emit,
    namespace,
    pipeline_fit_config,
    refit_sigma,
    run_batch_command,
    worker_setup,
    write_config,
)


def check_artifacts(args: argparse.Namespace, model) -> None:
    """What the pipeline needs, checked before any work: the refined dense map (or
    ``--dense-map initial``) and the noise calibration of these fits (or
    ``--uncalibrated``, or ``--regression gaussian``: the noise-free conditional asked for
    by name). A missing one stops with the command that builds it."""
    import logging

    from ..landmarks2d import LandmarkerConfig
    from ..reconstruct import RegressorConfig
    from ..reconstruct.noise import find_noise, missing_noise_error, observation_key
    from .fit import check_dense_map

    args.landmarks = args.landmarks or "dense"
    check_dense_map(args, model)
    cfg = RegressorConfig(seed=args.seed)
    key = observation_key(LandmarkerConfig(model=args.landmarker), pipeline_fit_config(args))
    noise_free = args.uncalibrated or getattr(args, "regression", None) == "gaussian"
    if find_noise(model, cfg, args.cache_dir, detector=key) is None:
        if not noise_free:
            raise as_typed(missing_noise_error(model, cfg, key), model, str(args.model))
        logging.getLogger("headrecon.cli").warning(
            "%r has no noise calibration for fits %r: regressing with the noise-free "
            "conditional, as asked; its σ is written as std_mm_uncalibrated.npy",
            model.info.name, key)


def _load(args: argparse.Namespace) -> dict:
    """The model and its regressor (the big read-only objects of a batch)."""
    from ..ears import find_ear_model
    from ..io import resolve_model
    from ..reconstruct import RegressorConfig, cached_regressor, check_reconstruct_model

    find_ear_model(args.ear_model, args.cache_dir)
    model = resolve_model(args.model, args.cache_dir)
    check_reconstruct_model(model)  # before the regressor is built
    import logging
    import time

    from ..artifacts import default_store
    from ..landmarks2d import LandmarkerConfig
    from ..provenance import source_id_of
    from ..reconstruct.noise import observation_key
    from ..reconstruct.regressor import REGRESSOR_KIND, regressor_settings

    cfg = RegressorConfig(seed=args.seed)
    log = logging.getLogger("headrecon.cli")
    check_artifacts(args, model)
    # a missing regressor is built here, said before and timed (never a silent wait)
    missing = default_store(args.cache_dir).get(REGRESSOR_KIND, source_id_of(model),
                                                regressor_settings(cfg)) is None
    if missing:
        log.warning("no regressor of %r in the artifact store: fitting it now (once, then "
                    "reused)", model.info.name)
    t0 = time.perf_counter()
    # the noise calibration measured on fits like these: --landmarker's detections and the
    # fit settings of --photometric / --set
    regressor = cached_regressor(model, cfg, args.cache_dir,
                                 detector=observation_key(
                                     LandmarkerConfig(model=args.landmarker),
                                     pipeline_fit_config(args)))
    if missing:
        log.warning("regressor of %r fitted in %.1f s: %s", model.info.name,
                    time.perf_counter() - t0, regressor.artifacts[0]["path"])
    return {"model": model, "regressor": regressor}


def _run_one(args: argparse.Namespace, image, out: Path, model, regressor) -> tuple[dict, str]:
    import numpy as np

    from ..atomic import atomic_path, atomic_write_text
    from ..ears import EarConfig
    from ..io import write_mesh
    from ..landmarks2d import LandmarkerConfig
    from ..reconstruct import reconstruct
    from ..render import Renderer, save_png, turntable

    out.mkdir(parents=True, exist_ok=True)
    rec = reconstruct(image, model, regressor=regressor, cache=args.cache_dir,
                      uncalibrated=args.uncalibrated,
                      allow_initial_map=args.dense_map == "initial",
                      fit_config=pipeline_fit_config(args), ears=args.ears,
                      landmarks=args.landmarks,
                      landmarker_config=LandmarkerConfig(model=args.landmarker),
                      ear_config=EarConfig(network=args.ear_model),
                      method=getattr(args, "regression", None),
                      ear_refit_sigma=refit_sigma(args),
                      device=None if args.device == "cpu" else args.device)
    files = {}
    for key, mesh in (("head", rec.head), ("head_expression", rec.head_expression)):
        for ext in ("obj", "ply"):
            files[f"{key}.{ext}"] = str(write_mesh(mesh, out / f"{key}.{ext}"))
    # The per-vertex uncertainty (std, mm) goes with every reconstruction: an array and
    # the head coloured blue (0 mm) to red (the largest std). An uncalibrated one (no
    # measured observation noise: it under-states the error) is never written under the
    # name of a measured one: std_mm_uncalibrated.npy, uncertainty_uncalibrated.ply.
    tag = "" if rec.uncertainty == "calibrated" else "_uncalibrated"
    std_name, ply_name = f"std_mm{tag}.npy", f"uncertainty{tag}.ply"
    with atomic_path(out / std_name, suffix=".npy") as tmp:
        np.save(tmp, rec.std_mm.astype(np.float32))
    files[std_name] = str(out / std_name)
    s = rec.std_mm / max(float(rec.std_mm.max()), 1e-9)
    colors = np.stack([s, 0.3 * np.ones_like(s), 1 - s], 1)
    files[ply_name] = str(write_mesh(rec.head.with_colors(colors), out / ply_name))
    params = rec.parameters()
    params["std_mm"] = {"file": std_name, "median": float(np.median(rec.std_mm)),
                        "max": float(rec.std_mm.max()), "uncertainty": rec.uncertainty}
    if rec.radius_mm is not None:
        # The distance reading: per vertex the radii of the 1σ / 2σ (68.3 / 95.4 %) balls
        # of the calibrated 3x3 covariance, each level with its own variance factor
        # (ObservationNoise.tail_scale; std_mm read as isotropic under-covers at 2σ).
        with atomic_path(out / "radius_mm.npy", suffix=".npy") as tmp:
            np.save(tmp, rec.radius_mm.astype(np.float32))
        files["radius_mm.npy"] = str(out / "radius_mm.npy")
        params["radius_mm"] = {"file": "radius_mm.npy", "levels": [0.683, 0.954],
                               "median": np.median(rec.radius_mm, axis=0).tolist()}
    atomic_write_text(out / "parameters.json", dump_json(params) + "\n")
    files["parameters.json"] = str(out / "parameters.json")
    from ..landmarks2d import load_image

    photo = load_image(image)
    h, w = photo.shape[:2]
    with Renderer(w, h) as r:
        res = r.render(rec.head_expression, rec.camera, color=(0.75, 0.6, 0.5))
    alpha = res.mask[..., None] * 0.6
    overlay = (photo * (1 - alpha) + res.color * alpha).astype(np.uint8)
    files["overlay.png"] = str(save_png(out / "overlay.png", overlay))
    files["turntable.png"] = str(save_png(out / "turntable.png", turntable(rec.head)))
    from ..render.viewer import write_viewer

    files["viewer.html"] = str(write_viewer(
        out, rec.head, rec.head_expression, rec.std_mm, photo, overlay=overlay,
        title=Path(image).name, facts={"model": str(args.model), "ears": rec.ear_source,
                                       "uncertainty": rec.uncertainty}))
    write_config(out, "reconstruct", args, ear_refit_sigma=refit_sigma(args))
    summary = {"files": files, "ear_source": rec.ear_source, "timings_s": rec.timings}
    return summary, "\n".join([f"wrote {v}" for v in files.values()]
                              + [f"ears: {rec.ear_source}",
                                 "seconds: " + ", ".join(
                                     f"{k} {v:.2f}" for k, v in rec.timings.items())])


def _shared(config: dict) -> dict:
    return _load(namespace(config))


def _batch_one(path: Path, folder: Path, ctx: dict) -> dict:
    from ..runner import final_folder

    args = namespace(vars(ctx["args"]), image=str(path), output=str(final_folder(folder)))
    summary, _ = _run_one(args, path, folder, ctx["model"], ctx["regressor"])
    return summary


def _run(args: argparse.Namespace) -> int:
    from ..runner import Job, is_batch

    check_device(args.device)
    refit_sigma(args)          # bad values stop before any work
    pipeline_fit_config(args)
    if is_batch(args.images):
        from ..io import resolve_model

        check_artifacts(args, resolve_model(args.model, args.cache_dir))  # before any photo
        job = Job(name="reconstruct", run=_batch_one, config=batch_config(args),
                  shared=_shared, setup=worker_setup)
        rc = run_batch_command(job, args.images, args)
        from ..render.viewer import write_batch_index
        from ..runner import MANIFEST, read_manifest

        write_batch_index(args.output, read_manifest(Path(args.output) / MANIFEST))
        return rc
    args.image = args.images[0]
    check_output_dir(args.output)
    from ..landmarks2d import _onnx

    _onnx.configure(device=args.device)
    big = _load(args)
    summary, text = _run_one(args, args.image, Path(args.output), big["model"],
                             big["regressor"])
    emit(summary, args.json, text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct the full head from photos")
    p.add_argument("images", nargs="+", metavar="PHOTO|DIR|GLOB",
                   help="photo (JPEG/PNG), folder of photos or pattern; several for a batch")
    p.add_argument("-o", "--output", required=True,
                   help="output directory (a batch: one folder per photo and manifest.jsonl)")
    p.add_argument("--model", default="synthetic-head",
                   help="head model with ear landmarks (default: synthetic-head)")
    p.add_argument("--landmarks", choices=("dense", "ibug68"), default=None,
                   help="the face fit's landmarks: dense (the detector's 468 points through "
                        "the model's dense correspondence; default) or ibug68")
    p.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                   help="face mesh network of the fit: mesh (default; level with attention "
                        "on the renders and better on the FRL ears, docs/reconstruction.md) "
                        "or attention (refined eyes and lips; fitted through its own dense "
                        "map and noise calibration where they exist)")
    add_ear_refit_flag(p)
    add_fit_settings_flags(p)
    p.add_argument("--ears", default="lifted", choices=("lifted", "fitted"),
                   help="ear landmarks for the regression: detected and lifted from the photo "
                   "(the paper's pipeline, default) or the fitted model's own, of the same fit "
                   "with the detected ear points (an ablation, see docs/reconstruction.md)")
    p.add_argument("--ear-model", default="default",
                   help="ear network: default (fine-tuned on the FRL London training people), "
                   "synthetic (synthetic renders only), a cache name or an .onnx file")
    p.add_argument("--regression", choices=("noisy", "gaussian"), default=None,
                   help="head from face and ears: noisy (the conditional with the "
                        "observation noise measured on renders, and its calibrated "
                        "uncertainty; the default where a calibration ships) or gaussian "
                        "(noise-free: the lifted ears taken as exact; measured closer to "
                        "the hand-placed ears on FRL photos, see docs/reconstruction.md)")
    p.add_argument("--uncalibrated", action="store_true",
                   help="reconstruct even without a noise calibration of the model (the "
                        "command otherwise stops and names `headrecon models calibrate "
                        "MODEL`): the noise-free conditional, a WARNING, \"uncertainty\": "
                        "\"uncalibrated\" in parameters.json and the σ written as "
                        "std_mm_uncalibrated.npy")
    add_dense_map_flag(p)
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the regressor's synthesised heads (cached per model and seed)")
    add_device_flag(p)
    add_batch_flags(p)
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)
