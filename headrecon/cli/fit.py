"""``headrecon fit PHOTO|DIR|GLOB ... --model M -o DIR``: detect, landmark and fit a model
to photos (several, a folder or a pattern: one folder per photo and ``manifest.jsonl``
under DIR, in this process or on Ray; see :mod:`headrecon.runner`)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ._common import (
    LANDMARKER_MODELS,
    add_batch_flags,
    add_cache_flag,
    add_dense_map_flag,
    add_device_flag,
    add_json_flag,
    as_typed,
    batch_config,
    check_device,
    check_output_dir,
    emit,
    namespace,
    run_batch_command,
    worker_setup,
    write_config,
)


def overlay_image(image, result, index: int = 0, alpha: float = 0.6):
    """The photo with the fitted mesh rendered over it (alpha-blended where it covers
    the pixel) and the landmarks: targets red, fitted model points green."""
    import cv2
    import numpy as np

    from ..render import Renderer

    cam = result.cameras[index]
    mesh = result.mesh(index)
    out = np.ascontiguousarray(image.copy())
    with Renderer(cam.width, cam.height) as r:
        res = r.render(mesh, cam, color=(0.75, 0.75, 0.78))
    m = res.mask[..., None]
    out = np.where(m, (alpha * res.color + (1 - alpha) * out).round(), out).astype(np.uint8)
    rad = max(1, round(max(image.shape[:2]) / 400))
    for (x, y), (u, v) in zip(result.landmarks_2d[index], result.landmarks_fitted[index],
                              strict=True):
        cv2.circle(out, (int(round(x)), int(round(y))), rad + 1, (255, 0, 0), -1)
        cv2.circle(out, (int(round(u)), int(round(v))), rad, (0, 255, 0), -1)
    return out


def _fit_one(args: argparse.Namespace, model, layer, out: Path) -> tuple[dict, str]:
    """Fit ``args.image`` and write the outputs into ``out``; (summary, text)."""
    import cv2
    import numpy as np

    from ..fitting import fit_image
    from ..io import write_fit_json, write_mesh
    from ..io.atomic import atomic_path
    from ..landmarks2d import LandmarkerConfig, load_image

    image = load_image(args.image)
    cfg = fit_config(args, model)
    out.mkdir(parents=True, exist_ok=True)
    fitted = fit_image(image, layer if layer is not None else model, config=cfg,
                       landmarks=args.landmarks,
                       landmarker_config=LandmarkerConfig(model=args.landmarker),
                       cache=args.cache_dir, name=str(args.image),
                       allow_initial_map=args.dense_map == "initial")
    res = fitted.result
    mesh_path = write_mesh(res.mesh(0), out / f"fit.{args.mesh_format}")
    params_path = write_fit_json(out / "fit.json", res, extra={
        "image": str(args.image),
        "model": str(args.model),
        "landmark_scheme": fitted.scheme,
        "dense_map": _dense_map_used(fitted.artifacts),
        "artifacts": [dict(a) for a in fitted.artifacts],
        "landmarks": {"names": list(res.landmark_names),
                      "target_px": res.landmarks_2d[0].tolist(),
                      "fitted_px": res.landmarks_fitted[0].tolist(),
                      "contour_vertices": res.contour_vertices[0].tolist()},
        "detector": {"box": list(map(float, fitted.landmarks.box)),
                     "score": float(fitted.landmarks.score),
                     "landmarker": args.landmarker},
    })
    params = {"landmark_rmse_px": float(res.landmark_rmse_px()[0]),
              **res.parameters(0)}
    overlay_path = out / "overlay.png"
    if not args.no_overlay:
        vis = overlay_image(image, res)
        with atomic_path(overlay_path) as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
    write_config(out, "fit", args, fit_config=cfg.to_dict(), model_name=model.info.name)
    summary = {"mesh": str(mesh_path), "parameters": str(params_path),
               "overlay": None if args.no_overlay else str(overlay_path),
               "landmark_rmse_px": params["landmark_rmse_px"],
               "focal_px": params["focal_px"], "losses": params["losses"]}
    yaw_pitch = np.degrees(np.asarray(params["rotation_axis_angle_rad"]))
    text = (f"{args.image}: fitted {model.info.name} to {len(res.landmark_names)} "
            f"{fitted.scheme} landmarks in {res.state.iteration} steps; landmark "
            f"RMSE {summary['landmark_rmse_px']:.2f} px, focal {summary['focal_px']:.0f} px, "
            f"rotation (axis-angle, deg) {np.round(yaw_pitch, 1).tolist()}\n"
            f"  mesh {mesh_path}\n  parameters {params_path}"
            + ("" if args.no_overlay else f"\n  overlay {overlay_path}"))
    return summary, text


def _dense_map_used(artifacts) -> str:
    """``"refined"``, ``"initial"`` (asked for with ``--dense-map initial``) or ``""``
    (no dense map: iBUG-68), from the fit's artifacts."""
    kinds = {a.get("kind") for a in artifacts}
    return ("refined" if "dense-map" in kinds else
            "initial" if "dense-map-initial" in kinds else "")


