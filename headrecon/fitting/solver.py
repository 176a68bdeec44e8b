"""Batched Levenberg-Marquardt on the landmark energy (second-order solver).

The energy of B independent fits (terms in :mod:`.terms`):

    E(θ, R, t, f) = ½ Σ_l ρ(|W_l (π(X_l(θ)) + M_l c - y_l)|²) + ½|c|²   fixed landmarks
                  + ½ Σ_j ρ(|W_j (π(X_c(j)(θ)) - y_j)|²)          jaw contour, c(j) re-selected
                  + ½ Σ_l ρ(w_z² (ẑ_l - a f/Z̄ (Z_l - Z̄))²)          relative depth (optional)
                  + ½ θᵀ Λ θ + ½ ((log f - log f₀) / σ_f)²         priors, lo ≤ θ ≤ hi

with ``X(θ) = m + A θ`` linear in the stacked coefficients ``θ = [α; w]``, ``Λ = diag(1,
..., 1/σ_w², ...)`` and ``π`` the pinhole of ``K(f), R, t``. ``M c`` is the detector's
correlated error (optional; ``M`` (L, 2, k) px, ``c ~ N(0, I)``): the measured modes in
which the detections of all points move together from image to image, so the fit can
explain such a pattern at the cost of ``½|c|²`` instead of bending the shape or pose to it
(marginalising ``c`` gives the landmark covariance ``D + M Mᵀ``, with ``W_lᵀ W_l = D_l⁻¹``;
:func:`headrecon.fitting.dense.error_modes`). The depth term (optional) compares the
detector's relative depth of each fixed landmark (MediaPipe's z, px, centred over the
landmarks: ``ẑ_l``) with the camera-frame depth ``Z_l`` of its model point about their
mean ``Z̄``, at the image scale ``f / Z̄`` times a factor ``a`` (MediaPipe: z "uses
roughly the same scale as x"). Every step linearises the
whitened residuals ``r`` in the increments ``δ = (δθ, δr, δt, δc, δ log f)`` — left rotation
increment ``R ← exp([δr]ₓ) R``; exact pinhole Jacobian
``∂(u, v)/∂X_c = [[f/z, 0, -f x/z²], [0, f/z, -f y/z²]]`` chained with
``∂X_c/∂θ = R A``, ``∂X_c/∂δr = -[R X]ₓ``, ``∂X_c/∂δt = I`` and
``∂(u, v)/∂ log f = (u - c_x, v - c_y)``, ``∂r_l/∂c = W_l M_l`` — and solves the
damped, iteratively reweighted normal equations (IRLS weights ``ω = ρ'(|r|²)``, Geman-McClure)

    (Jᵀ Ω J + Λ̃ + λ diag(Jᵀ Ω J + Λ̃)) δ = -(Jᵀ Ω r + Λ̃ x)

(Levenberg 1944; Marquardt 1963). The box on the expression weights is kept by a
projected step: a variable at a bound whose descent direction leaves the box is held
there, the others are solved for and the result is clipped. A step is kept only where it
lowers that fit's energy (λ ÷ 3), else λ × 5 — per fit, so a batch gives the same answer
as its fits one by one. The jaw contour's correspondence is re-selected at every
evaluation (Zhu et al. 2015's landmark marching, :mod:`.contour`).

The linear algebra runs in float64 whatever the model's dtype (the systems are
(P + 7)² per fit; the inputs are the landmarks' rows of the basis only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch

from ..camera import (
    axis_angle_to_matrix,
    intrinsics,
    matrix_to_axis_angle,
    project_points,
    skew,
)
from .contour import select_contour
from .params import FitParams
from .problem import LandmarkSystems
from .terms import geman_mcclure, geman_mcclure_weight

__all__ = ["LandmarkData", "LMConfig", "solve_landmarks", "landmark_energy", "contour_points",
           "normal_equations", "residual_scale", "without_modes"]


@dataclass(frozen=True, eq=False)
class LandmarkData:
    """The landmark targets of B fits with their whitening (see :mod:`.terms`).

    Attributes:
        y_fixed: (B, L, 2) px. W_fixed: (B, L, 2, 2) whitening (residual in σ units).
        y_contour: (B, J, 2) px. W_contour: (B, J, 2, 2).
        principal: (B, 2) px. log_f0: (B,) prior mean of log f.
        prior_precision: (P,) diagonal of Λ. lo, hi: (P,) bounds of θ.
        modes: (B, L, 2, k) px, the detector's correlated error modes ``M`` of the fixed
            landmarks (module docstring), or None.
        z_fixed: (B, L) px, the detector's relative depth of the fixed landmarks, or None
            (no depth term). w_depth: (B,) its whitening, 1 / (σ_z px).
        depth_scale: ``a`` of the depth term (module docstring).
    """

    y_fixed: torch.Tensor
    W_fixed: torch.Tensor
    y_contour: torch.Tensor
    W_contour: torch.Tensor
    principal: torch.Tensor
    log_f0: torch.Tensor
    prior_precision: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    modes: torch.Tensor | None = None
    z_fixed: torch.Tensor | None = None
    w_depth: torch.Tensor | None = None
    depth_scale: float = 1.0

    @property
    def n_modes(self) -> int:
        return 0 if self.modes is None else int(self.modes.shape[-1])

    def to(self, dtype: torch.dtype) -> LandmarkData:
        return LandmarkData(**{k: v.to(dtype) if isinstance(v, torch.Tensor) else v
                               for k, v in self.__dict__.items()})


@dataclass(frozen=True, kw_only=True)
class LMConfig:
    """Settings of :func:`solve_landmarks`.

    Attributes:
        iterations: maximum LM steps.
        robust_scale: Geman-McClure k (units of σ).
        focal_sigma: σ_f of the log-focal prior; None keeps f fixed.
        damping: initial λ.
        tolerance: stop when every fit's relative energy decrease is below this.
        grazing_power: down-weight each fixed landmark by ``max(cos γ, grazing_floor) ^
            grazing_power`` (γ: the angle between its surface normal and the viewing ray
            at the current iterate), i.e. its σ grows towards the silhouette; 0: off.
            Landmarks defined on a vertex (degenerate triangle) are not weighted.
        grazing_floor: see ``grazing_power``.
    """

    iterations: int = 30
    robust_scale: float = 3.0
    focal_sigma: float | None = 0.3
    damping: float = 1e-3
    tolerance: float = 1e-7
    grazing_power: float = 0.0
    grazing_floor: float = 0.1


def contour_points(sys: LandmarkSystems, theta: torch.Tensor, R: torch.Tensor,
                   t: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, J) the silhouette-most candidate of each contour line for the current pose, and
    their (B, J, 3) points (model frame)."""
    X = sys.candidates(theta)
    proj = project_points(X, K, R, t)
    outward = R[:, :2, 0] / R[:, :2, 0].norm(dim=-1, keepdim=True).clamp(min=1e-12)
    sel = select_contour(proj.pixels, proj.depth, sys.line_index, sys.n_lines, outward,
                         sys.contour_side)
    return sel, torch.gather(X, 1, sel[..., None].expand(-1, -1, 3))


