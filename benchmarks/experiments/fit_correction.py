"""A fit's output corrected by what renders with known geometry show about its errors.

An experiment, measured and not adopted (issue 33 moved it here from
``headrecon.fitting.correction``): ``fit``, ``reconstruct`` and the presets do not use it
(benchmarks/results/fit_renders.md, "A learned correction of the fit's output": learned
on renders unlike the test renders it shifts their pitch; a conditional mean carries the
prior of the renders it was learned on). ``python -m benchmarks fit_renders --correction-renders N``
scores it; its learned maps are stored in the artifact store as kind ``fit-correction``.
It uses only headrecon's public API, like the benchmarks.

The landmark fit of a model to detector points is not the truth plus unbiased noise: on
renders of ICT-FaceKit samples the fitted head's pitch is off by 2.1° (standard deviation
over 750 renders like the benchmark's) and that error is predicted from the fitted
identity and expression themselves (to 0.9°), because the detector's points shift with the
face's shape and expression in ways the per-point noise model does not describe. A fit
correction learns
that relation on calibration renders of the model's own samples
(:mod:`headrecon.render.calibration`, fitted with the same settings and detector by
:func:`correction_data`) and
maps every later fit to the conditional mean of the truth given the fit's output, linear
in features of the output:

    φ = [θ̂, θ̂ sin ψ̂, sin ψ̂, cos ψ̂, sin ϑ̂, 1]
    θ̃ = φ A,        ε̃ = φ C,        R̃ = Exp(−ε̃) R̂

with ``θ̂`` the fitted (identity, expression), ``ψ̂`` / ``ϑ̂`` the fitted head's yaw and
pitch to the camera (:func:`head_angles`), ``ε`` the rotation error ``R̂ R_trueᵀ`` as an
axis-angle in the camera frame, and A, C ridge regressions (the ridge chosen by K-fold
cross-validation over the renders). The translation moves so that the fitted face's
centroid stays where the fit put it in the camera frame; the focal length is kept.

A corrected fit no longer minimises the landmark energy (its projections are moved off
the points, by the bias the renders showed); it is the better estimate of the face and
pose in expectation over faces like the renders'. That holds as far as the photos are
like the calibration renders — docs/fitting.md measures both.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from headrecon.artifacts import ArtifactError, default_store
from headrecon.atomic import atomic_path
from headrecon.camera import Camera, axis_angle_to_matrix, matrix_to_axis_angle
from headrecon.errors import FileFormatError, InvalidInputError
from headrecon.fitting import fit
from headrecon.fitting.image import dense_target
from headrecon.model import Model
from headrecon.morphable import MorphableModel
from headrecon.provenance import source_id_of

__all__ = ["CorrectionData", "FitCorrection", "RIDGES", "CORRECTION_KIND", "build_correction",
           "correction_data", "correction_settings", "find_correction",
           "head_angles", "learn_correction", "load_correction", "save_correction"]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
#: ridge strengths tried by the cross-validation (features are coefficients in standard
#: units and sines, so one scale fits all columns)
RIDGES = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)


def head_angles(R: np.ndarray) -> np.ndarray:
    """(B, 2) yaw and pitch (radians) of heads with cam_from_model rotations ``R`` (B, 3,
    3): the model's +z (out of the face) in the camera frame, ``f = R[:, :, 2]``; yaw =
    atan2(f_x, −f_z) (positive: the nose to the image's right, as
    :meth:`headrecon.camera.Camera.orbit`), pitch = asin(f_y) (positive: tilted down);
    the orbit's own angles when one of them is 0."""
    f = np.asarray(R, dtype=np.float64)[..., :, 2]
    return np.stack([np.arctan2(f[..., 0], -f[..., 2]),
                     np.arcsin(np.clip(f[..., 1], -1.0, 1.0))], -1)


