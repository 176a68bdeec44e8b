"""``headrecon landmarks PHOTO|DIR|GLOB ...``, ``headrecon scan-landmarks SCAN`` and
``headrecon setup-landmarks``.

Several photos, a folder or a pattern are a batch (:mod:`headrecon.runner`): one folder
per photo under ``-o DIR`` with ``landmarks.json`` and ``overlay.png``, and
``manifest.jsonl``.

``headrecon scan-landmarks SCAN.ply -o OUT.json [--model MODEL] [--overlay OUT.png]``
finds 3D landmarks on a raw scan (:func:`headrecon.render.scan_landmarks.scan_landmarks`)
and writes them as ``{name: [x, y, z]}`` (mm, the scan's frame), the format
``headrecon register --landmarks`` reads, atomically, with ``scan-landmarks.config.json``
beside it. A scan without a face writes nothing and exits with status 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import (
    LANDMARKER_MODELS,
    add_batch_flags,
    add_cache_flag,
    add_device_flag,
    add_json_flag,
    batch_config,
    check_device,
    check_output_file,
    dump_json,
    emit,
    namespace,
    progress_callback,
    run_batch_command,
    write_config,
)


def _setup_landmarks(args: argparse.Namespace) -> int:
    from ..landmarks2d import setup_landmark_models

    res = setup_landmark_models(args.cache_dir, wheel=args.wheel, force=args.force)
    text = (f"{'converted' if res.converted else 'already up to date'}: {res.folder}\n"
            f"  detector (short range)  {res.detector.name}\n"
            f"  detector (full range)   {res.detector_full.name}\n"
            f"  landmarker              {res.landmarker.name}\n"
            f"  landmarker (attention)  {res.landmarker_attention.name}")
    emit({"folder": res.folder, "detector": res.detector, "detector_full": res.detector_full,
          "landmarker": res.landmarker, "landmarker_attention": res.landmarker_attention,
          "converted": res.converted}, args.json, text)
    return 0


def draw_overlay(image, faces) -> object:
    """An (H, W, 3) uint8 RGB copy of ``image`` with boxes, mesh points and iBUG-68 drawn."""
    import cv2
    import numpy as np

    out = np.ascontiguousarray(image.copy())
    r = max(1, round(max(image.shape[:2]) / 700))
    for f in faces:
        x0, y0, x1, y1 = (int(round(v)) for v in f.box)
        cv2.rectangle(out, (x0, y0), (x1, y1), (255, 200, 0), r)
        for x, y in f.points[:, :2]:
            cv2.circle(out, (int(round(x)), int(round(y))), r, (0, 255, 0), -1)
        for x, y in f.ibug68:
            cv2.circle(out, (int(round(x)), int(round(y))), 2 * r + 1, (255, 0, 0), -1)
    return out


def _landmarks_one(args: argparse.Namespace) -> tuple[dict, str]:
    from ..io.atomic import atomic_path
    from ..landmarks2d import DetectorConfig, LandmarkerConfig, landmarks, load_image

    image = load_image(args.image)
    faces = landmarks(image, detector_config=DetectorConfig(model=args.detector,
                                                            min_score=args.min_score),
                      landmarker_config=(LandmarkerConfig.single_pass if args.single_pass
                                         else LandmarkerConfig)(model=args.mesh),
                      cache=args.cache_dir)
    result = {
        "image": str(args.image),
        "image_size": list(image.shape[:2]),
        "found": bool(faces),
        "faces": [{"box": f.box, "score": f.score, "presence": f.presence,
                   "ibug68": f.ibug68, "points": f.points,
                   **({"iris": f.iris} if f.iris is not None else {})} for f in faces],
    }
    if args.output:
        import cv2

        out = Path(args.output)
        vis = draw_overlay(image, faces)
        with atomic_path(out) as tmp:
            if not cv2.imwrite(str(tmp), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR)):
                from ..errors import InvalidInputError

                raise InvalidInputError(f"overlay {out}: expected a writable image path with "
                                        f"a known extension (.png, .jpg)")
        write_config(out.parent, "landmarks", args, overlay=str(out))
    lines = [f"{args.image}: {len(faces)} face(s)"]
    for i, f in enumerate(faces):
        b = f.box
        lines.append(f"  face {i}: box ({b[0]:.1f}, {b[1]:.1f})-({b[2]:.1f}, {b[3]:.1f}) px, "
                     f"score {f.score:.3f}, presence {f.presence:.3f}, {len(f.points)} points")
    return result, "\n".join(lines)


def _setup(config: dict, shared) -> argparse.Namespace:
    from ..landmarks2d import _onnx

    _onnx.configure(device=config["device"])
    return namespace(config)


def _batch_one(path: Path, folder: Path, args: argparse.Namespace) -> dict:
    from ..atomic import atomic_write_text

    one = namespace(vars(args), image=str(path), output=str(folder / "overlay.png"))
    result, _ = _landmarks_one(one)
    atomic_write_text(folder / "landmarks.json", dump_json(result) + "\n")
    return {"found": result["found"], "faces": len(result["faces"])}


def _landmarks(args: argparse.Namespace) -> int:
    from ..errors import InvalidInputError
    from ..runner import Job, is_batch

    check_device(args.device)
    if is_batch(args.images):
        if not args.output:
            raise InvalidInputError("landmarks of several photos: expected -o DIR, got none")
        job = Job(name="landmarks", run=_batch_one, config=batch_config(args), setup=_setup)
        return run_batch_command(job, args.images, args)
    args.image = args.images[0]
    from ..landmarks2d import _onnx

    _onnx.configure(device=args.device)
    result, text = _landmarks_one(args)
    emit(result, args.json, text)
    return 0


def draw_scan_overlay(vertices, faces, colors, result, size: int = 480):
    """(H, W, 3) uint8: the scan rendered from ``result``'s frontal view with its iBUG
    points (red) and ear points (blue, where in view) drawn."""
    import cv2
    import numpy as np

    from ..mesh import Mesh
    from ..render import Renderer

    cam = result.frontal_camera
    c = None if colors is None else np.asarray(colors, np.float64) / 255.0
    with Renderer(cam.width, cam.height) as r:
        img = np.ascontiguousarray(
            r.render(Mesh(vertices, faces, colors=c), cam, cull_back_faces=False).color.copy())
    rad = max(1, round(cam.width / 240))
    for name, p in result.points.items():
        (u, v), = cam.project(np.asarray(p)[None]).pixels
        if cam.in_image(np.array([u, v])):
            colour = (255, 0, 0) if name.startswith("ibug") else (0, 90, 255)
            cv2.circle(img, (int(round(u)), int(round(v))), rad, colour, -1)
    return img


def _scan_landmarks(args: argparse.Namespace) -> int:
    import numpy as np

    from ..atomic import atomic_write_text
    from ..errors import InvalidInputError
    from ..io import read_mesh, resolve_model
    from ..io.atomic import atomic_path
    from ..render.scan_landmarks import ScanLandmarkConfig, scan_landmarks

    out = check_output_file(args.output)
    overlay = check_output_file(args.overlay, "--overlay") if args.overlay else None
    mesh = read_mesh(args.scan)
    colors = None
    if mesh.colors is not None and not args.untextured:
        colors = np.rint(255 * np.clip(mesh.colors, 0, 1)).astype(np.uint8)
    model = resolve_model(args.model, cache_dir=args.cache_dir) if args.model else None
    cfg = ScanLandmarkConfig(ears=not args.no_ears, ear_network=args.ear_network,
                             n_directions=args.directions)
    res = scan_landmarks(mesh.vertices, mesh.faces, colors, model=model, config=cfg,
                         cache=args.cache_dir, progress=progress_callback())
    summary = {"scan": str(args.scan), "detected": res.detected, "reason": res.reason,
               "convention": res.convention, "points": len(res.points),
               "views": len(res.views),
               "face_views_found": sum(v.found for v in res.views if v.kind == "face")}
    if not res.detected:
        emit(summary, args.json, f"{args.scan}: no landmarks ({res.reason})")
        return 1
    atomic_write_text(out, dump_json(res.to_json_dict()) + "\n")
    if overlay is not None:
        import cv2

        img = draw_scan_overlay(mesh.vertices, mesh.faces, colors, res)
        with atomic_path(overlay) as tmp:
            if not cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                raise InvalidInputError(f"--overlay {overlay}: expected a writable image path "
                                        f"with a known extension (.png, .jpg)")
    spread = {k: v for k, v in res.spread_mm.items() if np.isfinite(v)}
    write_config(out.parent, "scan-landmarks", args, resolved=cfg.__dict__,
                 convention=res.convention, output=str(out))
    summary.update(output=str(out), overlay=None if overlay is None else str(overlay),
                   median_spread_mm=float(np.median(list(spread.values()))) if spread else None)
    n_ear = sum(k.startswith("ear_") for k in res.points)
    text = (f"{args.scan}: {len(res.points)} landmarks ({len(res.points) - n_ear} face, "
            f"{n_ear} ear) -> {out}\n  convention {res.convention}; "
            f"{summary['face_views_found']} face views; median spread across views "
            f"{summary['median_spread_mm']:.2f} mm")
    emit(summary, args.json, text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("landmarks", help="detect faces and dense landmarks in a photo")
    p.add_argument("images", nargs="+", metavar="PHOTO|DIR|GLOB",
                   help="photo (JPEG, PNG, ...; EXIF orientation is applied), folder of "
                   "photos or pattern; several for a batch")
    p.add_argument("-o", "--output", default=None,
                   help="write an overlay image here (a batch: the output folder)")
    p.add_argument("--detector", choices=("short", "full", "auto"), default="auto",
                   help="BlazeFace short range, full range, or short then full when the "
                        "short-range one finds no face (default)")
    p.add_argument("--mesh", choices=LANDMARKER_MODELS, default="mesh",
                   help="face mesh: MediaPipe's plain 468-point one or the attention one "
                        "(refined eyes and lips, plus 10 iris points in the JSON)")
    p.add_argument("--single-pass", action="store_true",
                   help="MediaPipe's single pass on the detection's region (bit-identical "
                        "to MediaPipe's static-image mode) instead of the default, which "
                        "adds a pass on the region of the first points and one on the "
                        "mirrored image (closer to the truth, about 3x the mesh time)")
    p.add_argument("--min-score", type=float, default=None,
                   help="detector score threshold (default: MediaPipe's, 0.5 short range, "
                        "0.6 full range)")
    add_device_flag(p)
    add_batch_flags(p)
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_landmarks)

    q = sub.add_parser("scan-landmarks",
                       help="3D landmarks on a raw scan: render, detect, back-project, fuse")
    q.add_argument("scan", metavar="SCAN", help="the scan (.ply or .obj, mm; vertex colours "
                                                "are used when present)")
    q.add_argument("-o", "--output", required=True,
                   help="landmark JSON {name: [x, y, z]} (for register --landmarks)")
    q.add_argument("--model", default=None,
                   help="correct the iBUG points to this model's landmarks through its "
                        "dense map, and place the ear crops from its template (default: "
                        "the detector's iBUG convention, the synthetic head's ears)")
    q.add_argument("--overlay", default=None, help="also write a PNG of the frontal view "
                                                   "with the landmarks")
    q.add_argument("--untextured", action="store_true",
                   help="ignore the scan's colours (render it grey)")
    q.add_argument("--no-ears", action="store_true", help="face landmarks only")
    q.add_argument("--directions", type=int, default=26,
                   help="view directions of the frontal search besides the six axis "
                        "directions (default 26: any orientation is within ~35 degrees "
                        "of one)")
    q.add_argument("--ear-network", default="default",
                   help="ear network: default (FRL fine-tuned), synthetic, a cache name or "
                        "an .onnx path")
    add_json_flag(q)
    add_cache_flag(q)
    q.set_defaults(func=_scan_landmarks)

    s = sub.add_parser("setup-landmarks",
                       help="convert MediaPipe 0.10.21's face models to ONNX in the cache")
    s.add_argument("--wheel", default=None,
                   help="a downloaded mediapipe-0.10.21 wheel (default: pip download it)")
    s.add_argument("--force", action="store_true", help="convert even if up to date")
    add_json_flag(s)
    add_cache_flag(s)
    s.set_defaults(func=_setup_landmarks)
