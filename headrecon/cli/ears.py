"""``headrecon ears IMAGE --fit FIT.json`` and ``headrecon ears-train``.

FIT.json (read by :func:`read_fit_json`; the fitting command's output) must hold:

- ``camera``: ``Camera.to_dict()`` (``K``, ``R``, ``t`` mm, ``width``, ``height``,
  ``convention: "opencv"``), or ``cameras``: a list of them (the first is used);
- the fitted shape, one of: ``vertices`` ((V, 3) mm, model frame, or a list of them),
  ``vertices_file`` (a ``.npy`` of (V, 3) or (1, V, 3), relative to the JSON's folder), or
  ``identity`` (K standard-normal coefficients, optionally ``expression``: E weights) to
  evaluate with the model;
- ``model``: the model spec (``headrecon.io.resolve_model``), unless ``--model`` is given.

This is a minimal reader written before the fitting command's format was final; it reads
those keys wherever they are (top level or under ``"fit"``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ._common import add_cache_flag, add_json_flag, emit, write_config


def read_fit_json(path, model_spec: str | None = None, cache_dir=None):
    """``(camera, vertices (V, 3), model)`` from a FIT.json (see the module docstring)."""
    from ..camera import Camera
    from ..ears import ensure_ear_landmarks
    from ..errors import FileFormatError, HeadreconError
    from ..io import resolve_model
    from ..io.fit import read_fit_document

    p = Path(path)
    doc = read_fit_document(p)
    if isinstance(doc.get("fit"), dict):
        doc = {**doc, **doc["fit"]}
    cam_d = doc.get("camera")
    if cam_d is None and isinstance(doc.get("cameras"), list) and doc["cameras"]:
        cam_d = doc["cameras"][0]
    if not isinstance(cam_d, dict):
        raise FileFormatError(p, "expected 'camera' (K, R, t, width, height) or 'cameras'")
    try:
        camera = Camera.from_dict(cam_d)
    except HeadreconError as exc:
        raise FileFormatError(p, f"camera: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise FileFormatError(p, f"camera: expected numbers ({exc})") from None
    spec = model_spec or doc.get("model")
    if isinstance(spec, dict):
        spec = spec.get("spec") or spec.get("name") or spec.get("path")
    if not spec:
        raise FileFormatError(p, "expected 'model' (a model spec) or the --model option")
    model = ensure_ear_landmarks(resolve_model(spec, cache_dir))
    n = model.shape.n_vertices
    if "vertices" in doc:
        v = np.asarray(doc["vertices"], dtype=np.float64)
    elif "vertices_file" in doc:
        vf = p.parent / str(doc["vertices_file"])
        try:
            v = np.load(vf, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise FileFormatError(vf, f"expected a .npy of vertices ({exc})") from None
    elif "identity" in doc:
        ident = np.asarray(doc["identity"], dtype=np.float64).reshape(-1)
        if ident.ndim != 1 or len(ident) > model.shape.n_components:
            raise FileFormatError(p, f"identity: expected <= {model.shape.n_components} "
                                  f"coefficients, got {ident.shape}")
        full = np.zeros(model.shape.n_components)
        full[: len(ident)] = ident
        expr = doc.get("expression")
        if isinstance(expr, dict):
            expr = np.array([float(expr.get(k, 0.0)) for k in model.expression_names])
        v = model.instance(full, None if expr is None else np.asarray(expr, np.float64))
    else:
        raise FileFormatError(p, "expected the fitted shape: 'vertices', 'vertices_file' "
                              "or 'identity'")
    if v.ndim == 3 and v.shape[0] >= 1:
        v = v[0]
    if v.shape != (n, 3) or not np.isfinite(v).all():
        raise FileFormatError(p, f"vertices: expected finite ({n}, 3) for model "
                              f"{model.info.name!r}, got {v.shape}")
    return camera, v, model


def draw_ears(image, det, lifted=None):
    """(H, W, 3) uint8 overlay: detected ear points (red: left, blue: right), the fitted
    head's projected ear landmarks (small green), the crops (yellow)."""
    import cv2

    out = np.ascontiguousarray(np.asarray(image)[..., :3].copy())
    r = max(1, round(max(out.shape[:2]) / 500))
    for k in range(2):
        for x, y in det.initial[k]:
            if np.isfinite(x):
                cv2.circle(out, (int(round(x)), int(round(y))), r, (0, 200, 0), -1)
        crop = det.crops[k]
        if crop is not None:
            s = crop.size - 0.5
            corners = crop.to_image(np.array([[-0.5, -0.5], [s, -0.5], [s, s], [-0.5, s]]))
            cv2.polylines(out, [np.rint(corners).astype(np.int32)], True, (255, 220, 0), r)
        col = (255, 0, 0) if k == 0 else (0, 80, 255)
        for x, y in det.points[k]:
            if np.isfinite(x):
                cv2.circle(out, (int(round(x)), int(round(y))), 2 * r + 1, col, -1)
    return out


