"""``headrecon models ...``: inspect, import and preview models."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ._common import (
    LANDMARKER_MODELS,
    add_batch_flags,
    add_cache_flag,
    add_fit_settings_flags,
    add_json_flag,
    check_output_file,
    emit,
    write_config,
)


def _summary_text(s: dict) -> str:
    lines = [
        f"{s['name']}  ({s['source_format']}, {s['units']}, licence: {s['licence']})",
        f"  vertices     {s['vertices']}",
        f"  faces        {s['faces']}",
        f"  components   {s['components']}",
        f"  expressions  {s['expressions']}",
        f"  landmarks    {s['landmarks']}  "
        + ", ".join(f"{k}: {v}" for k, v in s["landmark_groups"].items()),
        "  regions      " + (", ".join(f"{k} ({v})" for k, v in s["regions"].items()) or "none"),
        "  explained variance by the first k modes  "
        + ", ".join(f"{k}: {100 * v:.1f}%" for k, v in s["explained_variance_ratio"].items()),
        "  per-vertex sd at 1 sd of modes 1..{} (mm, RMS over vertices / max): ".format(
            len(s["mode_vertex_sd_mm"]))
        + ", ".join(f"{m['rms']:.1f}/{m['max']:.1f}" for m in s["mode_vertex_sd_mm"]),
        f"  per-vertex sd, all modes (mm)  RMS {s['vertex_sd_mm']['rms']:.1f}, max "
        f"{s['vertex_sd_mm']['max']:.1f}",
        "  extent (mm)         " + " x ".join(f"{x:.0f}" for x in s["bbox_mm"]),
    ]
    if s["provenance"]:
        lines.append(f"  provenance   {s['provenance']}")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from ..io import resolve_model

    s = resolve_model(args.file, args.cache_dir).summary()
    emit(s, args.json, _summary_text(s))
    return 0


_DEFAULT_NAMES = {"ict-facekit": "ict-facekit", "sfm": "sfm"}


def _import(args: argparse.Namespace) -> int:
    from ..cache import cache_dir
    from ..io import import_model, save_model
    from ._common import progress

    kwargs = {}
    if args.scale is not None:
        if args.format not in ("lsfm", "lyhm", "statismo", "flame"):
            from ..errors import InvalidInputError

            raise InvalidInputError(f"--scale: not used by format {args.format!r}")
        kwargs["scale"] = args.scale
    if args.n_shape is not None:
        if args.format != "flame":
            from ..errors import InvalidInputError

            raise InvalidInputError(f"--n-shape: only for format flame, not {args.format!r}")
        kwargs["n_shape"] = args.n_shape
    name = args.name or _DEFAULT_NAMES.get(args.format) or Path(args.path).stem
    out = Path(args.output) if args.output else cache_dir(args.cache_dir) / "models" / f"{name}.npz"
    check_output_file(out)
    if args.prepare:
        _check_artifact_tools(args)
    if args.format == "ict-facekit":
        # neutral + 100 identities + 53 expressions in the distributed folder
        bar = progress(iter(range(154)), desc="reading ICT-FaceKit OBJs", total=154)
        kwargs["on_file"] = lambda _name: next(bar, None)
    model = _ready_for_reconstruction(import_model(args.format, args.path, **kwargs))
    if args.name:
        model = model.replace(info=dataclasses.replace(model.info, name=args.name))
    report_text, done = "", {}
    if args.prepare:
        prepared = _run_prepare(model, args, out)
        model, report_text = prepared.model, "\n" + _prepare_text(prepared.report)
    save_model(model, out)
    if args.prepare and not args.no_artifacts:
        done = _prepare_artifacts(model, prepared.report["kind"], args)
        report_text += "\n" + _artifacts_text(done)
    write_config(out.parent, f"{out.stem}.import", args, output=str(out))
    s = model.summary()
    s["output"] = str(out)
    if done:
        s["artifacts"] = done
    emit(s, args.json, _summary_text(s) + _import_notes(model) + report_text
         + f"\n  written to   {out}")
    return 0


def _resolve_reference(spec: str, cache):
    """``auto``: the imported ICT-FaceKit (``<cache>/models/ict-facekit.npz``) when there
    is one, else the synthetic default head."""
    from ..cache import cache_dir
    from ..io import resolve_model

    if spec == "auto":
        spec = ("ict-facekit" if (cache_dir(cache) / "models" / "ict-facekit.npz").exists()
                else "synthetic-head")
    return resolve_model(spec, cache)


def _run_prepare(model, args: argparse.Namespace, out: Path):
    """:func:`headrecon.prepare.prepare_model` with the flags; writes the picture sheet
    (``OUT.prepare.png`` unless ``--no-sheet``) and the report (``OUT.prepare.json``)."""
    import json

    from ..artifacts import default_store
    from ..io import load_model, save_model
    from ..io.atomic import atomic_write_text
    from ..io.landmark_files import read_landmark_definitions, read_region_definitions
    from ..prepare import PrepareConfig, PreparedModel, prepare_model
    from ..provenance import file_sha256, source_id_of
    from ..registration.transfer import TransferConfig

    lm = (read_landmark_definitions(args.landmarks, model.template)
          if args.landmarks else None)
    regions = (read_region_definitions(args.regions, model.n_vertices)
               if args.regions else None)
    cfg = PrepareConfig(up=args.up, forward=args.forward,
                        scale=1.0 if args.frame_scale is None else args.frame_scale,
                        ear_points=args.ear_points, transfer=TransferConfig(kind=args.kind))
    reference = _resolve_reference(args.reference, args.cache_dir)
    # the prepared model is an artifact of the store (kind prepared-model, keyed by the
    # input's source id and everything that shapes the result), built once: two
    # processes preparing the same model at once wait for one another and share it
    settings = {"config": cfg.to_dict(), "reference": source_id_of(reference),
                "detect": not args.no_detect,
                "landmarks_file": args.landmarks and file_sha256(args.landmarks),
                "regions_file": args.regions and file_sha256(args.regions)}
    built: dict = {}

    def build(tmp: Path) -> None:
        guide, detection = ((None, "off (--no-detect)") if args.no_detect
                            else _detect_guide(model, cfg, args.cache_dir))
        prepared = prepare_model(model, reference, landmarks=lm, regions=regions,
                                 guide_landmarks=guide, config=cfg)
        prepared.report["face_detection"] = detection
        built["prepared"] = prepared
        save_model(prepared.model.replace(info=dataclasses.replace(  # the report goes along
            prepared.model.info, extra={**prepared.model.info.extra,
                                        "prepare_report": prepared.report})), tmp)

    art = default_store(args.cache_dir).build_once("prepared-model", source_id_of(model),
                                                   settings, build)
    if "prepared" in built:
        prepared = built["prepared"]
    else:  # another process (or an earlier run) prepared this model with these settings
        done = load_model(art.path)
        extra = dict(done.info.extra)
        report = {**dict(extra.pop("prepare_report", {})), "reused": str(art.path)}
        prepared = PreparedModel(done.replace(info=dataclasses.replace(done.info, extra=extra)),
                                 None, report)
    prepared.report["artifact"] = art.to_dict()
    stem = out.with_suffix("")
    atomic_write_text(f"{stem}.prepare.json", json.dumps(prepared.report, indent=2) + "\n")
    if not args.no_sheet:
        from ..render import annotation_sheet, save_png

        save_png(f"{stem}.prepare.png", annotation_sheet(prepared.model))
        prepared.report["sheet"] = f"{stem}.prepare.png"
    return prepared


def _detect_guide(model, cfg, cache):
    """iBUG-68 points on the model's mean found by rendering it and detecting the face
    (:func:`headrecon.render.scan_landmarks.scan_landmarks`), in the frame ``cfg``
    orients to; the face's up and forward directions must be +y and +z there, else a
    :class:`~headrecon.registration.transfer.FrameError` names the axes to pass.
    ``(points or None, what happened)``; ``None`` (logged) when nothing renders or no face
    is found."""
    import logging

    import numpy as np

    from ..errors import ModelNotFoundError
    from ..prepare import orient_model
    from ..registration.transfer import FrameError, axes_rotation

    log = logging.getLogger("headrecon.cli")
    oriented = orient_model(model, up=cfg.up, forward=cfg.forward, scale=cfg.scale)
    try:
        from ..render.scan_landmarks import ScanLandmarkConfig, scan_landmarks

        found = scan_landmarks(oriented.shape.mean, oriented.faces,
                               config=ScanLandmarkConfig(ears=False), cache=cache)
    except ModelNotFoundError as exc:  # the user's to fix, or to decline
        raise ModelNotFoundError(f"{exc} (or pass --no-detect to align by the surfaces "
                                 "alone)") from None
    except Exception as exc:  # no OpenGL: the surfaces alone then, said and recorded
        log.warning("face detection on the mean failed (%s: %s); aligning by the surfaces "
                    "only", type(exc).__name__, exc)
        return None, f"failed ({type(exc).__name__})"
    if not found.detected:
        log.warning("no face found on renders of the mean (%s); aligning by the surfaces "
                    "only", found.reason)
        return None, "no face found"
    up, fwd = np.asarray(found.up), np.asarray(found.frontal)
    if up[1] < 0.7 or fwd[2] < 0.7:
        r = axes_rotation(cfg.up, cfg.forward)
        name = "+x -x +y -y +z -z".split()

        def axis(v):
            w = r.T @ v
            i = int(np.abs(w).argmax())
            return name[2 * i + (0 if w[i] > 0 else 1)]

        raise FrameError(f"mean shape: expected +y up and +z forward (headrecon's frame), "
                         f"got a face looking along {axis(fwd)} with {axis(up)} up (found "
                         f"on renders of the mean): pass --up={axis(up)} --forward="
                         f"{axis(fwd)}")
    return found.points, f"{len(found.points)} points found on renders of the mean"


def _prepare_text(r: dict) -> str:
    t = r["transfer"]
    lines = [f"prepared {r['model']} as a {r['kind']} model from reference {r['reference']} "
             f"in {r['seconds']:.1f} s",
             f"  frame        up {r['frame']['up']}, forward {r['frame']['forward']}, scale "
             f"{r['frame']['scale']:g}; extent (mm) "
             + " x ".join(f"{x:.0f}" for x in r["frame"]["extent_mm"]),
             f"  alignment    coarse trimmed RMS {t['coarse_rms_mm']:.1f} mm, NICP residual "
             f"{t['nicp_residual_mm']:.2f} mm, reference scaled by "
             f"{t['scale_target_per_reference']:.3f}; coarse alignment by "
             f"{t['coarse_alignment']} (face detection: {r.get('face_detection', 'n/a')})",
             "  landmarks    " + "; ".join(
                 f"{g}: " + ", ".join(f"{n} {src}" for src, n in by.items())
                 for g, by in r["landmarks"].items())]
    if t["dropped_landmarks"]:
        lines.append(f"  not carried  {', '.join(t['dropped_landmarks'])} (past the edge of "
                     "this surface)")
    if t["far_landmarks"]:
        lines.append(f"  check these  {', '.join(t['far_landmarks'])} (the registered "
                     "reference was far from this surface there)")
    lines.append("  regions      " + ", ".join(f"{k} {v['vertices']} ({v['source']})"
                                               for k, v in r["regions"].items()))
    lines.append(f"  expressions  {r['expression_space']}"
                 + (f": bounds {r['expression_bounds']}" if r["expression_bounds"] else ""))
    if "sheet" in r:
        lines.append(f"  check        {r['sheet']}")
    if "reused" in r:
        lines.append(f"  reused       {r['reused']} (prepared earlier with these settings)")
    return "\n".join(lines)


def _check_artifact_tools(args: argparse.Namespace) -> None:
    """Before any work: the face detector the dense map is refined with (unless
    ``--no-artifacts``), so that a prepare does not stop after its transfer."""
    if not args.no_artifacts:
        from ..landmarks2d.convert import find_landmark_models

        find_landmark_models(args.cache_dir)


def _prepare_artifacts(model, kind: str, args: argparse.Namespace) -> dict:
    """What ``fit`` and ``reconstruct`` need beyond the annotations, for the prepared
    ``model`` (keyed by its source id in the artifact store; one already there is reused):
    the refined dense map (``--dense-renders`` renders, as ``models dense-map``), for a
    head the regressor and, with ``--calibrate``, the noise calibration (as ``models
    calibrate``). Returns what was done, each with its artifact and seconds."""
    import time

    from ..fitting.dense import find_refined_map, store_refined_map
    from ..landmarks2d.landmarker import LandmarkerConfig
    from ..reconstruct.regressor import cached_regressor

    out: dict = {}
    t0 = time.perf_counter()
    dm = find_refined_map(model, cache_dir=args.cache_dir)
    if dm is None:
        _, dm, found, _, _ = refined_dense_map(model, args.dense_renders, DENSE_MAP_SEED,
                                               LandmarkerConfig(), args.cache_dir)
        art = store_refined_map(dm, model, cache_dir=args.cache_dir).to_dict()
        out["dense_map"] = {"artifact": art, "renders": args.dense_renders,
                            "faces_found": found, "kept": len(dm), "reused": False}
    else:
        out["dense_map"] = {"artifact": dm.artifact, "kept": len(dm), "reused": True}
    out["dense_map"]["seconds"] = time.perf_counter() - t0
    if kind != "head":
        return out
    t0 = time.perf_counter()
    reg = cached_regressor(model, cache=args.cache_dir)
    out["regressor"] = {"artifact": reg.artifacts[0], "seconds": time.perf_counter() - t0}
    if args.calibrate:
        got, _, seconds = run_calibration(model, views=args.calibrate_views,
                                          cache=args.cache_dir)
        out["noise"] = {"artifact": got.artifact.to_dict(), "views": got.noise.n_views,
                        "reused": bool(got.existing), "seconds": seconds}
    return out


def _artifacts_text(done: dict) -> str:
    names = {"dense_map": "dense map", "regressor": "regressor", "noise": "calibration"}
    lines = []
    for k, v in done.items():
        how = ("reused" if v.get("reused") else
               f"{v['faces_found']} of {v['renders']} renders" if "renders" in v else
               f"{v['views']} views" if "views" in v else "fitted")
        lines.append(f"  {names[k]:<12} {how}, {v['seconds']:.0f} s: {v['artifact']['path']}")
    if "regressor" in done and "noise" not in done:
        lines.append("  not built    the noise calibration (a few minutes): "
                     "`headrecon models calibrate MODEL` or prepare --calibrate")
    return "\n".join(lines)


def _prepare(args: argparse.Namespace) -> int:
    """``models prepare``: landmarks, ear points, regions and expression bounds for any
    imported model (:func:`headrecon.prepare.prepare_model`)."""
    from ..io import resolve_model, save_model

    out = check_output_file(args.output, suffixes=(".npz",))
    _check_artifact_tools(args)
    model = resolve_model(args.model, args.cache_dir)
    prepared = _run_prepare(model, args, out)
    save_model(prepared.model, out)
    done = {} if args.no_artifacts else _prepare_artifacts(prepared.model,
                                                           prepared.report["kind"], args)
    write_config(out.parent, f"{out.stem}.prepare", args, output=str(out))
    emit({**prepared.report, "artifacts": done, "output": str(out)}, args.json,
         _prepare_text(prepared.report) + f"\n  written to   {out}"
         + ("\n" + _artifacts_text(done) if done else ""))
    return 0


def _add_prepare_flags(p: argparse.ArgumentParser, *, in_import: bool) -> None:
    from ..reconstruct.calibrate import DEFAULT_VIEWS

    g = p.add_argument_group("prepare" + (" (with --prepare)" if in_import else ""))
    g.add_argument("--reference", default="auto",
                   help="annotated head the landmarks and regions come from: a model spec, "
                   "or auto (default): the imported ict-facekit when cached, else "
                   "synthetic-head")
    g.add_argument("--landmarks", default=None, metavar="FILE",
                   help="your own landmarks, they win by name: .pts (3D), .ljson, .json / "
                   ".csv (vertex ids, positions or barycentric points), FLAME's landmark "
                   "embedding (.npz/.pkl)")
    g.add_argument("--regions", default=None, metavar="FILE",
                   help="your own regions, they win by name: JSON {name: [vertex ids]} or "
                   ".npz")
    g.add_argument("--up", default="+y",
                   help="the file's axis that points up (default +y; a negative one as "
                   "--up=-z)")
    g.add_argument("--forward", default="+z",
                   help="the file's axis the face looks along (default +z; a negative one "
                   "as --forward=-y)")
    if not in_import:
        g.add_argument("--scale", dest="frame_scale", type=float, default=None,
                       help="multiply positions to get mm (10 for cm, 1000 for m)")
    g.add_argument("--kind", choices=("auto", "head", "face"), default="auto",
                   help="head (ear points, cranium, neck) or face (iBUG-68, face regions); "
                   "auto: a surface with a back of the head is a head")
    g.add_argument("--no-sheet", action="store_true",
                   help="skip the picture sheet OUT.prepare.png")
    g.add_argument("--no-detect", action="store_true",
                   help="align by the surfaces only (no renders of the mean, no face "
                   "detection)")
    g.add_argument("--ear-points", choices=("auto", "transfer", "rule"), default="auto",
                   help="a head's ear points from the reference (transfer) or by the "
                   "project's rule on the model's ears (rule); auto: the rule with the "
                   "synthetic reference")
    g.add_argument("--no-artifacts", action="store_true",
                   help="annotations only: do not build the refined dense map and (a head) "
                   "the regressor, which fit and reconstruct need (built by default; "
                   "`headrecon models dense-map` builds the map later)")
    g.add_argument("--dense-renders", type=int, default=DENSE_MAP_RENDERS, metavar="N",
                   help=f"renders the dense map is refined on (default {DENSE_MAP_RENDERS}, "
                   "as `models dense-map`)")
    g.add_argument("--calibrate", action="store_true",
                   help="also measure a head's noise calibration (`headrecon models "
                   "calibrate`: a few minutes; resumable)")
    g.add_argument("--calibrate-views", type=int, default=DEFAULT_VIEWS, metavar="N",
                   help=f"views of --calibrate (default {DEFAULT_VIEWS}, as `models "
                   "calibrate`)")


def _register_prepare(msub: argparse._SubParsersAction) -> None:
    p = msub.add_parser(
        "prepare", help="give an imported model landmarks, ear points, regions and "
        "expression bounds",
        description="Transfer iBUG-68, 20 ear points per ear (head models) and the regions "
        "face, face_inner, cranium, ears, neck from an annotated reference head onto the "
        "model's mean (similarity alignment, a fit of the reference model, NICP), after "
        "checking units and axes (mm, +y up, +z forward). Your own --landmarks/--regions "
        "win by name. Writes OUT (.npz), OUT.prepare.json (what was done) and "
        "OUT.prepare.png (the points and regions from several views: check them). "
        "Then builds the refined dense map and, for a head, the regressor (--no-artifacts: "
        "not), with --calibrate also the noise calibration, keyed by the prepared model's "
        "source id in the artifact store.")
    p.add_argument("model", help="model: native .npz or cached name (models import)")
    p.add_argument("-o", "--output", required=True, help="output model (.npz)")
    _add_prepare_flags(p, in_import=False)
    add_cache_flag(p)
    add_json_flag(p)
    p.set_defaults(func=_prepare)


def _ready_for_reconstruction(model):
    """A head model with ears (an ``ears`` region) and the iBUG-68 landmarks, but no ear
    landmarks (ICT-FaceKit), gets them here (:func:`headrecon.ears.with_ear_landmarks`), so
    that ``headrecon reconstruct --model NAME`` takes the imported model as it is. The
    importer already adds the iBUG-68 map and the ``face_inner`` region; face-only models
    are left as they are."""
    import logging

    from ..ears import ear_names, with_ear_landmarks
    from ..landmarks import IBUG68

    names = [n for side in ("left", "right") for n in ear_names(side)]
    if (all(n in model.landmarks for n in names) or "ears" not in model.regions
            or not all(n in model.landmarks for n in IBUG68)):
        return model
    logging.getLogger("headrecon.cli").info("adding the ear landmarks to %r "
                                            "(headrecon.ears.with_ear_landmarks)",
                                            model.info.name)
    return with_ear_landmarks(model)


def _import_notes(model) -> str:
    """Lines saying how the file's conventions were applied (version, basis conversion)."""
    x = model.info.extra
    lines = []
    if "statismo_version" in x:
        lines.append(f"  statismo     version {x['statismo_version']} (from {x['version_from']})"
                     + (f", noiseVariance {x['noise_variance_mm2']:.3g} mm^2 kept as metadata"
                        if x.get("noise_variance_mm2") else ""))
    if "eos_class_version" in x:
        lines.append(f"  eos          class version {x['eos_class_version']}")
    if x.get("basis_reorthonormalized"):
        lines.append(f"  basis        not orthonormal in the file (max |U^T U - I| = "
                     f"{x['basis_orthonormality_error']:.3g}): the same Gaussian re-decomposed "
                     "by a thin SVD of U diag(sqrt(lambda)) (covariance kept, coefficients "
                     "rotated)")
    return "".join("\n" + line for line in lines)


