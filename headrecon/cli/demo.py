"""``headrecon demo``: the main job on the embedded synthetic default.

Builds (or loads from the cache) the synthetic head population's models, prints their
summaries, renders previews (the head and face models' mean and ±3σ modes, as in the
paper's Fig. 1, and turntables of held-out test heads), then reconstructs the full head
in ``assets/example_synthetic.png`` (a person rendered from the population, in no
training set) with ``headrecon reconstruct``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ._common import add_cache_flag, add_json_flag, emit, write_config


def _run(args: argparse.Namespace) -> int:
    from ..render import model_variation_sheet, save_png, turntable
    from ..synthetic import default_models

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    d = default_models(cache_dir=args.cache_dir)
    t_models = time.perf_counter() - t0
    lines = [f"synthetic default ready in {t_models:.1f} s (built in {d.build_seconds:.1f} s)"]
    summaries = {}
    for m in (d.head_model, d.face_model):
        s = m.summary()
        summaries[s["name"]] = s
        lines.append(
            f"  {s['name']}: {s['vertices']} vertices, {s['components']} components, "
            f"{s['expressions']} expressions, {s['landmarks']} landmarks, regions "
            + ", ".join(f"{k} ({v})" for k, v in s["regions"].items())
        )
    files = {}
    for key, model in (("head_model", d.head_model), ("face_model", d.face_model)):
        sheet = model_variation_sheet(model, components=3, sigma=3.0, yaws=(0.0, 45.0),
                                      width=args.tile, height=args.tile)
        files[key] = str(save_png(out / f"{key}.png", sheet))
    heads = [d.test_head_mesh(i, "test") for i in range(min(3, len(d.test_heads)))]
    sheets = [turntable(h, (-60, -20, 0, 20, 60), width=args.tile, height=args.tile)
              for h in heads]
    import numpy as np

    files["test_heads"] = str(save_png(out / "test_heads.png", np.concatenate(sheets, axis=0)))
    if not args.no_reconstruct:
        # The main job: a full head from the example photo rendered from the population.
        from . import main as cli_main

        example = Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png"
        if example.exists():
            rec_dir = out / "reconstruction"
            argv = ["reconstruct", str(example), "-o", str(rec_dir)]
            if args.cache_dir:
                argv += ["--cache-dir", args.cache_dir]
            rc = cli_main.main(argv)
            if rc != 0:
                return rc
            files["reconstruction"] = str(rec_dir)
        else:
            lines.append(f"  (no example image at {example}; skipped the reconstruction)")
    write_config(out, "demo", args)
    lines += [f"  wrote {v}" for v in files.values()]
    result = {"seconds": time.perf_counter() - t0, "models": summaries, "files": files}
    emit(result, args.json, "\n".join(lines))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded synthetic default")
    p.add_argument("-o", "--output", default="out/demo", help="output directory")
    p.add_argument("--tile", type=int, default=256, help="preview tile size, pixels")
    p.add_argument("--no-reconstruct", action="store_true",
                   help="skip reconstructing the example image")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run)
