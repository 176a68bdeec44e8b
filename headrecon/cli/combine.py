"""``headrecon combine``: build a combined face-and-head model (CFHM-reg | GP | ref)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ._common import add_cache_flag, add_json_flag, emit, write_config

log = logging.getLogger(__name__)


def _run(args: argparse.Namespace) -> int:
    from ..combine import RefConfig, RegConfig, combine
    from ..combine.setup import prepare
    from ..io import resolve_model, save_model
    from ..rng import make_generator
    from ._common import progress_callback

    head = resolve_model(args.head, args.cache_dir)
    face = resolve_model(args.face, args.cache_dir)
    template = resolve_model(args.template, args.cache_dir) if args.template else None
    gen = make_generator(args.seed)
    out = Path(args.output)
    setup = prepare(head, face, template=template)
    kwargs: dict = {"setup": setup}
    if args.method in ("reg", "ref"):
        scans = None
        if args.scans:
            scans = _load_scans(args.scans, setup)
        kwargs.update(scans=scans, n_scans=args.n_scans, generator=gen)
        kwargs["progress"] = progress_callback()
    if args.method == "reg":
        kwargs["config"] = RegConfig(
            n_random_heads=args.n_random_heads,
            registration=args.registration,
            regression=args.regression,
            n_components=args.components,
        )
    elif args.method == "ref":
        kwargs["config"] = RefConfig(n_components=args.components)
    else:
        kwargs["n_components"] = args.components
    result = combine(args.method, head, face, **kwargs)
    path = out if out.suffix == ".npz" else out / f"cfhm-{args.method}.npz"
    save_model(result.model, path)
    write_config(path.parent, f"combine-{args.method}", args)
    summary = {"output": str(path), **result.report, "model": result.model.summary()}
    emit(summary, args.json, f"wrote {path}\n" + _text(result.report))
    return 0


def _text(report: dict) -> str:
    keys = [k for k in report if not isinstance(report[k], dict | list)]
    return "\n".join(f"  {k}: {report[k]}" for k in keys)


def _load_scans(directory: str, setup):
    """Meshes in the face model's topology (OBJ/PLY), in the face model's frame."""
    import numpy as np

    from ..combine import scans_from_meshes
    from ..errors import InvalidInputError
    from ..io import read_mesh

    files = sorted(p for p in Path(directory).iterdir() if p.suffix.lower() in (".obj", ".ply"))
    if not files:
        raise InvalidInputError(f"{directory}: no .obj or .ply face scans found")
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
    p.add_argument("--registration", choices=["transfer", "nicp"], default="transfer")
    p.add_argument("--regression", choices=["lstsq", "ridge", "gaussian"], default="gaussian",
                   help="CFHM-reg stage-1 map: the paper's least squares, ridge (CV), or the "
                        "MMSE map with the face covariance floored at the face prior "
                        "(default; see headrecon.regression.fit_floored_gaussian)")
    p.add_argument("--components", type=int, default=None, help="components to keep")
    p.add_argument("--seed", type=int, default=0)
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)
