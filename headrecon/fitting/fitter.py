"""Analysis-by-synthesis fitting of a morphable model to images, through kornia cameras.

Unknowns per image (all owned by the fitter, never stored in the model): identity
``α (K,)`` (standard normal), expression weights ``w (E,)``, head rotation ``r`` (axis
angle, rad) and translation ``t`` (mm) as the camera's ``cam_from_world`` (the model frame
is the world), focal length ``f`` (px; principal point at the image centre, square
pixels), SH lighting ``γ (9, 3)`` and a per-vertex albedo.

1. **Initialisation** (:func:`headrecon.camera.solve_pnp` + :mod:`.linear`): the pose from
   the mean shape's landmarks and the detected 2D points (SQPnP), then ``init_passes``
   alternations of the closed-form perspective-linearised shape/expression fit and a PnP
   refinement on the fitted shape, re-selecting the jaw contour (:mod:`.contour`) each time.
2. **Refinement**: Adam on

   E = ½ Σ_l ρ(|W_l (π(X_l) - y_l)| / (s σ_l))                   landmarks (fixed)
     + ½ Σ_j ρ(|W_j (π(X_c(j)) - y_j)| / (s σ_c))               jaw contour, c(j) re-selected
     + ½ n_p · mean_v∈vis ρ(|I(π(X_v)) - a_v ⊙ Y(n_v) γ| / σ_p)  photometric
     + ½ |α|² + ½ |w / σ_w|² + ½ (log f/f₀)² / σ_f²              priors

   with ``W_l = I``, or for sliding landmarks (the nose ridge) ``n nᵀ + t tᵀ / s_l``
   (tangent ``t`` of the detected curve: error along it counts ``1/s_l`` as much,
   :func:`.linear.whitening`), ``π`` the projection of a kornia ``PinholeCamera`` built from
   K(f), R(r), t at every step, ``s`` the face size in pixels, ``ρ`` Geman-McClure (Geman &
   McClure 1987; ``ρ(x) = x² k² / (k² + x²)``), ``I`` the image (linear RGB) bilinearly
   sampled at the projected vertices (``grid_sample``), ``Y`` the SH basis of the
   camera-frame normals (:mod:`.shading`) and ``vis`` the vertices passing back-face culling
   and the z-buffer test (:mod:`.visibility`, recomputed every ``visibility_every`` steps).
   The lighting γ and the albedo are solved in closed form at every step from the current
   geometry (:func:`.shading.solve_sh_lighting`, :func:`.shading.solve_albedo`: a mean
   albedo plus a per-vertex deviation with a Gaussian prior of strength μ), and held fixed
   while the geometry takes its gradient step (block-coordinate descent).

   Adam rather than L-BFGS: the energy changes discretely as visibility and contour
   correspondences are re-selected, which breaks L-BFGS's curvature pairs and line
   search; the robust terms are non-convex; expression bounds are a projection after
   each step; and Adam's per-element step keeps batch items independent (a batch gives
   the same answer as fitting its images one by one).

Only the vertices the energy touches (landmark triangles, contour candidates, photometric
samples and their one-ring) are evaluated during the steps, from the matching rows of the
basis; the full mesh is evaluated every ``visibility_every`` steps for the z-buffer.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import torch

from .._validate import as_array
from ..camera import Camera, axis_angle_to_matrix, matrix_to_axis_angle, solve_pnp
from ..errors import InvalidInputError, NonFiniteError, ShapeMismatchError
from ..landmarks import IBUG68
from ..mesh import Mesh
from ..model import Model
from ..morphable import MorphableModel
from .config import FitConfig
from .contour import ContourLines, contour_lines, select_contour
from .linear import gauss_newton_landmarks, linear_landmark_fit
from .shading import sh_basis, solve_albedo, solve_sh_lighting, srgb_to_linear
from .visibility import median_edge_px, vertex_normals, zbuffer_visibility

__all__ = ["FitTarget", "FitState", "FitResult", "fit", "fit_iter", "kornia_camera",
           "TERMS", "geman_mcclure"]

log = logging.getLogger(__name__)

TERMS = ("landmarks", "contour", "photometric", "identity_prior", "expression_prior",
         "focal_prior")

# Base Adam step sizes (per step, at learning_rate 1): rotation rad, translation as a
# fraction of the initial distance, identity / expression coefficients, log focal.
_LR = {"rotation": 0.004, "translation": 0.002, "identity": 0.04, "expression": 0.03,
       "log_focal": 0.004}


def geman_mcclure(x2: torch.Tensor, k: float) -> torch.Tensor:
    """Geman-McClure ``ρ`` of squared normalised residuals: ``x² k² / (k² + x²)``."""
    k2 = k * k
    return x2 * k2 / (k2 + x2)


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
    """

    landmarks: np.ndarray
    image: np.ndarray | None = None
    names: tuple[str, ...] = IBUG68
    size: tuple[int, int] | None = None
    focal_px: float | None = None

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
        object.__setattr__(self, "landmarks", lm)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "image", image)
        object.__setattr__(self, "size", size)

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
    """The fit after ``iteration`` steps (0 = the closed-form initialisation).

    Attributes:
        iteration: steps taken.
        losses: term name -> (B,) energy of that term (``TERMS``; already weighted).
        total: (B,) sum of the terms.
        identity: (B, K). expression: (B, E). axis_angle: (B, 3) rad. translation: (B, 3)
            mm. focal_px: (B,). sh: (B, 9, 3). albedo_mean: (B, 3) linear RGB.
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


@dataclass(frozen=True, eq=False)
class FitResult:
    """A finished fit of B images.

    Attributes:
        state: the final :class:`FitState` (parameters and per-term losses).
        initial: the state after the closed-form initialisation.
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


