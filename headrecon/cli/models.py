"""``headrecon models ...``: inspect, import and preview models."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ._common import add_batch_flags, add_cache_flag, add_json_flag, emit, write_config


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
        "  explained variance  "
        + ", ".join(f"{k}: {100 * v:.1f}%" for k, v in s["explained_variance_ratio"].items()),
        "  first std (mm)      " + ", ".join(f"{x:.2f}" for x in s["std_first_mm"]),
        "  extent (mm)         " + " x ".join(f"{x:.0f}" for x in s["bbox_mm"]),
    ]
    if s["provenance"]:
        lines.append(f"  provenance   {s['provenance']}")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from ..io import load_model

    s = load_model(args.file).summary()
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
    name = args.name or _DEFAULT_NAMES.get(args.format) or Path(args.path).stem
    out = Path(args.output) if args.output else cache_dir(args.cache_dir) / "models" / f"{name}.npz"
    if args.format == "ict-facekit":
        # neutral + 100 identities + 53 expressions in the distributed folder
        bar = progress(iter(range(154)), desc="reading ICT-FaceKit OBJs", total=154)
        kwargs["on_file"] = lambda _name: next(bar, None)
    model = import_model(args.format, args.path, **kwargs)
    if args.name:
        model = model.replace(info=dataclasses.replace(model.info, name=args.name))
    save_model(model, out)
    write_config(out.parent, f"{out.stem}.import", args, output=str(out))
    s = model.summary()
    s["output"] = str(out)
    emit(s, args.json, _summary_text(s) + f"\n  written to   {out}")
    return 0


def _parse_floats(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        from ..errors import InvalidInputError

        raise InvalidInputError(f"{what}: expected comma-separated numbers, got {text!r}") \
            from None


def _export(args: argparse.Namespace) -> int:
    import numpy as np

    from ..errors import InvalidInputError
    from ..io import load_model, write_mesh

    model = load_model(args.model)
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
    out = write_mesh(mesh, args.output)
    emit({"output": str(out), "vertices": mesh.n_vertices, "faces": mesh.n_faces}, args.json,
         f"wrote {out} ({mesh.n_vertices} vertices, {mesh.n_faces} faces)")
    return 0


def _show(args: argparse.Namespace) -> int:
    """``models show``: mean and ±k sd of the first components (the paper's Fig. 1)."""
    from pathlib import Path

    from ..io.resolve import resolve_model
    from ..render import model_variation_sheet, save_png
    from ._common import write_config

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


def _build(args: argparse.Namespace) -> int:
    """``models build``: GPA + PCA over registered meshes (one template)."""
    from ..errors import InvalidInputError
    from ..io import save_model
    from ..model import ModelInfo
    from ..registration import build_model
    from ..runner import MESH_SUFFIXES, expand_inputs, map_tasks
    from ._common import progress, runner_config

    paths = expand_inputs(args.meshes, MESH_SUFFIXES)
    meshes: list = [None] * len(paths)
    errors = []
    tasks = map_tasks(_read_one, [str(p) for p in paths], runner=runner_config(args))
    for i, outcome in progress(tasks, desc="reading", total=len(paths)):
        if outcome.status == "ok":
            meshes[i] = outcome.value
        else:
            errors.append(f"{paths[i]}: {outcome.error}")
    if errors:
        raise InvalidInputError(f"models build: expected {len(paths)} readable meshes, got "
                                f"{len(errors)} that failed:\n  " + "\n  ".join(errors))
    out = Path(args.output)
    info = ModelInfo(name=args.name or out.stem, source_format="native",
                     provenance=f"headrecon models build from {len(meshes)} meshes")
    model = build_model(meshes, n_components=args.components, variance_ratio=args.variance,
                        align=not args.no_align, scale=args.scale, info=info)
    save_model(model, out)
    write_config(out.parent, "models-build", args,
                 n_components=model.shape.n_components)
    s = model.summary()
    emit({**s, "output": str(out)}, args.json,
         f"built {out} from {len(meshes)} meshes: {model.shape.n_components} components, "
         f"{model.n_vertices} vertices")
    return 0


def _register_build(msub: argparse._SubParsersAction) -> None:
    b = msub.add_parser("build", help="build a PCA model from registered meshes (GPA + PCA)")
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
    add_batch_flags(b, force=False, title="reading the meshes (headrecon.runner)")
    add_json_flag(b)
    b.set_defaults(func=_build)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="inspect, import and preview models")
    msub = p.add_subparsers(dest="models_command", metavar="ACTION")
    msub.required = True

    info = msub.add_parser("info", help="print a model's summary")
    info.add_argument("file", help="native model (.npz)")
    add_json_flag(info)
    info.set_defaults(func=_info)
    _register_show(msub)
    _register_build(msub)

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
    add_cache_flag(imp)
    add_json_flag(imp)
    imp.set_defaults(func=_import)

    exp = msub.add_parser("export", help="write a model instance as OBJ/PLY")
    exp.add_argument("model", help="native model (.npz)")
    exp.add_argument("-o", "--output", required=True, help="mesh file (.obj or .ply)")
    exp.add_argument("--coefficients", default=None,
                     help="identity coefficients, standard-normal, comma separated (missing "
                     "trailing ones are 0)")
    exp.add_argument("--expression", action="append", default=[], metavar="NAME=W",
                     help="expression weight (repeatable)")
    add_json_flag(exp)
    exp.set_defaults(func=_export)
