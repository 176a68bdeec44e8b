"""Fitting a morphable model to images: the driver.

Unknowns per image (owned by the fit, never stored in the model; :class:`~.params.FitParams`):
identity ``α (K,)`` (standard normal), expression weights ``w (E,)``, head rotation and
translation as the camera's ``cam_from_world`` (the model frame is the world), focal
length ``f`` (px; principal point at the image centre, square pixels).

1. **Initialisation** (:mod:`.init`): the pose of the mean shape from the landmarks
   (SQPnP).
2. **Landmark solve** (:mod:`.solver`): batched Levenberg-Marquardt on pose, focal,
   identity and expression with the robust landmark likelihood and the priors
   (:mod:`.terms`); each landmark's residual is whitened by its noise — isotropic
   (``landmark_sigma``), sliding along a curve (``sliding_landmarks``), or a measured 2D
   covariance (dense landmarks, :mod:`.dense`) — and the jaw contour's correspondence is
   re-selected at every step (:mod:`.contour`).
3. **Photometric refinement** (optional, ``iterations > 0``; :mod:`.photometric`): Adam
   on the landmark terms plus a photometric term through a kornia ``PinholeCamera``, with
   SH lighting and albedo solved in closed form.

What the energy touches is collected once (:class:`~.problem.FitProblem`) and evaluated
through :meth:`MorphableModel.restrict`. A batch gives the same answer as fitting its
images one by one.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from types import MappingProxyType

import numpy as np
import torch

from .._validate import as_array
from ..camera import Camera, axis_angle_to_matrix, image_center
from ..errors import InvalidInputError, NonFiniteError, ShapeMismatchError
from ..landmarks import IBUG68, LandmarkSet
from ..mesh import Mesh
from ..model import Model
from ..morphable import MorphableModel
from .config import FitConfig
from .init import initial_params
from .params import FitParams
from .photometric import Photometric, images_tensor, refine_iter
from .problem import FitProblem
from .solver import (
    LandmarkData,
    LMConfig,
    landmark_energy,
    residual_scale,
    solve_landmarks,
    without_modes,
)
from .terms import covariance_whitening, geman_mcclure, sliding_whitening

__all__ = ["FitTarget", "FitState", "FitResult", "fit", "fit_iter", "TERMS", "geman_mcclure",
           "FIT_FORMAT_VERSION"]

log = logging.getLogger(__name__)

TERMS = ("landmarks", "contour", "depth", "photometric", "identity_prior",
         "expression_prior", "focal_prior")
FIT_FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FitTarget:
    """One image to fit.

    Attributes:
        landmarks: (L, 2) detected 2D landmarks, pixels (OpenCV convention).
        image: (H, W, 3) uint8 sRGB (or float in [0, 1]), or None (no photometric
            term; then ``size`` is required).
        names: L landmark names (default iBUG-68 ``ibug01..ibug68``).
        size: (width, height) of the image, pixels (taken from ``image`` if given).
        focal_px: known focal length (overrides the config's initial value).
        covariance: (L, 2, 2) 2D error covariance of each landmark in units of the face
            size squared (:attr:`face_size_px`), e.g. a dense map's measured covariances;
            None: ``FitConfig.landmark_sigma`` (with sliding groups).
        error_modes: (L, 2, k) correlated error modes of the landmarks in face-size units
            (with ``covariance``, then the independent rest of the noise): the
            detections are modelled as ``π(X) + s · error_modes @ c + ε``, ``c ~ N(0, I)``
            (:func:`headrecon.fitting.dense.error_modes`); None: independent points.
        depth: (L,) the detector's relative depth of each landmark, px (MediaPipe's z:
            larger is farther from the camera, about the scale of x), used by the depth
            term when ``FitConfig.depth_sigma`` is set; None: no depth.
    """

    landmarks: np.ndarray
    image: np.ndarray | None = None
    names: tuple[str, ...] = IBUG68
    size: tuple[int, int] | None = None
    focal_px: float | None = None
    covariance: np.ndarray | None = None
    error_modes: np.ndarray | None = None
    depth: np.ndarray | None = None

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        try:
            lm = as_array(self.landmarks, "landmarks", shape=(len(names), 2))
        except NonFiniteError as exc:
            raise NonFiniteError(f"{exc} (drop undetected landmarks and their names "
                                 "instead of passing NaN)") from None
        lm = lm.copy()
        lm.setflags(write=False)
        image = self.image
        if image is not None:
            image = np.asarray(image)
            if image.ndim != 3 or image.shape[2] != 3:
                raise ShapeMismatchError(f"image: expected shape (H, W, 3), got {image.shape}")
            if image.dtype != np.uint8:
                image = as_array(image, "image", shape=(None, None, 3), dtype=np.float32)
                if image.min() < 0 or image.max() > 1:
                    raise InvalidInputError("image: expected uint8 or floats in [0, 1]")
            size = (int(image.shape[1]), int(image.shape[0]))
            if self.size is not None and tuple(self.size) != size:
                raise ShapeMismatchError(f"size: expected {size} (the image's), got {self.size}")
        else:
            if self.size is None:
                raise InvalidInputError("size: expected (width, height) when there is no image")
            size = (int(self.size[0]), int(self.size[1]))
            if size[0] <= 0 or size[1] <= 0:
                raise InvalidInputError(f"size: expected positive, got {self.size}")
        if self.focal_px is not None and not self.focal_px > 0:
            raise InvalidInputError(f"focal_px: expected > 0, got {self.focal_px}")
        cov = self.covariance
        if cov is not None:
            cov = as_array(cov, "covariance", shape=(len(names), 2, 2)).copy()
            if not (np.allclose(cov, cov.transpose(0, 2, 1), atol=1e-12)
                    and (np.linalg.eigvalsh(cov) > 0).all()):
                raise InvalidInputError("covariance: expected symmetric positive-definite "
                                        "2x2 matrices")
            cov.setflags(write=False)
        modes = self.error_modes
        if modes is not None:
            if cov is None:
                raise InvalidInputError("error_modes: expected with a covariance (the "
                                        "independent part of the noise)")
            modes = as_array(modes, "error_modes", shape=(len(names), 2, None)).copy()
            modes.setflags(write=False)
        depth = self.depth
        if depth is not None:
            depth = as_array(depth, "depth", shape=(len(names),)).copy()
            depth.setflags(write=False)
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "error_modes", modes)
        object.__setattr__(self, "landmarks", lm)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "image", image)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "covariance", cov)

    @property
    def face_size_px(self) -> float:
        """√ of the area of the landmarks' bounding box, pixels."""
        ext = self.landmarks.max(0) - self.landmarks.min(0)
        return float(math.sqrt(max(ext[0] * ext[1], 1e-6)))