class _Point(NamedTuple):
    """The solver's iterate: θ (B, P), R (B, 3, 3), t (B, 3), log f (B,), and the
    detector error coefficients c (B, k)."""

    theta: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    log_f: torch.Tensor
    c: torch.Tensor

    @classmethod
    def of(cls, p: FitParams, sys: LandmarkSystems, data: LandmarkData, k: float = 3.0
           ) -> _Point:
        """The iterate at ``p``; ``c`` (which ``FitParams`` does not carry) is the best
        for ``p``: the minimiser of the fixed-landmark energy in ``c`` alone (a linear
        least-squares problem per fit, reweighted three times for the robust kernel)."""
        c = p.identity.new_zeros(p.batch, data.n_modes)
        x = cls(p.coefficients, p.rotation, p.translation, p.log_focal, c)
        if not data.n_modes:
            return x
        K = intrinsics(torch.exp(x.log_f), data.principal)
        r0 = torch.einsum("blij,blj->bli", data.W_fixed,
                          project_points(sys.landmarks(x.theta), K, x.R, x.t).pixels
                          - data.y_fixed).flatten(1)  # (B, 2L)
        WM = (data.W_fixed @ data.modes).flatten(1, 2)  # (B, 2L, k)
        eye = torch.eye(data.n_modes, dtype=c.dtype, device=c.device)
        for _ in range(3):
            r = (r0 + (WM @ c[..., None])[..., 0]).unflatten(1, (-1, 2))
            w = geman_mcclure_weight((r ** 2).sum(-1), k).repeat_interleave(2, 1)
            A = torch.einsum("bni,bn,bnj->bij", WM, w, WM) + eye
            c = -torch.linalg.solve(A, torch.einsum("bni,bn,bn->bi", WM, w, r0))
        return x._replace(c=c)


