"""``headrecon register``: non-rigid registration of a template onto a target surface.

    headrecon register SOURCE TARGET -o OUT.obj [--landmarks SRC.json TGT.json] [--json]
    headrecon register SOURCE DIR|GLOB|TARGET... -o OUTDIR [--landmarks SRC.json 'lm/{stem}.json']
        [--workers N | --address ADDR] [--force]

SOURCE and TARGET are mesh files (``.obj``/``.ply``, mm) or models (a native ``.npz`` or
any name ``headrecon.io.resolve_model`` knows), in which case the model's mean is used.
The output is SOURCE's topology deformed onto TARGET (optimal-step NICP,
:func:`headrecon.registration.nricp`), written atomically, with
``register.config.json`` (the resolved settings) beside it.

Landmark files are JSON objects mapping a landmark name to either a vertex index of that
mesh (an integer) or a position ``[x, y, z]`` in mm (a source position is snapped to the
closest point of the source surface)::

    {"ibug31": 114, "ibug37": [-45.2, 38.1, -20.0]}

Landmarks present in both files are paired by name. Give ``-`` for a file to use the
model's own landmark set (when SOURCE/TARGET is a model).

Raw scans onto a model's template (every positional is then a scan, always a batch)::

    headrecon register SCANS... --template MODEL -o DIR [--landmarks - 'lm/{stem}.json']
        [--stiffness-weights uniform|face|FILE.npy] [--init model|mean]
        [--quality RULES.json] [--sheet 6]

Without ``--landmarks`` the landmarks of each scan are found automatically
(:func:`headrecon.render.scan_landmarks.scan_landmarks`: renders, face detector and
468-point mesh, ear network on side views, back-projected and fused; corrected to MODEL's
landmark convention through its dense map) and written to ``DIR/<scan>/landmarks.json``;
a scan on which no face is found is reported ``failed`` with the reason (no
registration). With ``--landmarks - 'lm/{stem}.json'`` each scan's landmarks are read from
its file instead (e.g. from ``headrecon scan-landmarks``).
Each scan gets the model's mean registered onto it
(:func:`headrecon.registration.quality.register_scan`: similarity from the landmarks, a
model fit, landmark-guided optimal-step NICP with per-vertex stiffness weights, clutter
dropped by distance (default 10 mm), normal and boundary tests), statistics of the
result and a decision ``ok``/``failed`` with its reasons (thresholds of
:class:`~headrecon.registration.quality.QualityRules`, or a JSON of them, e.g. from
``benchmarks/raw_scans.py --calibrate-only``). Each manifest record's summary carries
``status``, ``failure_reasons`` and ``statistics``; ``DIR/report.md`` and
``DIR/report.json`` list every scan, ``DIR/worst.png`` shows the worst registrations.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InvalidInputError
from ._common import (
    add_batch_flags,
    add_cache_flag,
    add_json_flag,
    batch_config,
    batch_progress,
    check_output_dir,
    dump_json,
    emit,
    namespace,
    progress,
    run_batch_command,
    runner_config,
    write_config,
)


def _floats(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InvalidInputError(f"expected comma-separated numbers, got {text!r}") from None


def _load_surface(spec: str, cache_dir):
    """(Mesh, LandmarkSet | None) from a mesh file or a model spec."""
    from ..io import read_mesh, resolve_model

    path = Path(spec)
    if path.suffix.lower() in (".obj", ".ply"):
        return read_mesh(path), None
    model = resolve_model(spec, cache_dir=cache_dir)
    return model.template, model.landmarks


def _read_landmark_file(path: str) -> dict:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileFormatError(path, "no such landmark file") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"expected JSON, got a parse error: {exc}") from None
    if not isinstance(data, dict):
        raise FileFormatError(path, f"expected a JSON object name -> index or [x, y, z], "
                                    f"got {type(data).__name__}")
    return data


def _landmark_entries(spec: str, mesh):
    """(name, vertex index or (3,) point, mm) of each entry of the landmark file ``spec``,
    checked against ``mesh``."""
    for name, val in _read_landmark_file(spec).items():
        if isinstance(val, int) and not isinstance(val, bool):
            if not 0 <= val < mesh.n_vertices:
                raise InvalidInputError(f"{spec}: landmark {name!r}: vertex {val} outside "
                                        f"[0, {mesh.n_vertices})")
            yield name, val
        else:
            p = np.asarray(val, dtype=float)
            if p.shape != (3,):
                raise InvalidInputError(f"{spec}: landmark {name!r}: expected an index or "
                                        f"[x, y, z], got {val!r}")
            yield name, p


def _source_points(spec: str, mesh, own):
    """name -> (triangle (3,), weights (3,))."""
    from ..registration import closest_point_on_surface

    if spec == "-":
        if own is None or not len(own):
            raise InvalidInputError("--landmarks: '-' for the source needs a model with landmarks")
        return {n: (own.triangles[i], own.weights[i]) for i, n in enumerate(own.names)}
    out = {}
    for name, val in _landmark_entries(spec, mesh):
        if isinstance(val, int):
            out[name] = (np.array([val] * 3), np.array([1.0, 0.0, 0.0]))
        else:
            cp = closest_point_on_surface(val[None], mesh)
            out[name] = (mesh.faces[cp.face_ids[0]], cp.barycentric[0])
    return out


def _target_points(spec: str, mesh, own) -> dict:
    if spec == "-":
        if own is None or not len(own):
            raise InvalidInputError("--landmarks: '-' for the target needs a model with landmarks")
        pos = own.positions(mesh.vertices)
        return {n: pos[i] for i, n in enumerate(own.names)}
    return {name: mesh.vertices[val] if isinstance(val, int) else val
            for name, val in _landmark_entries(spec, mesh)}


class _Run:
    """Iterate NICP states, keeping the generator's final result."""

    def __init__(self, gen) -> None:
        self.gen = gen
        self.result = None

    def __iter__(self):
        self.result = yield from self.gen