def correction_features(identity: np.ndarray, expression: np.ndarray,
                        R: np.ndarray) -> np.ndarray:
    """(B, F) features φ of fits (module docstring): identity (B, K), expression (B, E),
    cam_from_model rotations (B, 3, 3)."""
    theta = np.concatenate([np.asarray(identity, np.float64),
                            np.asarray(expression, np.float64).reshape(len(identity), -1)], 1)
    yaw, pitch = head_angles(R).T
    sy = np.sin(yaw)[:, None]
    return np.concatenate([theta, theta * sy, sy, np.cos(yaw)[:, None],
                           np.sin(pitch)[:, None], np.ones((len(theta), 1))], 1)


def _rotation_errors(R_fit: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """(N, 3) axis-angle (radians, camera frame) of ``R_fit R_trueᵀ``."""
    import torch

    E = np.einsum("nij,nkj->nik", R_fit, R_true)
    return matrix_to_axis_angle(torch.as_tensor(E)).numpy()


@dataclass(frozen=True, eq=False)
class CorrectionData:
    """Fits of calibration renders with their truth (N renders).

    Attributes:
        identity, expression: (N, K), (N, E) the fits' coefficients.
        rotation: (N, 3, 3) the fits' cam_from_model rotations.
        true_identity, true_expression: (N, K), (N, E) the rendered heads' (the model's
            own samples, so exactly in the fit's span).
        true_rotation: (N, 3, 3) the render cameras' rotations.
    """

    identity: np.ndarray
    expression: np.ndarray
    rotation: np.ndarray
    true_identity: np.ndarray
    true_expression: np.ndarray
    true_rotation: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.identity)
        for name in ("expression", "rotation", "true_identity", "true_expression",
                     "true_rotation"):
            if len(getattr(self, name)) != n:
                raise InvalidInputError(f"CorrectionData.{name}: expected {n} rows, got "
                                        f"{len(getattr(self, name))}")
        if self.identity.shape != self.true_identity.shape:
            raise InvalidInputError(f"CorrectionData: fitted identity {self.identity.shape} "
                                    f"and true {self.true_identity.shape} differ")

    def __len__(self) -> int:
        return len(self.identity)


def _ridge(X: np.ndarray, Y: np.ndarray, lam: float) -> np.ndarray:
    """Ridge solution of Y ≈ X W (the last column of X, the constant, unpenalised)."""
    reg = lam * np.eye(X.shape[1])
    reg[-1, -1] = 0.0
    return np.linalg.solve(X.T @ X + reg, X.T @ Y)


def _cv(X: np.ndarray, Y: np.ndarray, lam: float, folds: np.ndarray) -> np.ndarray:
    """Held-out predictions of every row (K-fold by ``folds``)."""
    out = np.zeros_like(Y)
    for f in np.unique(folds):
        test = folds == f
        out[test] = X[test] @ _ridge(X[~test], Y[~test], lam)
    return out


