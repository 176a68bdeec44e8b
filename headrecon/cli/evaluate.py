"""``headrecon evaluate``: measure models.

A command group; each evaluation is a sub-command:

- ``evaluate intrinsic MODEL... --test MESHES|synthetic -o DIR``: compactness,
  generalization and specificity curves over the number of components (paper Sec. 4,
  Fig. 5), written as ``intrinsic.json`` and ``intrinsic.png``.

- ``evaluate reconstruction --models M... --test-heads synthetic|samples[:SEED]|DIR -o DIR``:
  full heads from rendered test heads (paper Sec. 5, Tables 1–2, Fig. 8): AUC and failure
  rate of the CED of normalised dense errors, (a) from the fitted face and (b) from the
  ground-truth face, per region and in mm; ``reconstruction.json``, ``ced.png``,
  ``ced_regions.png``, ``error_maps.png``.

- ``evaluate compare RUN_A RUN_B``: the paired AUC difference of two reconstruction runs
  on the same test views, with its standard error over the heads.

Further evaluations join by adding a ``_register_*`` function and calling it from
:func:`register`.
"""

from __future__ import annotations

import argparse
import logging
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
    check_device,
    dump_json,
    emit,
    pipeline_fit_config,
    progress,
    progress_callback,
    refit_sigma,
    runner_config,
    write_config,
)

log = logging.getLogger(__name__)

TABLE_KS = (20, 40, 60)
MESH_SUFFIXES = (".obj", ".ply")