def _parse_floats(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        from ..errors import InvalidInputError

        raise InvalidInputError(f"{what}: expected comma-separated numbers, got {text!r}") \
            from None


_EXPORT_SUFFIXES = {".obj": "mesh", ".ply": "mesh", ".npz": "native", ".h5": "statismo",
                    ".hdf5": "statismo", ".bin": "eos"}


def _export_format(args: argparse.Namespace) -> str:
    from ..errors import InvalidInputError

    if args.format:
        return args.format
    suffix = Path(args.output).suffix.lower()
    try:
        return _EXPORT_SUFFIXES[suffix]
    except KeyError:
        raise InvalidInputError(
            f"--output: cannot tell the format from the suffix {suffix or '(none)'!r} of "
            f"{args.output}; expected one of {', '.join(sorted(_EXPORT_SUFFIXES))} or --format"
        ) from None


def _export(args: argparse.Namespace) -> int:
    """``models export``: the model itself (native / statismo / eos) or one instance as a mesh."""
    import numpy as np

    from ..errors import InvalidInputError
    from ..io import export_model, write_mesh
    from ..io.resolve import resolve_model

    fmt = _export_format(args)
    out = check_output_file(args.output)
    model = resolve_model(args.model, args.cache_dir)
    if fmt != "mesh":
        if args.coefficients or args.expression:
            raise InvalidInputError(f"--coefficients/--expression: only for a mesh instance "
                                    f"(--format mesh), not for --format {fmt}")
        written = export_model(model, fmt, out)
        write_config(written.parent, f"{written.stem}.export", args, format=fmt)
        s = {"output": str(written), "format": fmt, "vertices": model.n_vertices,
             "faces": len(model.faces), "components": model.shape.n_components,
             "expressions": len(model.expression_names)}
        notes = {"statismo": " (identity PCA only: statismo holds no expressions/landmarks)",
                 "eos": " (float32; vertex landmarks as landmark definitions)",
                 "native": ""}[fmt]
        emit(s, args.json, f"wrote {written} ({fmt}: {model.n_vertices} vertices, "
             f"{model.shape.n_components} components, {len(model.expression_names)} "
             f"expressions){notes}")
        return 0
    k = model.shape.n_components
    c = np.zeros(k)
    given = _parse_floats(args.coefficients, "--coefficients")
    if given:
        if len(given) > k:
            raise InvalidInputError(f"--coefficients: expected at most {k} values, got "
                                    f"{len(given)}")
        c[: len(given)] = given  # unspecified trailing coefficients are the mean (0)
    w = None
    if args.expression:
        w = np.zeros(len(model.expression_names))
        for item in args.expression:
            name, _, val = item.partition("=")
            if model.expressions is None:
                raise InvalidInputError("--expression: this model has no expressions")
            w[model.expressions.index(name)] = float(val or 1.0)
    mesh = model.mesh(model.instance(c, w))
    written = write_mesh(mesh, out)
    emit({"output": str(written), "format": "mesh", "vertices": mesh.n_vertices,
          "faces": mesh.n_faces}, args.json,
         f"wrote {written} ({mesh.n_vertices} vertices, {mesh.n_faces} faces)")
    return 0


def _show(args: argparse.Namespace) -> int:
    """``models show``: mean and ±k sd of the first components (the paper's Fig. 1)."""
    from pathlib import Path

    from ..io.resolve import resolve_model
    from ..render import model_variation_sheet, save_png
    from ._common import write_config

    check_output_file(args.output, suffixes=(".png",))
    model = resolve_model(args.file, args.cache_dir)
    yaws = {"frontal": (0.0,), "profile": (90.0,), "both": (0.0, 90.0)}[args.views]
    size = int(args.tile)
    sheet = model_variation_sheet(model, components=args.components, sigma=args.sigma,
                                  yaws=yaws, width=size, height=size)
    out = save_png(args.output, sheet)
    write_config(Path(out).parent, f"{Path(out).stem}.models-show", args)
    emit({"output": str(out), "shape": list(sheet.shape)}, args.json, f"wrote {out}")
    return 0


def _register_show(msub: argparse._SubParsersAction) -> None:
    show = msub.add_parser("show", help="render the mean and ±k sd of the first components")
    show.add_argument("file", help="model: native .npz, cached name or synthetic-head")
    show.add_argument("-o", "--output", required=True, help="output PNG")
    show.add_argument("--components", type=int, default=3, help="rows (default 3)")
    show.add_argument("--sigma", type=float, default=3.0, help="sd per side (default 3)")
    show.add_argument("--views", choices=("frontal", "profile", "both"), default="frontal")
    show.add_argument("--tile", type=int, default=256, help="tile size, pixels")
    show.add_argument("--cache-dir", default=None, help="cache directory (default: "
                      "$HEADRECON_CACHE or ~/.cache/headrecon)")
    add_json_flag(show)
    show.set_defaults(func=_show)


def _read_one(path: str, _ctx):
    """One mesh of ``models build`` (a runner task)."""
    from ..io import read_mesh

    return read_mesh(path)


def _named_error(path: str, error: str) -> str:
    """``PATH: message`` from a task's error (``"FileFormatError: PATH: message"``): the
    exception's type name and a repeated path are dropped."""
    kind, sep, rest = error.partition(": ")
    if sep and kind.isidentifier() and kind.endswith("Error"):
        error = rest
    return error if error.startswith(f"{path}: ") else f"{path}: {error}"


def _read_meshes(paths: list, runner, template=None, desc: str | None = None) -> list:
    """Read ``paths`` (on the runner); every failure and every mesh whose topology differs
    from ``template`` is named in one error."""
    from ..errors import InvalidInputError
    from ..runner import map_tasks
    from ._common import progress

    meshes: list = [None] * len(paths)
    errors = []
    tasks = map_tasks(_read_one, [str(p) for p in paths], runner=runner)
    if desc:
        tasks = progress(tasks, desc=desc, total=len(paths))
    for i, outcome in tasks:
        if outcome.status != "ok":
            errors.append(_named_error(str(paths[i]), str(outcome.error)))
            continue
        if template is not None:
            try:
                template.check_same_topology(outcome.value, name=str(paths[i]))
            except InvalidInputError as exc:
                errors.append(str(exc))
                continue
        meshes[i] = outcome.value
    if errors:
        raise InvalidInputError(f"models build: expected readable meshes on one template, got "
                                f"{len(errors)} that failed:\n  " + "\n  ".join(errors))
    return meshes


def _build(args: argparse.Namespace) -> int:
    """``models build``: GPA + PCA over registered meshes (one template).

    Streams by default: the meshes are read ``--batch-size`` at a time in every pass of the
    GPA and the PCA (:func:`headrecon.registration.build_model` with a
    :class:`~headrecon.shape_source.ShapeSource`), one progress bar per pass; the first
    mesh is the template every other must match. ``--in-memory`` reads them all first."""
    from ..errors import InvalidInputError
    from ..io import save_model
    from ..model import ModelInfo
    from ..registration import build_model
    from ..runner import MESH_SUFFIXES, expand_inputs
    from ..shape_source import ShapeSource
    from ._common import progress_callback, runner_config

    out = check_output_file(args.output)
    for name in ("batch_size", "block_size"):
        if getattr(args, name) < 1:
            raise InvalidInputError(f"--{name.replace('_', '-')}: expected >= 1, got "
                                    f"{getattr(args, name)}")
    paths = expand_inputs(args.meshes, MESH_SUFFIXES)
    runner = runner_config(args)
    import os

    from ..provenance import files_source_id

    root = os.path.commonpath([os.path.abspath(p) for p in paths]) if len(paths) > 1 else None
    recipe = {"components": args.components, "variance": args.variance,
              "align": not args.no_align, "scale": args.scale}
    info = ModelInfo(name=args.name or out.stem, source_format="native",
                     provenance=f"headrecon models build from {len(paths)} meshes",
                     source_id=files_source_id("models-build", "1",
                                               [os.path.abspath(p) for p in paths], root,
                                               recipe))
    opts = dict(n_components=args.components, variance_ratio=args.variance,
                align=not args.no_align, scale=args.scale, info=info)
    if args.in_memory:
        meshes = _read_meshes(paths, runner, desc="reading")
        model = build_model(meshes, **opts)
    else:
        template = _read_meshes(paths[:1], runner)[0]

        def read(batch):
            return [m.vertices for m in _read_meshes(list(batch), runner, template)]

        bars = progress_callback()
        source = ShapeSource(items=tuple(str(p) for p in paths), read=read,
                             n_vertices=template.n_vertices, batch_size=args.batch_size,
                             progress=bars)
        try:
            model = build_model(source, template.faces, block_size=args.block_size, **opts)
        finally:   # an error in a pass is printed after its bar is gone
            bars.close()
    save_model(model, out)
    write_config(out.parent, "models-build", args,
                 n_components=model.shape.n_components)
    s = model.summary()
    emit({**s, "output": str(out)}, args.json,
         f"built {out} from {len(paths)} meshes: {model.shape.n_components} components, "
         f"{model.n_vertices} vertices")
    return 0


def _register_build(msub: argparse._SubParsersAction) -> None:
    b = msub.add_parser(
        "build", help="build a PCA model from registered meshes (GPA + PCA)",
        description="Generalized Procrustes alignment and PCA of meshes on one template "
        "(the first mesh's). The meshes are streamed: read --batch-size at a time in each "
        "pass (one per GPA iteration, about (N / --block-size + 1) / 2 for the PCA's Gram "
        "matrix, one for its components), never all in memory; the model equals the "
        "in-memory build (--in-memory) up to float rounding. Binary PLY reads ~100x faster "
        "than OBJ.")
    b.add_argument("meshes", nargs="+", metavar="MESH|DIR|GLOB",
                   help="registered meshes (.obj/.ply), one template; folders and patterns "
                   "too (read in parallel with --workers/--address)")
    b.add_argument("-o", "--output", required=True, help="output model (.npz)")
    k = b.add_mutually_exclusive_group()
    k.add_argument("--components", type=int, default=None, help="number of components")
    k.add_argument("--variance", type=float, default=None,
                   help="keep the fewest components explaining this share (e.g. 0.98)")
    b.add_argument("--no-align", action="store_true", help="skip generalized Procrustes")
    b.add_argument("--scale", action="store_true", help="GPA also removes scale")
    b.add_argument("--name", default=None, help="model name (default: the output stem)")
    b.add_argument("--batch-size", type=int, default=64,
                   help="meshes read at a time in each pass (default 64)")
    b.add_argument("--block-size", type=int, default=512,
                   help="meshes held at once for the PCA's Gram matrix (default 512; "
                   "memory about (block + batch) x 24 bytes x vertices)")
    b.add_argument("--in-memory", action="store_true",
                   help="read every mesh first and build in memory (small sets)")
    add_batch_flags(b, force=False, title="reading the meshes (headrecon.runner)")
    add_json_flag(b)
    b.set_defaults(func=_build)


def _dense_stats(dm, obs) -> dict:
    from ..fitting.dense import DENSE_GROUPS, dense_residuals

    res = dense_residuals(dm, obs)
    out = {"all": res.summary()}
    pos = {int(p): k for k, p in enumerate(dm.point_ids)}
    for name, ids in DENSE_GROUPS.items():
        cols = [pos[i] for i in ids if i in pos]
        if cols:
            out[name] = res.summary(cols)
    return out


#: Renders and seed of a refined dense map, ``models dense-map``'s defaults and what
#: ``models prepare`` builds with: the two make the same map.
DENSE_MAP_RENDERS = 60
DENSE_MAP_SEED = 1217


def refined_dense_map(model, renders: int, seed: int, landmarker_config, cache=None):
    """The NICP map of the detector's face-mesh points onto ``model`` refined on
    ``renders`` renders of its samples (``headrecon models dense-map``, ``models prepare``):
    (initial map, refined map, faces found, the renders' observations,
    ``observe(config, desc)``, which renders and detects more views for held-out checks).

    Raises:
        HeadreconError: the detector found a face in fewer than 5 renders.
    """
    import logging

    from ..fitting.dense import canonical_face_mesh, initial_dense_map, refine_dense_map
    from ..render.calibration import (
        CalibrationConfig,
        calibration_iter,
        calibration_observations,
    )
    from ._common import progress

    log = logging.getLogger("headrecon.cli")
    start = initial_dense_map(model, canonical_face_mesh())
    cfg = CalibrationConfig(n_renders=renders, seed=seed, landmarker=landmarker_config)

    def observe(config, desc):
        it = calibration_iter(model, config, dense_map=start, cache=cache)
        views = list(progress(it, desc=desc, total=config.n_renders))
        found = sum(r.found for r in views)
        log.info("%s: face found in %d of %d renders", desc, found, len(views))
        return calibration_observations(views), found

    obs, found = observe(cfg, "calibration renders")
    if found < 5:
        from ..errors import HeadreconError

        raise HeadreconError(f"the detector found a face in only {found} of "
                             f"{renders} renders of {model.info.name!r}")
    return start, refine_dense_map(model, start, obs), found, obs, observe


def _dense_map(args: argparse.Namespace) -> int:
    """``models dense-map``: NICP map of the face-mesh points, refined on renders."""
    import numpy as np

    from ..fitting.dense import DENSE_GROUPS, error_modes
    from ..io.resolve import resolve_model
    from ..render.calibration import CalibrationConfig

    if args.output:
        check_output_file(args.output)
    model = resolve_model(args.model, args.cache_dir)
    if args.model == "synthetic-face" and model.expressions is None:
        from ..synthetic import default_models

        # the face expressions of the synthetic default (as benchmarks/fit_renders.py
        # fits them); expressions are not part of the model digest
        model = model.replace(expressions=default_models(args.cache_dir).face_expressions())
    from ..landmarks2d.landmarker import LandmarkerConfig

    lcfg = LandmarkerConfig(model=args.landmarker)
    start, dm, found, obs, observe = refined_dense_map(model, args.renders, args.seed,
                                                       lcfg, args.cache_dir)
    if args.error_modes:
        dm = error_modes(dm, obs, args.error_modes)
    # without -o: into the artifact store, keyed by the model's source id and the
    # detections (a map of another face mesh has its own key)
    if args.output:
        out = dm.save(Path(args.output))
    else:
        from ..fitting.dense import store_refined_map

        out = store_refined_map(dm, model, cache_dir=args.cache_dir).path
    write_config(out.parent, f"{out.stem}.dense-map", args, output=str(out))
    summary = {"model": model.info.name, "source_id": model.info.source_id,
               "output": str(out),
               "kept": len(dm), "dropped": dm.n_dropped, "renders": args.renders,
               "faces_found": found, "seed": args.seed, "detector": dm.detector,
               "error_modes": args.error_modes}
    lines = [f"{model.info.name} ({model.info.source_id}): {len(dm)} of 468 face-mesh "
             f"points kept, {dm.n_dropped} dropped; refined on {found} of {args.renders} "
             f"renders (seed {args.seed})"]
    ev = np.linalg.eigvalsh(dm.covariance)
    sd = np.sqrt(ev)
    pos = {int(p): k for k, p in enumerate(dm.point_ids)}
    groups = {}
    for name, ids in DENSE_GROUPS.items():
        cols = [pos[i] for i in ids if i in pos]
        if cols:
            groups[name] = {"sd_major": float(np.median(sd[cols, 1])),
                            "sd_minor": float(np.median(sd[cols, 0])),
                            "anisotropy": float(np.median(sd[cols, 1] / sd[cols, 0]))}
    groups["all"] = {"sd_major": float(np.median(sd[:, 1])),
                     "sd_minor": float(np.median(sd[:, 0])),
                     "anisotropy": float(np.median(sd[:, 1] / sd[:, 0]))}
    summary["covariance"] = groups
    lines.append("  covariance (face sizes; medians over the group): "
                 + ", ".join(f"{k} {v['sd_major']:.4f}/{v['sd_minor']:.4f}"
                             for k, v in groups.items()))
    if args.held_out:
        hcfg = CalibrationConfig(n_renders=args.held_out, seed=args.seed + 1, landmarker=lcfg)
        hobs, hfound = observe(hcfg, "held-out renders")
        before, after = _dense_stats(start, hobs), _dense_stats(dm, hobs)
        summary["held_out"] = {"renders": args.held_out, "faces_found": hfound,
                               "seed": args.seed + 1, "initial": before, "refined": after}
        lines.append(f"  held-out error ({hfound} of {args.held_out} renders, seed "
                     f"{args.seed + 1}): median / p90, face sizes (px)")
        for k in before:
            b, a = before[k], after[k]
            if b.get("n"):
                lines.append(f"    {k:<14} initial {b['median_face']:.4f} / {b['p90_face']:.4f}"
                             f" ({b['median_px']:.2f} / {b['p90_px']:.2f})   refined "
                             f"{a['median_face']:.4f} / {a['p90_face']:.4f} "
                             f"({a['median_px']:.2f} / {a['p90_px']:.2f})")
    lines.append(f"  written to {out}")
    emit(summary, args.json, "\n".join(lines))
    return 0


def _register_dense_map(msub: argparse._SubParsersAction) -> None:
    d = msub.add_parser(
        "dense-map", help="map the detector's 468 face-mesh points onto a model",
        description="Register MediaPipe's canonical face mesh onto the model's mean (NICP), "
        "then refine the map on renders of model samples run through the detector and "
        "measure each point's 2D error covariance. Written to the artifact store "
        "(<cache>/artifacts/dense-map/, keyed by the model's source id and the detections: "
        "where headrecon.fitting.dense.dense_map_for looks) unless -o.")
    d.add_argument("model", help="model: native .npz, cached name or synthetic-face")
    d.add_argument("--renders", type=int, default=DENSE_MAP_RENDERS,
                   help=f"calibration renders (default {DENSE_MAP_RENDERS})")
    d.add_argument("--held-out", type=int, default=0, metavar="N",
                   help="also render N held-out views (seed + 1) and report the error "
                   "of the initial and the refined map on them")
    d.add_argument("--seed", type=int, default=DENSE_MAP_SEED,
                   help=f"seed of the calibration renders (default {DENSE_MAP_SEED}; the "
                   "benchmarks use 0)")
    d.add_argument("--error-modes", type=int, default=0, metavar="K",
                   help="also measure K correlated detector-error modes on the calibration "
                   "renders (headrecon.fitting.dense.error_modes; default 0: none — on the "
                   "benchmark renders they made the fits worse, docs/fitting.md)")
    d.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                   help="face mesh network whose detections the map is refined on "
                   "(LandmarkerConfig.model; default mesh). A map of 'attention' has a key "
                   "of its own and is found by dense_map_for(model, "
                   "detector=LandmarkerConfig(model='attention').points_key)")
    d.add_argument("-o", "--output", default=None, help="output .npz")
    add_cache_flag(d)
    add_json_flag(d)
    d.set_defaults(func=_dense_map)


