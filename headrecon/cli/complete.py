"""``headrecon complete MESH -o DIR``: the full head from a face mesh made elsewhere.

The input's landmarks, the first that applies:

1. ``--landmarks FILE``: 3D landmarks (``.pts``, menpo ``.ljson``, ``.json``, ``.csv``;
   :func:`headrecon.io.landmark_files.read_landmark_points`), iBUG-68 names or order;
2. a MediaPipe face mesh (468 or 478 points, MediaPipe's canonical triangles): its points
   through the head model's dense map (units: the similarity's scale unless ``--units``
   says; per-frame meshes come in pixels or normalised image units);
3. a mesh in a known model's topology (``--topology MODEL``, else the head model's own or
   the synthetic face model's when the triangles match): that model's landmarks;
4. otherwise the scan landmarking (renders of the mesh, face detection, back-projection:
   :func:`headrecon.render.scan_landmarks.scan_landmarks`).

What the mesh is worth (``--observation``): a surface (a scan, a registration, an exact
fit: isotropic ``--noise-mm``, every observed vertex kept), or a kind of input made from
one image, whose noise is measured once per head model on renders of calibration heads
(:mod:`headrecon.reconstruct.complete_noise`; stored in the artifact store): ``mediapipe``
(the default for a MediaPipe mesh) or ``image-fit`` (a fit of the ``--topology`` model to
an image's landmarks, as eos makes one).

Then :func:`headrecon.reconstruct.complete.complete_head` and the outputs of
``reconstruct``: ``head.obj``/``head.ply`` (the input's frame, mm), ``std_mm.npy``,
``uncertainty.ply``, ``observed.npy``, ``parameters.json`` (units, scale, pose, face
deviation), ``turntable.png``, ``viewer.html`` and ``complete.config.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import (
    add_cache_flag,
    add_json_flag,
    check_output_dir,
    dump_json,
    emit,
    progress_callback,
    write_config,
)

# models whose topology is recognised without --topology (resolved only when the vertex
# count matches)
KNOWN_TOPOLOGIES = ("synthetic-face",)


def _landmarks(args, mesh, model):
    """(name -> (3,), surface points or None, source description, what the mesh is:
    ``"mediapipe"``, the topology's :class:`~headrecon.model.Model`, or ``None``)."""
    import numpy as np

    from ..io import resolve_model
    from ..landmarks2d.maps import canonical_face_mesh
    from ..reconstruct.complete import mediapipe_landmarks, topology_landmarks

    if args.landmarks:
        from ..io.landmark_files import read_landmark_points

        return read_landmark_points(args.landmarks), None, f"file {args.landmarks}", None
    canon = canonical_face_mesh().faces
    if mesh.n_vertices in (468, 478) and len(mesh.faces) >= len(canon) \
            and np.array_equal(mesh.faces[:len(canon)], canon):
        from ..fitting.dense import dense_map_for

        lm, sp = mediapipe_landmarks(mesh.vertices,
                                     dense_map_for(model, cache_dir=args.cache_dir))
        if args.units == "auto":
            # a face mesh as apps get it per frame is in pixels or normalised image
            # units, whose eye distance can pass for mm or m: never guessed
            args.units = "similarity"
        return lm, sp, "mediapipe face mesh (the model's dense map)", "mediapipe"
    candidates = [args.topology] if args.topology else [None, *KNOWN_TOPOLOGIES]
    for name in candidates:
        topo = model if name is None else None
        if topo is None:
            if not args.topology and name == "synthetic-face" and mesh.n_vertices != 13618:
                continue
            topo = resolve_model(name, cache_dir=args.cache_dir)
        if topo.n_vertices == mesh.n_vertices and np.array_equal(topo.faces, mesh.faces):
            return (topology_landmarks(mesh.vertices, mesh.faces, topo), None,
                    f"topology of {topo.info.name}", topo)
        if args.topology:  # asked for: say why it does not fit
            topology_landmarks(mesh.vertices, mesh.faces, topo)
    from ..render.scan_landmarks import ScanLandmarkConfig, scan_landmarks

    colors = None
    if mesh.colors is not None:
        colors = np.rint(255 * np.clip(mesh.colors, 0, 1)).astype(np.uint8)
    res = scan_landmarks(mesh.vertices, mesh.faces, colors, model=model,
                         config=ScanLandmarkConfig(ears=False), cache=args.cache_dir,
                         progress=progress_callback())
    if not res.detected:
        from ..errors import InvalidInputError

        raise InvalidInputError(f"{args.mesh}: no face landmarks found ({res.reason}); "
                                f"give them with --landmarks FILE")
    return ({k: np.asarray(v) for k, v in res.points.items() if k.startswith("ibug")}, None,
            "scan landmarking (renders, detector)", None)


def _input_noise(args, model, what, cfg):
    """The measured noise of ``--observation``'s kind of input (built once per model and
    kind in the artifact store), or ``None`` for a surface."""
    from ..errors import InvalidInputError

    kind = args.observation
    if kind == "auto":
        kind = "mediapipe" if what == "mediapipe" else "surface"
    if kind == "surface":
        return None
    from ..reconstruct.complete_noise import (
        calibrate_input_noise,
        image_fit_input,
        mediapipe_input,
    )
    from ..render import render_head_images

    if kind == "mediapipe":
        if what != "mediapipe":
            raise InvalidInputError(f"{args.mesh}: --observation mediapipe needs a MediaPipe "
                                    f"face mesh (468 or 478 points, its canonical triangles)")
        if cfg.units != "similarity":
            raise InvalidInputError("--observation mediapipe: measured with --units similarity "
                                    "(the units of a per-frame mesh are not known)")
        make, settings = mediapipe_input(model, cache=args.cache_dir)
    else:  # image-fit
        if what is None or what == "mediapipe":
            raise InvalidInputError(f"{args.mesh}: --observation image-fit needs a mesh in a "
                                    f"known model's topology (--topology MODEL)")
        make, settings = image_fit_input(what, cache=args.cache_dir)
    return calibrate_input_noise(model, make, settings, render_views=render_head_images,
                                 n_views=args.calibration_views, cache=args.cache_dir)


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..atomic import atomic_path, atomic_write_text
    from ..io import read_mesh, resolve_model, write_mesh
    from ..reconstruct.complete import CompleteConfig, complete_head
    from ..render import save_png, turntable
    from ..render.viewer import write_viewer

    kw = {} if args.noise_mm is None else {"noise_mm": args.noise_mm}
    CompleteConfig(units=args.units, **kw)  # bad values stop before any work
    if args.calibration_views < 10:
        from ..errors import InvalidInputError

        raise InvalidInputError(f"--calibration-views: expected at least 10, got "
                                f"{args.calibration_views}")
    out = check_output_dir(args.output)
    mesh = read_mesh(args.mesh)
    model = resolve_model(args.model, cache_dir=args.cache_dir)
    lm, surface, source, what = _landmarks(args, mesh, model)
    cfg = CompleteConfig(units=args.units, **kw)
    noise = _input_noise(args, model, what, cfg)
    res = complete_head(model, mesh.vertices, mesh.faces, lm, surface_points=surface,
                        config=cfg, noise=noise)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for ext in ("obj", "ply"):
        files[f"head.{ext}"] = str(write_mesh(res.head, out / f"head.{ext}"))
    for name, arr in (("std_mm", res.std_mm.astype(np.float32)), ("observed", res.observed)):
        with atomic_path(out / f"{name}.npy", suffix=".npy") as tmp:
            np.save(tmp, arr)
        files[f"{name}.npy"] = str(out / f"{name}.npy")
    s = res.std_mm / max(float(res.std_mm.max()), 1e-9)
    colors = np.stack([s, 0.3 * np.ones_like(s), 1 - s], 1)
    files["uncertainty.ply"] = str(write_mesh(res.head.with_colors(colors),
                                              out / "uncertainty.ply"))
    params = res.parameters()
    params.update(input=str(args.mesh), model=str(args.model), landmark_source=source,
                  std_mm={"file": "std_mm.npy", "median": float(np.median(res.std_mm)),
                          "max": float(res.std_mm.max())})
    atomic_write_text(out / "parameters.json", dump_json(params) + "\n")
    files["parameters.json"] = str(out / "parameters.json")
    # pictures in the model frame (upright, facing +z), whatever the input's pose
    upright = res.head_model_frame
    files["turntable.png"] = str(save_png(out / "turntable.png", turntable(upright)))
    files["viewer.html"] = str(write_viewer(
        out, upright, None, res.std_mm, None, title=Path(args.mesh).name,
        facts={"model": str(args.model), "input units": res.units,
               "observed vertices": f"{res.n_observed} of {res.n_region}"}))
    write_config(out, "complete", args, resolved=cfg.to_dict(), landmark_source=source)
    dev = res.face_deviation_mm
    summary = {"files": files, "units": res.units, "mm_per_unit": res.mm_per_unit,
               "landmark_source": source, "observed": res.n_observed,
               "noise": res.noise_source, "conditioned": res.n_used,
               "face_deviation_mm": dev, "timings_s": res.timings}
    text = "\n".join([f"wrote {v}" for v in files.values()] + [
        f"landmarks: {source} ({len(res.landmark_names)} used, rms {res.landmark_rms_mm:.2f} mm)",
        f"units: {res.units} (x{res.mm_per_unit:.4g} to mm; eye-corner distance "
        f"{res.eye_distance_input:.4g} in the input's units)",
        f"noise: {res.noise_source} (conditioned on {res.n_used} vertices)",
        f"observed: {res.n_observed} of {res.n_region} {cfg.region} vertices, kept within "
        f"{dev['kept_max']:.2g} mm of the input" + (
            "" if dev["input_to_output_mean"] is None else
            f"; input to head {dev['input_to_output_mean']:.2f} mm mean")
        if res.n_observed else
        f"observed: none of the {cfg.region} vertices kept (the input is within "
        f"{cfg.keep_mm:g} mm of the truth nowhere, as measured): the regression's head",
        f"seconds: {res.timings['total']:.2f}"])
    emit(summary, args.json, text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("complete", help="the full head from a face mesh made by another tool")
    p.add_argument("mesh", metavar="MESH",
                   help="face mesh (.obj/.ply): a MediaPipe face mesh, a mesh in a known "
                        "model's topology (eos/Surrey, FLAME, BFM), or any face mesh or scan")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--model", default="synthetic-head",
                   help="head model to complete with (default: synthetic-head)")
    p.add_argument("--landmarks", default=None, metavar="FILE",
                   help="3D iBUG-68 landmarks of the mesh: .pts, menpo .ljson, .json "
                        "{name: [x, y, z]} or list, .csv (default: from the mesh's "
                        "topology, else detected on renders of it)")
    p.add_argument("--topology", default=None, metavar="MODEL",
                   help="the model whose topology the mesh is in (its landmarks are used)")
    p.add_argument("--units", default="auto", choices=("auto", "mm", "cm", "m", "similarity"),
                   help="the mesh's units: auto (from the eye-corner distance, default), "
                        "mm, cm, m, or similarity (unknown: scale to the model's face)")
    p.add_argument("--noise-mm", type=float, default=None,
                   help="observation noise of the face along its normal, mm (default: "
                        "CompleteConfig's 2, measured in benchmarks/complete.py)")
    p.add_argument("--observation", default="auto",
                   choices=("auto", "surface", "mediapipe", "image-fit"),
                   help="what the mesh is worth: surface (a scan, a registration, an exact "
                        "fit: --noise-mm, every observed vertex kept), mediapipe (the "
                        "detector's face mesh of one image) or image-fit (a fit of the "
                        "--topology model to one image, as eos makes): the noise of that "
                        "kind of input measured on renders of calibration heads, the face "
                        "kept only where it is within 1 mm of the truth; auto (default): "
                        "mediapipe for a MediaPipe mesh, else surface")
    p.add_argument("--calibration-views", type=int, default=40, metavar="N",
                   help="renders the noise of a mediapipe or image-fit input is measured on "
                        "(default 40; stored, measured once per model and kind)")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)