def check_dense_map(args: argparse.Namespace, model) -> None:
    """Dense landmarks need the model's refined dense map: without one, stop before any
    work with the command that builds it, unless ``--dense-map initial`` asks for the
    unrefined map (:func:`headrecon.fitting.dense.dense_map_for_landmarker`)."""
    if args.landmarks != "dense":
        return
    from ..errors import MissingArtifactError
    from ..fitting.dense import dense_map_for_landmarker
    from ..landmarks2d import LandmarkerConfig

    try:
        dense_map_for_landmarker(model, LandmarkerConfig(model=args.landmarker),
                                 cache_dir=args.cache_dir,
                                 allow_initial_map=args.dense_map == "initial")
    except MissingArtifactError as e:
        raise as_typed(e, model, str(args.model)) from None


def _load(args: argparse.Namespace) -> dict:
    """The model, and its torch layer on ``args.device`` when that is not the CPU."""
    from ..io import resolve_model

    model = resolve_model(args.model, cache_dir=args.cache_dir)
    check_dense_map(args, model)
    layer = None
    if args.device != "cpu":
        from ..morphable import MorphableModel

        layer = MorphableModel(model).to(args.device)
    return {"model": model, "layer": layer}


def _shared(config: dict) -> dict:
    return _load(namespace(config))


def _batch_one(path: Path, folder: Path, ctx: dict) -> dict:
    from ..runner import final_folder

    args = namespace(vars(ctx["args"]), image=str(path), output=str(final_folder(folder)))
    summary, _ = _fit_one(args, ctx["model"], ctx["layer"], folder)
    return summary


PRESET_NAMES = ("renders", "photos")  # headrecon.fitting.config.PRESETS, without importing it


def apply_preset(args: argparse.Namespace) -> None:
    """Fill ``--landmarks`` / ``--landmarker`` left unset from ``--preset``
    (:data:`headrecon.fitting.config.PRESETS`) and keep its FitConfig overrides
    (``args.preset_set``) for :func:`fit_config`, where the named flags and ``--set`` win
    over them."""
    from ..fitting.config import PRESETS

    p = PRESETS[args.preset]
    args.landmarks = args.landmarks or p.landmarks
    args.landmarker = args.landmarker or p.landmarker
    args.preset_set = p.override_items()