def run_calibration(model, *, views: int, landmarker: str = "mesh", fit_config=None,
                    seed: int = 0, cache=None):
    """The noise calibration of ``model``'s regressor on ``views`` renders
    (:func:`headrecon.reconstruct.calibrate.calibrate_noise`, with progress bars):
    (:class:`~headrecon.reconstruct.calibrate.NoiseCalibration`, its config, seconds)."""
    import time

    from ..errors import InvalidInputError
    from ..landmarks2d import LandmarkerConfig
    from ..reconstruct import RegressorConfig
    from ..reconstruct.calibrate import NoiseCalibrationConfig, calibrate_noise
    from ..render import render_head_images
    from ._common import progress_callback

    if views < 5:
        raise InvalidInputError(f"--views: expected >= 5, got {views}")
    t0 = time.perf_counter()
    cfg = NoiseCalibrationConfig(n_views=views, regressor=RegressorConfig(seed=seed),
                                 landmarker_config=LandmarkerConfig(model=landmarker),
                                 fit_config=fit_config)
    bars = progress_callback()
    try:
        got = calibrate_noise(model, config=cfg, render_views=render_head_images,
                              cache=cache, progress=bars)
    finally:   # an error is printed after its bar is gone
        bars.close()
    return got, cfg, time.perf_counter() - t0