def parse_components(text: str) -> list[int]:
    """``"5:80:5"`` -> 5, 10, ..., 80 (stop included); ``"10,20,40"`` -> a list; ``"7"``."""
    from ..errors import InvalidInputError

    try:
        if ":" in text:
            parts = [int(p) for p in text.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            start, stop = parts[0], parts[1]
            step = parts[2] if len(parts) == 3 else 1
            if step < 1 or stop < start:
                raise ValueError
            ks = list(range(start, stop + 1, step))
        else:
            ks = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise InvalidInputError(
            f"--components: expected START:STOP[:STEP] or a comma list of integers, "
            f"got {text!r}"
        ) from None
    if not ks or min(ks) < 0:
        raise InvalidInputError(f"--components: expected non-negative counts, got {text!r}")
    return sorted(set(ks))


def _mesh_test_shapes(directory: str, model):
    """OBJ/PLY meshes of ``directory`` (sorted by name) in ``model``'s topology."""
    import numpy as np

    from ..errors import InvalidInputError, TopologyError
    from ..evaluation import TestShapes
    from ..io import read_mesh

    root = Path(directory)
    if not root.is_dir():
        raise InvalidInputError(
            f"--test {directory}: expected a directory of .obj/.ply meshes or 'synthetic'"
        )
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InvalidInputError(f"--test {root}: no .obj or .ply meshes found")
    verts = []
    for f in files:
        m = read_mesh(f)
        if m.n_vertices != model.n_vertices:
            raise TopologyError(
                f"{f}: expected a mesh in the topology of model {model.info.name!r} "
                f"({model.n_vertices} vertices), got {m.n_vertices}; register the test "
                "meshes onto the model's template first"
            )
        if len(m.faces) and not np.array_equal(m.faces, model.faces):
            log.warning("%s: the vertex count of model %r but other faces; vertex order is "
                        "taken to correspond", f, model.info.name)
        verts.append(m.vertices)
    return TestShapes(np.stack(verts), f"{len(files)} meshes from {root}",
                      tuple(f.stem for f in files))


def _names(specs: list[str], models) -> list[str]:
    names = [m.info.name for m in models]
    if len(set(names)) == len(names):
        return names
    return [Path(s).stem if Path(s).suffix else s for s in specs]


def _run_intrinsic(args: argparse.Namespace) -> int:
    from ..errors import InvalidInputError
    from ..evaluation import evaluate_intrinsic, synthetic_test_shapes
    from ..evaluation.plots import plot_intrinsic
    from ..io import resolve_model
    from ..io.atomic import atomic_write_text
    from ..rng import make_generator

    ks_asked = parse_components(args.components)
    regions = [r for r in (args.regions or "").split(",") if r]
    if args.samples < 1:
        raise InvalidInputError(f"--samples: expected >= 1, got {args.samples}")
    models = [resolve_model(s, args.cache_dir) for s in progress(args.models, "loading models")]
    names = _names(args.models, models)
    for m in models:
        for r in regions:
            m.region(r)  # a clear error naming the missing region
    out = Path(args.output)
    curves, entries = [], []
    update = progress_callback()
    for spec, name, model in zip(args.models, names, models, strict=True):
        if args.test == "synthetic":
            test = synthetic_test_shapes(model, args.cache_dir)
        else:
            test = _mesh_test_shapes(args.test, model)
        ks = [k for k in ks_asked if k <= model.shape.n_components]
        dropped = [k for k in ks_asked if k > model.shape.n_components]
        if dropped:
            log.warning("model %r has %d components: k = %s not evaluated", name,
                        model.shape.n_components, dropped)
        if not ks:
            raise InvalidInputError(
                f"--components: model {name!r} has {model.shape.n_components} components, "
                f"fewer than every k asked ({args.components})"
            )
        c = evaluate_intrinsic(
            model.shape, test.vertices, ks, name=name,
            regions={r: model.region(r) for r in regions},
            n_samples=args.samples, generator=make_generator(args.seed),
            progress=lambda done, total, n=name: update(f"specificity {n}", done, total),
        )
        curves.append(c)
        table = [c.at(k) if k in ks else {"k": k, "missing": "fewer components"}
                 for k in TABLE_KS]
        entries.append({
            "model": spec, "name": name, "vertices": model.n_vertices,
            "components": model.shape.n_components, "test": test.source,
            "n_test": int(len(test.vertices)), "ks_not_evaluated": dropped,
            "curves": c.to_dict(), "table": table,
        })
    result = {
        "measures": "compactness (variance ratio), generalization and specificity (mean "
                    "per-vertex distance, mm); Ploumpis et al. CVPR 2019 Sec. 4",
        "samples": args.samples, "seed": args.seed, "regions": regions,
        "table_ks": list(TABLE_KS), "models": entries,
    }
    json_path = out / "intrinsic.json"
    atomic_write_text(json_path, dump_json(result) + "\n")
    png_path = out / "intrinsic.png"
    plot_intrinsic(curves, png_path, title=f"Intrinsic evaluation ({entries[0]['test']})"
                   if len({e['test'] for e in entries}) == 1 else "Intrinsic evaluation")
    write_config(out, "evaluate-intrinsic", args, components_resolved=ks_asked,
                 regions_resolved=regions, names=names)
    emit(result, args.json, _text(result, json_path, png_path))
    return 0


def _text(result: dict, json_path: Path, png_path: Path) -> str:
    lines = [f"wrote {json_path} and {png_path}"]
    regions = result["regions"]
    head = f"{'model':<24}{'k':>4}{'compact':>9}{'gen mm':>9}{'spec mm':>9}"
    widths = {r: max(14, len(r) + 6) for r in regions}
    head += "".join(f"{'gen ' + r:>{widths[r]}}" for r in regions)
    lines.append(head)
    for e in result["models"]:
        for row in e["table"]:
            if "missing" in row:
                lines.append(f"{e['name']:<24}{row['k']:>4}  ({row['missing']})")
                continue
            line = (f"{e['name']:<24}{row['k']:>4}{row['compactness']:>9.3f}"
                    f"{row['generalization_mm']:>9.3f}{row['specificity_mm']:>9.3f}")
            line += "".join(f"{row[f'generalization_{r}_mm']:>{widths[r]}.3f}" for r in regions)
            lines.append(line)
    return "\n".join(lines)


def _register_intrinsic(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "intrinsic",
        help="compactness, generalization and specificity curves (paper Sec. 4, Fig. 5)",
        description="Intrinsic evaluation of shape models against held-out shapes in each "
        "model's correspondence: compactness C(k), generalization G(k) and specificity "
        "S(k) over the number of components k. Writes intrinsic.json and intrinsic.png.",
    )
    p.add_argument("models", nargs="+", metavar="MODEL",
                   help="models (path, cached name, synthetic-head, synthetic-face)")
    p.add_argument("--test", required=True, metavar="MESHES|synthetic",
                   help="'synthetic': the synthetic default's held-out heads on each model's "
                   "template; or a directory of OBJ/PLY meshes in the models' topology")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--components", default="5:80:5",
                   help="k values: START:STOP[:STEP] (stop included) or a comma list")
    p.add_argument("--samples", type=int, default=5000, help="specificity samples")
    p.add_argument("--regions", default="",
                   help="comma list of regions for per-region generalization (e.g. face,cranium)")
    p.add_argument("--seed", type=int, default=0, help="seed of the specificity samples")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run_intrinsic)


