"""Rendered training crops for the ear-landmark network (:mod:`headrecon.ears.train`).

Per head, a random identity of a morphable model
(``c ~ N(0, I)``) whose template carries ``ear_left_NN`` / ``ear_right_NN``; per view, a
random ear (subject's left or right), a random head pose that shows it (|yaw| from −10° to
95° towards that ear, pitch ±25°, roll ±20°), distance 0.4–1.2 m and a focal length that
makes the ear 45–170 px tall, random lighting (:meth:`.Lighting.random`),
a random skin tone with per-vertex blotchiness, and a random background (flat colour,
gradient, smoothed noise or stripes) composited under the render's mask. The crop is
placed from the true ear points (:func:`headrecon.ears.crop.crop_from_points`) with
jitter (centre ±15 % of the side, side ×0.8–1.3, ±12° rotation), so the network learns to
recover the points from a misplaced crop; left ears are mirrored.

The settings are :class:`headrecon.ears.train.RenderConfig` (its jitter fields are shared
with the FRL crops of :func:`headrecon.ears.train.frl_ear_crops`). Everything is seeded by
one ``torch.Generator``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import torch

from ..camera import Camera, axis_angle_to_matrix
from ..ears.crop import crop_from_points
from ..ears.definitions import ear_names
from ..ears.train import EarCropSet, RenderConfig
from ..errors import InvalidInputError
from ..mesh import Mesh
from ..rng import uniform
from .renderer import Lighting, Renderer
from .skin import sample_skin_tone, skin_colors

__all__ = ["render_ear_crops_iter", "render_ear_crops", "random_background"]


def random_background(h: int, w: int, g: torch.Generator) -> np.ndarray:
    """(H, W, 3) float [0, 1] random background."""
    import cv2

    kind = int(uniform((1,), g)[0] * 4)
    col = uniform((3,), g)
    if kind == 0:
        return np.broadcast_to(col, (h, w, 3)).copy()
    if kind == 1:
        col2 = uniform((3,), g)
        ang = uniform((1,), g)[0] * 2 * np.pi
        yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
        t = (np.cos(ang) * xx + np.sin(ang) * yy)
        t = (t - t.min()) / max(t.max() - t.min(), 1e-6)
        return (1 - t)[..., None] * col + t[..., None] * col2
    if kind == 2:
        k = int(3 + uniform((1,), g)[0] * 30) | 1
        noise = torch.rand((h, w, 3), generator=g).numpy().astype(np.float32)
        noise = cv2.GaussianBlur(noise, (k, k), 0)
        noise = (noise - noise.min()) / max(float(noise.max() - noise.min()), 1e-6)
        return 0.5 * col + 0.5 * noise
    period = 4 + uniform((1,), g)[0] * 40
    ang = uniform((1,), g)[0] * np.pi
    yy, xx = np.mgrid[0:h, 0:w]
    t = 0.5 + 0.5 * np.sin((np.cos(ang) * xx + np.sin(ang) * yy) * 2 * np.pi / period)
    return t[..., None] * col + (1 - t[..., None]) * uniform((3,), g)


def render_ear_crops_iter(
    model,
    n_heads: int,
    generator: torch.Generator,
    config: RenderConfig | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray, str, float]]:
    """Yield ``(crop (S, S) uint8, points (20, 2) crop px, side, yaw_deg)`` per view.

    Args:
        model: a :class:`~headrecon.model.Model` with ``ear_left_01..20`` and
            ``ear_right_01..20`` landmarks; its ``skin`` region, when present, is the mesh
            that is rendered.
        n_heads: random identities; each gives ``config.views_per_head`` views.
        generator: seeds identities, poses, lighting, skin and backgrounds.
        config: the settings (default ``RenderConfig()``).
    """
    config = RenderConfig() if config is None else config
    names = {s: ear_names(s) for s in ("left", "right")}
    for s in names.values():
        missing = [n for n in s if n not in model.landmarks]
        if missing:
            raise InvalidInputError(f"model: expected ear landmarks, missing {missing[:3]}…")
    lms = {s: model.landmarks.subset(names[s]) for s in names}
    skin = model.regions.get("skin")
    size = config.image_size
    with Renderer(size, size) as r:
        for _ in range(n_heads):
            c = torch.randn(model.shape.n_components, generator=generator,
                            dtype=torch.float64).numpy() * config.identity_scale
            verts = model.shape.instance(c)
            full = Mesh(verts, model.shape.faces)
            if skin is not None:
                mesh, ids = full.submesh(skin)
                lookup = np.full(len(verts), -1)
                lookup[ids] = np.arange(len(ids))
            else:
                mesh = full
            tone = sample_skin_tone(generator)
            mesh = mesh.with_colors(skin_colors(mesh.n_vertices, tone, generator, variation=0.04))
            centre = verts.mean(0)
            for _ in range(config.views_per_head):
                u = uniform((10,), generator)
                side = "left" if u[0] < 0.5 else "right"
                ear3 = lms[side].positions(verts)
                ear_c = ear3.mean(0)
                lo, hi = config.yaw_range_deg
                yaw = lo + (hi - lo) * u[1]
                yaw = yaw if side == "right" else -yaw
                pitch = (2 * u[2] - 1) * config.pitch_max_deg
                roll = (2 * u[3] - 1) * config.roll_max_deg
                d = config.distance_mm[0] + (config.distance_mm[1] - config.distance_mm[0]) * u[4]
                ear_h = float(np.linalg.norm(ear3[0] - ear3[4]))
                hpx = config.ear_height_px[0] + (config.ear_height_px[1]
                                                 - config.ear_height_px[0]) * u[5]
                f = hpx * d / max(ear_h, 1.0)
                cam = Camera.orbit(yaw, pitch, d, target=centre, focal_px=f,
                                   width=size, height=size)
                # re-aim at the ear (pure rotation about the camera centre), then roll
                look = Camera.look_at(cam.center, ear_c, -cam.R[1], focal_px=f,
                                      width=size, height=size)
                rz = np.asarray(axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(roll)])))
                cam = look.with_pose(rz @ look.R, rz @ look.t)
                res = r.render(mesh, cam, lighting=Lighting.random(generator),
                               background=(0.0, 0.0, 0.0))
                bg = random_background(size, size, generator)
                img = np.where(res.mask[..., None], res.color / 255.0, bg)
                img = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
                pix = cam.project(ear3).pixels
                crop = crop_from_points(
                    pix, side,
                    shift=tuple(np.clip((u[6:8] - 0.5) * 2 * config.shift_max,
                                        -config.shift_max, config.shift_max)),
                    scale=config.scale_range[0] + (config.scale_range[1]
                                                   - config.scale_range[0]) * u[8],
                    rotation_deg=(2 * u[9] - 1) * config.rotation_max_deg,
                )
                grey = np.clip(np.rint(crop.warp(img) * 255), 0, 255).astype(np.uint8)
                yield grey, crop.to_crop(pix).astype(np.float32), side, float(yaw)


def render_ear_crops(model, n_heads: int, generator: torch.Generator,
                     config: RenderConfig | None = None) -> EarCropSet:
    """All of :func:`render_ear_crops_iter` as one :class:`EarCropSet`."""
    crops, pts, sides, yaws = [], [], [], []
    for c, p, s, y in render_ear_crops_iter(model, n_heads, generator, config):
        crops.append(c)
        pts.append(p)
        sides.append(s)
        yaws.append(y)
    return EarCropSet(np.stack(crops), np.stack(pts), tuple(sides), np.array(yaws))