# ---------------------------------------------------------------------------------------
# the kornia camera
# ---------------------------------------------------------------------------------------
def kornia_camera(focal: torch.Tensor, principal: torch.Tensor, R: torch.Tensor,
                  t: torch.Tensor, sizes: torch.Tensor):
    """A batched kornia ``PinholeCamera`` from tensors, differentiably.

    Args:
        focal: (B,) px. principal: (B, 2) px. R: (B, 3, 3). t: (B, 3) mm.
        sizes: (B, 2) (width, height).

    The 4×4 matrices are assembled with ``torch.stack``/``cat`` (no in-place writes into
    a leaf), so gradients reach ``focal``, ``R`` and ``t`` through kornia's
    ``PinholeCamera.project`` (checked by ``gradcheck`` in ``tests/fitting``).
    """
    from kornia.geometry.camera import PinholeCamera

    b = focal.shape[0]
    z = torch.zeros_like(focal)
    o = torch.ones_like(focal)
    intr = torch.stack([
        torch.stack([focal, z, principal[:, 0], z], -1),
        torch.stack([z, focal, principal[:, 1], z], -1),
        torch.stack([z, z, o, z], -1),
        torch.stack([z, z, z, o], -1),
    ], -2)
    bottom = torch.cat([torch.zeros(b, 1, 3, dtype=R.dtype, device=R.device),
                        torch.ones(b, 1, 1, dtype=R.dtype, device=R.device)], -1)
    extr = torch.cat([torch.cat([R, t[:, :, None]], -1), bottom], -2)
    return PinholeCamera(intr, extr, sizes[:, 1].to(focal.dtype), sizes[:, 0].to(focal.dtype))