def _parse_floats(text: str, flag: str) -> list[float]:
    from ..errors import InvalidInputError

    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InvalidInputError(f"{flag}: expected a comma list of numbers, got {text!r}") from None
    if not vals:
        raise InvalidInputError(f"{flag}: expected at least one number, got {text!r}")
    return vals


def _mesh_head_set(directory: str, model, n_heads: int):
    """Meshes of ``directory`` in ``model``'s topology as ground-truth heads."""
    from ..evaluation.reconstruction import EVAL_REGIONS, HeadTestSet
    from ..mesh import Mesh

    shapes = _mesh_test_shapes(directory, model)
    v = shapes.vertices[:n_heads]
    meshes = tuple(Mesh(x, model.faces) for x in v)
    return HeadTestSet(
        meshes=meshes, landmarks=model.landmarks,
        regions={r: model.region(r) for r in EVAL_REGIONS if r in model.regions},
        names=shapes.names[:n_heads], source=shapes.source,
        on_model=lambda m, i: meshes[i].vertices if m.n_vertices == model.n_vertices
        else _topology_error(m, model),
    )


def _topology_error(m, model):
    from ..errors import TopologyError

    raise TopologyError(f"model {m.info.name!r}: the test meshes are in the topology of "
                        f"{model.info.name!r}; mode gt_face needs the same template")