def _nicp_config(args: argparse.Namespace):
    from ..registration import NICPConfig

    kw = {}
    if args.stiffness is not None:
        kw["stiffness"] = _floats(args.stiffness)
    if args.landmark_weights is not None:
        kw["landmark_weights"] = _floats(args.landmark_weights)
    elif "stiffness" in kw:
        d = NICPConfig().landmark_weights
        n = len(kw["stiffness"])
        kw["landmark_weights"] = tuple(d[:n]) + (d[-1],) * max(0, n - len(d))
    return NICPConfig(
        **kw,
        max_iterations=args.max_iterations,
        distance_threshold=args.distance_threshold,
        normal_threshold_deg=None if args.normal_threshold <= 0 else args.normal_threshold,
        drop_boundary=not args.keep_boundary,
        initial_alignment=args.alignment,
        solver=args.solver,
    )


def _register_one(args: argparse.Namespace, source, src_lm, target_spec: str, out: Path,
                  bar: bool = True) -> tuple[dict, str]:
    """Register ``source`` onto ``target_spec`` and write ``out``; (summary, text)."""
    from ..landmarks import LandmarkSet
    from ..registration import nricp_iter

    target, tgt_lm = _load_surface(target_spec, args.cache_dir)
    config = _nicp_config(args)
    lm_names: list[str] = []
    source_landmarks = target_landmarks = None
    if args.landmarks:
        sp = _source_points(args.landmarks[0], source, src_lm)
        tgt_file = args.landmarks[1].replace("{stem}", Path(target_spec).stem)
        tp = _target_points(tgt_file, target, tgt_lm)
        lm_names = [n for n in sp if n in tp]
        if not lm_names:
            raise InvalidInputError("--landmarks: the two files share no landmark names")
        source_landmarks = LandmarkSet(
            tuple(lm_names),
            np.stack([sp[n][0] for n in lm_names]),
            np.stack([sp[n][1] for n in lm_names]),
        )
        target_landmarks = np.stack([tp[n] for n in lm_names])
    run = _Run(nricp_iter(
        source.vertices, source.faces, target.vertices, target.faces,
        source_landmarks=source_landmarks, target_landmarks=target_landmarks, config=config,
    ))
    for _ in (progress(run, desc="nricp") if bar else run):
        pass
    res = run.result

    from ..io import write_mesh

    write_mesh(source.with_vertices(res.vertices), out)
    d = res.distances
    summary = {
        "output": str(out),
        "source_vertices": source.n_vertices,
        "target_vertices": target.n_vertices,
        "landmarks": len(lm_names),
        "iterations": res.n_iterations,
        "seconds": res.seconds,
        "solver": res.solver,
        "valid_fraction": float(res.valid.mean()),
        "residual_mm": res.residual,
        "distance_mean_mm": float(d.mean()),
        "distance_p95_mm": float(np.percentile(d, 95)),
        "landmark_error_mean_mm": float(res.landmark_errors.mean()) if lm_names else None,
        "landmark_error_max_mm": float(res.landmark_errors.max()) if lm_names else None,
        "alignment": res.alignment.to_dict(),
    }
    write_config(out.parent, "register", args, nicp=config.to_dict(), landmark_names=lm_names)
    text = (
        f"registered {source.n_vertices} vertices onto {target.n_vertices} in "
        f"{res.seconds:.1f} s ({res.n_iterations} iterations, {res.solver})\n"
        f"  distance to target: mean {summary['distance_mean_mm']:.3f} mm, "
        f"95th percentile {summary['distance_p95_mm']:.3f} mm "
        f"({100 * summary['valid_fraction']:.1f}% valid correspondences)\n"
        + (f"  landmarks ({len(lm_names)}): mean {summary['landmark_error_mean_mm']:.3f} mm, "
           f"max {summary['landmark_error_max_mm']:.3f} mm\n" if lm_names else "")
        + f"  wrote {out}"
    )
    return summary, text


