"""Build the ear-landmark network exactly as the committed one was built.

Renders ``--parts`` crop sets of ``--heads`` random identities each (seeds ``--seed + 11``,
``--seed + 12``, ...; each part can run in its own process with ``--render-only PART``),
holds the last 200 crops out for a validation figure, trains with seed ``--seed`` and
exports ONNX (+ the ``.pt`` state dict, for fine-tuning). The committed
``headrecon/models/ear_landmarks_synthetic.onnx`` is::

    python scripts/train_ear_model.py --model synthetic-head --heads 300 --parts 2 \
        --epochs 12 --out headrecon/models/ear_landmarks_synthetic.onnx

(about 4.5 min of rendering per part and ~1 min per epoch on 2 shared CPU cores).
Anything trained with ``--model ict-facekit:DIR`` goes to the cache, never the repository.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    from headrecon.ears import ensure_ear_landmarks
    from headrecon.ears.train import (
        EarCropSet,
        RenderConfig,
        TrainConfig,
        export_onnx,
        train_ear_net_iter,
    )
    from headrecon.io import load_ict_facekit, resolve_model
    from headrecon.render.ear_crops import render_ear_crops
    from headrecon.rng import make_generator

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--heads", type=int, default=300)
    ap.add_argument("--parts", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default=".cache/ears-train", help="where crop sets are kept")
    ap.add_argument("--render-only", type=int, default=None, help="render this part, exit")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    tag = args.model.replace(":", "_").replace("/", "_")

    def part_path(i: int) -> Path:
        return work / f"{tag}-h{args.heads}-s{args.seed + 11 + i}.npz"

    def render(i: int) -> None:
        if part_path(i).exists():
            return
        if args.model.startswith("ict-facekit:"):
            model = load_ict_facekit(args.model.split(":", 1)[1])
        else:
            model = resolve_model(args.model)
        model = ensure_ear_landmarks(model)
        t = time.perf_counter()
        ds = render_ear_crops(model, args.heads, make_generator(args.seed + 11 + i),
                              RenderConfig())
        ds.save(part_path(i))
        print(f"part {i}: {len(ds)} crops in {time.perf_counter() - t:.0f} s")

    if args.render_only is not None:
        render(args.render_only)
        return
    for i in range(args.parts):
        render(i)
    ds = EarCropSet.concat([EarCropSet.load(part_path(i)) for i in range(args.parts)])
    nval = 200
    val = EarCropSet(ds.crops[-nval:], ds.points[-nval:], ds.sides[-nval:], ds.yaw_deg[-nval:])
    tr = EarCropSet(ds.crops[:-nval], ds.points[:-nval], ds.sides[:-nval], ds.yaw_deg[:-nval])
    t = time.perf_counter()
    net = None
    for st in train_ear_net_iter(tr, make_generator(args.seed), TrainConfig(epochs=args.epochs)):
        net = st.net.eval()
        with torch.no_grad():
            p = net(torch.from_numpy(val.crops).float()[:, None] / 255).numpy()
        e = np.linalg.norm(p - val.points, axis=-1).mean()
        print(f"epoch {st.epoch}: train L1 {st.loss_px:.2f} px, validation mean "
              f"{e:.2f} crop px, {time.perf_counter() - t:.0f} s", flush=True)
        net.train()
    assert net is not None
    net.eval()
    out = Path(args.out)
    export_onnx(net, out, metadata={
        "provenance": f"{len(tr)} renders of {args.parts} x {args.heads} random identities "
                      f"of {args.model!r} (headrecon.render.ear_crops.render_ear_crops)",
        "seed": str(args.seed), "epochs": str(args.epochs)})
    torch.save(net.state_dict(), out.with_suffix(".pt"))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {out.with_suffix('.pt')}")


if __name__ == "__main__":
    main()
