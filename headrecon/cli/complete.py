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
    """(name -> (3,), surface points or None, source description)."""
    import numpy as np

    from ..io import resolve_model
    from ..landmarks2d.maps import canonical_face_mesh
    from ..reconstruct.complete import mediapipe_landmarks, topology_landmarks

    if args.landmarks:
        from ..io.landmark_files import read_landmark_points

        return read_landmark_points(args.landmarks), None, f"file {args.landmarks}"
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
        return lm, sp, "mediapipe face mesh (the model's dense map)"
    candidates = [args.topology] if args.topology else [None, *KNOWN_TOPOLOGIES]
    for name in candidates:
        topo = model if name is None else None
        if topo is None:
            if not args.topology and name == "synthetic-face" and mesh.n_vertices != 13618:
                continue
            topo = resolve_model(name, cache_dir=args.cache_dir)
        if topo.n_vertices == mesh.n_vertices and np.array_equal(topo.faces, mesh.faces):
            return (topology_landmarks(mesh.vertices, mesh.faces, topo), None,
                    f"topology of {topo.info.name}")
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
            "scan landmarking (renders, detector)")


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..atomic import atomic_path, atomic_write_text
    from ..io import read_mesh, resolve_model, write_mesh
    from ..reconstruct.complete import CompleteConfig, complete_head
    from ..render import save_png, turntable
    from ..render.viewer import write_viewer

    kw = {} if args.noise_mm is None else {"noise_mm": args.noise_mm}
    CompleteConfig(units=args.units, **kw)  # bad values stop before any work
    out = check_output_dir(args.output)
    mesh = read_mesh(args.mesh)
    model = resolve_model(args.model, cache_dir=args.cache_dir)
    lm, surface, source = _landmarks(args, mesh, model)
    cfg = CompleteConfig(units=args.units, **kw)
    res = complete_head(model, mesh.vertices, mesh.faces, lm, surface_points=surface,
                        config=cfg)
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
               "face_deviation_mm": dev, "timings_s": res.timings}
    text = "\n".join([f"wrote {v}" for v in files.values()] + [
        f"landmarks: {source} ({len(res.landmark_names)} used, rms {res.landmark_rms_mm:.2f} mm)",
        f"units: {res.units} (x{res.mm_per_unit:.4g} to mm; eye-corner distance "
        f"{res.eye_distance_input:.4g} in the input's units)",
        f"observed: {res.n_observed} of {res.n_region} {cfg.region} vertices, kept within "
        f"{dev['kept_max']:.2g} mm of the input; input to head {dev['input_to_output_mean']:.2f}"
        f" mm mean",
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
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)

