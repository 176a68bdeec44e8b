"""``headrecon synthetic scans``: a set of synthetic raw scans with their ground truth.

    headrecon synthetic scans -o DIR [--n N] [--model synthetic-head|MODEL] [--broken K]
        [--seed S] [--pixel-mm 2.5] [--noise-mm 0.25]

Heads come from the synthetic population (``synthetic-head``: individuals of the
population on the synthetic head model's template) or are samples of any other model (for
example ``ict-facekit`` once imported), with skin colours. Each head is scanned as a
multi-view range scanner would (:func:`headrecon.synthetic.scans.make_scan`): another
topology and resolution, noise, holes, missing hair and chin regions, clutter, random
pose and scale. ``--broken K`` adds K scans a registration must reject (half a head, two
heads fused, a wrong object, a misplaced view, in turn). Scans are shuffled and named
``scan_0000.ply`` ... so that nothing in ``DIR/scans`` tells good from broken.

Written: ``DIR/scans/NAME.ply`` (with vertex colours), and apart from them
``DIR/truth/NAME.npz`` (``vertices`` (V, 3) the head in template topology in the scan's
frame, ``observed`` (V,) bool, ``rotation``, ``translation``, ``scale``),
``DIR/truth/NAME.landmarks.json`` (name -> [x, y, z] mm on the scan, the JSON
``headrecon register --landmarks`` reads), ``DIR/truth/index.json`` (per scan: broken
kind or null, what went into it) and ``synthetic.config.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ._common import add_cache_flag, add_json_flag, check_output_dir, emit, progress, write_config


def _heads(spec: str, n: int, seed: int, cache_dir):
    """(N, V, 3) heads, faces, landmarks of ``spec``."""
    import torch

    from ..io import resolve_model

    model = resolve_model(spec, cache_dir=cache_dir)
    g = torch.Generator().manual_seed(seed)
    if spec == "synthetic-head":
        from ..synthetic import get_template, head_mesh, sample_individuals

        t = get_template("head")
        people = sample_individuals(n, g)
        heads = np.stack([head_mesh(people.latents[i], t).vertices for i in range(n)])
        if not np.array_equal(t.faces, model.faces):
            raise RuntimeError("the synthetic head template and model disagree")
    else:
        heads = model.shape.sample(n, g)
    return model, heads


def _colors(vertices: np.ndarray, landmarks, g) -> np.ndarray:
    from ..landmarks import IBUG68
    from ..render.skin import face_feature_colors, sample_skin_tone, skin_colors

    c = skin_colors(len(vertices), sample_skin_tone(g), g, variation=0.02)
    if all(n in landmarks.names for n in IBUG68):
        c = face_feature_colors(vertices, landmarks, c)
    return c


def make_scan_set(out: Path, *, model_spec: str, n: int, broken: int, seed: int,
                  config, cache_dir=None, bar: bool = True) -> list[dict]:
    """Write a scan set into ``out`` (see the module docstring); returns the index."""
    import torch

    from ..io import write_mesh
    from ..io.atomic import atomic_write_bytes, atomic_write_text
    from ..mesh import Mesh
    from ..synthetic.scans import BROKEN_KINDS, make_broken_scan, make_scan

    total = n + broken
    model, heads = _heads(model_spec, total + 1, seed, cache_dir)
    g = torch.Generator().manual_seed(seed + 1)
    order = torch.randperm(total, generator=g).numpy()
    (out / "scans").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    index = []
    items = range(total)
    for j in (progress(items, desc="scans", total=total) if bar else items):
        name = f"scan_{int(order[j]):04d}"
        colors = _colors(heads[j], model.landmarks, g)
        if j < n:
            scan = make_scan(heads[j], model.faces, colors=colors, landmarks=model.landmarks,
                             config=config, generator=g)
        else:
            kind = BROKEN_KINDS[(j - n) % len(BROKEN_KINDS)]
            scan = make_broken_scan(kind, heads[j], model.faces, colors=colors,
                                    landmarks=model.landmarks, other=heads[j + 1],
                                    config=config, generator=g)
        tr = scan.truth
        write_mesh(Mesh(scan.vertices, scan.faces, colors=scan.colors),
                   out / "scans" / f"{name}.ply")
        import io as _io

        buf = _io.BytesIO()
        np.savez(buf, vertices=tr.vertices, observed=tr.observed, rotation=tr.rotation,
                 translation=tr.translation, scale=np.float64(tr.scale))
        atomic_write_bytes(out / "truth" / f"{name}.npz", buf.getvalue())
        atomic_write_text(out / "truth" / f"{name}.landmarks.json",
                          json.dumps(tr.landmark_dict()) + "\n")
        index.append({"name": name, "broken": tr.broken, "features": tr.features,
                      "n_vertices": scan.n_vertices, "n_faces": int(len(scan.faces)),
                      "observed_fraction": float(tr.observed.mean()), "scale": tr.scale})
    index.sort(key=lambda r: r["name"])
    atomic_write_text(out / "truth" / "index.json",
                      json.dumps({"model": model_spec, "seed": seed, "template_vertices":
                                  model.n_vertices, "scans": index}, indent=1) + "\n")
    return index


def _scans(args: argparse.Namespace) -> int:
    from ..errors import InvalidInputError
    from ..synthetic.scans import ScanConfig

    out = check_output_dir(args.output)
    if args.n < 0 or args.broken < 0 or args.n + args.broken < 1:
        raise InvalidInputError(f"--n/--broken: expected counts >= 0 with at least one scan, "
                                f"got {args.n} and {args.broken}")
    config = ScanConfig(pixel_mm=args.pixel_mm, noise_mm=args.noise_mm)
    index = make_scan_set(out, model_spec=args.model, n=args.n, broken=args.broken,
                          seed=args.seed, config=config, cache_dir=args.cache_dir)
    write_config(out, "synthetic", args, scan_config=config.to_dict())
    text = (f"wrote {len(index)} scans ({args.broken} broken) of {args.model} to "
            f"{out / 'scans'}, truth in {out / 'truth'}")
    emit({"scans": index, "output": str(out)}, args.json, text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synthetic", help="synthetic data with ground truth (raw scans)",
                       description=__doc__.split("\n\n", 1)[1],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    ss = p.add_subparsers(dest="synthetic_command", metavar="SUBCOMMAND")
    ss.required = True
    q = ss.add_parser("scans", help="raw scans with ground truth, and broken ones",
                      description=__doc__.split("\n\n", 1)[1],
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("-o", "--output", required=True, help="output folder")
    q.add_argument("--n", type=int, default=10, help="good scans (default 10)")
    q.add_argument("--broken", type=int, default=0, help="broken scans (default 0)")
    q.add_argument("--model", default="synthetic-head",
                   help="synthetic-head (population heads) or a model whose samples to scan")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--pixel-mm", type=float, default=2.5, help="scan resolution (mm)")
    q.add_argument("--noise-mm", type=float, default=0.25, help="depth noise (mm)")
    add_cache_flag(q)
    add_json_flag(q)
    q.set_defaults(func=_scans)