# ---------------------------------------------------------------------------------------
# the problem: which vertices the energy touches
# ---------------------------------------------------------------------------------------
class _Problem:
    """Index sets and the basis rows of the vertices the energy uses (built once)."""

    def __init__(self, layer: MorphableModel, names: tuple[str, ...], config: FitConfig,
                 with_photo: bool) -> None:
        model: Model = layer.model
        dev, dt = layer.mean.device, layer.mean.dtype
        self.layer = layer
        lm_names = set(layer.landmark_names)
        contour: ContourLines | None = None
        if config.use_contour:
            try:
                contour = contour_lines(model, reach_mm=config.contour_reach_mm)
            except InvalidInputError:
                contour = None
        dyn = [] if contour is None else [n for n in contour.names if n in names]
        fixed = [n for n in names if n in lm_names and n not in dyn]
        if len(fixed) < 4:
            raise InvalidInputError(
                f"landmarks: expected at least 4 names shared with the model's landmarks, "
                f"got {len(fixed)} ({', '.join(fixed) or 'none'}; model has "
                f"{', '.join(layer.landmark_names[:6])}...)")
        self.fixed_names = tuple(fixed)
        self.contour_names = tuple(dyn)
        self.fixed_target_idx = torch.as_tensor([names.index(n) for n in fixed], device=dev)
        self.contour_target_idx = torch.as_tensor([names.index(n) for n in dyn],
                                                  dtype=torch.long, device=dev)
        lms = model.landmarks.subset(fixed)
        pieces = [lms.triangles.ravel()]
        if dyn:
            keep = [contour.names.index(n) for n in dyn]
            lines = [contour.lines[k] for k in keep]
            self.contour_side = torch.as_tensor(contour.side[keep], dtype=dt, device=dev)
            cand = np.concatenate(lines)
            line_index = np.concatenate([np.full(len(x), j) for j, x in enumerate(lines)])
            pieces.append(cand)
        else:
            cand = np.zeros(0, np.int64)
            line_index = np.zeros(0, np.int64)
            self.contour_side = torch.zeros(0, dtype=dt, device=dev)
        self.n_lines = len(dyn)
        # photometric samples and the faces around them
        faces = model.faces
        samples = np.zeros(0, np.int64)
        sample_faces = np.zeros((0, 3), np.int64)
        if with_photo and config.photometric_weight > 0 and config.photometric_samples > 0:
            region = config.photometric_region
            pool = (model.regions[region] if region is not None and region in model.regions
                    else np.arange(model.n_vertices))
            on_face = np.zeros(model.n_vertices, bool)
            on_face[faces.ravel()] = True
            pool = pool[on_face[pool]]
            g = torch.Generator().manual_seed(int(config.seed))
            n = min(int(config.photometric_samples), len(pool))
            samples = np.sort(pool[torch.randperm(len(pool), generator=g)[:n].numpy()])
            mark = np.zeros(model.n_vertices, bool)
            mark[samples] = True
            sample_faces = faces[mark[faces].any(1)]
            pieces += [samples, sample_faces.ravel()]
        used = np.unique(np.concatenate(pieces))
        lookup = np.full(model.n_vertices, -1, np.int64)
        lookup[used] = np.arange(len(used))
        self.used = torch.as_tensor(used, device=dev)
        self.n_used = len(used)
        t = lambda a: torch.as_tensor(a, dtype=torch.long, device=dev)  # noqa: E731
        self.lm_tri = t(lookup[lms.triangles])
        self.lm_w = torch.as_tensor(np.array(lms.weights), dtype=dt, device=dev)
        self.cand = t(lookup[cand])
        self.cand_vertex = t(cand)
        self.line_index = t(line_index)
        self.samples = t(lookup[samples])
        self.sample_faces = t(lookup[sample_faces]) if len(sample_faces) else t(
            np.zeros((0, 3), np.int64))
        self.n_samples = len(samples)
        p = layer.basis_t.shape[0]
        v = layer.n_vertices
        self.mean_u = layer.mean.view(v, 3)[self.used]  # (U, 3)
        self.basis_u = layer.basis_t.view(p, v, 3)[:, self.used].reshape(p, -1)  # (P, 3U)
        self.faces = layer.faces
        self.face_center_w = None

    def vertices(self, theta: torch.Tensor) -> torch.Tensor:
        """(B, U, 3) used vertices for stacked coefficients (B, P)."""
        b = theta.shape[0]
        flat = torch.addmm(self.mean_u.reshape(1, -1).expand(b, -1), theta, self.basis_u)
        return flat.view(b, self.n_used, 3)

    def landmark_points(self, verts_u: torch.Tensor) -> torch.Tensor:
        tri = verts_u[:, self.lm_tri]  # (B, L, 3, 3)
        return torch.einsum("blkd,lk->bld", tri, self.lm_w)

    def landmark_basis(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Fixed landmarks' mean (L, 3) and basis (L, 3, P)."""
        p = self.basis_u.shape[0]
        bu = self.basis_u.view(p, self.n_used, 3)
        mean = torch.einsum("lkd,lk->ld", self.mean_u[self.lm_tri], self.lm_w)
        basis = torch.einsum("plkd,lk->ldp", bu[:, self.lm_tri], self.lm_w)
        return mean, basis

    def vertex_basis(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean (N, 3) and basis (N, 3, P) of used vertices ``idx``."""
        p = self.basis_u.shape[0]
        bu = self.basis_u.view(p, self.n_used, 3)
        return self.mean_u[idx], bu[:, idx].permute(1, 2, 0)


# ---------------------------------------------------------------------------------------
# the fit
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
    return targets


def _images(targets: tuple[FitTarget, ...], dev, dt) -> torch.Tensor | None:
    """(B, 3, Hmax, Wmax) linear RGB, zero-padded at the bottom/right, or None."""
    if all(t.image is None for t in targets):
        return None
    wmax = max(t.size[0] for t in targets)
    hmax = max(t.size[1] for t in targets)
    out = torch.zeros(len(targets), 3, hmax, wmax, dtype=dt, device=dev)
    for i, t in enumerate(targets):
        if t.image is None:
            continue
        im = torch.as_tensor(np.array(t.image), device=dev)
        im = im.to(dt) / 255.0 if t.image.dtype == np.uint8 else im.to(dt)
        out[i, :, : t.size[1], : t.size[0]] = srgb_to_linear(im).permute(2, 0, 1)
    return out


def sliding_whitening(y: torch.Tensor, names: Sequence[str],
                      groups: Sequence[Sequence[str]], factor: float) -> torch.Tensor:
    """(B, L, 2, 2) unit-σ whitening matrices of landmarks ``y`` (B, L, 2) named ``names``.

    Identity, except for the landmarks of each group in ``groups`` (at least two of its
    names present): ``n nᵀ + t tᵀ / factor`` with ``t`` the unit tangent of the group's
    detected polyline at the point (central difference, one-sided at the ends) and ``n``
    its normal.
    """
    B, L, _ = y.shape
    eye = torch.eye(2, dtype=y.dtype, device=y.device)
    W = eye.expand(B, L, 2, 2).clone()
    freed = 1.0 if math.isinf(factor) else 1.0 - 1.0 / factor  # share of t tᵀ removed
    index = {n: i for i, n in enumerate(names)}
    for g in groups:
        ids = [index[n] for n in g if n in index]
        if len(ids) < 2:
            continue
        p = y[:, ids]  # (B, G, 2)
        d = torch.empty_like(p)
        d[:, 1:-1] = p[:, 2:] - p[:, :-2]
        d[:, 0] = p[:, 1] - p[:, 0]
        d[:, -1] = p[:, -1] - p[:, -2]
        t = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        W[:, ids] = eye - freed * (t[..., :, None] * t[..., None, :])  # n nᵀ + t tᵀ / factor
    return W


class _Fit:
    """The state machine behind :func:`fit_iter` (internal)."""

    def __init__(self, layer: MorphableModel, targets: tuple[FitTarget, ...],
                 config: FitConfig) -> None:
        self.layer, self.targets, self.cfg = layer, targets, config
        dev, dt = layer.mean.device, layer.mean.dtype
        self.dev, self.dt = dev, dt
        self.B = len(targets)
        self.K, self.E = layer.n_identity, layer.n_expressions
        self.has_image = torch.as_tensor([t.image is not None for t in targets], device=dev)
        self.images = _images(targets, dev, dt)
        self.prob = _Problem(layer, targets[0].names, config,
                             with_photo=self.images is not None)
        f = lambda x: torch.as_tensor(np.asarray(x), dtype=dt, device=dev)  # noqa: E731
        self.y = f(np.stack([t.landmarks for t in targets]))  # (B, L, 2)
        self.sizes = f([t.size for t in targets])  # (B, 2)
        self.principal = (self.sizes - 1.0) / 2.0
        self.face_size = f([t.face_size_px for t in targets])
        f0 = [t.focal_px or config.focal_px or config.focal_factor * max(t.size)
              for t in targets]
        self.log_f0 = torch.log(f(f0))
        self.y_fixed = self.y[:, self.prob.fixed_target_idx]
        W = sliding_whitening(self.y, targets[0].names, config.sliding_landmarks,
                              config.sliding_factor)
        self.W_fixed = W[:, self.prob.fixed_target_idx]
        self.W_contour = W[:, self.prob.contour_target_idx]
        self.y_contour = self.y[:, self.prob.contour_target_idx]
        lo, hi = (-math.inf, math.inf) if config.expression_bounds is None \
            else config.expression_bounds
        self.expr_lo, self.expr_hi = float(lo), float(hi)

    # ---------------------------------------------------------------- geometry helpers
    def K_of(self, log_f: torch.Tensor, principal: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, 3) intrinsics for log focal lengths (B,) and principal points (B, 2)."""
        pp = self.principal if principal is None else principal
        fx = torch.exp(log_f)
        z, o = torch.zeros_like(fx), torch.ones_like(fx)
        return torch.stack([
            torch.stack([fx, z, pp[:, 0]], -1),
            torch.stack([z, fx, pp[:, 1]], -1),
            torch.stack([z, z, o], -1)], -2)

    def outward(self, R: torch.Tensor) -> torch.Tensor:
        """(B, 2) unit image direction of the model's +x axis (orthographic approx.)."""
        d = R[:, :2, 0]
        return d / d.norm(dim=-1, keepdim=True).clamp(min=1e-12)

    # ---------------------------------------------------------------- initialisation
    def initialise(self) -> dict[str, torch.Tensor]:
        cfg, prob, B = self.cfg, self.prob, self.B
        P = self.K + self.E
        f64 = torch.float64
        lm_mean, lm_basis = prob.landmark_basis()
        lm_mean, lm_basis = lm_mean.to(f64), lm_basis.to(f64)
        c_mean, c_basis = prob.vertex_basis(prob.cand)
        c_mean, c_basis = c_mean.to(f64), c_basis.to(f64)
        prec = torch.ones(P, dtype=f64, device=self.dev)
        prec[self.K:] = 1.0 / cfg.expression_sigma ** 2
        lo = torch.full((P,), -math.inf, dtype=f64, device=self.dev)
        hi = torch.full((P,), math.inf, dtype=f64, device=self.dev)
        lo[self.K:], hi[self.K:] = self.expr_lo, self.expr_hi
        thetas, rvecs, ts, focals = [], [], [], []
        for b in range(B):
            y_f = self.y_fixed[b].to(f64)
            y_c = self.y_contour[b].to(f64)
            K = self.K_of(self.log_f0[b:b + 1], self.principal[b:b + 1]).to(f64)[0]
            theta = torch.zeros(P, dtype=f64, device=self.dev)
            if self.E and self.expr_lo > 0:
                theta[self.K:] = self.expr_lo
            pnp = solve_pnp((lm_mean + lm_basis @ theta).cpu().numpy(), y_f.cpu().numpy(),
                            K.cpu().numpy())
            if not pnp.success:
                raise InvalidInputError(f"targets[{b}]: PnP failed on the landmarks "
                                        "(degenerate or inconsistent points)")
            R = torch.as_tensor(pnp.R, dtype=f64, device=self.dev)
            t = torch.as_tensor(pnp.t, dtype=f64, device=self.dev)
            if float(t[2]) <= 0:
                raise InvalidInputError(f"targets[{b}]: PnP put the face behind the camera")
            s_px = float(self.face_size[b])
            focal = torch.exp(self.log_f0[b]).to(f64)
            principal = self.principal[b].to(f64)
            log_f0 = self.log_f0[b].to(f64)

            W_f = self.W_fixed[b].to(f64) / (cfg.landmark_sigma * s_px)
            W_c = self.W_contour[b].to(f64) / (cfg.contour_sigma * s_px)

            def gather(theta, R, t, focal, y_f=y_f, y_c=y_c, principal=principal, W_f=W_f,
                       W_c=W_c):
                """The landmark system for the current pose (contour re-selected)."""
                means, bases, tg = [lm_mean], [lm_basis], [y_f]
                sig = [W_f]
                if prob.n_lines:
                    X = c_mean + c_basis @ theta
                    pc = X @ R.T + t
                    pix = pc[:, :2] / pc[:, 2:3] * focal + principal
                    sel = select_contour(pix[None], pc[None, :, 2], prob.line_index,
                                         prob.n_lines, self.outward(R[None]),
                                         prob.contour_side.to(f64))[0]
                    means.append(c_mean[sel])
                    bases.append(c_basis[sel])
                    tg.append(y_c)
                    sig.append(W_c)
                return torch.cat(means), torch.cat(bases), torch.cat(tg), torch.cat(sig)

            # eos-style alternation: linear shape fit at the current pose, then PnP
            for _ in range(cfg.init_passes):
                m, bs, yy, sg = gather(theta, R, t, focal)
                K = self.K_of(torch.log(focal)[None], principal[None])[0]
                theta = linear_landmark_fit(m, bs, yy, K, R, t, sg, prec, lo, hi,
                                            theta0=theta)
                pnp = solve_pnp((m + bs @ theta).cpu().numpy(), yy.cpu().numpy(),
                                K.cpu().numpy(), initial=(R.cpu().numpy(), t.cpu().numpy()))
                if pnp.success and pnp.t[2] > 0:
                    R = torch.as_tensor(pnp.R, dtype=f64, device=self.dev)
                    t = torch.as_tensor(pnp.t, dtype=f64, device=self.dev)
            # then joint Gauss-Newton (LM) on pose, shape, expression (and focal)
            damping = 1e-3
            for _ in range(cfg.init_gauss_newton):
                m, bs, yy, sg = gather(theta, R, t, focal)
                theta, R, t, focal, ok = gauss_newton_landmarks(
                    m, bs, yy, sg, theta, R, t, focal, principal, prec, lo, hi,
                    focal_sigma=cfg.focal_prior_sigma if cfg.optimize_focal else None,
                    log_f0=log_f0, damping=damping)
                damping = damping / 3.0 if ok else damping * 10.0
                if damping > 1e6:
                    break
            focals.append(torch.log(focal))
            thetas.append(theta)
            rvecs.append(matrix_to_axis_angle(R))
            ts.append(t)
        dt = self.dt
        theta = torch.stack(thetas).to(dt)
        return {
            "identity": theta[:, : self.K].clone(),
            "expression": theta[:, self.K:].clone(),
            "rotation": torch.stack(rvecs).to(dt),
            "translation": torch.stack(ts).to(dt),
            "log_focal": torch.stack(focals).to(dt),
        }

    # ---------------------------------------------------------------- energy
    def visibility(self, theta: torch.Tensor, R, t, log_f) -> torch.Tensor:
        """(B, N) bool visibility of the photometric samples (z-buffer + culling)."""
        prob = self.prob
        with torch.no_grad():
            full = self.layer(theta[:, : self.K], theta[:, self.K:] if self.E else None)
            K = self.K_of(log_f)
            faces = self.layer.faces
            cent = full[:, faces].mean(2)
            pts = torch.cat([full, cent], 1)
            pc = pts @ R.transpose(1, 2) + t[:, None]
            z = pc[..., 2]
            zs = z.clamp(min=1e-6)
            pix = pc[..., :2] / zs[..., None] * K[:, None, [0, 1], [0, 1]] + \
                K[:, None, :2, 2]
            V = full.shape[1]
            edge = median_edge_px(pix[:, :V], faces)
            cell = (2.0 * edge).clamp(min=1.0)
            depth_med = z[:, :V].median(1).values
            tol = self.cfg.visibility_tol_mm + cell * depth_med / K[:, 0, 0]
            verts_u = full[:, prob.used]
            n = vertex_normals(verts_u, prob.sample_faces, prob.n_used)[:, prob.samples]
            q = verts_u[:, prob.samples]
            qc = q @ R.transpose(1, 2) + t[:, None]
            ncam = n @ R.transpose(1, 2)
            facing = (ncam * qc).sum(-1) < -0.05 * qc.norm(dim=-1)
            qz = qc[..., 2]
            qpix = qc[..., :2] / qz.clamp(min=1e-6)[..., None] * K[:, None, [0, 1], [0, 1]] \
                + K[:, None, :2, 2]
            return zbuffer_visibility(pix, z, qpix, qz, facing, self.sizes, cell, tol)

    def energy(self, params: dict[str, torch.Tensor], vis: torch.Tensor | None
               ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Per-term energies (B,) and by-products."""
        cfg, prob = self.cfg, self.prob
        theta = torch.cat([params["identity"], params["expression"]], 1)
        R = axis_angle_to_matrix(params["rotation"])
        t = params["translation"]
        log_f = params["log_focal"]
        cam = kornia_camera(torch.exp(log_f), self.principal, R, t, self.sizes)
        verts = prob.vertices(theta)  # (B, U, 3) model frame
        k = cfg.robust_scale
        out: dict[str, torch.Tensor] = {}
        extra: dict[str, torch.Tensor] = {}
        lm3 = prob.landmark_points(verts)
        lm2 = cam.project(lm3)
        rw = torch.einsum("blij,blj->bli", self.W_fixed, lm2 - self.y_fixed)
        r2 = (rw ** 2).sum(-1) / (cfg.landmark_sigma * self.face_size[:, None]) ** 2
        out["landmarks"] = 0.5 * geman_mcclure(r2, k).sum(-1)
        extra["fixed_2d"] = lm2
        if prob.n_lines:
            cv = verts[:, prob.cand]
            cpix = cam.project(cv)
            cdepth = (cv @ R.transpose(1, 2) + t[:, None])[..., 2]
            sel = select_contour(cpix.detach(), cdepth.detach(), prob.line_index, prob.n_lines,
                                 self.outward(R.detach()), prob.contour_side)
            c2 = torch.gather(cpix, 1, sel[..., None].expand(-1, -1, 2))
            rwc = torch.einsum("blij,blj->bli", self.W_contour, c2 - self.y_contour)
            r2c = (rwc ** 2).sum(-1) / (cfg.contour_sigma * self.face_size[:, None]) ** 2
            out["contour"] = 0.5 * geman_mcclure(r2c, k).sum(-1)
            extra["contour_2d"] = c2
            extra["contour_sel"] = sel
        else:
            out["contour"] = torch.zeros(self.B, dtype=self.dt, device=self.dev)
        zero = torch.zeros(self.B, dtype=self.dt, device=self.dev)
        if self.images is not None and prob.n_samples and vis is not None:
            q = verts[:, prob.samples]
            n = vertex_normals(verts, prob.sample_faces, prob.n_used)[:, prob.samples]
            ncam = n @ R.transpose(1, 2)
            qpix = cam.project(q)
            wmax, hmax = self.images.shape[3], self.images.shape[2]
            grid = torch.stack([2.0 * qpix[..., 0] / (wmax - 1) - 1.0,
                                2.0 * qpix[..., 1] / (hmax - 1) - 1.0], -1)
            col = torch.nn.functional.grid_sample(
                self.images, grid[:, None], mode="bilinear", padding_mode="border",
                align_corners=True)[:, :, 0].transpose(1, 2)  # (B, N, 3)
            w = (vis & self.has_image[:, None]).to(self.dt)
            Y = sh_basis(ncam)
            with torch.no_grad():
                gamma = params["sh"]
                shade = Y @ gamma
                amean, alb = solve_albedo(col, shade, w, cfg.albedo_smoothness)
                gamma = solve_sh_lighting(col, alb, Y, w)
                shade = Y @ gamma
                amean, alb = solve_albedo(col, shade, w, cfg.albedo_smoothness)
                params["sh"].copy_(gamma)
                extra["albedo_mean"] = amean
            pred = alb * (Y @ gamma)
            e2 = ((col - pred) ** 2).sum(-1) / cfg.photometric_sigma ** 2
            nvis = w.sum(1).clamp(min=1.0)
            out["photometric"] = 0.5 * cfg.photometric_weight * (
                geman_mcclure(e2, k) * w).sum(1) / nvis
            extra["visible_fraction"] = w.mean(1)
        else:
            out["photometric"] = zero
        out["identity_prior"] = 0.5 * (params["identity"] ** 2).sum(1)
        out["expression_prior"] = 0.5 * (params["expression"] ** 2).sum(1) / (
            cfg.expression_sigma ** 2)
        out["focal_prior"] = 0.5 * ((log_f - self.log_f0) / cfg.focal_prior_sigma) ** 2
        return out, extra

    def state(self, it: int, params, losses, extra) -> FitState:
        def npy(x):
            return x.detach().cpu().double().numpy().copy()

        ls = {k: npy(losses[k]) for k in TERMS}
        total = sum(ls.values())
        am = extra.get("albedo_mean")
        vf = extra.get("visible_fraction")
        return FitState(
            iteration=it,
            losses=MappingProxyType(ls),
            total=total,
            identity=npy(params["identity"]),
            expression=npy(params["expression"]),
            axis_angle=npy(params["rotation"]),
            translation=npy(params["translation"]),
            focal_px=npy(torch.exp(params["log_focal"])),
            sh=npy(params["sh"]),
            albedo_mean=np.full((self.B, 3), np.nan) if am is None else npy(am),
            visible_fraction=np.zeros(self.B) if vf is None else npy(vf),
        )


def fit_iter(
    model: Model | MorphableModel,
    targets: FitTarget | Sequence[FitTarget],
    *,
    config: FitConfig | None = None,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
) -> Iterator[FitState]:
    """Fit ``model`` to every target, yielding a :class:`FitState` after the
    initialisation (iteration 0) and after every step (see the module docstring).

    The generator's return value (``StopIteration.value``) is the :class:`FitResult`;
    :func:`fit` runs it to the end.

    Args:
        model: a :class:`~headrecon.model.Model` or a :class:`MorphableModel` layer (its
            device and dtype are used unless ``device``/``dtype`` say otherwise).
        targets: one or more :class:`FitTarget` with the same landmark names.
        config: :class:`FitConfig`.
    """
    cfg = config or FitConfig()
    if not isinstance(cfg, FitConfig):
        raise InvalidInputError(f"config: expected a FitConfig, got {type(cfg).__name__}")
    targets = _check_targets(targets)
    layer = _as_layer(model, device, dtype)
    run = _Fit(layer, targets, cfg)
    init = run.initialise()
    sh0 = torch.zeros(run.B, 9, 3, dtype=run.dt, device=run.dev)
    sh0[:, 0] = 1.0 / 0.28209479177387814
    params = {k: v.detach().clone() for k, v in init.items()}
    params["sh"] = sh0
    # translation is stepped in units of the initial distance
    t_scale = params["translation"][:, 2:3].abs().clamp(min=1.0).detach()
    t0 = params["translation"].detach().clone()
    opt_vars = {
        "rotation": params["rotation"].clone().requires_grad_(True),
        "translation": torch.zeros_like(t0).requires_grad_(True),
        "identity": params["identity"].clone().requires_grad_(True),
        "expression": params["expression"].clone().requires_grad_(True),
        "log_focal": params["log_focal"].clone().requires_grad_(True),
    }
    groups = [{"params": [opt_vars[k]], "lr": _LR[k] * cfg.learning_rate, "name": k}
              for k in opt_vars if not (k == "log_focal" and not cfg.optimize_focal)
              and not (k == "expression" and run.E == 0)]
    opt = torch.optim.Adam(groups, betas=(0.9, 0.99))
    base_lr = [g["lr"] for g in groups]

    def current() -> dict[str, torch.Tensor]:
        p = dict(opt_vars)
        p["translation"] = t0 + opt_vars["translation"] * t_scale
        p["sh"] = params["sh"]
        return p

    vis = None
    history: dict[str, list[np.ndarray]] = {k: [] for k in (*TERMS, "total")}
    first = last = None
    last_extra: dict[str, torch.Tensor] = {}
    T = int(cfg.iterations)
    for it in range(T + 1):
        p = current()
        if run.images is not None and run.prob.n_samples and (
                vis is None or it % cfg.visibility_every == 0):
            theta = torch.cat([p["identity"], p["expression"]], 1).detach()
            vis = run.visibility(theta, axis_angle_to_matrix(p["rotation"].detach()),
                                 p["translation"].detach(), p["log_focal"].detach())
        losses, extra = run.energy(p, vis)
        total = sum(losses.values())
        st = run.state(it, p, losses, extra)
        for k in TERMS:
            history[k].append(st.losses[k])
        history["total"].append(st.total)
        if not np.isfinite(st.total).all():
            raise NonFiniteError(f"fit: the energy became non-finite at step {it} "
                                 f"(terms {dict((k, v.tolist()) for k, v in st.losses.items())})")
        if first is None:
            first = st
        last, last_extra = st, extra
        yield st
        if it == T:
            break
        opt.zero_grad(set_to_none=True)
        total.sum().backward()
        frac = 1.0 - 0.9 * it / max(T, 1)
        for g, lr in zip(opt.param_groups, base_lr, strict=True):
            g["lr"] = lr * frac
        opt.step()
        if run.E and cfg.expression_bounds is not None:
            with torch.no_grad():
                opt_vars["expression"].clamp_(run.expr_lo, run.expr_hi)
    # ------------------------------------------------------------------ result
    p = current()
    with torch.no_grad():
        ident, expr = p["identity"].detach(), p["expression"].detach()
        verts = layer(ident, expr if run.E else None).double().cpu().numpy()
    R = np.asarray(axis_angle_to_matrix(last.axis_angle))
    cams = []
    for b, tg in enumerate(targets):
        K = Camera.intrinsics(float(last.focal_px[b]), tg.size[0], tg.size[1])
        cams.append(Camera(K, R[b], last.translation[b], tg.size[0], tg.size[1]))
    fitted = [last_extra["fixed_2d"]]
    names = list(run.prob.fixed_names)
    target_2d = [run.y_fixed]
    contour_vertices = np.zeros((run.B, 0), np.int64)
    if run.prob.n_lines:
        fitted.append(last_extra["contour_2d"])
        names += list(run.prob.contour_names)
        target_2d.append(run.y_contour)
        sel = last_extra["contour_sel"]
        contour_vertices = run.prob.cand_vertex[sel].cpu().numpy()
    result = FitResult(
        state=last,
        initial=first,
        history=MappingProxyType({k: np.stack(v) for k, v in history.items()}),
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
    return result


def fit(
    model: Model | MorphableModel,
    targets: FitTarget | Sequence[FitTarget],
    *,
    config: FitConfig | None = None,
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
    it = fit_iter(model, targets, config=config, device=device, dtype=dtype)
    while True:
        try:
            next(it)
        except StopIteration as stop:
            return stop.value
