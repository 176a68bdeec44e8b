"""Offscreen rendering (a leaf: the core never imports it).

pyrender with EGL by default, OSMesa as fallback (see :mod:`headrecon._opengl`); every
image follows the camera convention of :mod:`headrecon.camera`.
"""

from .dataset import (
    Frame,
    HeadSample,
    RenderConfig,
    mesh_samples,
    model_samples,
    parse_expressions,
    render_frames_iter,
)
from .head_views import render_head_images, render_test_views
from .renderer import (
    DEFAULT_LIGHTING,
    VISIBILITY_TOL_MM,
    DirectionalLight,
    Lighting,
    Renderer,
    RenderResult,
    render,
    visible_points,
)
from .sheet import (
    annotation_sheet,
    contact_sheet,
    frame_mesh,
    model_variation_sheet,
    save_png,
    turntable,
)
from .skin import SKIN_TONES, sample_skin_tone, skin_colors

__all__ = [
    "DEFAULT_LIGHTING",
    "VISIBILITY_TOL_MM",
    "DirectionalLight",
    "Frame",
    "HeadSample",
    "RenderConfig",
    "mesh_samples",
    "model_samples",
    "model_variation_sheet",
    "annotation_sheet",
    "parse_expressions",
    "render_frames_iter",
    "render_head_images",
    "render_test_views",
    "Lighting",
    "Renderer",
    "RenderResult",
    "SKIN_TONES",
    "contact_sheet",
    "frame_mesh",
    "render",
    "sample_skin_tone",
    "save_png",
    "skin_colors",
    "turntable",
    "visible_points",
]