def _shared(config: dict) -> dict:
    source, src_lm = _load_surface(config["source"], config["cache_dir"])
    return {"source": source, "source_landmarks": src_lm, "args": namespace(config)}


def _batch_one(path: Path, folder: Path, ctx: dict) -> dict:
    from ..runner import final_folder

    out = final_folder(folder) / f"registered.{ctx['args'].mesh_format}"
    args = namespace(vars(ctx["args"]), target=str(path), output=str(out))
    summary, _ = _register_one(args, ctx["source"], ctx["source_landmarks"], str(path),
                               folder / out.name, bar=False)
    return summary


# ----------------------------------------------------------------------------- --template


def _scan_config(args: argparse.Namespace, model):
    import dataclasses

    from ..registration.quality import SCAN_NICP, ScanRegistrationConfig

    kw = {}
    if args.stiffness is not None:
        kw["stiffness"] = _floats(args.stiffness)
        kw["landmark_weights"] = (_floats(args.landmark_weights) if args.landmark_weights
                                  else (SCAN_NICP.landmark_weights[-1],) * len(kw["stiffness"]))
    elif args.landmark_weights is not None:
        kw["landmark_weights"] = _floats(args.landmark_weights)
    nicp = dataclasses.replace(
        SCAN_NICP, **kw, max_iterations=args.max_iterations,
        distance_threshold=(SCAN_NICP.distance_threshold if args.distance_threshold is None
                            else args.distance_threshold),
        normal_threshold_deg=None if args.normal_threshold <= 0 else args.normal_threshold,
        drop_boundary=not args.keep_boundary, solver=args.solver)
    sw = args.stiffness_weights
    if sw not in ("uniform", "face"):
        path = Path(sw)
        if path.suffix != ".npy" or not path.is_file():
            raise InvalidInputError(f"--stiffness-weights: expected uniform, face or an "
                                    f"existing .npy file, got {sw!r}")
        sw = np.load(path, allow_pickle=False)
        if sw.shape != (model.n_vertices,):
            raise InvalidInputError(f"--stiffness-weights {path}: expected ({model.n_vertices},) "
                                    f"weights (one per template vertex), got {sw.shape}")
    return ScanRegistrationConfig(nicp=nicp, stiffness=sw, init=args.init)


def _quality_rules(spec: str | None):
    from ..registration.quality import QualityRules

    if spec is None:
        return QualityRules()
    data = _read_landmark_file(spec)  # a JSON object
    return QualityRules.from_dict(data.get("rules", data))


def _template_shared(config: dict) -> dict:
    from ..io import resolve_model

    args = namespace(config)
    model = resolve_model(args.template, cache_dir=args.cache_dir)
    return {"model": model, "config": _scan_config(args, model),
            "rules": _quality_rules(args.quality), "args": args}


