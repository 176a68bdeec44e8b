"""Tiling renders into one picture: contact sheets and turntables."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..camera import Camera, distance_to_fit
from ..errors import InvalidInputError
from ..mesh import Mesh

__all__ = ["contact_sheet", "save_png", "turntable", "frame_mesh", "model_variation_sheet",
           "annotation_sheet", "REGION_COLORS"]

#: sRGB colours of the standard regions on :func:`annotation_sheet` (later wins).
REGION_COLORS = {"cranium": (0.62, 0.70, 0.86), "neck": (0.70, 0.86, 0.66),
                 "face": (0.93, 0.80, 0.62), "face_inner": (0.96, 0.66, 0.52),
                 "ears": (0.86, 0.62, 0.86)}


def contact_sheet(
    images: Sequence[np.ndarray],
    labels: Sequence[str] | None = None,
    *,
    columns: int | None = None,
    pad: int = 4,
    background: int = 255,
) -> np.ndarray:
    """Tile images row by row into one (H, W, 3) uint8 picture, labels under each tile.

    Args:
        images: (h, w, 3) or (h, w) uint8 arrays (sizes may differ; tiles take the largest).
        labels: one string per image, or None.
        columns: tiles per row (default: about square).
    """
    from PIL import Image, ImageDraw, ImageFont

    if not images:
        raise InvalidInputError("images: expected at least one image")
    if labels is not None and len(labels) != len(images):
        raise InvalidInputError(f"labels: expected {len(images)} labels, got {len(labels)}")
    ims = []
    for k, im in enumerate(images):
        a = np.asarray(im)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        if a.ndim != 3 or a.shape[2] not in (3, 4) or a.dtype != np.uint8:
            raise InvalidInputError(
                f"images[{k}]: expected (h, w, 3) uint8, got {a.shape} {a.dtype}"
            )
        ims.append(a[..., :3])
    n = len(ims)
    cols = columns or math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    th = max(a.shape[0] for a in ims)
    tw = max(a.shape[1] for a in ims)
    font = ImageFont.load_default()
    lh = 14 if labels is not None else 0
    sheet = Image.new(
        "RGB", (cols * (tw + pad) + pad, rows * (th + lh + pad) + pad), (background,) * 3
    )
    draw = ImageDraw.Draw(sheet)
    for k, a in enumerate(ims):
        r, c = divmod(k, cols)
        x, y = pad + c * (tw + pad), pad + r * (th + lh + pad)
        sheet.paste(Image.fromarray(a), (x, y))
        if labels is not None:
            draw.text((x + 2, y + th + 1), str(labels[k]), fill=(0, 0, 0), font=font)
    return np.asarray(sheet)


def save_png(path: str | os.PathLike[str], image: np.ndarray) -> Path:
    """Write an (H, W, 3) or (H, W) uint8 image as PNG, atomically."""
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3):
        raise InvalidInputError(f"image: expected (H, W[, 3]) uint8, got {a.shape} {a.dtype}")
    with atomic_path(path, suffix=".png") as tmp:
        Image.fromarray(a).save(tmp, format="PNG")
    return Path(path)


def frame_mesh(
    vertices: np.ndarray,
    yaw_deg: float,
    pitch_deg: float = 0.0,
    *,
    width: int,
    height: int,
    focal_px: float | None = None,
    distance_mm: float | None = None,
    fill: float = 0.85,
    target: Sequence[float] | None = None,
) -> Camera:
    """An orbit camera (:meth:`Camera.orbit`, model frame y up, z forward) around the
    centre of the vertices' bounding box, far enough that their bounding sphere fills
    ``fill`` of the smaller image side (unless ``distance_mm`` is given). The focal length
    defaults to ``1.5 · max(W, H)`` (a moderate telephoto, like a portrait lens)."""
    v = np.asarray(vertices, dtype=np.float64)
    centre = (v.max(0) + v.min(0)) / 2 if target is None else np.asarray(target, float)
    f = 1.5 * max(width, height) if focal_px is None else float(focal_px)
    if distance_mm is None:
        radius = float(np.linalg.norm(v - centre, axis=1).max())
        distance_mm = distance_to_fit(radius, f, min(width, height), fill)
    return Camera.orbit(yaw_deg, pitch_deg, distance_mm, centre, f, width, height)


def turntable(
    mesh: Mesh,
    yaws: Sequence[float] = (-90, -45, 0, 45, 90),
    *,
    pitch_deg: float = 0.0,
    width: int = 256,
    height: int = 256,
    renderer=None,
    labels: bool = True,
    columns: int | None = None,
    **render_kwargs,
) -> np.ndarray:
    """A contact sheet of ``mesh`` seen at each yaw (degrees, sign as in
    :meth:`Camera.orbit`), one framing for all views. ``render_kwargs`` go to
    :meth:`Renderer.render`."""
    from .renderer import Renderer

    own = renderer is None
    r = Renderer(width, height) if own else renderer
    try:
        cam0 = frame_mesh(mesh.vertices, 0.0, pitch_deg, width=width, height=height)
        centre = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2
        dist = float(np.linalg.norm(cam0.center - centre))
        ims = [
            r.render(
                mesh,
                frame_mesh(mesh.vertices, y, pitch_deg, width=width, height=height,
                           distance_mm=dist),
                **render_kwargs,
            ).color
            for y in yaws
        ]
    finally:
        if own:
            r.close()
    names = [f"yaw {y:+g}" for y in yaws] if labels else None
    return contact_sheet(ims, names, columns=columns or len(ims))


def model_variation_sheet(
    model,
    *,
    components: int = 3,
    sigma: float = 3.0,
    yaws: Sequence[float] = (0.0,),
    width: int = 256,
    height: int = 256,
    color: Sequence[float] = (0.78, 0.60, 0.48),
    renderer=None,
) -> np.ndarray:
    """The mean and ±``sigma`` standard deviations of the first identity components, as
    in the paper's Fig. 1: one row per component, columns ``-σ, mean, +σ`` for each yaw
    in ``yaws`` (e.g. ``(0, 90)`` for frontal and profile). One camera framing (from the
    mean) for every tile, so sizes compare.

    Args:
        model: a :class:`headrecon.model.Model`.

    Returns:
        (H, W, 3) uint8 contact sheet.
    """
    from .renderer import Renderer

    k_max = model.shape.n_components
    if not 1 <= components <= k_max:
        raise InvalidInputError(f"components: expected 1..{k_max}, got {components}")
    if not sigma > 0:
        raise InvalidInputError(f"sigma: expected > 0, got {sigma}")
    template = model.template
    mean = template.vertices
    own = renderer is None
    r = Renderer(width, height) if own else renderer
    images, labels = [], []
    try:
        cams = {y: frame_mesh(mean, y, width=width, height=height) for y in yaws}
        mean_ims = {y: r.render(template, cams[y], color=color).color for y in yaws}
        for k in range(components):
            for y in yaws:
                for s in (-sigma, 0.0, sigma):
                    if s == 0.0:
                        images.append(mean_ims[y])
                    else:
                        c = np.zeros(k_max)
                        c[k] = s
                        mesh = template.with_vertices(model.shape.instance(c))
                        images.append(r.render(mesh, cams[y], color=color).color)
                    labels.append(f"PC{k + 1} {s:+g} sd" if s else f"PC{k + 1} mean")
    finally:
        if own:
            r.close()
    return contact_sheet(images, labels, columns=3 * len(yaws))


def annotation_sheet(
    model,
    *,
    yaws: Sequence[float] = (0.0, 45.0, 90.0, -90.0),
    pitches: Sequence[float] = (0.0,),
    size: int = 384,
    renderer=None,
) -> np.ndarray:
    """The model's mean from several views with its regions as colours
    (:data:`REGION_COLORS`; grey: no region) and its landmarks as dots (iBUG red, ears
    blue; only those the view shows), for a person to check a ``models prepare``.

    Args:
        model: a :class:`headrecon.Model`.
        yaws, pitches: views, degrees (:meth:`Camera.orbit`), every yaw at every pitch.
        size: tile size, pixels.

    Returns:
        (H, W, 3) uint8 contact sheet, one labelled tile per view.
    """
    from PIL import Image, ImageDraw

    from .renderer import Renderer, visible_points

    mesh = model.template
    colors = np.full((mesh.n_vertices, 3), 0.75)
    for name, c in REGION_COLORS.items():
        if name in model.regions:
            colors[model.regions[name]] = c
    mesh = Mesh(mesh.vertices, mesh.faces, colors=colors)
    pts = model.landmarks.positions(mesh.vertices)
    names = model.landmarks.names
    own = renderer is None
    r = Renderer(size, size) if own else renderer
    tiles, labels = [], []
    try:
        cam0 = frame_mesh(mesh.vertices, 0.0, 0.0, width=size, height=size)
        centre = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2
        dist = float(np.linalg.norm(cam0.center - centre))
        for pitch in pitches:
            for yaw in yaws:
                cam = frame_mesh(mesh.vertices, yaw, pitch, width=size, height=size,
                                 distance_mm=dist)
                res = r.render(mesh, cam, cull_back_faces=False)
                im = Image.fromarray(res.color)
                draw = ImageDraw.Draw(im)
                if len(pts):
                    vis = visible_points(pts, None, cam, res.depth_mm, tol_mm=3.0)
                    pix, _ = cam.project(pts)
                    rad = max(2, size // 160)
                    for (x, y), n, v in zip(np.asarray(pix), names, vis, strict=True):
                        if v:
                            fill = (40, 70, 220) if n.startswith("ear_") else (220, 30, 30)
                            draw.ellipse([x - rad, y - rad, x + rad, y + rad], fill=fill)
                tiles.append(np.asarray(im))
                labels.append(f"yaw {yaw:+g} pitch {pitch:+g}")
    finally:
        if own:
            r.close()
    return contact_sheet(tiles, labels, columns=len(yaws))