def _calibrate(args: argparse.Namespace) -> int:
    """``models calibrate``: the regressor's observation-noise calibration on renders."""
    from ..ears import ensure_ear_landmarks
    from ..io import resolve_model
    from ._common import pipeline_fit_config

    model = ensure_ear_landmarks(resolve_model(args.model, args.cache_dir))
    got, cfg, seconds = run_calibration(model, views=args.views, landmarker=args.landmarker,
                                        fit_config=pipeline_fit_config(args), seed=args.seed,
                                        cache=args.cache_dir)
    art = got.artifact
    if not got.existing:   # never beside a shipped artifact
        write_config(art.path.parent, f"{art.key}.calibrate", args, views=cfg.n_views,
                     detector=cfg.detector, output=str(art.path))
    summary = {"model": model.info.name, "source_id": art.source_id, "output": str(art.path),
               "key": art.key, "views": got.noise.n_views, "computed": got.computed,
               "reused": got.reused, "existing": got.existing, "detector": cfg.detector,
               "default_observation": got.noise.default, "seconds": seconds}
    if got.existing:
        text = (f"{model.info.name}: already calibrated for these fits ({cfg.detector}, "
                f"{got.noise.n_views} views): {art.path}")
    else:
        text = (f"{model.info.name}: noise calibration on {got.noise.n_views} views "
                f"({got.computed} rendered and fitted now, {got.reused} from an interrupted "
                f"run) in {seconds:.0f} s\n  written to {art.path} (artifact noise "
                f"{art.key} of {art.source_id})")
    emit(summary, args.json, text)
    return 0


