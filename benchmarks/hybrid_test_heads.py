"""Test heads for the real models that lie in no model's span: ICT cranium + SFM face.

Each head is a random ICT-FaceKit skin head (coefficients N(0, I), seed ``--head-seed``)
whose face is replaced by a random Surrey Face Model face (seed ``--face-seed``) with the
paper's stage-2 merge (NICP of the face onto the head with stiffness falling and data
weight rising away from the nose tip, ``headrecon.combine.reg.merge_scan``) and carried onto
the ICT skin template (``transfer_to_template``). The transfer alone leaves a step at the
rim of the face the SFM covers (up to ~30 mm at the cheek sides, where the SFM face is
wider than ICT's — seen on renders), so the displacement it makes is faded out linearly
over the last ``--blend-mm`` (default 25 mm) before the uncovered vertices: the heads are
smooth, the inner face is the SFM's, the rest ICT's. Neither seed is used by any model build
(``benchmarks/combine_real.py`` uses SFM seed 1 for the scans, seed 2 for CFHM-reg's
stage 1 and ICT seed 101 for its held-out samples), so no model was built from these heads:
the ICT head model cannot represent their SFM faces, and the combined models saw other
SFM faces on other crania.

Writes ``DIR/hybridNNN.obj`` (ICT skin topology, mm); evaluate with
``headrecon evaluate reconstruction --models ict-skin.npz ... --test-heads DIR``.
Never commit the output (derived from ../shared/data).

Run: ``.venv/bin/python -m benchmarks hybrid_test_heads
--head-model ict-skin.npz --out DIR [--n 30]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SFM = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data")) / "sfm"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--head-model", required=True, help="ICT skin model (combine_real.py "
                    "--save-models writes ict-skin.npz)")
    ap.add_argument("--sfm", default=str(SFM))
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--head-seed", type=int, default=201)
    ap.add_argument("--face-seed", type=int, default=202)
    ap.add_argument("--blend-mm", type=float, default=25.0)
    args = ap.parse_args()

    from headrecon.combine import RegConfig, prepare, scans_from_face_model
    from headrecon.combine.reg import merge_scan, transfer_to_template
    from headrecon.io import load_model, load_sfm, write_mesh
    from headrecon.mesh import Mesh

    head = load_model(args.head_model)
    face = load_sfm(args.sfm)
    t = time.perf_counter()
    setup = prepare(head, face)
    print(f"prepare {time.perf_counter() - t:.1f} s", flush=True)
    heads = head.shape.sample(args.n, torch.Generator().manual_seed(args.head_seed))
    scans = scans_from_face_model(setup.face, args.n,
                                  torch.Generator().manual_seed(args.face_seed))
    out = Path(args.out)
    cfg = RegConfig()
    from scipy.spatial import cKDTree

    covered = np.asarray(setup.template_to_face.valid, bool)
    tree = cKDTree(head.shape.mean[~covered])
    dist, _ = tree.query(head.shape.mean)
    fade = np.clip(dist / args.blend_mm, 0.0, 1.0)[:, None]
    for i, (hv, scan) in enumerate(zip(heads, scans, strict=True)):
        t = time.perf_counter()
        _, merged_face = merge_scan(setup, scan, hv, cfg)
        v = hv + fade * (transfer_to_template(setup, hv, merged_face) - hv)
        if not np.isfinite(v).all():
            raise SystemExit(f"head {i}: non-finite vertices")
        moved = np.linalg.norm(v - hv, axis=1)
        write_mesh(Mesh(v, head.faces), out / f"hybrid{i:03d}.obj")
        print(f"  hybrid{i:03d}: {time.perf_counter() - t:.1f} s, face moved "
              f"{moved.mean():.2f} mm on average (max {moved.max():.1f})", flush=True)
    print(f"wrote {args.n} heads to {out}")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("hybrid_test_heads", main))