def _run_reconstruction(args: argparse.Namespace) -> int:
    from ..ears import EarConfig, ensure_ear_landmarks
    from ..errors import InvalidInputError
    from ..evaluation import reconstruction as R
    from ..evaluation.plots import plot_ced_panels
    from ..io import resolve_model
    from ..io.atomic import atomic_write_text
    from ..landmarks2d import LandmarkerConfig
    from ..render import render_test_views

    check_device(args.device)
    refit_sigma(args)  # a bad --ear-refit-sigma or --set stops before any work
    fit_config = pipeline_fit_config(args)
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in R.MODES]
    if bad or not modes:
        raise InvalidInputError(f"--modes: expected a comma list of {R.MODES}, got {args.modes!r}")
    yaws = _parse_floats(",".join(args.yaws), "--yaws")
    if args.n_heads < 1:
        raise InvalidInputError(f"--n-heads: expected >= 1, got {args.n_heads}")
    models = [ensure_ear_landmarks(resolve_model(s, args.cache_dir))
              for s in progress(args.models, "loading models")]
    names = _names(args.models, models)
    if "fitted" in modes:  # a model without its refined dense map stops before rendering
        from ..fitting.dense import dense_map_for_landmarker

        for m in models:
            dense_map_for_landmarker(m, LandmarkerConfig(model=args.landmarker),
                                     cache_dir=args.cache_dir,
                                     allow_initial_map=args.dense_map == "initial")
    spec = args.test_heads
    if spec == "synthetic":
        tests = R.synthetic_head_test_set(args.n_heads, args.cache_dir)
    elif spec == "samples" or spec.startswith("samples:"):
        seed = int(spec.split(":", 1)[1]) if ":" in spec else 101
        tests = R.model_sample_test_set(
            models[0], args.n_heads, seed, score_region=args.score_region or None,
            source=f"{args.n_heads} samples of {names[0]!r} (seed {seed}, not used by any "
            "model build)")
    else:
        tests = _mesh_head_set(spec, models[0], args.n_heads)
    if args.score_region and spec == "synthetic":
        log.warning("--score-region is used with samples test heads only; ignored")
    update = progress_callback()
    views = render_test_views(tests, yaws, all_yaws=args.all_yaws, size=args.size,
                              seed=args.seed, paint_features=not args.plain_skin,
                              progress=lambda d, t: update("rendering test heads", d, t))
    scores = R.evaluate_reconstruction(list(zip(names, models, strict=True)), tests, views,
                                       modes=modes, method=args.method, ears=args.ears,
                                       ear_config=EarConfig(network=args.ear_model),
                                       landmarker_config=LandmarkerConfig(
                                           model=args.landmarker),
                                       ear_refit_sigma=refit_sigma(args),
                                       fit_config=fit_config,
                                       cache=args.cache_dir,
                                       progress=update, runner=runner_config(args),
                                       device=None if args.device == "cpu" else args.device,
                                       allow_initial_map=args.dense_map == "initial")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "protocol": "per ground-truth vertex distance to the similarity-aligned reconstruction "
                    "(landmarks + trimmed similarity ICP), / outer-eye-corner distance; CED "
                    "on [0, 0.105]; AUC = integral / 0.105 (Simpson 0.01 and exact); failure "
                    "rate = 1 - CED(0.105); Ploumpis et al. CVPR 2019 Tables 1-2",
        "test_heads": tests.source, "n_heads": len(tests), "n_views": len(views),
        "yaws_deg": yaws, "all_yaws": args.all_yaws,
        "method": {f"{sc.model} {sc.mode}": sc.methods() for sc in scores},
        "method_option": args.method or "default",
        "painted_features": not args.plain_skin, "ears": args.ears,
        "landmarker": args.landmarker,
        "fit_overrides": {} if fit_config is None else fit_config.overrides(),
        "ear_refit_sigma": refit_sigma(args),
        "models": [{"name": n, "model": s, "source_id": m.info.source_id,
                    "vertices": m.n_vertices,
                    "components": m.shape.n_components}
                   for n, s, m in zip(names, args.models, models, strict=True)],
        "scores": [{**sc.summary(), "per_view": sc.per_view} for sc in scores],
    }
    json_path = out / "reconstruction.json"
    atomic_write_text(json_path, dump_json(result) + "\n")
    titles = {"fitted": "(a) fitted face", "gt_face": "(b) ground-truth face"}
    panels = {titles[m]: {sc.model: sc.curve for sc in scores if sc.mode == m} for m in modes}
    plot_ced_panels(panels, out / "ced.png", title=f"Head reconstruction: {tests.source}")
    region_panels = {}
    for m in modes:
        for sc in scores:
            if sc.mode == m:
                for r, c in sc.regions.items():
                    region_panels.setdefault(f"{titles[m]}, {r}", {})[sc.model] = c
    if region_panels:
        plot_ced_panels(region_panels, out / "ced_regions.png",
                        columns=len(region_panels) // len(modes))
    _error_maps(scores, tests, out / "error_maps.png")
    write_config(out, "evaluate-reconstruction", args, names=names, yaws_resolved=yaws)
    emit(result, args.json, _reconstruction_text(result, out))
    return 0


def _error_maps(scores, tests, path: Path) -> None:
    """Mean per-vertex error of each model and mode on the mean test head (front, sides,
    back), one row each."""
    import numpy as np

    from ..evaluation.plots import plot_image_rows
    from ..mesh import Mesh
    from ..render import turntable

    mean = np.mean([m.vertices for m in tests.meshes], axis=0)
    faces = tests.meshes[0].faces
    rows = {}
    maps = [(sc, sc.vertex_mean_mm) for sc in scores if sc.vertex_mean_mm is not None]
    if not maps:
        return
    vmax = float(np.quantile(np.concatenate([v for _, v in maps]), 0.98))
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    for sc, v in maps:
        full = np.full(len(mean), np.nan)
        ids = tests.error_vertices if tests.error_vertices is not None else slice(None)
        full[ids] = v
        rgb = np.where(np.isnan(full)[:, None], 0.6,
                       cmap(np.clip(np.nan_to_num(full) / max(vmax, 1e-9), 0, 1))[:, :3])
        rows[f"{sc.model}\n{sc.mode}"] = turntable(
            Mesh(mean, faces, colors=rgb), (-90, -45, 0, 45, 90, 180), width=220, height=220,
            labels=False)
    plot_image_rows(rows, path, title="mean error per ground-truth vertex",
                    colorbar=("mm", vmax))


def _reconstruction_text(result: dict, out: Path) -> str:
    from ..evaluation.reconstruction import EVAL_REGIONS

    lines = [f"wrote {out / 'reconstruction.json'}, ced.png, ced_regions.png, error_maps.png",
             f"test heads: {result['test_heads']}; {result['n_views']} views, yaw "
             f"{result['yaws_deg']}",
             f"{'model':<18}{'mode':<9}{'AUC':>7}{'fine':>7}{'± se':>7}{'fail %':>8}"
             f"{'mean mm':>9}"
             f"{'face':>7}{'cran':>7}{'ears':>7}{'neck':>7}{'failed':>7}"]
    for s in result["scores"]:
        mm = s["mm"]
        reg = "".join(f"{mm.get(r, {}).get('mean', float('nan')):>7.2f}"
                      for r in EVAL_REGIONS)
        lines.append(f"{s['model']:<18}{s['mode']:<9}{s['auc']:>7.3f}{s['auc_fine']:>7.3f}"
                     f"{s.get('auc_se', float('nan')):>7.3f}"
                     f"{100 * s['failure_rate']:>8.2f}{mm['all']['mean']:>9.2f}{reg}"
                     f"{s['n_failed']:>7d}")
    return "\n".join(lines)


def _register_reconstruction(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reconstruction",
        help="full heads from rendered test heads: CED, AUC, failure rate (paper Tables 1-2)",
        description="Render held-out test heads at yaws from -20 to +20 degrees, reconstruct "
        "each with every model (detect, fit, ears, regress) and score it against the "
        "ground truth: (a) from the fitted face, (b) from the ground-truth face. Writes "
        "reconstruction.json, ced.png, ced_regions.png and error_maps.png.",
    )
    p.add_argument("--models", nargs="+", required=True, metavar="MODEL",
                   help="head models with expressions (path, cached name, synthetic-head)")
    p.add_argument("--test-heads", default="synthetic", metavar="synthetic|samples[:SEED]|DIR",
                   help="'synthetic': the synthetic default's held-out heads; 'samples:SEED': "
                   "random heads of the first model; or a directory of OBJ/PLY meshes in the "
                   "first model's topology")
    p.add_argument("--n-heads", type=int, default=30, help="test heads (default 30)")
    p.add_argument("--yaws", nargs="+", default=["-20,-10,0,10,20"], metavar="DEG",
                   help="yaw angles, degrees, as separate values (--yaws -20 0 20) or one "
                   "comma list with '=' (--yaws=-20,0,20); head i is rendered at the "
                   "(i mod n)-th")
    p.add_argument("--all-yaws", action="store_true", help="render every head at every yaw")
    p.add_argument("--modes", default="fitted,gt_face",
                   help="fitted (a: the whole pipeline) and/or gt_face (b)")
    p.add_argument("--method", default=None, choices=("lstsq", "ridge", "gaussian", "noisy"),
                   help="regression map (default: as headrecon reconstruct does — 'noisy', "
                   "the conditional with the measured observation noise, for a model with a "
                   "calibration, else 'gaussian', the noise-free conditional mean; mode "
                   "gt_face: 'gaussian'); the JSON records the one each view used")
    p.add_argument("--ears", default="lifted", choices=("lifted", "fitted"),
                   help="mode fitted: ear landmarks detected in the image and lifted "
                   "(default), or the fitted model's own (ablation)")
    p.add_argument("--landmarker", default="mesh", choices=LANDMARKER_MODELS,
                   help="face mesh network of the fit (default mesh, reconstruct's; "
                   "attention uses its own dense maps and noise calibrations where they "
                   "exist)")
    add_dense_map_flag(p)
    add_ear_refit_flag(p)
    add_fit_settings_flags(p)
    p.add_argument("--score-region", default="",
                   help="with samples test heads: score only this region (e.g. skin for ICT)")
    p.add_argument("--ear-model", default="default",
                   help="ear network of the lifted ears: default (fine-tuned on the FRL "
                   "training people), synthetic (synthetic renders only), a cache name or .onnx")
    p.add_argument("--size", type=int, default=640, help="rendered image size, px")
    p.add_argument("--plain-skin", action="store_true",
                   help="render untextured skin (default: brows, eyes and lips painted at "
                   "the heads' landmarks, as a scan's texture would show them)")
    p.add_argument("--seed", type=int, default=0, help="seed of skin tones and lighting")
    p.add_argument("-o", "--output", required=True, help="output directory")
    add_device_flag(p)
    add_batch_flags(p, force=False, title="views in parallel (headrecon.runner)")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run_reconstruction)


