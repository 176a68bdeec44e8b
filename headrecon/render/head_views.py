"""Renders of the test heads of a head-reconstruction evaluation.

:func:`render_test_views` draws the views that
:func:`headrecon.evaluation.reconstruction.evaluate_reconstruction` scores (paper Sec. 5:
test heads rendered at yaws from -20° to 20°). It lives here, in the rendering leaf, so
that the evaluation core never imports the renderer.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from ..evaluation.reconstruction import HeadTestSet, TestView, view_yaws
from ..rng import make_generator
from .renderer import Lighting, Renderer
from .sheet import frame_mesh
from .skin import face_feature_colors, sample_skin_tone, skin_colors

__all__ = ["render_head_images", "render_test_views"]


def render_test_views(
    tests: HeadTestSet,
    yaws: Sequence[float] = (-20.0, -10.0, 0.0, 10.0, 20.0),
    *,
    all_yaws: bool = False,
    size: int = 640,
    seed: int = 0,
    paint_features: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> list[TestView]:
    """Render the test heads with pyrender: skin tone and lighting drawn per view from
    ``seed``, the head filling 70 % of a ``size``² image, yaw around the y-axis.

    ``paint_features`` draws brows, eyes and lips on the skin at the heads' iBUG
    landmarks (:func:`headrecon.render.skin.face_feature_colors`), as the texture of a
    real scan would show them: an untextured synthetic face defeats the face detector
    on some views (3 of 30 in a test), a painted one did not (30 of 30)."""
    g = make_generator(seed)
    pairs = view_yaws(len(tests), yaws, all_yaws)
    views = []
    with Renderer(size, size) as r:
        for k, (i, yaw) in enumerate(pairs):
            mesh = tests.meshes[i]
            skin = sample_skin_tone(g)
            light = Lighting.random(g)
            cam = frame_mesh(mesh.vertices, yaw, 0.0, width=size, height=size, fill=0.7)
            colors = skin_colors(mesh.n_vertices, skin)
            if paint_features:
                colors = face_feature_colors(mesh.vertices, tests.landmarks, colors)
            res = r.render(mesh.with_colors(colors), cam, lighting=light,
                           background=(0.92, 0.93, 0.95))
            views.append(TestView(i, yaw, res.color, cam))
            if progress is not None:
                progress(k + 1, len(pairs))
    return views


def render_head_images(meshes: Sequence, landmarks, yaws: Sequence[float], *, size: int = 640,
                       seed: int = 0) -> list:
    """(size, size, 3) uint8 images of ``meshes`` (one template, mm, model frame; its
    ``landmarks`` place the painted features), one view each at yaw ``yaws[i % len(yaws)]``,
    rendered as :func:`render_test_views` renders them: the renderer the noise calibration
    (:func:`headrecon.reconstruct.calibrate.calibrate_noise`) is given."""
    tests = HeadTestSet(meshes=tuple(meshes), landmarks=landmarks, regions={},
                        names=tuple(f"head{i}" for i in range(len(meshes))), source="")
    return [v.image for v in render_test_views(tests, yaws, size=size, seed=seed)]