# ---------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FitState:
    """The fit after ``iteration`` steps (0 = the PnP initialisation).

    Attributes:
        iteration: steps taken (LM steps, then photometric steps).
        losses: term name -> (B,) energy of that term (``TERMS``; already weighted).
        total: (B,) sum of the terms.
        identity: (B, K). expression: (B, E). axis_angle: (B, 3) rad. translation: (B, 3)
            mm. focal_px: (B,). sh: (B, 9, 3). albedo_mean: (B, 3) linear RGB (NaN
            without the photometric stage).
        visible_fraction: (B,) share of the photometric samples visible.
    """

    iteration: int
    losses: Mapping[str, np.ndarray]
    total: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    axis_angle: np.ndarray
    translation: np.ndarray
    focal_px: np.ndarray
    sh: np.ndarray
    albedo_mean: np.ndarray
    visible_fraction: np.ndarray

    @property
    def rotation(self) -> np.ndarray:
        """(B, 3, 3) cam_from_world rotations."""
        return np.asarray(axis_angle_to_matrix(self.axis_angle))

    def to_dict(self) -> dict:
        return {"iteration": int(self.iteration),
                "losses": {k: np.asarray(v).tolist() for k, v in self.losses.items()},
                **{k: np.asarray(getattr(self, k)).tolist() for k in _STATE_ARRAYS}}

    @classmethod
    def from_dict(cls, d: Mapping) -> FitState:
        losses = {k: np.asarray(v, np.float64) for k, v in d["losses"].items()}
        arrays = {k: np.asarray(d[k], np.float64) for k in _STATE_ARRAYS if k != "total"}
        return cls(iteration=int(d["iteration"]), losses=MappingProxyType(losses),
                   total=sum(losses.values()), **arrays)


