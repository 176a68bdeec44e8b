"""``headrecon reconstruct IMAGE -o DIR``: the full head from one photo."""

from __future__ import annotations

import argparse

from ._common import (
    add_cache_flag,
    add_json_flag,
    check_output_dir,
    dump_json,
    emit,
    write_config,
)


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..atomic import atomic_write_text
    from ..ears import EarConfig, find_ear_model
    from ..io import resolve_model, write_mesh
    from ..reconstruct import (
        RegressorConfig,
        cached_regressor,
        check_reconstruct_model,
        reconstruct,
    )
    from ..render import Renderer, save_png, turntable

    out = check_output_dir(args.output)
    find_ear_model(args.ear_model, args.cache_dir)
    model = resolve_model(args.model, args.cache_dir)
    check_reconstruct_model(model)  # before the regressor is built
    out.mkdir(parents=True, exist_ok=True)
    regressor = cached_regressor(model, RegressorConfig(seed=args.seed), args.cache_dir)
    rec = reconstruct(args.image, model, regressor=regressor, cache=args.cache_dir,
                      ears=args.ears, landmarks=args.landmarks,
                      ear_config=EarConfig(network=args.ear_model))
    files = {}
    for key, mesh in (("head", rec.head), ("head_expression", rec.head_expression)):
        for ext in ("obj", "ply"):
            files[f"{key}.{ext}"] = str(write_mesh(mesh, out / f"{key}.{ext}"))
    # The per-vertex uncertainty (std, mm) goes with every reconstruction: an array and
    # the head coloured blue (0 mm) to red (the largest std).
    from ..atomic import atomic_path

    with atomic_path(out / "std_mm.npy", suffix=".npy") as tmp:
        np.save(tmp, rec.std_mm.astype(np.float32))
    files["std_mm.npy"] = str(out / "std_mm.npy")
    s = rec.std_mm / max(float(rec.std_mm.max()), 1e-9)
    colors = np.stack([s, 0.3 * np.ones_like(s), 1 - s], 1)
    files["uncertainty.ply"] = str(write_mesh(rec.head.with_colors(colors),
                                              out / "uncertainty.ply"))
    params = rec.parameters()
    params["std_mm"] = {"file": "std_mm.npy", "median": float(np.median(rec.std_mm)),
                        "max": float(rec.std_mm.max())}
    atomic_write_text(out / "parameters.json", dump_json(params) + "\n")
    files["parameters.json"] = str(out / "parameters.json")
    from ..landmarks2d import load_image

    photo = load_image(args.image)
    h, w = photo.shape[:2]
    with Renderer(w, h) as r:
        res = r.render(rec.head_expression, rec.camera, color=(0.75, 0.6, 0.5))
    alpha = res.mask[..., None] * 0.6
    overlay = (photo * (1 - alpha) + res.color * alpha).astype(np.uint8)
    files["overlay.png"] = str(save_png(out / "overlay.png", overlay))
    files["turntable.png"] = str(save_png(out / "turntable.png", turntable(rec.head)))
    write_config(out, "reconstruct", args)
    summary = {"files": files, "ear_source": rec.ear_source, "timings_s": rec.timings}
    emit(summary, args.json, "\n".join([f"wrote {v}" for v in files.values()]
                                       + [f"ears: {rec.ear_source}",
                                          "seconds: " + ", ".join(
                                              f"{k} {v:.2f}" for k, v in rec.timings.items())]))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct the full head from one photo")
    p.add_argument("image", help="photo (JPEG/PNG)")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--model", default="synthetic-head",
                   help="head model with ear landmarks (default: synthetic-head)")
    p.add_argument("--landmarks", choices=("dense", "ibug68"), default=None,
                   help="the face fit's landmarks: dense (the detector's 468 points through "
                        "the model's dense correspondence; default) or ibug68")
    p.add_argument("--ears", default="lifted", choices=("lifted", "fitted"),
                   help="ear landmarks for the regression: detected and lifted from the photo "
                   "(the paper's pipeline, default) or the fitted model's own (measured "
                   "better on synthetic renders, see docs/reconstruction.md)")
    p.add_argument("--ear-model", default="default",
                   help="ear network: default (fine-tuned on the FRL London training people), "
                   "synthetic (synthetic renders only), a cache name or an .onnx file")
    p.add_argument("--uncertainty", action="store_true",
                   help="(kept for old scripts: the per-vertex uncertainty, std_mm.npy and "
                   "uncertainty.ply, is now always written)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the regressor's synthesised heads (cached per model and seed)")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)