def _auto_landmarks(scan, model, folder: Path, cache_dir):
    """Landmarks found on ``scan`` (:func:`headrecon.render.scan_landmarks.scan_landmarks`,
    corrected to ``model``'s landmark convention); written to ``folder/landmarks.json``
    (the JSON ``--landmarks`` reads) when a face was found."""
    from ..io.atomic import atomic_write_text
    from ..render.scan_landmarks import scan_landmarks

    colors = None
    if scan.colors is not None:
        colors = np.rint(255 * np.clip(scan.colors, 0, 1)).astype(np.uint8)
    found = scan_landmarks(scan.vertices, scan.faces, colors, model=model, cache=cache_dir)
    if found.detected:
        atomic_write_text(folder / "landmarks.json", dump_json(found.to_json_dict()) + "\n")
    return found


def _template_one(path: Path, folder: Path, ctx: dict) -> dict:
    from ..io import read_mesh, write_mesh
    from ..io.atomic import atomic_write_text
    from ..registration.quality import assess, register_scan

    args, model = ctx["args"], ctx["model"]
    scan = read_mesh(path)
    found = None
    if args.landmarks is None:
        found = _auto_landmarks(scan, model, folder, args.cache_dir)
        if not found.detected:
            summary = {"output": None, "status": "failed",
                       "failure_reasons": [f"no landmarks: {found.reason}"],
                       "statistics": None, "scan_vertices": scan.n_vertices,
                       "landmarks": 0, "landmark_source": "auto"}
            atomic_write_text(folder / "quality.json", dump_json(summary) + "\n")
            return summary
        lms = found.points
    else:
        lm_file = args.landmarks[1].replace("{stem}", path.stem)
        lms = _target_points(lm_file, scan, None)
    reg = register_scan(model, scan.vertices, scan.faces, lms, config=ctx["config"])
    decision = assess(reg.statistics, ctx["rules"])
    out = folder / f"registered.{args.mesh_format}"
    write_mesh(model.template.with_vertices(reg.vertices), out)
    res = reg.nicp
    summary = {
        "output": str(out),
        "status": decision.status,
        "failure_reasons": list(decision.reasons),
        "statistics": reg.statistics.to_dict(),
        "scan_vertices": scan.n_vertices,
        "landmarks": len(reg.landmark_names),
        "landmark_source": "file" if found is None else "auto",
        "iterations": res.n_iterations,
        "nicp_seconds": res.seconds,
        "solver": res.solver,
    }
    atomic_write_text(folder / "quality.json", dump_json(summary) + "\n")
    return summary


def _template_records(summary) -> list[dict]:
    """One row per scan (ok, rejected by quality, or failed with an error)."""
    from ..runner import TASK_FILE

    rows = []
    for r in summary.records:
        summ = r.summary
        if summ is None and r.status == "skipped" and r.output:
            try:
                summ = json.loads((Path(r.output) / TASK_FILE).read_text())["summary"]
            except (OSError, ValueError, KeyError):
                summ = None
        if r.status == "failed" or summ is None:
            rows.append({"scan": r.input, "status": "failed",
                         "failure_reasons": [f"error: {r.error}"], "statistics": None,
                         "output": None})
        else:
            rows.append({"scan": r.input, "status": summ["status"],
                         "failure_reasons": summ["failure_reasons"],
                         "statistics": summ["statistics"], "output": summ["output"]})
    return rows


def _badness(row: dict, rules) -> float:
    """How far beyond (> 1) or within (< 1) its thresholds a registration is."""
    from ..registration.quality import RULE_SENSE

    st = row["statistics"]
    if st is None:
        return float("inf")
    worst = 0.0
    for name, sense in RULE_SENSE.items():
        thr = getattr(rules, name)
        if thr is None or not np.isfinite(st.get(name, np.nan)):
            continue
        v = st[name]
        ratio = v / thr if sense == "max" else thr / max(v, 1e-9)
        worst = max(worst, ratio)
    return worst