_STATE_ARRAYS = ("total", "identity", "expression", "axis_angle", "translation", "focal_px",
                 "sh", "albedo_mean", "visible_fraction")


@dataclass(frozen=True, eq=False)
class FitResult:
    """A finished fit of B images.

    Attributes:
        state: the final :class:`FitState` (parameters and per-term losses).
        initial: the state after the initialisation.
        history: term name -> (T + 1, B) energies over the steps (and ``"total"``).
        cameras: B fitted :class:`~headrecon.camera.Camera` (K, R, t, image size).
        vertices: (B, V, 3) fitted vertices, mm, model frame.
        faces: (F, 3) the model's triangles.
        landmark_names: names of the landmarks used (fixed, then contour).
        landmarks_2d: (B, L, 2) their targets, pixels.
        landmarks_fitted: (B, L, 2) the fitted model points' projections, pixels.
        contour_vertices: (B, J) model vertex ids matched to the contour landmarks.
        expression_names: E names.
        config: the configuration used.
    """

    state: FitState
    initial: FitState
    history: Mapping[str, np.ndarray]
    cameras: tuple[Camera, ...]
    vertices: np.ndarray
    faces: np.ndarray
    landmark_names: tuple[str, ...]
    landmarks_2d: np.ndarray
    landmarks_fitted: np.ndarray
    contour_vertices: np.ndarray
    expression_names: tuple[str, ...]
    config: FitConfig

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def losses(self) -> Mapping[str, np.ndarray]:
        return self.state.losses

    @property
    def identity(self) -> np.ndarray:
        return self.state.identity

    @property
    def expression(self) -> np.ndarray:
        return self.state.expression

    def mesh(self, index: int = 0) -> Mesh:
        """The ``index``-th fitted mesh (model frame, mm)."""
        return Mesh(self.vertices[index], self.faces)

    def landmark_rmse_px(self) -> np.ndarray:
        """(B,) RMS distance between fitted and target landmarks, pixels."""
        d = np.linalg.norm(self.landmarks_fitted - self.landmarks_2d, axis=-1)
        return np.sqrt((d ** 2).mean(-1))

    def parameters(self, index: int = 0) -> dict:
        """JSON-friendly parameters of one image's fit."""
        s, cam = self.state, self.cameras[index]
        return {
            "identity": s.identity[index].tolist(),
            "expression": dict(zip(self.expression_names, s.expression[index].tolist(),
                                   strict=True)),
            "rotation_axis_angle_rad": s.axis_angle[index].tolist(),
            "camera": cam.to_dict(),
            "focal_px": float(s.focal_px[index]),
            "sh_lighting": s.sh[index].tolist(),
            "albedo_mean_linear_rgb": s.albedo_mean[index].tolist(),
            "losses": {k: float(v[index]) for k, v in s.losses.items()},
            "iterations": int(s.iteration),
        }

    def to_dict(self) -> dict:
        """The whole result as JSON-friendly values (``format_version``
        :data:`FIT_FORMAT_VERSION`), without the per-step history and the vertices (they
        follow from the model and the coefficients; :meth:`from_dict`)."""
        return {
            "format_version": FIT_FORMAT_VERSION,
            "kind": "headrecon.FitResult",
            "state": self.state.to_dict(),
            "initial": self.initial.to_dict(),
            "cameras": [c.to_dict() for c in self.cameras],
            "landmark_names": list(self.landmark_names),
            "landmarks_2d": self.landmarks_2d.tolist(),
            "landmarks_fitted": self.landmarks_fitted.tolist(),
            "contour_vertices": self.contour_vertices.tolist(),
            "expression_names": list(self.expression_names),
            "config": self.config.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: Mapping, model: Model) -> FitResult:
        """The result back from :meth:`to_dict`'s output; vertices are re-evaluated with
        ``model`` (which must be the fitted one: its identity and expression counts are
        checked)."""
        version = d.get("format_version")
        if d.get("kind") != "headrecon.FitResult" or version != FIT_FORMAT_VERSION:
            raise InvalidInputError(
                f"fit: expected a headrecon.FitResult of format_version "
                f"{FIT_FORMAT_VERSION}, got kind {d.get('kind')!r} version {version!r}")
        state = FitState.from_dict(d["state"])
        names = tuple(d["expression_names"])
        K = state.identity.shape[1]
        if K > model.shape.n_components or (names and names != tuple(
                n for n in model.expression_names if n in set(names))):
            raise ShapeMismatchError(
                f"fit: expected a model with >= {K} identity modes and expressions "
                f"{list(names)[:4]}..., got {model.shape.n_components} modes and "
                f"{list(model.expression_names)[:4]}...")
        layer = MorphableModel(model, n_identity=K, expressions=names, dtype=torch.float64)
        with torch.no_grad():
            v = layer(torch.as_tensor(state.identity),
                      torch.as_tensor(state.expression) if names else None).numpy()
        cfg = dict(d["config"])
        cfg["sliding_landmarks"] = tuple(tuple(g) for g in cfg.get("sliding_landmarks", ()))
        if isinstance(cfg.get("expression_bounds"), list):
            cfg["expression_bounds"] = tuple(cfg["expression_bounds"])
        for k in ("noise_scale_bounds", "photometric_hold"):
            if k in cfg:
                cfg[k] = tuple(cfg[k])
        return cls(
            state=state, initial=FitState.from_dict(d["initial"]),
            history=MappingProxyType({}),
            cameras=tuple(Camera.from_dict(c) for c in d["cameras"]),
            vertices=v, faces=model.faces,
            landmark_names=tuple(d["landmark_names"]),
            landmarks_2d=np.asarray(d["landmarks_2d"], np.float64),
            landmarks_fitted=np.asarray(d["landmarks_fitted"], np.float64),
            contour_vertices=np.asarray(d["contour_vertices"], np.int64).reshape(
                len(d["cameras"]), -1),
            expression_names=names, config=FitConfig(**cfg))


