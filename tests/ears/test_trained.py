"""The packaged ear networks on synthetic renders (ground-truth camera and mesh) and the
default one on the held-out FRL people."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.camera import Camera
from headrecon.ears import EarLandmarker, detect_ear_landmarks, ear_names, lift_ear_landmarks
from headrecon.model import Model
from headrecon.pca import PCAModel

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def head():
    """A synthetic individual drawn from the population (not a training identity: the
    network was trained on samples of the PCA head model) on the head template."""
    import torch

    from headrecon.synthetic import get_template, head_mesh, sample_individuals

    people = sample_individuals(1, torch.Generator().manual_seed(4321))
    mesh = head_mesh(people.latents[0], "head")
    t = get_template("head")
    basis = np.zeros((3 * mesh.n_vertices, 1))
    basis[0, 0] = 1.0
    layer = Model(PCAModel(mesh.vertices, basis, np.ones(1), mesh.faces),
                  landmarks=t.landmarks)
    return mesh, layer


# The mean / max 2D error bound (px) of both packaged networks on this ~75 px ear: a smoke
# bound that a broken crop, mirror or point order (errors of tens of px) cannot pass.
# benchmarks/ears.py measures the synthetic-only network at ~2-3 px mean on held-out heads;
# the default (fine-tuned on FRL photos together with renders) measured 2026-12-17 1.9 px
# (yaw -45) and 3.2 px (yaw +30). Its accuracy on real ears is tested below.
BOUND_MEAN_PX, BOUND_MAX_PX = 6.0, 15.0


@pytest.mark.parametrize("network", ["synthetic", "default"])
@pytest.mark.parametrize("yaw", [-45.0, 30.0])
def test_packaged_network_finds_the_ear(head, yaw, network):
    from headrecon.render import Renderer, sample_skin_tone, skin_colors
    from headrecon.rng import make_generator

    net = EarLandmarker(network)
    mesh, layer = head
    g = make_generator(7)
    centre = mesh.vertices.mean(0)
    cam = Camera.orbit(yaw, 5.0, 900.0, target=centre, focal_px=1200.0)
    coloured = mesh.with_colors(skin_colors(mesh.n_vertices, sample_skin_tone(g)))
    with Renderer(640, 480) as r:
        img = r.render(coloured, cam, background=(0.3, 0.4, 0.5)).color
    det = detect_ear_landmarks(np.asarray(img), cam, layer, vertices=mesh.vertices,
                               landmarker=net)
    side = "right" if yaw > 0 else "left"
    assert det.visible_ear == side
    k = ("left", "right").index(side)
    truth = cam.project(layer.landmarks.subset(ear_names(side)).positions(mesh.vertices))
    vis = det.visible[k]
    err = np.linalg.norm(det.points[k, vis] - truth.pixels[vis], axis=1)
    assert err.mean() < BOUND_MEAN_PX and err.max() < BOUND_MAX_PX, (err.mean(), err.round(1))
    lifted = lift_ear_landmarks(det, cam, layer, vertices=mesh.vertices)
    true3d = layer.landmarks.subset(ear_names(side)).positions(mesh.vertices)
    assert np.linalg.norm(lifted.points[k] - true3d, axis=1).mean() < 6.0


def test_default_network_on_held_out_frl_people(frl_dir):
    """The default network on the 20 FRL people it was not fine-tuned on (the protocol of
    benchmarks/ears.py --frl): measured 2026-12-17 0.044 / 0.040 outer-eye-corner
    distances (subject's left / right ear) against 0.092 / 0.088 for the synthetic-only
    network."""
    from headrecon.ears import crop_from_points
    from headrecon.ears.train import frl_ear_points, frl_split, read_tem

    _, test = frl_split(frl_dir)
    nets = {n: EarLandmarker(n) for n in ("default", "synthetic")}
    errs = {n: [] for n in nets}
    for person in test:
        img, ears = frl_ear_points(frl_dir, person)
        pts = read_tem(frl_dir / "neutral_front" / f"{person}_03.tem")
        iod = np.linalg.norm(pts[18] - pts[27])
        for name, net in nets.items():
            for k, side in enumerate(("left", "right")):
                crop = crop_from_points(ears[k], side, shift=(0.1, -0.1), scale=1.15)
                for _ in range(2):
                    pred = crop.to_image(net(crop.warp(img)[None])[0])
                    crop = crop_from_points(pred, side)
                errs[name].append(np.linalg.norm(pred[:10] - ears[k, :10], axis=1).mean() / iod)
    default, synthetic = np.mean(errs["default"]), np.mean(errs["synthetic"])
    assert default < 0.055, default
    assert default < 0.7 * synthetic, (default, synthetic)