def fit_config(args: argparse.Namespace, model=None):
    """The FitConfig of the flags: the preset's overrides, then the named flags the user
    gave (``--photometric-weight``, ``--focal``, ``--no-contour``), then ``--set``
    (``--set iterations=N`` for the photometric steps); ``model`` (the fitted model)
    resolves ``expression_bounds="model"`` (:meth:`~headrecon.fitting.FitConfig.for_model`:
    the bounds ``headrecon models prepare`` declared)."""
    from ..fitting import FitConfig

    named = {"photometric_weight": args.photometric_weight, "focal_px": args.focal,
             "use_contour": False if args.no_contour else None}
    cfg = FitConfig().with_overrides(getattr(args, "preset_set", []))
    cfg = dataclasses.replace(cfg, **{k: v for k, v in named.items() if v is not None})
    cfg = cfg.with_overrides(args.set or [])
    return cfg if model is None else cfg.for_model(model)


def _fit(args: argparse.Namespace) -> int:
    from ..fitting.image import check_scheme
    from ..runner import Job, is_batch

    check_device(args.device)
    apply_preset(args)
    check_scheme(args.landmarks)
    fit_config(args)  # a bad --set fails before any work
    if is_batch(args.images):
        from ..io import resolve_model

        check_dense_map(args, resolve_model(args.model, cache_dir=args.cache_dir))
        job = Job(name="fit", run=_batch_one, config=batch_config(args), shared=_shared,
                  setup=worker_setup)
        return run_batch_command(job, args.images, args)
    args.image = args.images[0]
    check_output_dir(args.output)
    from ..landmarks2d import _onnx

    _onnx.configure(device=args.device)
    big = _load(args)
    summary, text = _fit_one(args, big["model"], big["layer"], Path(args.output))
    emit(summary, args.json, text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit a morphable model to a face photo (analysis by synthesis)")
    p.add_argument("images", nargs="+", metavar="PHOTO|DIR|GLOB",
                   help="photo (JPEG, PNG, ...), folder of photos or pattern; several for a "
                   "batch")
    p.add_argument("--model", required=True,
                   help="model: .npz path, synthetic-face/synthetic-head, or a cached name")
    p.add_argument("-o", "--output", required=True,
                   help="output folder (a batch: one folder per photo and manifest.jsonl)")
    p.add_argument("--preset", choices=PRESET_NAMES, default="renders",
                   help="renders (default): dense landmarks of the attention face mesh "
                        "through its own dense maps, then 200 photometric steps of weight "
                        "1000 on 6000 samples (about 6 s per photo on 2 cores; --set "
                        "iterations=0 for the landmark fit alone, 0.1 s), the best on the "
                        "benchmark renders; "
                        "photos: iBUG-68 of the attention mesh with 1 noise pass, robust "
                        "k 2, contour sigma 0.045, nose sliding 30 — the best on the FRL "
                        "London photos (docs/fitting.md); "
                        "--landmarks, --landmarker and --set override it")
    p.add_argument("--landmarks", choices=("dense", "ibug68"), default=None,
                   help="dense: the detector's 468 face-mesh points through the model's "
                        "dense correspondence; ibug68: the 68 iBUG points (default: the "
                        "preset's)")
    p.add_argument("--landmarker", choices=LANDMARKER_MODELS, default=None,
                   help="face mesh network: the plain 468-point one or the attention one "
                        "(refined eyes and lips); dense points use the map refined on its "
                        "detections (`headrecon models dense-map --landmarker`); default: "
                        "the preset's")
    add_dense_map_flag(p)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="FitConfig override, repeatable (e.g. noise_passes=2; numbers as "
                        "numbers, booleans 0/1)")
    p.add_argument("--photometric-weight", type=float, default=None,
                   help="weight of the photometric term (0: landmarks only; default: the "
                        "preset's)")
    p.add_argument("--focal", type=float, default=None,
                   help="initial focal length in pixels (default 1.5 x the long side)")
    p.add_argument("--no-contour", action="store_true",
                   help="fixed jaw landmarks instead of the dynamic contour")
    p.add_argument("--mesh-format", choices=("ply", "obj"), default="ply")
    p.add_argument("--no-overlay", action="store_true", help="skip the overlay render")
    add_device_flag(p)
    add_batch_flags(p)
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_fit)