# ---------------------------------------------------------------------------------------
# set-up
# ---------------------------------------------------------------------------------------
def _as_layer(model: Model | MorphableModel, device, dtype) -> MorphableModel:
    if isinstance(model, MorphableModel):
        layer = model
        if device is not None or dtype is not None:
            layer = layer.to(device=device or layer.mean.device, dtype=dtype or layer.mean.dtype)
        return layer
    if isinstance(model, Model):
        layer = MorphableModel(model, dtype=dtype or torch.float32)
        return layer.to(device) if device is not None else layer
    raise InvalidInputError(
        f"model: expected a headrecon Model or MorphableModel, got {type(model).__name__}")


def _check_targets(targets: FitTarget | Sequence[FitTarget]) -> tuple[FitTarget, ...]:
    if isinstance(targets, FitTarget):
        targets = (targets,)
    targets = tuple(targets)
    if not targets:
        raise InvalidInputError("targets: expected at least one FitTarget")
    for i, tg in enumerate(targets):
        if not isinstance(tg, FitTarget):
            raise InvalidInputError(f"targets[{i}]: expected a FitTarget, got "
                                    f"{type(tg).__name__}")
        if tg.names != targets[0].names:
            raise InvalidInputError(f"targets[{i}]: expected the same landmark names as "
                                    "targets[0] (one landmark scheme per batch)")
        if (tg.covariance is None) != (targets[0].covariance is None):
            raise InvalidInputError(f"targets[{i}]: expected covariances on every target "
                                    "or on none")
        if (tg.depth is None) != (targets[0].depth is None):
            raise InvalidInputError(f"targets[{i}]: expected depths on every target or on "
                                    "none")
        k0 = None if targets[0].error_modes is None else targets[0].error_modes.shape[2]
        if (None if tg.error_modes is None else tg.error_modes.shape[2]) != k0:
            raise InvalidInputError(f"targets[{i}]: expected the same number of error "
                                    "modes on every target")
    return targets