def _ears(args: argparse.Namespace) -> int:
    from ..ears import EarConfig, EarLandmarker, detect_ear_landmarks, lift_ear_landmarks
    from ..ears.pipeline import NoVisibleEarError
    from ..io.atomic import atomic_path
    from ..landmarks2d import load_image

    image = load_image(args.image)
    camera, verts, model = read_fit_json(args.fit, args.model, args.cache_dir)
    cfg = EarConfig(min_visible=args.min_visible, refine_iterations=args.refine)
    net = EarLandmarker(args.ear_model, cache_dir=args.cache_dir)
    det = detect_ear_landmarks(image, camera, model, vertices=verts, landmarker=net, config=cfg)
    result: dict = {"image": str(args.image), "fit": str(args.fit),
                    "ear_model": str(net.path), "detection": det.to_dict()}
    try:
        lifted = lift_ear_landmarks(det, camera, model, vertices=verts, config=cfg)
        result["lifted"] = lifted.to_dict()
    except NoVisibleEarError as exc:
        lifted = None
        result["lifted"] = None
        result["problem"] = str(exc)
    if args.output:
        import cv2

        from ..errors import InvalidInputError

        out = Path(args.output)
        vis = draw_ears(image, det, lifted)
        with atomic_path(out) as tmp:
            if not cv2.imwrite(str(tmp), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR)):
                raise InvalidInputError(f"overlay {out}: expected a writable image path with "
                                        "a known extension (.png, .jpg)")
        write_config(out.parent, "ears", args, overlay=str(out), ear_model=str(net.path))
    lines = [f"{args.image}: visible ear {det.visible_ear or 'none'} "
             f"(head yaw {det.yaw_deg:+.1f}°)"]
    for k, side in enumerate(("left", "right")):
        state = "detected" if det.detected[k] else "not visible"
        if lifted is not None:
            state += ", mirrored" if lifted.mirrored[k] else \
                f", lifted (reprojection {lifted.reprojection_rmse_px[k]:.2f} px)"
        lines.append(f"  {side} ear: {int(det.visible[k].sum())}/20 landmarks visible, {state}")
    emit(result, args.json, "\n".join(lines))
    return 0 if lifted is not None else 3


