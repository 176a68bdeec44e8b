"""``headrecon combine``: build a combined face-and-head model (CFHM-reg | GP | ref).

``--bespoke LABELS`` (reg, ref; with ``--scans``) also writes one bespoke model per label
(paper Sec. 4, Fig. 5b: models of sub-populations such as ethnicity or age groups), the
PCA of that label's reconstructions (:func:`headrecon.combine.bespoke_models`), beside
the combined model as ``<stem>-<label>.npz``.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ._common import add_cache_flag, add_json_flag, emit, progress_callback, write_config

log = logging.getLogger(__name__)


def _run(args: argparse.Namespace) -> int:
    from ..combine import RefConfig, combine
    from ..combine.setup import prepare
    from ..errors import InvalidInputError
    from ..io import resolve_model, save_model
    from ..rng import make_generator

    head = resolve_model(args.head, args.cache_dir)
    face = resolve_model(args.face, args.cache_dir)
    template = resolve_model(args.template, args.cache_dir) if args.template else None
    gen = make_generator(args.seed)
    out = Path(args.output)
    if args.bespoke and args.method == "gp":
        raise InvalidInputError("--bespoke: expected --method reg or ref (CFHM-GP has no "
                                "per-scan reconstructions), got gp")
    if args.bespoke and not args.scans:
        raise InvalidInputError("--bespoke: expected --scans too (the labels name scan "
                                "files), got face-model samples")
    if args.bespoke_min_scans < 2:
        raise InvalidInputError(f"--bespoke-min-scans: expected >= 2 (a PCA needs two "
                                f"scans), got {args.bespoke_min_scans}")
    labels = None
    if args.bespoke:  # check the labels before the (slow) setup
        labels = _read_labels(args.bespoke, [f.stem for f in _scan_files(args.scans)])
    setup = prepare(head, face, template=template)
    kwargs: dict = {"setup": setup}
    if args.method in ("reg", "ref"):
        scans = None
        if args.scans:
            scans = _load_scans(args.scans, setup)
        kwargs.update(scans=scans, n_scans=args.n_scans, generator=gen)
        kwargs["progress"] = progress_callback()
    resolved: dict = {}
    if args.method == "reg":
        kwargs["config"] = reg_config(args)
        resolved = {"stage1": kwargs["config"].stage1}
    elif args.method == "ref":
        kwargs["config"] = RefConfig(n_components=args.components)
    else:
        kwargs["n_components"] = args.components
    result = combine(args.method, head, face, **kwargs)
    path = out if out.suffix == ".npz" else out / f"cfhm-{args.method}.npz"
    save_model(result.model, path)
    write_config(path.parent, f"combine-{args.method}", args, **resolved)
    summary = {"output": str(path), **result.report, "model": result.model.summary()}
    text = f"wrote {path}\n" + _text(result.report)
    if args.bespoke:
        summary["bespoke"] = _write_bespoke(result, labels, path, args)
        text += "".join(f"\nwrote {b['output']} ({b['n_scans']} scans, {b['components']} "
                        f"components)" for b in summary["bespoke"].values())
    emit(summary, args.json, text)
    return 0


def reg_config(args: argparse.Namespace):
    """The :class:`~headrecon.combine.RegConfig` of the parsed options (``--stage1``,
    ``--stage3``, ``--regression``, ``--components``)."""
    from ..combine import RegConfig

    return RegConfig(
        n_random_heads=args.n_random_heads,
        stage1=args.stage1,
        stage3=args.stage3,
        regression=args.regression,
        n_components=args.components,
    )


_LABEL_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.+-")


def _read_labels(path: str, names: list[str]) -> list[str | None]:
    """A label per scan (scan order) from ``path``: CSV rows ``scan,label`` (scan = file
    stem; an optional ``scan,label`` header; ``#`` comments) or a JSON object
    ``{scan: label}``. Unlisted scans get ``None`` (left out of the bespoke models)."""
    import csv
    import json

    from ..errors import InvalidInputError

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InvalidInputError(f"{p}: cannot read the bespoke labels ({exc})") from None
    if p.suffix.lower() == ".json":
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"{p}: expected a JSON object, got invalid JSON "
                                    f"({exc})") from None
        if not isinstance(obj, dict):
            raise InvalidInputError(f"{p}: expected a JSON object {{scan: label}}, got "
                                    f"{type(obj).__name__}")
        rows = [(str(k), v) for k, v in obj.items()]
    else:
        rows = []
        for i, row in enumerate(csv.reader(text.splitlines()), 1):
            if not row or row[0].strip().startswith("#"):
                continue
            if len(row) != 2:
                raise InvalidInputError(f"{p} line {i}: expected 'scan,label', got {row}")
            if i == 1 and [c.strip().lower() for c in row] == ["scan", "label"]:
                continue
            rows.append((row[0].strip(), row[1].strip()))
    table: dict[str, str | None] = {}
    for scan, label in rows:
        if scan in table:
            raise InvalidInputError(f"{p}: expected one label per scan, got {scan!r} twice")
        if label in (None, ""):
            table[scan] = None
            continue
        if not isinstance(label, str) or not set(label) <= _LABEL_CHARS:
            raise InvalidInputError(f"{p}: label of {scan!r}: expected letters, digits or "
                                    f"'_.+-' (it names a file), got {label!r}")
        table[scan] = label
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise InvalidInputError(f"{p}: expected labels of the scans in --scans, got unknown "
                                f"scans {unknown[:5]}{' ...' if len(unknown) > 5 else ''}")
    missing = [n for n in names if n not in table]
    if missing:
        log.info("%d scans have no label and are left out of the bespoke models", len(missing))
    return [table.get(n) for n in names]


def _write_bespoke(result, labels: list[str | None], path: Path, args) -> dict:
    from ..combine import bespoke_models
    from ..errors import InvalidInputError
    from ..io import save_model

    models = bespoke_models(result, labels, n_components=args.components,
                            min_scans=args.bespoke_min_scans)
    counts = {x: labels.count(x) for x in set(labels) if x is not None}
    skipped = sorted(x for x in counts if x not in models)
    if skipped:
        log.warning("bespoke: labels with fewer than %d scans skipped: %s",
                    args.bespoke_min_scans, ", ".join(skipped))
    if not models:
        raise InvalidInputError(f"--bespoke: expected a label with at least "
                                f"{args.bespoke_min_scans} scans, got {counts}")
    out = {}
    for label, model in models.items():
        bpath = path.with_name(f"{path.stem}-{label}.npz")
        save_model(model, bpath)
        out[label] = {"output": str(bpath), "n_scans": counts[label],
                      "components": model.shape.n_components}
    return out


def _text(report: dict) -> str:
    keys = [k for k in report if not isinstance(report[k], dict | list)]
    return "\n".join(f"  {k}: {report[k]}" for k in keys)


def _scan_files(directory: str) -> list[Path]:
    from ..errors import InvalidInputError

    d = Path(directory)
    if not d.is_dir():
        raise InvalidInputError(f"--scans {directory}: expected a directory of face scans")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in (".obj", ".ply"))
    if not files:
        raise InvalidInputError(f"{directory}: no .obj or .ply face scans found")
    return files


def _load_scans(directory: str, setup):
    """Meshes in the face model's topology (OBJ/PLY), in the face model's frame."""
    import numpy as np

    from ..combine import scans_from_meshes
    from ..errors import InvalidInputError
    from ..io import read_mesh

    files = _scan_files(directory)
    tf = setup.head_from_face
    verts = []
    for f in files:
        m = read_mesh(f)
        if m.n_vertices != setup.face.n_vertices:
            raise InvalidInputError(
                f"{f}: expected a face scan in the face model's topology "
                f"({setup.face.n_vertices} vertices), got {m.n_vertices}"
            )
        verts.append(tf.apply(m.vertices))
    return scans_from_meshes(setup.face, np.stack(verts), names=[f.stem for f in files])


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "combine",
        help="combine a face model and a head model (CFHM-reg, CFHM-GP, CFHM-ref)",
        description="Fuse a face model and a head model with different, partly overlapping "
        "templates into one head model (Ploumpis et al. CVPR 2019, Sec. 3).",
    )
    p.add_argument("--method", required=True, choices=["reg", "gp", "ref"])
    p.add_argument("--head", required=True, help="head model (path, cached name, synthetic-head)")
    p.add_argument("--face", required=True, help="face model (path, cached name, synthetic-face)")
    p.add_argument("--template", help="combined template S_t (default: the head model's)")
    p.add_argument("-o", "--output", required=True, help="output .npz or directory")
    p.add_argument("--scans", help="directory of face scans (face-model topology, OBJ/PLY)")
    p.add_argument("--n-scans", type=int, default=200, help="face-model samples as scans")
    p.add_argument("--n-random-heads", type=int, default=500, help="CFHM-reg stage 1 n_r")
    p.add_argument("--stage1", choices=["transfer", "nicp"], default="transfer",
                   help="CFHM-reg stage 1, the face template on each head sample: by its "
                        "barycentric coordinates on the head mean (transfer, default) or "
                        "by NICP (the paper's; slower, see docs/evaluation.md)")
    p.add_argument("--stage3", choices=["transfer", "nicp"], default="transfer",
                   help="CFHM-reg stage 3, the template onto each merged mesh: by "
                        "barycentric coordinates (transfer, default) or by the paper's "
                        "NICP with centre-of-mass stiffness weights and ear landmarks")
    p.add_argument("--regression", choices=["lstsq", "ridge", "gaussian"], default="gaussian",
                   help="CFHM-reg stage-1 map: the paper's least squares, ridge (CV), or the "
                        "MMSE map with the face covariance floored at the face prior "
                        "(default; see headrecon.regression.fit_floored_gaussian)")
    p.add_argument("--components", type=int, default=None, help="components to keep")
    p.add_argument("--bespoke", metavar="LABELS",
                   help="also write a bespoke model per label (Fig. 5b), from a CSV of "
                        "'scan,label' rows (scan: file stem in --scans) or a JSON "
                        "{scan: label}; reg/ref only")
    p.add_argument("--bespoke-min-scans", type=int, default=2,
                   help="skip labels with fewer scans (default 2, the least a PCA needs)")
    p.add_argument("--seed", type=int, default=0)
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)
