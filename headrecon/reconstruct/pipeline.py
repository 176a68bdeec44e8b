"""Full head from one image (paper Sec. 5): detect → fit → ears → regress.

1. Detect the face and its iBUG-68 landmarks (:mod:`headrecon.landmarks2d`).
2. Fit the head model (identity + expressions, pose, focal, light) to the photo by
   analysis-by-synthesis (:mod:`headrecon.fitting`); only the face drives the fit.
3. Find the ear landmarks where the fitted head's ears project, fit once more with the
   visible ear's detected points added (:mod:`.observe`), lift the visible ear to 3D with
   that fit's camera and depth, and mirror it for the occluded ear (:mod:`headrecon.ears`).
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
from .noise import observation_key
from .observe import EAR_REFIT_SIGMA, fit_face_and_ears
from .regressor import HeadRegressor, RegressorConfig, cached_regressor, fit_regressor

__all__ = ["Reconstruction", "reconstruct", "check_reconstruct_model"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """A full head reconstructed from one photo.

    Attributes:
        head: the predicted head, neutral (the model's template), mm, model frame.
        head_expression: the same with the fitted expression.
        fitted: the fitted mesh (the model's own estimate before regression).
        camera: the fitted camera (model frame = world).
        identity: (K,) predicted head coefficients (standard-normal units);
            ``fitted_identity`` (K,) the fit's own.
        expression: (E,) fitted expression weights, in ``expression_names`` order (the
            model's expressions; E = 0 for a model without expressions).
        expression_names: E names.
        std_mm: (V,) per-vertex uncertainty of the regression, mm (root of the trace of
            each vertex's covariance; calibrated on renders when the regressor carries an
            observation-noise calibration, see :mod:`headrecon.reconstruct.noise`).
        ear_source: ``"lifted-left"``, ``"lifted-right"`` (the other mirrored) or
            ``"model"`` (no ear visible: the fitted model's ear landmarks).
        timings: stage -> seconds.
        method: the regression map used (:attr:`HeadPrediction.method`: ``"noisy"``,
            ``"gaussian"``, ``"ridge"`` or ``"lstsq"``).
        observation: for ``"noisy"`` the observation conditioned on (``"lifted"``,
            ``"fitted"`` or ``"lifted+fitted"``), else ``""``.
        radius_mm: for ``"noisy"``, (V, 2) radii of the balls around each vertex that
            hold the true vertex with 68.3 % (1σ) and 95.4 % (2σ) probability under the
            calibrated 3x3 covariance, mm (the distance reading of the uncertainty:
            ``std_mm`` read as an isotropic std under-covers at 2σ); else ``None``.
        artifacts: the stored artifacts the reconstruction used (``Artifact.to_dict()``:
            the fit's dense map, the regressor, its noise calibration), listed in
            ``parameters.json``.
    """

    head: Mesh
    head_expression: Mesh
    fitted: Mesh
    camera: Camera
    identity: np.ndarray
    fitted_identity: np.ndarray
    expression: np.ndarray
    expression_names: tuple[str, ...]
    std_mm: np.ndarray
    ear_source: str
    timings: dict
    method: str = ""
    observation: str = ""
    radius_mm: np.ndarray | None = None
    artifacts: tuple = ()

    @property
    def uncertainty(self) -> str:
        """``"calibrated"`` when ``std_mm`` includes a measured observation noise (method
        ``"noisy"``), else ``"uncalibrated"`` (the noise-free conditional's σ, which
        under-states the error)."""
        return "calibrated" if self.method == "noisy" else "uncalibrated"

    @property
    def dense_map(self) -> str:
        """``"refined"``, ``"initial"`` (the unrefined NICP map, asked for with
        ``allow_initial_map``) or ``""`` (the fit used no dense map: iBUG-68)."""
        kinds = {a.get("kind") for a in self.artifacts}
        return ("refined" if "dense-map" in kinds else
                "initial" if "dense-map-initial" in kinds else "")

    def parameters(self) -> dict:
        """JSON-friendly parameters (the only place the arrays become lists)."""
        return {
            "identity": self.identity.tolist(),
            "fitted_identity": self.fitted_identity.tolist(),
            "expression": dict(zip(self.expression_names, self.expression.tolist(),
                                   strict=True)),
            "camera": self.camera.to_dict(),
            "ear_source": self.ear_source,
            "regression": {"method": self.method, "observation": self.observation},
            "uncertainty": self.uncertainty,
            "dense_map": self.dense_map,
            "artifacts": [dict(a) for a in self.artifacts],
            "timings_s": self.timings,
        }


def reconstruct(
    image: np.ndarray | str | os.PathLike[str],
    model: Model,
    *,
    regressor: HeadRegressor | None = None,
    fit_config=None,
    cache: str | os.PathLike[str] | None = None,
    generator=None,
    name: str | None = None,
    ears: str = "lifted",
    ear_config=None,
    landmarks: str | None = None,
    landmarker_config=None,
    device: str | None = None,
    method: str | None = None,
    ear_refit_sigma: float | None = EAR_REFIT_SIGMA,
    uncalibrated: bool = False,
    allow_initial_map: bool = False,
) -> Reconstruction:
    """Reconstruct the full head in ``image`` (a path or an (H, W, 3) uint8 RGB array).

    Args:
        model: a :class:`~headrecon.model.Model` with ear landmarks (``ear_*``) and an
            inner-face region (a name or a path goes through
            :func:`headrecon.io.resolve_model` first: files are read by the io leaf, not
            here).
        regressor: a fitted regressor for ``model`` (when ``None``: from the cache, or
            built there on first use — 10,000 synthesised heads, a few seconds).
        generator: draws the regressor's heads (bypasses the cache).
        landmarks: the fit's landmark scheme, ``"dense"`` or ``"ibug68"`` (default
            :data:`headrecon.fitting.image.DEFAULT_LANDMARKS`; see
            :func:`headrecon.fitting.fit_image`).
        landmarker_config: the face mesh network of the fit's detections
            (:class:`headrecon.landmarks2d.LandmarkerConfig`; default the plain mesh).
        ears: ``"lifted"`` — detect the ear landmarks in the photo and lift them
            (:func:`headrecon.ears.ear_landmarks`, settings ``ear_config``); ``"fitted"`` —
            regress from the fitted model's own ear landmarks, of the same fit (the second
            one, with the detected ear points, as the noise calibration's ``fitted``
            observation measures them; an ablation, see docs/reconstruction.md).
        device: torch device of the fit (default: the CPU); the regression stays in numpy.
        method: the regression map (:meth:`HeadRegressor.predict`): ``"noisy"``,
            ``"gaussian"``, ``"ridge"`` or ``"lstsq"``; default the regressor's
            :attr:`~HeadRegressor.default_method` (``"noisy"`` when it carries an
            observation-noise calibration). ``"noisy"`` without one is refused.
        ear_refit_sigma: when an ear is found, fit again with its detected points at this
            noise (face sizes; :func:`headrecon.reconstruct.observe.fit_face_and_ears`);
            ``None`` or 0: the face-only fit. The shipped noise calibrations were measured
            with the default.
        uncalibrated: regress without a noise calibration when the regressor has none
            (the noise-free conditional; WARNING, and the result's ``uncertainty`` says
            ``"uncalibrated"``). Without it, a regressor with no calibration and no
            explicit noise-free ``method`` stops before the fit.
        allow_initial_map: fit dense landmarks through the unrefined NICP map when the
            model has no refined one (:func:`headrecon.fitting.image.fit_image`).

    Raises:
        MissingArtifactError: no noise calibration (``headrecon models calibrate``) and
            neither ``uncalibrated`` nor a noise-free ``method``; or dense landmarks, no
            refined dense map (``headrecon models dense-map``) and not
            ``allow_initial_map``. Both before the fit.
    """
    from ..errors import InvalidInputError
    from ..fitting.image import DEFAULT_LANDMARKS, check_scheme
    from .regressor import METHODS

    if ears not in ("lifted", "fitted"):
        raise InvalidInputError(f"ears: expected 'lifted' or 'fitted', got {ears!r}")
    if method is not None and method not in METHODS:
        raise InvalidInputError(f"method: expected one of {METHODS}, got {method!r}")
    check_scheme(landmarks or DEFAULT_LANDMARKS)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    if isinstance(image, str | os.PathLike):
        from ..landmarks2d import load_image

        name = name or os.fspath(image)
        image = load_image(image)
    name = name or "image"
    check_reconstruct_model(model, regressor)
    if (landmarks or DEFAULT_LANDMARKS) == "dense":  # a missing map stops before any work
        from ..fitting.dense import dense_map_for_landmarker

        dense_map_for_landmarker(model, landmarker_config, cache_dir=cache,
                                 allow_initial_map=allow_initial_map)
    timings["load"] = time.perf_counter() - t

    t = time.perf_counter()
    if regressor is None:
        regressor = (cached_regressor(model, RegressorConfig(), cache,
                                      detector=observation_key(landmarker_config,
                                                               fit_config))
                     if generator is None
                     else fit_regressor(model, RegressorConfig(), generator))
    timings["regressor"] = time.perf_counter() - t
    if regressor.noise is None and (method == "noisy" or (method is None and not uncalibrated)):
        from .noise import missing_noise_error

        raise missing_noise_error(model, RegressorConfig() if generator is None else None,
                                  observation_key(landmarker_config, fit_config))

    fit_model = model
    if device is not None:
        from ..morphable import MorphableModel

        fit_model = MorphableModel(model).to(device)
    t = time.perf_counter()
    obs = fit_face_and_ears(image, model, fit_model=fit_model, fit_config=fit_config,
                            landmarks=landmarks or DEFAULT_LANDMARKS,
                            landmarker_config=landmarker_config, cache=cache, name=name,
                            ear_config=ear_config, refit_sigma=ear_refit_sigma,
                            allow_initial_map=allow_initial_map)
    fitted = obs.fit
    lifted = obs.lifted if ears == "lifted" else None
    timings.update(fitted.seconds)
    timings["ears"] = (time.perf_counter() - t) - sum(fitted.seconds.values())
    res = fitted.result
    ident = np.asarray(res.identity[0], dtype=np.float64)            # (K,)
    expr = _model_order(np.asarray(res.expression[0], dtype=np.float64),
                        tuple(res.expression_names), model.expression_names)  # (E,)
    camera = res.cameras[0]
    neutral = model.shape.instance(ident)

    if lifted is not None:
        # (2, 20, 3) -> the regressor's ear order, by one index array
        row = {n: i for i, n in enumerate(np.asarray(lifted.names).reshape(-1))}
        order = np.array([row[n] for n in regressor.ears.names])
        ear_points = np.asarray(lifted.points).reshape(-1, 3)[order]
        ear_source = f"lifted-{lifted.visible_ear}"
    else:
        ear_points = regressor.ears.positions(neutral)
        ear_source = "model"

    t = time.perf_counter()
    # The regressor's default method: with a noise calibration, the conditional with the
    # measured input noise of this ear source (the model's ears as a second observation).
    pred = regressor.predict(neutral[regressor.face_ids], ear_points, method=method,
                             ears="lifted" if lifted is not None else "fitted",
                             model_ear_points=regressor.ears.positions(neutral))
    head = model.mesh(pred.vertices)
    with_expr = pred.vertices
    if model.expressions is not None and expr.size:
        with_expr = model.expressions.apply(pred.vertices, expr)
    timings["regress"] = time.perf_counter() - t
    if pred.method != "noisy":
        log.warning("%s: the per-vertex σ of %r is uncalibrated (method %r, no measured "
                    "observation noise), as asked: it under-states the error; "
                    "parameters.json says \"uncertainty\": \"uncalibrated\"",
                    name or "reconstruction", model.info.name, pred.method)
    return Reconstruction(
        head=head,
        head_expression=model.mesh(with_expr),
        fitted=model.mesh(res.vertices[0]),
        camera=camera,
        identity=pred.coefficients,
        fitted_identity=ident,
        expression=expr,
        expression_names=tuple(model.expression_names),
        std_mm=pred.std_mm,
        ear_source=ear_source,
        timings=timings,
        method=pred.method,
        observation=pred.observation,
        radius_mm=pred.radius_mm,
        artifacts=tuple(fitted.artifacts) + tuple(regressor.artifacts),
    )


def check_reconstruct_model(model: Model, regressor: HeadRegressor | None = None,
                            config: RegressorConfig | None = None) -> None:
    """Raise :class:`~headrecon.errors.InvalidInputError` unless ``model`` can be
    reconstructed with: a :class:`~headrecon.model.Model` with the 40 ear landmarks
    (``ear_left_01..20``, ``ear_right_01..20``), the iBUG-68 landmarks the fit needs and
    the regressor's inner-face region (``config.face_region``; not needed when a
    ``regressor`` is given). Cheap: callers run it before any work."""
    from ..ears import ear_names
    from ..errors import InvalidInputError
    from ..landmarks import IBUG68

    if not isinstance(model, Model):
        raise InvalidInputError(
            f"model: expected a headrecon Model (load a name or path with "
            f"headrecon.io.resolve_model), got {type(model).__name__}")
    missing = [n for side in ("left", "right") for n in ear_names(side)
               if n not in model.landmarks]
    if missing:
        raise InvalidInputError(
            f"model {model.info.name!r}: expected ear landmarks ear_left_01..20 and "
            f"ear_right_01..20, missing {len(missing)} ({', '.join(missing[:3])}, ...); add "
            f"them with headrecon.ears.with_ear_landmarks (`headrecon models import "
            f"ict-facekit` does)")
    if any(n not in model.landmarks for n in IBUG68):
        have = sum(n in model.landmarks for n in IBUG68)
        raise InvalidInputError(f"model {model.info.name!r}: expected the 68 iBUG landmarks "
                                f"ibug01..ibug68 for the face fit, got {have}")
    config = RegressorConfig() if config is None else config
    if regressor is None and config.face_region not in model.regions:
        have = ", ".join(sorted(model.regions)) or "none"
        raise InvalidInputError(f"model {model.info.name!r}: expected a "
                                f"{config.face_region!r} region (the inner face the head is "
                                f"regressed from), have {have}")


def _model_order(weights: np.ndarray, names: tuple[str, ...],
                 model_names: tuple[str, ...]) -> np.ndarray:
    """(E_fit,) fitted weights in the fit's order -> (E,) in the model's order (0 where
    the fit had no such expression); the identity map when the orders agree."""
    model_names = tuple(model_names)
    if names == model_names:
        return weights
    pos = {n: i for i, n in enumerate(names)}
    idx = np.array([pos.get(n, -1) for n in model_names], dtype=np.int64)
    out = np.zeros(len(model_names))
    out[idx >= 0] = weights[idx[idx >= 0]]
    return out