def _register_calibrate(msub: argparse._SubParsersAction) -> None:
    from ..reconstruct.calibrate import DEFAULT_VIEWS

    c = msub.add_parser(
        "calibrate", help="measure the regressor's observation noise on renders",
        description="Render new heads, fit and lift their ears as `headrecon reconstruct` "
        "does, and measure the noise of the regressor's input, which calibrates the "
        "per-vertex uncertainty of every reconstruction (headrecon.reconstruct.calibrate). "
        "Written to the artifact store (<cache>/artifacts/noise/, keyed by the model's "
        "source id, the regressor and the fits: where `headrecon reconstruct` looks). "
        "Each view is checkpointed as it is done: a killed run started again computes "
        "only the missing views.")
    c.add_argument("model", help="head model with ear landmarks: native .npz, cached name "
                   "or synthetic-head")
    c.add_argument("--views", type=int, default=DEFAULT_VIEWS,
                   help=f"calibration views, one head each (default {DEFAULT_VIEWS}; about "
                   "2 s each on two cores for the synthetic default)")
    c.add_argument("--landmarker", choices=LANDMARKER_MODELS, default="mesh",
                   help="face mesh of the fits (a calibration holds for the detections it "
                   "was measured on; `reconstruct --landmarker` finds its own)")
    add_fit_settings_flags(c)
    c.add_argument("--seed", type=int, default=0,
                   help="seed of the regressor's synthesised heads, as `reconstruct --seed`")
    add_cache_flag(c)
    add_json_flag(c)
    c.set_defaults(func=_calibrate)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="inspect, import and preview models")
    msub = p.add_subparsers(dest="models_command", metavar="ACTION")
    msub.required = True

    info = msub.add_parser("info", help="print a model's summary")
    info.add_argument("file", help="model: native .npz, cached name (as written by `models "
                      "import`) or synthetic-head / synthetic-face")
    add_json_flag(info)
    add_cache_flag(info)
    info.set_defaults(func=_info)
    _register_show(msub)
    _register_build(msub)
    _register_dense_map(msub)
    _register_prepare(msub)
    _register_calibrate(msub)

    from ..io import FORMATS

    imp = msub.add_parser(
        "import",
        help="import a third-party model into the native format",
        description="Import a model and write it as native .npz (default: "
        "<cache>/models/<name>.npz; cache = --cache-dir, $HEADRECON_CACHE, or "
        "~/.cache/headrecon).",
    )
    imp.add_argument("format", choices=FORMATS, help="source format")
    imp.add_argument("path", help="model file or folder (ICT: the FaceXModel/ folder)")
    imp.add_argument("-o", "--output", default=None, help="output .npz")
    imp.add_argument("--name", default=None, help="model name (and default file name)")
    imp.add_argument("--scale", type=float, default=None,
                     help="multiply positions (lsfm/lyhm/statismo/flame) to get mm")
    imp.add_argument("--n-shape", type=int, default=None, metavar="K",
                     help="flame: the first K columns of shapedirs are identity, the rest "
                     "expressions (default 300, as the FLAME releases)")
    imp.add_argument("--prepare", action="store_true",
                     help="also run `models prepare` on the imported model (its flags below)")
    _add_prepare_flags(imp, in_import=True)
    imp.set_defaults(frame_scale=None)
    add_cache_flag(imp)
    add_json_flag(imp)
    imp.set_defaults(func=_import)

    exp = msub.add_parser(
        "export",
        help="write a model as native .npz, statismo .h5 or eos .bin, or an instance as a mesh",
        description="Write MODEL (a native .npz, a cached name, synthetic-head/face) as a "
        "model file another tool reads (native .npz, statismo 0.9 .h5 for scalismo/statismo, "
        "eos .bin for eos/eos-py; docs/formats.md) or one instance as OBJ/PLY. The format "
        "comes from --format or the output suffix (.npz, .h5, .bin, .obj, .ply). Written "
        "atomically.",
    )
    exp.add_argument("model", help="model: native .npz, cached name or synthetic-head/face")
    exp.add_argument("-o", "--output", required=True, help="output file")
    exp.add_argument("--format", choices=("native", "statismo", "eos", "mesh"), default=None,
                     help="output format (default: from the output suffix)")
    exp.add_argument("--coefficients", default=None,
                     help="mesh only: identity coefficients, standard-normal, comma separated "
                     "(missing trailing ones are 0)")
    exp.add_argument("--expression", action="append", default=[], metavar="NAME=W",
                     help="mesh only: expression weight (repeatable)")
    add_cache_flag(exp)
    add_json_flag(exp)
    exp.set_defaults(func=_export)
