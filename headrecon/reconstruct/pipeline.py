"""Full head from one image (paper Sec. 5): detect → fit → ears → regress.

1. Detect the face and its iBUG-68 landmarks (:mod:`headrecon.landmarks2d`).
2. Fit the head model (identity + expressions, pose, focal, light) to the photo by
   analysis-by-synthesis (:mod:`headrecon.fitting`); only the face drives the fit.
3. Find the ear landmarks where the fitted head's ears project, lift the visible ear to
   3D with the fitted camera and depth, and mirror it for the occluded ear
   (:mod:`headrecon.ears`).
4. Regress the whole head from the fitted inner face and the ear points
   (:class:`~headrecon.reconstruct.regressor.HeadRegressor`), neutral; the fitted
   expression is added back for the expressive head.

If no ear is visible, the regression falls back to the fitted model's own ear landmarks
(the result says so).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from ..mesh import Mesh
from ..model import Model
from .regressor import HeadRegressor, RegressorConfig, cached_regressor, fit_regressor

__all__ = ["Reconstruction", "reconstruct"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """A full head reconstructed from one photo.

    Attributes:
        head: the predicted head, neutral (the model's template), mm, model frame.
        head_expression: the same with the fitted expression.
        fitted: the fitted mesh (the model's own estimate before regression).
        camera: the fitted camera (model frame = world).
        identity: (K,) predicted head coefficients; ``fitted_identity`` the fit's own.
        expression: name -> fitted weight.
        std_mm: (V,) per-vertex uncertainty of the regression (conditional Gaussian).
        ear_source: ``"lifted-left"``, ``"lifted-right"`` (the other mirrored) or
            ``"model"`` (no ear visible: the fitted model's ear landmarks).
        timings: stage -> seconds.
    """

    head: Mesh
    head_expression: Mesh
    fitted: Mesh
    camera: Camera
    identity: np.ndarray
    fitted_identity: np.ndarray
    expression: dict
    std_mm: np.ndarray
    ear_source: str
    timings: dict

    def parameters(self) -> dict:
        return {
            "identity": self.identity.tolist(),
            "fitted_identity": self.fitted_identity.tolist(),
            "expression": self.expression,
            "camera": self.camera.to_dict(),
            "ear_source": self.ear_source,
            "timings_s": self.timings,
        }


def reconstruct(
    image: np.ndarray | str | os.PathLike[str],
    model: Model | str = "synthetic-head",
    *,
    regressor: HeadRegressor | None = None,
    fit_config=None,
    cache: str | os.PathLike[str] | None = None,
    generator=None,
    name: str | None = None,
    ears: str = "lifted",
    ear_config=None,
    device: str | None = None,
) -> Reconstruction:
    """Reconstruct the full head in ``image`` (a path or an (H, W, 3) uint8 RGB array).

    Args:
        model: a :class:`~headrecon.model.Model` with ear landmarks (``ear_*``) and an
            inner-face region, or a spec for :func:`headrecon.io.resolve_model`.
        regressor: a fitted regressor for ``model`` (when ``None``: from the cache, or
            built there on first use — 10,000 synthesised heads, a few seconds).
        generator: draws the regressor's heads (bypasses the cache).
        ears: ``"lifted"`` — detect the ear landmarks in the photo and lift them
            (:func:`headrecon.ears.ear_landmarks`, settings ``ear_config``); ``"fitted"`` —
            skip the ear step and regress from the fitted model's own ear landmarks (an
            ablation: on synthetic renders the lifted ears were not closer to the truth
            than the fitted ones, see docs/reconstruction.md).
        device: torch device of the fit (default: the CPU); the regression stays in numpy.
    """
    from ..ears import NoVisibleEarError, ear_landmarks
    from ..fitting import fit_image

    if ears not in ("lifted", "fitted"):
        from ..errors import InvalidInputError

        raise InvalidInputError(f"ears: expected 'lifted' or 'fitted', got {ears!r}")
    timings: dict[str, float] = {}
    t = time.perf_counter()
    if isinstance(image, str | os.PathLike):
        from ..landmarks2d import load_image

        name = name or os.fspath(image)
        image = load_image(image)
    name = name or "image"
    if not isinstance(model, Model):
        from ..io import resolve_model

        model = resolve_model(model, cache)
    timings["load"] = time.perf_counter() - t

    t = time.perf_counter()
    if regressor is None:
        regressor = (cached_regressor(model, RegressorConfig(), cache) if generator is None
                     else fit_regressor(model, RegressorConfig(), generator))
    timings["regressor"] = time.perf_counter() - t

    fit_model = model
    if device is not None:
        from ..morphable import MorphableModel

        fit_model = MorphableModel(model).to(device)
    fitted = fit_image(image, fit_model, config=fit_config, cache=cache, name=name)
    timings.update(fitted.seconds)
    res = fitted.result
    params = res.parameters(0)
    ident = np.asarray(params["identity"], dtype=np.float64)
    expr = {k: float(v) for k, v in params["expression"].items()}
    camera = res.cameras[0]
    neutral = model.shape.instance(ident)

    t = time.perf_counter()
    lifted = None
    if ears == "lifted":
        try:
            kw = {} if ear_config is None else {"config": ear_config}
            _, lifted = ear_landmarks(image, res, model, **kw)
        except NoVisibleEarError:
            log.warning("%s: no ear visible; regressing from the fitted model's ears", name)
    if lifted is not None:
        by_name = {n: p for side in range(2)
                   for n, p in zip(lifted.names[side], lifted.points[side], strict=True)}
        ear_points = np.stack([by_name[n] for n in regressor.ears.names])
        ear_source = f"lifted-{lifted.visible_ear}"
    else:
        ear_points = regressor.ears.positions(neutral)
        ear_source = "model"
    timings["ears"] = time.perf_counter() - t

    t = time.perf_counter()
    pred = regressor.predict(neutral[regressor.face_ids], ear_points, method="gaussian")
    head = model.mesh(pred.vertices)
    with_expr = pred.vertices
    if model.expressions is not None and expr:
        w = np.array([expr.get(n, 0.0) for n in model.expression_names])
        with_expr = model.expressions.apply(pred.vertices, w)
    timings["regress"] = time.perf_counter() - t
    return Reconstruction(
        head=head,
        head_expression=model.mesh(with_expr),
        fitted=model.mesh(res.vertices[0]),
        camera=camera,
        identity=pred.coefficients,
        fitted_identity=ident,
        expression=expr,
        std_mm=pred.std_mm,
        ear_source=ear_source,
        timings=timings,
    )