def _write_sheet(rows: list[dict], model, out: Path, n: int) -> Path | None:
    """Scan and registration, front and side, of the ``n`` worst registrations."""
    import logging

    from ..io import read_mesh
    from ..mesh import Mesh
    from ..registration import procrustes

    log = logging.getLogger(__name__)
    try:
        from ..render.renderer import Renderer
        from ..render.sheet import contact_sheet, frame_mesh, save_png

        ims, labels = [], []
        with Renderer(200, 200) as r:
            for row in rows[:n]:
                if row["output"] is None:
                    continue
                reg = read_mesh(row["output"])
                scan = read_mesh(row["scan"])
                back = procrustes(reg.vertices, model.shape.mean, scale=True)
                reg_m = reg.with_vertices(back.apply(reg.vertices))
                scan_m = Mesh(back.apply(scan.vertices), scan.faces, colors=scan.colors)
                for mesh, what in ((scan_m, "scan"), (reg_m, "registered")):
                    for yaw in (0.0, 70.0):
                        cam = frame_mesh(reg_m.vertices, yaw, 0.0, width=200, height=200)
                        ims.append(r.render(mesh, cam).color)
                        labels.append(f"{Path(row['scan']).stem} {what} {row['status']}")
        if not ims:
            return None
        return save_png(out / "worst.png", contact_sheet(ims, labels, columns=4))
    except Exception as exc:  # rendering is optional: no OpenGL, no sheet
        log.warning("register: no picture sheet (%s: %s)", type(exc).__name__, exc)
        return None


def _write_report(rows: list[dict], rules, out: Path, sheet: Path | None) -> None:
    from ..io.atomic import atomic_write_text

    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "failed")}
    atomic_write_text(out / "report.json", dump_json(
        {"counts": counts, "rules": rules.to_dict(), "sheet": sheet, "scans": rows}) + "\n")
    cols = ["residual_mm", "landmark_error_mm", "face_coverage", "unexplained",
            "stretch_p95", "model_residual_mm", "model_norm"]
    lines = ["# headrecon register --template: report", "",
             f"{counts['ok']} ok, {counts['failed']} failed (rules: {rules.source}); "
             + (f"worst registrations in `{sheet.name}`." if sheet else "no picture sheet."),
             "", "| scan | status | " + " | ".join(cols) + " | reasons |",
             "|---" * (len(cols) + 3) + "|"]
    for r in rows:
        st = r["statistics"] or {}
        vals = [f"{st[c]:.3g}" if c in st else "" for c in cols]
        lines.append(f"| {Path(r['scan']).name} | {r['status']} | " + " | ".join(vals)
                     + f" | {'; '.join(r['failure_reasons'])} |")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")


def _register_template(args: argparse.Namespace) -> int:
    from tqdm.contrib.logging import logging_redirect_tqdm

    from ..runner import MESH_SUFFIXES, Job, expand_inputs, run_batch

    if args.landmarks is not None and args.landmarks[0] != "-":
        raise InvalidInputError(f"--template: expected '-' (the model's own landmarks) as "
                                f"the first --landmarks file, got {args.landmarks[0]!r}")
    scans = [args.source, *args.targets]
    out = check_output_dir(args.output)
    job = Job(name="register", run=_template_one, config=batch_config(args),
              shared=_template_shared, suffixes=MESH_SUFFIXES)
    total = len(expand_inputs(scans, MESH_SUFFIXES))
    update, close = batch_progress(total, "register")
    try:
        with logging_redirect_tqdm():
            summary = run_batch(job, scans, out, runner_config(args), progress=update)
    finally:
        close()
    from ..io import resolve_model

    model = resolve_model(args.template, cache_dir=args.cache_dir)
    rules = _quality_rules(args.quality)
    rows = _template_records(summary)
    worst = sorted(rows, key=lambda r: -_badness(r, rules))
    sheet = _write_sheet(worst, model, out, args.sheet) if args.sheet > 0 else None
    _write_report(rows, rules, out, sheet)
    c = summary.counts
    n_ok = sum(r["status"] == "ok" for r in rows)
    lines = [f"register: {len(rows)} scans, {n_ok} ok, {len(rows) - n_ok} failed "
             f"({c['failed']} with an error, {c['skipped']} already done) in "
             f"{summary.seconds:.1f} s; report {out / 'report.md'}"]
    lines += [f"  failed {Path(r['scan']).name}: {'; '.join(r['failure_reasons'])}"
              for r in rows if r["status"] == "failed"]
    emit({"counts": {"ok": n_ok, "failed": len(rows) - n_ok}, "manifest": summary.manifest,
          "report": out / "report.json", "seconds": summary.seconds, "scans": rows},
         args.json, "\n".join(lines))
    return 0 if not summary.failed else 1