def _reconstruction_json(path: str) -> dict:
    import json

    from ..errors import FileFormatError, InvalidInputError

    p = Path(path)
    if p.is_dir():
        p = p / "reconstruction.json"
    if not p.is_file():
        raise InvalidInputError(f"{path}: expected an `evaluate reconstruction` output folder "
                                "or its reconstruction.json, got no such file")
    try:
        d = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FileFormatError(str(p), f"not JSON ({e})") from None
    if not isinstance(d, dict) or "scores" not in d:
        raise FileFormatError(str(p), "not an `evaluate reconstruction` result (no scores)")
    return d


def _run_compare(args: argparse.Namespace) -> int:
    from ..evaluation.reconstruction import compare_runs

    rows = compare_runs(_reconstruction_json(args.run_a), _reconstruction_json(args.run_b),
                        model_a=args.model_a, model_b=args.model_b)
    lines = [f"A: {args.run_a}", f"B: {args.run_b}",
             f"{'model A':<18}{'model B':<18}{'mode':<9}{'views':>6}{'AUC A':>8}{'AUC B':>8}"
             f"{'B - A':>8}{'± se':>7}"]
    for r in rows:
        lines.append(f"{r['model_a']:<18}{r['model_b']:<18}{r['mode']:<9}{r['n_views']:>6d}"
                     f"{r['auc_a']:>8.3f}{r['auc_b']:>8.3f}{r['difference']:>+8.4f}"
                     f"{r['se']:>7.4f}")
    lines.append("exact AUC on the views both runs scored; B - A paired by view, its standard "
                 "error over the test heads")
    emit({"a": args.run_a, "b": args.run_b, "comparisons": rows}, args.json,
         "\n".join(lines))
    return 0


def _register_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="paired AUC difference of two reconstruction evaluations",
        description="Compare two `headrecon evaluate reconstruction` runs on the same test "
        "heads view by view: the exact AUC of each and B - A with its standard error over "
        "the heads (tighter than the runs' own `± se` as far as their errors on the shared "
        "views are correlated).")
    p.add_argument("run_a", metavar="RUN_A", help="output folder or reconstruction.json")
    p.add_argument("run_b", metavar="RUN_B", help="output folder or reconstruction.json")
    p.add_argument("--model-a", default=None, help="compare only this model of RUN_A ...")
    p.add_argument("--model-b", default=None, help="... against this model of RUN_B")
    add_json_flag(p)
    p.set_defaults(func=_run_compare)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="evaluate models (intrinsic measures, reconstruction)",
                       description="Evaluate morphable models.")
    group = p.add_subparsers(dest="evaluation", metavar="EVALUATION")
    group.required = True
    _register_intrinsic(group)
    _register_reconstruction(group)
    _register_compare(group)
    from .evaluate_paper import register_paper  # the paper's experiments: its own module

    register_paper(group)