def landmark_data(problem: FitProblem, targets: tuple[FitTarget, ...], config: FitConfig,
                  n_identity: int, n_expressions: int, dev, dt) -> LandmarkData:
    """The targets, their whitening and the priors of a batch (see :mod:`.terms`)."""
    cfg = config
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=dt, device=dev)  # noqa: E731
    y = f(np.stack([t.landmarks for t in targets]))  # (B, L, 2)
    sizes = f([t.size for t in targets])
    s = f([t.face_size_px for t in targets])[:, None, None, None]
    if targets[0].covariance is not None:
        scale = (cfg.dense_noise_scale if targets[0].error_modes is None
                 else cfg.dense_mode_noise_scale)
        cov = f(np.stack([t.covariance for t in targets])) * scale ** 2
        W = covariance_whitening(cov, floor=cfg.dense_covariance_floor ** 2) / s
    else:
        W = sliding_whitening(y, targets[0].names, cfg.sliding_landmarks,
                              cfg.sliding_factor) / (cfg.landmark_sigma * s)
    Wc = sliding_whitening(y, targets[0].names, cfg.sliding_landmarks,
                           cfg.sliding_factor) / (cfg.contour_sigma * s)
    f0 = [t.focal_px or cfg.focal_px or cfg.focal_factor * max(t.size) for t in targets]
    P = n_identity + n_expressions
    prec = torch.ones(P, dtype=dt, device=dev)
    prec[n_identity:] = 1.0 / cfg.expression_sigma ** 2
    box = cfg.for_model(problem.layer).expression_bounds
    lo_b, hi_b = (-math.inf, math.inf) if box is None else box
    lo = torch.full((P,), -math.inf, dtype=dt, device=dev)
    hi = torch.full((P,), math.inf, dtype=dt, device=dev)
    lo[n_identity:], hi[n_identity:] = float(lo_b), float(hi_b)
    fi, ci = problem.fixed_target_idx, problem.contour_target_idx
    modes = None
    if targets[0].error_modes is not None:
        modes = (f(np.stack([t.error_modes for t in targets])) * s)[:, fi]  # px
    z = w_z = None
    if cfg.depth_sigma is not None and targets[0].depth is not None and len(fi) > 1:
        z = f(np.stack([t.depth for t in targets]))[:, fi]
        w_z = 1.0 / (cfg.depth_sigma * s[:, 0, 0, 0])
    return LandmarkData(y_fixed=y[:, fi], W_fixed=W[:, fi], y_contour=y[:, ci],
                        W_contour=Wc[:, ci], principal=image_center(sizes),
                        log_f0=torch.log(f(f0)), prior_precision=prec, lo=lo, hi=hi,
                        modes=modes, z_fixed=z, w_depth=w_z, depth_scale=cfg.depth_scale)


def _state(it: int, params: FitParams, losses: Mapping[str, torch.Tensor], *,
           sh: torch.Tensor | None = None, albedo_mean: torch.Tensor | None = None,
           visible_fraction: torch.Tensor | None = None) -> FitState:
    def npy(x):
        return x.detach().cpu().double().numpy().copy()

    B = params.batch
    ls = {k: npy(losses[k]) if k in losses else np.zeros(B) for k in TERMS}
    return FitState(
        iteration=it, losses=MappingProxyType(ls), total=sum(ls.values()),
        identity=npy(params.identity), expression=npy(params.expression),
        axis_angle=npy(params.axis_angle), translation=npy(params.translation),
        focal_px=npy(params.focal),
        sh=np.zeros((B, 9, 3)) if sh is None else npy(sh),
        albedo_mean=np.full((B, 3), np.nan) if albedo_mean is None else npy(albedo_mean),
        visible_fraction=np.zeros(B) if visible_fraction is None else npy(visible_fraction))


