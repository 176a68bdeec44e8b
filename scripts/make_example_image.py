"""Render assets/example_synthetic.png: a synthetic person (not in any training set) at
yaw +20 deg, so the README's main job has an input on a fresh machine. The person is drawn
from a generator seed disjoint from the default's build draws; ground truth (latent,
camera) is written beside it as JSON.

Brows, eyes and lips are painted on the skin at the person's landmarks
(:func:`headrecon.render.skin.face_feature_colors`), as on the evaluation's renders and as
any photo shows them. The example before 2026-12-22 was a bare skin-coloured head: the
detector then guessed where the eyes and mouth are, the fit was 4.6 degrees off in pose
and the reconstruction 2.21 mm from the truth against 1.83 mm for the mean head; painted,
3.3 degrees and 1.59 mm (tests/reconstruct/test_pipeline.py).

    .venv/bin/python scripts/make_example_image.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from headrecon.render import Lighting, Renderer, frame_mesh, save_png
from headrecon.render.skin import face_feature_colors, sample_skin_tone
from headrecon.synthetic import default_population, get_template, sample_individuals

ROOT = Path(__file__).resolve().parents[1]
SEED = 20260101  # not the default build's seed (0): a person no model was built from


def main() -> None:
    g = torch.Generator().manual_seed(SEED)
    ind = sample_individuals(1, g)
    pop = default_population()
    mesh = pop.mesh(ind.latents[0], "test", seed=int(ind.seeds[0]))
    skin = sample_skin_tone(g)
    colors = np.repeat(np.asarray(skin)[None], mesh.n_vertices, 0)
    colors = face_feature_colors(mesh.vertices, get_template("test").landmarks, colors)
    cam = frame_mesh(mesh.vertices, 20.0, 0.0, width=640, height=640, fill=0.7)
    with Renderer(640, 640) as r:
        res = r.render(mesh.with_colors(colors), cam, lighting=Lighting(),
                       background=(0.92, 0.93, 0.95))
    out = ROOT / "assets" / "example_synthetic.png"
    save_png(out, res.color)
    truth = {"seed": SEED, "latent": ind.latents[0].tolist(), "residual_seed": int(ind.seeds[0]),
             "camera": cam.to_dict(), "yaw_deg": 20.0, "template": "test"}
    (ROOT / "assets" / "example_synthetic.json").write_text(json.dumps(truth, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