def landmark_energy(sys: LandmarkSystems, data: LandmarkData, params: FitParams,
                    k: float, focal_sigma: float | None) -> dict[str, torch.Tensor]:
    """Per-term energies (B,) of the objective (module docstring) at ``params``; ``sys``,
    ``data`` and ``params`` in one dtype."""
    return _energies(sys, data, _Point.of(params, sys, data, k), params.identity.shape[1], k,
                     focal_sigma)


def without_modes(sys: LandmarkSystems, data: LandmarkData, params: FitParams,
                  k: float = 3.0) -> LandmarkData:
    """``data`` with the detector error ``M c`` that best explains the residuals at
    ``params`` taken out of the targets (``y ← y - M c``) and the modes dropped: the same
    fixed-landmark residuals at ``params`` for stages that do not solve for ``c`` (the
    photometric refinement)."""
    if not data.n_modes:
        return data
    f64 = torch.float64
    c = _Point.of(params.to(f64), sys.to(f64), data.to(f64), k).c.to(data.modes)
    return replace(data, y_fixed=data.y_fixed - (data.modes @ c[:, None, :, None])[..., 0],
                   modes=None)


def _energies(sys: LandmarkSystems, data: LandmarkData, x: _Point, n_identity: int,
              k: float, focal_sigma: float | None) -> dict[str, torch.Tensor]:
    theta, R, t = x.theta, x.R, x.t
    K = intrinsics(torch.exp(x.log_f), data.principal)
    out = {}
    d = project_points(sys.landmarks(theta), K, R, t).pixels - data.y_fixed
    if data.n_modes:
        d = d + (data.modes @ x.c[:, None, :, None])[..., 0]
    r = torch.einsum("blij,blj->bli", data.W_fixed, d)
    out["landmarks"] = (0.5 * geman_mcclure((r ** 2).sum(-1), k).sum(-1)
                        + 0.5 * (x.c ** 2).sum(-1))
    if sys.n_lines:
        _, Xc = contour_points(sys, theta, R, t, K)
        rc = torch.einsum("blij,blj->bli", data.W_contour,
                          project_points(Xc, K, R, t).pixels - data.y_contour)
        out["contour"] = 0.5 * geman_mcclure((rc ** 2).sum(-1), k).sum(-1)
    else:
        out["contour"] = torch.zeros_like(out["landmarks"])
    if data.z_fixed is not None:
        rz, _ = _depth_rows(sys, data, x, jacobian=False)
        out["depth"] = 0.5 * geman_mcclure(rz ** 2, k).sum(-1)
    kk = n_identity
    prec = data.prior_precision
    out["identity_prior"] = 0.5 * (prec[:kk] * theta[:, :kk] ** 2).sum(1)
    out["expression_prior"] = 0.5 * (prec[kk:] * theta[:, kk:] ** 2).sum(1)
    if focal_sigma is not None:
        out["focal_prior"] = 0.5 * ((x.log_f - data.log_f0) / focal_sigma) ** 2
    else:
        out["focal_prior"] = torch.zeros_like(out["landmarks"])
    return out