def _check_finite(st: FitState) -> None:
    if not np.isfinite(st.total).all():
        raise NonFiniteError(f"fit: the energy became non-finite at step {st.iteration} "
                             f"(terms {dict((k, v.tolist()) for k, v in st.losses.items())})")


def _rescaled_solves(sys, data: LandmarkData, params: FitParams, lm_cfg: LMConfig,
                     cfg: FitConfig, steps: int) -> tuple[LandmarkData, FitParams, int]:
    """``cfg.noise_passes`` times: rescale every landmark σ of each fit by the scale its
    residuals estimate (:func:`~.solver.residual_scale`, product kept within
    ``cfg.noise_scale_bounds``) and solve again from the current solution."""
    lo, hi = cfg.noise_scale_bounds
    base_f, base_c = data.W_fixed, data.W_contour
    scale = torch.ones(params.batch, dtype=base_f.dtype, device=base_f.device)
    for _ in range(cfg.noise_passes):
        scale = (scale * residual_scale(sys, data, params, lm_cfg).to(scale)).clamp(lo, hi)
        log.debug("landmark noise scale: %s", scale.tolist())
        data = replace(data, W_fixed=base_f / scale[:, None, None, None],
                       W_contour=base_c / scale[:, None, None, None])
        params, more = solve_landmarks(sys, data, params, lm_cfg)
        steps += more
    return data, params, steps