def _register(args: argparse.Namespace) -> int:
    from ..runner import MESH_SUFFIXES, Job, is_batch

    if args.template is not None:
        return _register_template(args)
    for flag, val, default in (("--stiffness-weights", args.stiffness_weights, "uniform"),
                               ("--init", args.init, "model"), ("--quality", args.quality, None)):
        if val != default:
            raise InvalidInputError(f"{flag}: expected only with --template, got {val!r}")
    if not args.targets:
        raise InvalidInputError("expected SOURCE and at least one TARGET (or --template MODEL "
                                "with scans), got only one positional argument")

    if is_batch(args.targets):
        job = Job(name="register", run=_batch_one, config=batch_config(args),
                  shared=_shared, suffixes=MESH_SUFFIXES)
        return run_batch_command(job, args.targets, args)
    args.target = args.targets[0]
    source, src_lm = _load_surface(args.source, args.cache_dir)
    summary, text = _register_one(args, source, src_lm, args.target, Path(args.output))
    emit(summary, args.json, text)
    return 0




def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "register",
        help="non-rigidly register a template mesh or model mean onto a target surface",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("source", metavar="SOURCE|SCAN",
                   help="template: mesh file (.obj/.ply) or model (.npz or name); with "
                   "--template the first scan")
    p.add_argument("targets", nargs="*", metavar="TARGET|DIR|GLOB",
                   help="target surface: mesh file or model (its mean); a folder, a pattern "
                   "or several for a batch; with --template more scans")
    p.add_argument("--template", default=None, metavar="MODEL",
                   help="register the mean of MODEL onto every positional (raw scans), with "
                   "quality statistics, a decision per scan, report.md and worst.png")
    p.add_argument("--stiffness-weights", default="uniform", metavar="uniform|face|FILE.npy",
                   help="--template: per-vertex stiffness weights (face: stiff inner face, "
                   "ten times freer at the back of the head; a .npy of (V,) > 0)")
    p.add_argument("--init", choices=("model", "mean"), default="model",
                   help="--template: NICP starts from the model fitted to the scan, or from "
                   "the landmark-aligned mean")
    p.add_argument("--quality", default=None, metavar="RULES.json",
                   help="--template: failure thresholds (QualityRules fields; default: the "
                   "built-in calibration)")
    p.add_argument("--sheet", type=int, default=6,
                   help="--template: worst registrations in worst.png (0: none)")
    p.add_argument("-o", "--output", required=True,
                   help="registered mesh (.obj or .ply); a batch: the output folder (one "
                   "folder per target and manifest.jsonl)")
    p.add_argument("--landmarks", nargs=2, metavar=("SRC", "TGT"), default=None,
                   help="landmark JSON files for source and target ('-': the model's own; "
                   "in a batch, {stem} in TGT is each target's file stem); --template "
                   "without it finds each scan's landmarks automatically")
    p.add_argument("--mesh-format", choices=("obj", "ply"), default="ply",
                   help="a batch: format of each folder's registered mesh")
    p.add_argument("--stiffness", default=None,
                   help="stiffness schedule, comma separated (default 50,20,5,2,0.8,0.5,0.35,0.2)")
    p.add_argument("--landmark-weights", default=None,
                   help="landmark weight per stiffness step, comma separated")
    p.add_argument("--max-iterations", type=int, default=10, help="ICP iterations per step")
    p.add_argument("--distance-threshold", type=float, default=None,
                   help="drop correspondences farther than this (mm)")
    p.add_argument("--normal-threshold", type=float, default=60.0,
                   help="drop correspondences whose normals differ more (degrees; 0: keep)")
    p.add_argument("--keep-boundary", action="store_true",
                   help="keep correspondences on the target's open boundary")
    p.add_argument("--alignment", choices=("similarity", "rigid", "none"), default="similarity",
                   help="initial landmark alignment (needs >= 3 landmarks)")
    p.add_argument("--solver", choices=("auto", "cholmod", "superlu"), default="auto")
    add_batch_flags(p)
    add_cache_flag(p)
    add_json_flag(p)
    p.set_defaults(func=_register)