def _total(sys, data, x: _Point, n_identity: int, cfg) -> torch.Tensor:
    return sum(_energies(sys, data, x, n_identity, cfg.robust_scale, cfg.focal_sigma).values())


def normal_equations(sys: LandmarkSystems, data: LandmarkData, p: FitParams,
                     cfg: LMConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The reweighted Gauss-Newton system ``(H, g)`` of every fit at ``p``.

    ``H = Jᵀ Ω J + Λ̃`` (B, n, n) and ``g = -(Jᵀ Ω r + Λ̃ x)`` (B, n) over the increments
    ``(δθ, δr, δt[, δ log f])``; ``-g`` is the exact gradient of the energy with respect
    to them (Geman-McClure IRLS: ``∂ ½ρ(|r|²) = ρ'(|r|²) Jᵀ r``; checked against autograd
    in the tests).
    """
    return _normal(sys, data, _Point.of(p, sys, data, cfg.robust_scale), cfg)


def _linearise(sys: LandmarkSystems, data: LandmarkData, pt: _Point, cfg: LMConfig
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Whitened residuals ``r`` (B, N, 2), their Jacobian ``J`` (B, N, 2, n) in the
    increments ``(δθ, δr, δt, δc[, δ log f])`` and the IRLS weights ``ω`` (B, N) of every
    landmark row (fixed, then contour) at ``pt``."""
    theta, R, t = pt.theta, pt.R, pt.t
    B = theta.shape[0]
    f = torch.exp(pt.log_f)
    K = intrinsics(f, data.principal)
    X = sys.landmarks(theta)  # (B, L, 3)
    A = sys.landmarks.basis.expand(B, -1, -1, -1)  # (B, L, 3, P)
    y, W = data.y_fixed, data.W_fixed
    if sys.n_lines:
        sel, Xc = contour_points(sys, theta, R, t, K)
        Ac = sys.candidates.basis[sel]  # (B, J, 3, P)
        X = torch.cat([X, Xc], 1)
        A = torch.cat([A, Ac], 1)
        y = torch.cat([y, data.y_contour], 1)
        W = torch.cat([W, data.W_contour], 1)
    Xr = X @ R.transpose(1, 2)  # rotated points, for ∂X_c/∂δr
    x, yy, z = (Xr + t[:, None]).unbind(-1)
    z = z.clamp(min=1e-6)
    uv = project_points(X, K, R, t).pixels
    fz = f[:, None] / z
    n_modes = data.n_modes
    if n_modes:  # the detector error M c on the fixed rows (none on the contour's)
        M = data.modes
        if sys.n_lines:
            M = torch.cat([M, M.new_zeros(B, y.shape[1] - M.shape[1], 2, n_modes)], 1)
        WM = W @ M  # (B, N, 2, k)
        r = torch.einsum("bnij,bnj->bni", W, uv - y) + (WM @ pt.c[:, None, :, None])[..., 0]
    else:
        r = torch.einsum("bnij,bnj->bni", W, uv - y)  # (B, N, 2) whitened
    w = geman_mcclure_weight((r ** 2).sum(-1), cfg.robust_scale)  # (B, N) IRLS weights
    zero = torch.zeros_like(fz)
    Jp = torch.stack([torch.stack([fz, zero, -fz * x / z], -1),
                      torch.stack([zero, fz, -fz * yy / z], -1)], -2)  # (B, N, 2, 3)
    Jp = W @ Jp
    cols = [torch.einsum("bnkd,bde,bnep->bnkp", Jp, R, A),  # θ
            -Jp @ skew(Xr),  # δr
            Jp]  # δt
    if n_modes:
        cols.append(WM)  # δc
    if cfg.focal_sigma is not None:
        cols.append(torch.einsum("bnij,bnj->bni", W, uv - data.principal[:, None])[..., None])
    return r, torch.cat(cols, -1), w


def _depth_rows(sys: LandmarkSystems, data: LandmarkData, pt: _Point, *,
                jacobian: bool = True, with_focal: bool = True
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Whitened depth residuals ``r_z`` (B, L) of the fixed landmarks (module docstring)
    and their Jacobian (B, L, n) in the increments ``(δθ, δr, δt, δc[, δ log f])``.

    ``r_l = w (ẑ_l - s D_l)`` with ``D_l = Z_l - Z̄``, ``s = a f / Z̄``; so
    ``∂r_l = -w (D_l ∂s + s ∂D_l)``, ``∂s = s (∂ log f - ∂Z̄ / Z̄)``, and ``∂Z_l`` is the
    third row of ``∂X_c`` (see :func:`_linearise`)."""
    theta, R, t = pt.theta, pt.R, pt.t
    f = torch.exp(pt.log_f)
    Xr = sys.landmarks(theta) @ R.transpose(1, 2)
    Z = Xr[..., 2] + t[:, None, 2]  # (B, L)
    Zbar = Z.mean(1, keepdim=True)
    s = data.depth_scale * f[:, None] / Zbar
    D = Z - Zbar
    zc = data.z_fixed - data.z_fixed.mean(1, keepdim=True)
    w = data.w_depth[:, None]
    r = w * (zc - s * D)
    if not jacobian:
        return r, None
    B, L = Z.shape
    A = sys.landmarks.basis.expand(B, -1, -1, -1)  # (B, L, 3, P)
    ez = torch.zeros(B, L, 3, dtype=Z.dtype, device=Z.device)
    ez[..., 2] = 1.0
    cols = [torch.einsum("bd,bldp->blp", R[:, 2], A),  # θ
            -skew(Xr)[..., 2, :],  # δr: third row of -[R X]ₓ
            ez]  # δt
    if data.n_modes:
        cols.append(Z.new_zeros(B, L, data.n_modes))
    dZ = torch.cat(cols, -1)  # (B, L, n without log f)
    dZbar = dZ.mean(1, keepdim=True)
    ds = -s[..., None] * dZbar / Zbar[..., None]  # (B, 1, n)
    J = -w[..., None] * (D[..., None] * ds + s[..., None] * (dZ - dZbar))
    if with_focal:  # ∂s/∂ log f = s
        J = torch.cat([J, (-w * s * D)[..., None]], -1)
    return r, J


def _prior_diagonal(data: LandmarkData, n: int, cfg: LMConfig, like: torch.Tensor
                    ) -> torch.Tensor:
    """(n,) the priors' precisions on the increments (0 for rotation and translation)."""
    P = data.prior_precision.shape[0]
    prec = torch.zeros(n, dtype=like.dtype, device=like.device)
    prec[:P] = data.prior_precision
    prec[P + 6:P + 6 + data.n_modes] = 1.0
    if cfg.focal_sigma is not None:
        prec[-1] = 1.0 / cfg.focal_sigma ** 2
    return prec


def _normal(sys: LandmarkSystems, data: LandmarkData, pt: _Point, cfg: LMConfig
            ) -> tuple[torch.Tensor, torch.Tensor]:
    theta = pt.theta
    r, J, w = _linearise(sys, data, pt, cfg)
    n = J.shape[-1]
    Jw = J * w[..., None, None]
    H = torch.einsum("bnki,bnkj->bij", Jw, J)
    g = -torch.einsum("bnki,bnk->bi", Jw, r)
    if data.z_fixed is not None:
        rz, Jz = _depth_rows(sys, data, pt, with_focal=cfg.focal_sigma is not None)
        Jzw = Jz * geman_mcclure_weight(rz ** 2, cfg.robust_scale)[..., None]
        H = H + torch.einsum("bli,blj->bij", Jzw, Jz)
        g = g - torch.einsum("bli,bl->bi", Jzw, rz)
    g[:, :theta.shape[1]] -= data.prior_precision * theta
    P = theta.shape[1]
    g[:, P + 6:P + 6 + data.n_modes] -= pt.c
    if cfg.focal_sigma is not None:
        g[:, -1] -= (pt.log_f - data.log_f0) / cfg.focal_sigma ** 2
    return H + torch.diag(_prior_diagonal(data, n, cfg, H)), g


def residual_scale(sys: LandmarkSystems, data: LandmarkData, params: FitParams,
                   config: LMConfig | None = None) -> torch.Tensor:
    """(B,) how far the landmark residuals at ``params`` say the assumed noise is off.

    With whitened residuals ``r_l`` (unit variance per axis if the assumed σ is right,
    so ``|r_l|²`` is χ²₂ with median ``2 ln 2``), the robust estimate

        ĉ² = median_l |r_l|² / (2 ln 2) · 2N / (2N - p_eff)

    over the N landmark points (fixed plus contour), where ``p_eff = tr((JᵀJ + Λ̃)⁻¹ JᵀJ)``
    is the effective number of parameters the fit spent on the 2N residuals (the priors
    shrink it below the parameter count; the degrees-of-freedom correction of a
    regularised least-squares fit, Hastie, Tibshirani & Friedman, *Elements of
    Statistical Learning*, 2nd ed., Sec. 7.6). The median keeps a few gross detector
    errors from inflating it. ``ĉ < 1``: the landmarks are more precise than assumed.
    """
    cfg = config or LMConfig()
    f64 = torch.float64
    prob, d = sys.to(f64), data.to(f64)
    pt = _Point.of(params.to(f64), prob, d, cfg.robust_scale)
    r, J, _ = _linearise(prob, d, pt, cfg)
    n = J.shape[-1]
    G = torch.einsum("bnki,bnkj->bij", J, J)
    H = G + torch.diag(_prior_diagonal(d, n, cfg, G))
    p_eff = torch.linalg.solve(H, G).diagonal(dim1=1, dim2=2).sum(-1)
    rows = 2.0 * r.shape[1]
    med = (r ** 2).sum(-1).median(dim=-1).values / (2.0 * math.log(2.0))
    return torch.sqrt(med * rows / (rows - p_eff).clamp(min=1.0)).to(params.identity.dtype)


def _step(sys: LandmarkSystems, data: LandmarkData, x: _Point, lam: torch.Tensor,
          cfg: LMConfig) -> _Point:
    """The damped, projected Gauss-Newton step of every fit (module docstring)."""
    theta = x.theta
    B = theta.shape[0]
    P = data.prior_precision.shape[0]
    H, g = _normal(sys, data, x, cfg)
    n = H.shape[-1]
    use_f = cfg.focal_sigma is not None
    H = H + lam[:, None, None] * torch.diag_embed(H.diagonal(dim1=1, dim2=2).clamp(min=1e-9))
    # projected step: hold variables at a bound whose descent direction leaves the box
    lo = torch.cat([data.lo, torch.full((n - P,), -torch.inf, dtype=H.dtype, device=H.device)])
    hi = torch.cat([data.hi, torch.full((n - P,), torch.inf, dtype=H.dtype, device=H.device)])
    x0 = torch.cat([theta, torch.zeros(B, n - P, dtype=H.dtype, device=H.device)], 1)
    held = ((x0 <= lo) & (g < 0)) | ((x0 >= hi) & (g > 0))
    for _ in range(3):
        free = (~held).to(H.dtype)
        Hm = H * free[:, :, None] * free[:, None, :] + torch.diag_embed(1.0 - free)
        d = torch.linalg.solve(Hm, (g * free)[..., None])[..., 0]
        nxt = torch.minimum(torch.maximum(x0 + d, lo), hi)
        # a free variable that the step pushed past a bound is held for the next solve
        out = ((x0 + d < lo) | (x0 + d > hi)) & ~held
        if not bool(out.any()):
            break
        held = held | out
    d = nxt - x0
    k = data.n_modes
    return _Point(nxt[:, :P], axis_angle_to_matrix(d[:, P:P + 3]) @ x.R,
                  x.t + d[:, P + 3:P + 6], x.log_f + d[:, -1] if use_f else x.log_f,
                  x.c + d[:, P + 6:P + 6 + k])


def _grazing(sys: LandmarkSystems, data: LandmarkData, x: _Point, cfg: LMConfig
             ) -> LandmarkData:
    """``data`` with the fixed landmarks' whitening scaled by their view-angle weights."""
    if cfg.grazing_power <= 0 or sys.corners is None:
        return data
    n = sys.landmark_normals(x.theta) @ x.R.transpose(1, 2)  # camera frame
    p = sys.landmarks(x.theta) @ x.R.transpose(1, 2) + x.t[:, None]
    cos = -(n * p).sum(-1) / p.norm(dim=-1).clamp(min=1e-9)
    c = cos.clamp(min=cfg.grazing_floor) ** cfg.grazing_power
    # landmarks on a vertex (no triangle, no normal) keep their weight
    c = torch.where(n.norm(dim=-1) > 0, c, torch.ones_like(c))
    return replace(data, W_fixed=data.W_fixed * c[..., None, None])


def solve_landmarks(sys: LandmarkSystems, data: LandmarkData, params: FitParams,
                    config: LMConfig | None = None) -> tuple[FitParams, int]:
    """Minimise the landmark energy of B fits from ``params`` (module docstring).

    Args:
        sys: the fit's landmark and contour systems (:meth:`FitProblem.systems`; any
            dtype, solved in float64).
        data: targets and whitening.
        params: the starting point.

    Returns:
        ``(params, steps)``: the solution (in ``params``' dtype) and the steps taken.
    """
    cfg = config or LMConfig()
    f64 = torch.float64
    dtype = params.identity.dtype
    prob = sys.to(f64)
    base = data.to(f64)
    K = params.identity.shape[1]
    x = _Point.of(params.to(f64), prob, base, cfg.robust_scale)
    data = _grazing(prob, base, x, cfg)
    e = _total(prob, data, x, K, cfg)
    lam = torch.full_like(e, cfg.damping)
    active = torch.ones_like(e, dtype=torch.bool)
    steps = 0
    for steps in range(1, cfg.iterations + 1):  # noqa: B007
        if cfg.grazing_power > 0 and steps > 1:  # weights of the current iterate
            data = _grazing(prob, base, x, cfg)
            e = _total(prob, data, x, K, cfg)
        q = _step(prob, data, x, lam, cfg)
        e_new = _total(prob, data, q, K, cfg)
        ok = torch.isfinite(e_new) & (e_new < e) & active & (q.t[:, 2] > 0)
        rel = torch.where(ok, (e - e_new) / e.abs().clamp(min=1e-12), torch.zeros_like(e))
        m = ok[:, None]
        x = _Point(torch.where(m, q.theta, x.theta), torch.where(m[..., None], q.R, x.R),
                   torch.where(m, q.t, x.t), torch.where(ok, q.log_f, x.log_f),
                   torch.where(m, q.c, x.c))
        e = torch.where(ok, e_new, e)
        lam = torch.where(ok, lam / 3.0, lam * 5.0).clamp(1e-9, 1e9)
        # a fit is done once a kept step gains almost nothing or λ has run away
        active = active & ~((ok & (rel < cfg.tolerance)) | (lam >= 1e9))
        if not bool(active.any()):
            break
    p = FitParams(identity=x.theta[:, :K], expression=x.theta[:, K:],
                  axis_angle=matrix_to_axis_angle(x.R), translation=x.t, log_focal=x.log_f)
    return p.to(dtype), steps