@dataclass(frozen=True, eq=False)
class FitCorrection:
    """A learned correction of one model's fits (module docstring).

    Attributes:
        model_digest: the fitted model's :meth:`~headrecon.model.Model.digest`.
        fit_key: what the fits were (the noise calibrations' key: the detections' points
            key and the fit settings' :meth:`~headrecon.fitting.FitConfig.key`).
        n_identity: K; expression_names: the E expressions of the features.
        coefficients: (F, K + E) the map A; rotation: (F, 3) the map C.
        ridges: the chosen ridge of A and of C.
        n_renders: calibration renders it was learned on.
        heldout: the cross-validation's figures (what the correction did to renders it
            was not learned on), e.g. ``{"pose_deg": [before, after], "coefficients":
            [before, after]}`` (mean rotation error, RMS metric-weighted coefficient error).
        source: how the renders were made.
    """

    model_digest: str
    fit_key: str
    n_identity: int
    expression_names: tuple[str, ...]
    coefficients: np.ndarray
    rotation: np.ndarray
    ridges: tuple[float, float]
    n_renders: int
    heldout: dict = field(default_factory=dict)
    source: str = ""

    def predict(self, identity: np.ndarray, expression: np.ndarray, R: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corrected (identity (B, K), expression (B, E), rotation (B, 3, 3))."""
        import torch

        identity = np.asarray(identity, np.float64)
        if identity.ndim != 2 or identity.shape[1] != self.n_identity:
            raise InvalidInputError(f"identity: expected (B, {self.n_identity}), got "
                                    f"{identity.shape}")
        phi = correction_features(identity, expression, R)
        theta = phi @ self.coefficients
        eps = phi @ self.rotation
        undo = axis_angle_to_matrix(torch.as_tensor(-eps)).numpy()
        return (theta[:, :self.n_identity], theta[:, self.n_identity:],
                np.einsum("bij,bjk->bik", undo, np.asarray(R, np.float64)))

    def check(self, model, fit_key: str) -> None:
        """Raise :class:`InvalidInputError` unless this correction fits ``model``'s fits
        of key ``fit_key``: its identity modes and expressions (it is found by the
        model's declared source id; ``model_digest`` is a record only)."""
        names = tuple(model.expression_names)
        if (self.n_identity != model.shape.n_components
                or tuple(self.expression_names) != names):
            raise InvalidInputError(f"fit correction: measured for a model of "
                                    f"{self.n_identity} identity modes and expressions "
                                    f"{list(self.expression_names)[:3]}..., got "
                                    f"{model.info.name!r} with {model.shape.n_components} "
                                    f"and {list(names)[:3]}...")
        if self.fit_key != fit_key:
            raise InvalidInputError(f"fit correction: measured on fits {self.fit_key!r}, "
                                    f"these are {fit_key!r}")

    def apply(self, result, model, index_expressions: tuple[str, ...] | None = None):
        """``result`` (a :class:`~headrecon.fitting.FitResult` of ``model``) with its
        identity, expression, rotation and translation corrected and its vertices
        re-evaluated; the landmark targets and projections are the fit's (before the
        correction). Expressions stay in the fit's bounds."""
        import torch

        s = result.state
        if tuple(result.expression_names) != tuple(self.expression_names):
            raise InvalidInputError(f"fit correction: learned for expressions "
                                    f"{list(self.expression_names)[:3]}..., the fit has "
                                    f"{list(result.expression_names)[:3]}...")
        R = np.stack([c.R for c in result.cameras])
        ident, expr, R2 = self.predict(s.identity, s.expression, R)
        bounds = result.config.expression_bounds
        if bounds is not None and expr.size:
            expr = np.clip(expr, *bounds)
        layer = MorphableModel(model, n_identity=self.n_identity,
                               expressions=tuple(result.expression_names) or None,
                               dtype=torch.float64)
        with torch.no_grad():
            v = layer(torch.as_tensor(ident),
                      torch.as_tensor(expr) if expr.size else None).numpy()
        cams, t2 = [], []
        for b, cam in enumerate(result.cameras):
            # the face's centroid stays where the fit put it in the camera frame
            c_old, c_new = result.vertices[b].mean(0), v[b].mean(0)
            t = cam.R @ c_old + cam.t - R2[b] @ c_new
            cams.append(Camera(cam.K, R2[b], t, cam.width, cam.height))
            t2.append(t)
        aa = matrix_to_axis_angle(torch.as_tensor(R2)).numpy()
        state = replace(s, identity=ident, expression=expr, axis_angle=aa,
                        translation=np.stack(t2))
        return replace(result, state=state, cameras=tuple(cams), vertices=v)


def learn_correction(data: CorrectionData, *, model_digest: str, fit_key: str,
                     expression_names: tuple[str, ...], metric: np.ndarray | None = None,
                     folds: int = 5, ridges: tuple[float, ...] = RIDGES,
                     source: str = "") -> FitCorrection:
    """Learn :class:`FitCorrection` from fits with known truth.

    Args:
        metric: (K + E, K + E) the coefficient error's metric for choosing the ridge (e.g.
            ``BᵀB`` of the model's face rows, so that the choice minimises the face's
            vertex error); default the identity.
        folds: cross-validation folds (renders assigned in turn).
    """
    n = len(data)
    if n < 2 * folds:
        raise InvalidInputError(f"fit correction: expected at least {2 * folds} renders, "
                                f"got {n}")
    X = correction_features(data.identity, data.expression, data.rotation)
    Y = np.concatenate([data.true_identity, data.true_expression.reshape(n, -1)], 1)
    eps = _rotation_errors(data.rotation, data.true_rotation)
    G = np.eye(Y.shape[1]) if metric is None else np.asarray(metric, np.float64)
    fold = np.arange(n) % folds
    theta_hat = np.concatenate([data.identity, data.expression.reshape(n, -1)], 1)

    def coef_err(P: np.ndarray) -> float:
        d = P - Y
        return float(np.sqrt(np.einsum("ni,ij,nj->n", d, G, d).mean()))

    def pose_err(E: np.ndarray) -> float:
        return float(np.degrees(np.linalg.norm(E, axis=1)).mean())

    cv_c = {lam: coef_err(_cv(X, Y, lam, fold)) for lam in ridges}
    cv_r = {lam: pose_err(eps - _cv(X, eps, lam, fold)) for lam in ridges}
    lam_c, lam_r = min(cv_c, key=cv_c.get), min(cv_r, key=cv_r.get)
    heldout = {"coefficients": [coef_err(theta_hat), cv_c[lam_c]],
               "pose_deg": [pose_err(eps), cv_r[lam_r]],
               "ridge_cv": {"coefficients": {str(k): v for k, v in cv_c.items()},
                            "pose_deg": {str(k): v for k, v in cv_r.items()}}}
    return FitCorrection(model_digest, fit_key, data.identity.shape[1],
                         tuple(expression_names), _ridge(X, Y, lam_c), _ridge(X, eps, lam_r),
                         (float(lam_c), float(lam_r)), n, heldout, source)


# ----------------------------------------------------------------------------- storage


#: The artifact kind of a fit correction (:mod:`headrecon.artifacts`).
CORRECTION_KIND = "fit-correction"


def correction_settings(fit_key: str, **settings) -> dict:
    """The settings that key a correction: the fits' key and any further settings of its
    calibration (e.g. ``n_renders``)."""
    return {"fit_key": fit_key, **settings}


def save_correction(corr: FitCorrection, path: str | os.PathLike[str]) -> Path:
    """Write ``corr`` to ``path`` (.npz, atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format_version": FORMAT_VERSION, "kind": "headrecon.FitCorrection",
            "model_digest": corr.model_digest, "fit_key": corr.fit_key,
            "n_identity": corr.n_identity, "expression_names": list(corr.expression_names),
            "ridges": list(corr.ridges), "n_renders": corr.n_renders,
            "heldout": corr.heldout, "source": corr.source}
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, coefficients=corr.coefficients, rotation=corr.rotation,
                     meta=np.array(json.dumps(meta)))
    return path


def load_correction(path: str | os.PathLike[str]) -> FitCorrection:
    """Read a file of :func:`save_correction`.

    Raises:
        FileFormatError: not such a file, or of another format version.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            A, C = np.asarray(z["coefficients"]), np.asarray(z["rotation"])
    except (OSError, KeyError, ValueError) as e:
        raise FileFormatError(path, f"expected a headrecon fit correction (.npz): {e}") \
            from e
    if meta.get("kind") != "headrecon.FitCorrection" or \
            meta.get("format_version") != FORMAT_VERSION:
        raise FileFormatError(path, f"expected a headrecon.FitCorrection of format "
                                    f"{FORMAT_VERSION}, got {meta.get('kind')!r} "
                                    f"{meta.get('format_version')!r}")
    k, e = int(meta["n_identity"]), len(meta["expression_names"])
    if A.shape[1] != k + e or C.shape != (A.shape[0], 3):
        raise FileFormatError(path, f"maps of shapes {A.shape}, {C.shape} do not fit "
                                    f"{k} identity modes and {e} expressions")
    return FitCorrection(meta["model_digest"], meta["fit_key"], k,
                         tuple(meta["expression_names"]), A, C, tuple(meta["ridges"]),
                         int(meta["n_renders"]), meta.get("heldout", {}),
                         meta.get("source", ""))


def find_correction(model, fit_key: str, cache=None, *, settings: dict | None = None,
                    store=None) -> FitCorrection | None:
    """The stored correction of ``model``'s fits of key ``fit_key`` (artifact
    :data:`CORRECTION_KIND`, keyed by the model's declared source id and
    :func:`correction_settings`), checked against the model, or None."""
    store = default_store(cache) if store is None else store
    art = store.get(CORRECTION_KIND, source_id_of(model),
                    correction_settings(fit_key, **(settings or {})))
    return None if art is None else _checked(art, model, fit_key)


def build_correction(model, fit_key: str, learn, cache=None, *,
                     settings: dict | None = None, store=None) -> FitCorrection:
    """The stored correction of ``model``'s fits of key ``fit_key``, learned by
    ``learn()`` (returns a :class:`FitCorrection`) and stored when there is none — once,
    when processes ask together (:meth:`~headrecon.artifacts.ArtifactStore.build_once`)."""
    store = default_store(cache) if store is None else store
    art = store.build_once(CORRECTION_KIND, source_id_of(model),
                           correction_settings(fit_key, **(settings or {})),
                           lambda tmp: save_correction(learn(), tmp))
    return _checked(art, model, fit_key)


def _checked(art, model, fit_key: str) -> FitCorrection:
    corr = load_correction(art.path)
    try:
        corr.check(model, fit_key)
    except InvalidInputError as e:
        raise ArtifactError(f"fit correction artifact {art.path}: {e}") from None
    return corr


# ----------------------------------------------------------------------------- data


def correction_data(model: Model, renders, *, fit_config=None, dense_map=None,
                    progress=None):
    """Fit ``model`` to every calibration render in ``renders`` (its own samples, from
    :func:`headrecon.render.calibration.calibration_iter`) as
    :func:`headrecon.fitting.fit_image` does with dense landmarks (the renders' detections
    through ``dense_map``) and collect each fit with its truth: :class:`CorrectionData`
    for :func:`learn_correction`. Renders without a face are skipped; ``progress(done)``
    after each render."""
    names = model.expression_names
    rows: dict[str, list] = {k: [] for k in ("identity", "expression", "rotation",
                                             "true_identity", "true_expression",
                                             "true_rotation")}
    for k, cr in enumerate(renders, start=1):
        if cr.found and cr.face is not None:
            res = fit(model, dense_target(cr.face, dense_map, cr.image), config=fit_config,
                      landmarks=dense_map.landmarks())
            rows["identity"].append(res.identity[0])
            rows["expression"].append(res.expression[0])
            rows["rotation"].append(res.cameras[0].R)
            rows["true_identity"].append(np.asarray(cr.identity, np.float64))
            rows["true_expression"].append([cr.expression.get(n, 0.0) for n in names])
            rows["true_rotation"].append(cr.camera.R)
        if progress is not None:
            progress(k)
    if not rows["identity"]:
        raise InvalidInputError(f"model {model.info.name!r}: the detector found no face in "
                                "any calibration render")
    return CorrectionData(**{k: np.asarray(v, np.float64).reshape(len(v), -1)
                             if k in ("expression", "true_expression") else
                             np.asarray(v, np.float64) for k, v in rows.items()})