def _train(args: argparse.Namespace) -> int:
    import torch

    from ..cache import cache_dir
    from ..ears import ensure_ear_landmarks
    from ..ears.network import EarNet
    from ..ears.train import (
        EarCropSet,
        RenderConfig,
        TrainConfig,
        export_onnx,
        frl_ear_crops,
        frl_split,
        train_ear_net,
    )
    from ..io import load_ict_facekit, resolve_model
    from ..render.ear_crops import render_ear_crops
    from ..rng import make_generator

    g = make_generator(args.seed)
    out = Path(args.out) if args.out else cache_dir(args.cache_dir) / "ears" / f"{args.name}.onnx"
    sets, provenance = [], []
    if args.model:
        if args.model.startswith("ict-facekit:"):
            model = load_ict_facekit(args.model.split(":", 1)[1])
        else:
            model = resolve_model(args.model, args.cache_dir)
        model = ensure_ear_landmarks(model)
        rcfg = RenderConfig(views_per_head=args.views)
        data = render_ear_crops(model, args.heads, g, rcfg)
        sets.append(data)
        provenance.append(f"{len(data)} renders of {args.heads} random identities of "
                          f"{model.info.name!r} ({model.info.licence})")
    if args.frl:
        train_ids, test_ids = frl_split(args.frl)
        fr = frl_ear_crops(args.frl, train_ids, g, per_ear=args.frl_per_ear)
        sets.append(fr)
        provenance.append(f"{len(fr)} crops of FRL London photos of {len(train_ids)} people "
                          f"(CC BY 4.0; held out: {test_ids[0]}..{test_ids[-1]})")
    for extra in args.crops or ():
        sets.append(EarCropSet.load(extra))
        provenance.append(f"crops from {extra}")
    if not sets:
        from ..errors import InvalidInputError

        raise InvalidInputError("ears-train: expected --model, --frl or --crops")
    data = EarCropSet.concat(sets)
    init = None
    if args.init:
        import onnx  # noqa: F401  (validates the dependency early)

        init = EarNet()
        init.load_state_dict(torch.load(args.init, map_location="cpu", weights_only=True))
        provenance.append(f"fine-tuned from {Path(args.init).as_posix()}")
    tcfg = TrainConfig(epochs=args.epochs, threads=args.threads)
    net = train_ear_net(data, g, tcfg, init=init)
    export_onnx(net, out, metadata={"provenance": "; ".join(provenance),
                                    "seed": str(args.seed), "epochs": str(args.epochs)})
    import io as _io

    from ..atomic import atomic_write_bytes

    buf = _io.BytesIO()
    torch.save(net.state_dict(), buf)
    atomic_write_bytes(out.with_suffix(".pt"), buf.getvalue())
    write_config(out.parent, f"ears-train-{out.stem}", args, output=str(out),
                 crops=len(data), provenance=provenance)
    emit({"output": str(out), "crops": len(data), "provenance": provenance,
          "bytes": out.stat().st_size}, args.json,
         f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) from {len(data)} crops")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ears", help="2D ear landmarks on a fitted photo, lifted to 3D")
    p.add_argument("image", help="the photo the head was fitted to")
    p.add_argument("--fit", required=True, help="FIT.json of the fit (camera + shape)")
    p.add_argument("--model", default=None, help="model spec (default: the FIT.json's)")
    p.add_argument("--ear-model", default=None,
                   help="ear network: 'default' (packaged, fine-tuned on the FRL training "
                   "people), 'synthetic' (packaged, synthetic renders only), a cache name "
                   "or .onnx")
    p.add_argument("-o", "--output", default=None, help="write an overlay image here")
    p.add_argument("--min-visible", type=int, default=6,
                   help="visible ear landmarks needed to detect an ear")
    p.add_argument("--refine", type=int, default=1, help="crop refinement passes")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_ears)

    t = sub.add_parser("ears-train", help="train the ear-landmark network and export ONNX")
    t.add_argument("--model", default=None,
                   help="render heads of this model (spec, or ict-facekit:DIR)")
    t.add_argument("--heads", type=int, default=400, help="random identities to render")
    t.add_argument("--views", type=int, default=4, help="views per identity")
    t.add_argument("--frl", default=None, help="FRL London folder: add its training split")
    t.add_argument("--frl-per-ear", type=int, default=8, help="jittered crops per FRL ear")
    t.add_argument("--crops", nargs="*", default=None, help="pre-rendered crop sets (.npz)")
    t.add_argument("--init", default=None, help="start from these weights (.pt)")
    t.add_argument("--epochs", type=int, default=30)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--name", default="default", help="cache name (cache/ears/NAME.onnx)")
    t.add_argument("--out", default=None, help="output .onnx (overrides --name)")
    add_json_flag(t)
    add_cache_flag(t)
    t.set_defaults(func=_train)