# ---------------------------------------------------------------------------------------
# the fit
# ---------------------------------------------------------------------------------------
def fit_iter(
    model: Model | MorphableModel,
    targets: FitTarget | Sequence[FitTarget],
    *,
    config: FitConfig | None = None,
    landmarks: LandmarkSet | None = None,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
) -> Iterator[FitState]:
    """Fit ``model`` to every target, yielding a :class:`FitState` after the
    initialisation (iteration 0), after the landmark solve and after every photometric
    step (see the module docstring).

    The generator's return value (``StopIteration.value``) is the :class:`FitResult`;
    :func:`fit` runs it to the end.

    Args:
        model: a :class:`~headrecon.model.Model` or a :class:`MorphableModel` layer (its
            device and dtype are used unless ``device``/``dtype`` say otherwise).
        targets: one or more :class:`FitTarget` with the same landmark names.
        config: :class:`FitConfig`.
        landmarks: landmark definitions on the model beyond its own (e.g.
            :meth:`headrecon.fitting.dense.DenseMap.landmarks` for dense targets).
    """
    cfg = config or FitConfig()
    if not isinstance(cfg, FitConfig):
        raise InvalidInputError(f"config: expected a FitConfig, got {type(cfg).__name__}")
    targets = _check_targets(targets)
    layer = _as_layer(model, device, dtype)
    cfg = cfg.for_model(layer)  # the model's expression bounds (prepare declares them)
    dev, dt = layer.mean.device, layer.mean.dtype
    photo = cfg.iterations > 0 and cfg.photometric_weight > 0
    images = images_tensor([t.image if photo else None for t in targets],
                           [t.size for t in targets], dev, dt)
    problem = FitProblem(layer, targets[0].names, cfg, extra_landmarks=landmarks,
                         with_photo=images is not None)
    data = landmark_data(problem, targets, cfg, layer.n_identity, layer.n_expressions, dev, dt)
    sys = problem.systems(dt)
    focal_sigma = cfg.focal_prior_sigma if cfg.optimize_focal else None
    lm_cfg = LMConfig(iterations=cfg.lm_iterations, robust_scale=cfg.robust_scale,
                      focal_sigma=focal_sigma, tolerance=cfg.lm_tolerance,
                      grazing_power=cfg.grazing_power)

    def energies(p: FitParams) -> dict[str, torch.Tensor]:
        out = landmark_energy(sys, data, p, cfg.robust_scale, focal_sigma)
        if focal_sigma is None:  # a fixed focal length still reports its prior term
            out["focal_prior"] = 0.5 * ((p.log_focal - data.log_f0)
                                        / cfg.focal_prior_sigma) ** 2
        return out

    with torch.no_grad():
        params = initial_params(sys, data, layer.n_identity)
        first = _state(0, params, energies(params))
        _check_finite(first)
        yield first
        params, steps = solve_landmarks(sys, data, params, lm_cfg)
        data, params, steps = _rescaled_solves(sys, data, params, lm_cfg, cfg, steps)
        last = _state(steps, params, energies(params))
        _check_finite(last)
        history = [first, last]
        yield last
    extra: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        ph_data = without_modes(sys, data, params, cfg.robust_scale)
    ph = Photometric(problem, ph_data, images,
                     torch.as_tensor([t.image is not None for t in targets], device=dev),
                     torch.as_tensor([t.size for t in targets], dtype=dt, device=dev), cfg)
    if cfg.iterations > 0:
        for it, p, losses, extra, sh in refine_iter(ph, params):
            if it == 0:
                continue
            params = p
            last = _state(steps + it, p, losses, sh=sh, albedo_mean=extra.get("albedo_mean"),
                          visible_fraction=extra.get("visible_fraction"))
            _check_finite(last)
            history.append(last)
            yield last
    # ------------------------------------------------------------------ result
    with torch.no_grad():
        ident, expr = params.identity, params.expression
        verts = layer(ident, expr if layer.n_expressions else None).double().cpu().numpy()
        sh0 = torch.zeros(params.batch, 9, 3, dtype=dt, device=dev)
        _, extra = ph.energy(params, None, sh0)
    R = np.asarray(axis_angle_to_matrix(last.axis_angle))
    cams = []
    for b, tg in enumerate(targets):
        K = Camera.intrinsics(float(last.focal_px[b]), tg.size[0], tg.size[1])
        cams.append(Camera(K, R[b], last.translation[b], tg.size[0], tg.size[1]))
    fitted = [extra["fixed_2d"]]
    names = list(problem.fixed_names)
    target_2d = [data.y_fixed]
    contour_vertices = np.zeros((len(targets), 0), np.int64)
    if problem.n_lines:
        fitted.append(extra["contour_2d"])
        names += list(problem.contour_names)
        target_2d.append(data.y_contour)
        contour_vertices = problem.cand_vertex[extra["contour_sel"]].cpu().numpy()
    return FitResult(
        state=last,
        initial=first,
        history=MappingProxyType({k: np.stack([h.losses[k] for h in history])
                                  for k in TERMS} | {
            "total": np.stack([h.total for h in history])}),
        cameras=tuple(cams),
        vertices=verts,
        faces=layer.faces.cpu().numpy(),
        landmark_names=tuple(names),
        landmarks_2d=torch.cat(target_2d, 1).detach().double().cpu().numpy(),
        landmarks_fitted=torch.cat(fitted, 1).detach().double().cpu().numpy(),
        contour_vertices=contour_vertices,
        expression_names=layer.expression_names,
        config=cfg,
    )


def fit(
    model: Model | MorphableModel,
    targets: FitTarget | Sequence[FitTarget],
    *,
    config: FitConfig | None = None,
    landmarks: LandmarkSet | None = None,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
) -> FitResult:
    """Fit ``model`` to one or more images (see :func:`fit_iter`); returns a
    :class:`FitResult`.

    Example:
        >>> from headrecon.fitting import FitTarget, fit                    # doctest: +SKIP
        >>> res = fit(model, FitTarget(ibug68_px, image=photo))             # doctest: +SKIP
        >>> res.cameras[0], res.vertices.shape, res.losses["landmarks"]     # doctest: +SKIP
    """
    it = fit_iter(model, targets, config=config, landmarks=landmarks, device=device,
                  dtype=dtype)
    while True:
        try:
            next(it)
        except StopIteration as stop:
            return stop.value
