"""Closed-form steps of the landmark initialisation.

**Linear shape and expression fit** (eos's ``fitting::fit_shape_to_landmarks_linear``,
Huber et al., VISAPP 2016, which follows Aldrian & Smith, "Inverse Rendering of Faces with
a 3D Morphable Model", PAMI 2013, Eq. 19-23 for an affine camera). Here the camera is the
full pinhole, linearised: a landmark ``X_l(θ) = m_l + A_l θ`` (mean position plus the
landmark's rows of the stacked identity/expression basis, ``θ = [α; w]``) projects to
``y_l`` when ``(K_{1:2} - y_l K_3)(R X_l + t) = 0`` (two equations linear in θ, the DLT
form). Dividing by the current depth ``z_l⁰`` of the landmark makes each row a residual in
pixels (exact when ``z_l = z_l⁰``), so with noise ``σ_l`` px and priors the estimate is

    θ* = argmin_θ  Σ_l |J_l θ + c_l|² / σ_l² + θᵀ Λ θ,    lo ≤ θ ≤ hi,
    J_l = M_l R A_l / z_l⁰,  c_l = M_l (R m_l + t) / z_l⁰,  M_l = K_{1:2} - y_l K_3,

with ``Λ = diag(1, ..., 1, 1/σ_w², ...)``: ``α ~ N(0, I)`` is the Tikhonov term of eos
(its ``lambda``) in standard-normal units, and the blendshape weights get a Gaussian
prior plus box bounds (eos's ``fit_expressions`` uses non-negative least squares). The
box-constrained quadratic is solved exactly by an active-set loop (:func:`box_qp`); the
depths ``z⁰`` are updated and
the solve repeated (``passes``), which converges to the perspective least-squares fit.

**Anisotropic landmark noise.** Every function here takes the noise either as ``σ_l``
(isotropic, pixels) or as a whitening matrix ``W_l`` (2×2, ``W_lᵀ W_l = Σ_l⁻¹``) so that
the residual in noise units is ``W_l (π(X_l) - y_l)``; ``|r|² / σ_l²`` is the case
``W_l = I / σ_l``. Sliding landmarks (points placed along a curve, e.g. the nose ridge,
whose position along it the annotation does not fix) use
``W_l = (n nᵀ + t tᵀ / s) / σ_l`` with the curve's tangent ``t`` and normal ``n`` and a
large along-curve factor ``s`` (:func:`whitening`).
"""

from __future__ import annotations

import torch

from ..camera import transform_points

__all__ = ["linear_landmark_fit", "box_qp", "whitening"]


def whitening(sigma: torch.Tensor) -> torch.Tensor:
    """(L, 2, 2) whitening matrices from σ (L,) or from (L, 2, 2) matrices (returned as is)."""
    if sigma.ndim == 1:
        eye = torch.eye(2, dtype=sigma.dtype, device=sigma.device)
        return eye[None] / sigma[:, None, None]
    if sigma.ndim != 3 or sigma.shape[1:] != (2, 2):
        raise ValueError(f"sigma: expected (L,) or (L, 2, 2), got {tuple(sigma.shape)}")
    return sigma


def box_qp(H: torch.Tensor, g: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
           iterations: int = 300) -> torch.Tensor:
    """``argmin ½ θᵀ H θ - gᵀ θ`` subject to ``lo ≤ θ ≤ hi`` (H symmetric positive definite).

    An active-set loop (fix the variables that leave their box at their bound, re-solve
    the rest, free a fixed variable whose gradient points into the box) finds the exact
    minimiser in a few solves; if it has not settled after 20 rounds, accelerated
    projected gradient (FISTA, ``iterations`` steps) from its last point finishes.

    Args:
        H: (P, P). g, lo, hi: (P,) (bounds may be ±inf).

    Returns:
        (P,) the minimiser.
    """
    theta = torch.linalg.solve(H, g)
    if bool(((theta >= lo) & (theta <= hi)).all()):
        return theta
    at_lo = theta < lo
    at_hi = theta > hi
    for _ in range(20):
        fixed = at_lo | at_hi
        x = torch.where(at_lo, lo, torch.where(at_hi, hi, torch.zeros_like(theta)))
        free = ~fixed
        if bool(free.any()):
            rhs = g[free] - H[free][:, fixed] @ x[fixed]
            x[free] = torch.linalg.solve(H[free][:, free], rhs)
        out_lo = free & (x < lo)
        out_hi = free & (x > hi)
        if bool(out_lo.any() or out_hi.any()):
            at_lo, at_hi = at_lo | out_lo, at_hi | out_hi
            continue
        grad = H @ x - g
        release = (at_lo & (grad < 0)) | (at_hi & (grad > 0))
        if not bool(release.any()):
            return x
        # free the most violating one only (avoids cycling)
        k = int(torch.argmax(torch.where(release, grad.abs(), torch.zeros_like(grad))))
        at_lo[k] = False
        at_hi[k] = False
    theta = torch.minimum(torch.maximum(x, lo), hi)
    step = 1.0 / torch.linalg.eigvalsh(H)[-1]
    y, prev, tk = theta.clone(), theta.clone(), 1.0
    for _ in range(iterations):
        nxt = torch.minimum(torch.maximum(y - step * (H @ y - g), lo), hi)
        tn = (1.0 + (1.0 + 4.0 * tk * tk) ** 0.5) / 2.0
        y = nxt + ((tk - 1.0) / tn) * (nxt - prev)
        prev, tk = nxt, tn
    return prev


def linear_landmark_fit(
    mean: torch.Tensor,
    basis: torch.Tensor,
    target: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    sigma_px: torch.Tensor,
    prior_precision: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    *,
    passes: int = 2,
    theta0: torch.Tensor | None = None,
) -> torch.Tensor:
    """Coefficients that project the landmarks onto their targets (module docstring).

    Args:
        mean: (L, 3) landmark positions at θ = 0, mm, model frame.
        basis: (L, 3, P) d X_l / d θ.
        target: (L, 2) pixels.
        K: (3, 3) intrinsics. R: (3, 3), t: (3,) cam_from_world.
        sigma_px: (L,) landmark noise, pixels, or (L, 2, 2) whitening matrices (module
            docstring).
        prior_precision: (P,) diagonal of Λ.
        lo, hi: (P,) bounds.
        passes: depth re-linearisations.
        theta0: (P,) the estimate the depths ``z⁰`` are taken at (default 0).

    Returns:
        (P,) θ.
    """
    p = basis.shape[-1]
    theta = torch.zeros(p, dtype=mean.dtype, device=mean.device) if theta0 is None else theta0
    M = K[None, :2, :] - target[:, :, None] * K[None, 2:3, :]  # (L, 2, 3)
    W = whitening(sigma_px)
    MR = W @ M @ R  # (L, 2, 3)
    Mt = W @ M @ t  # (L, 2)
    for _ in range(passes):
        X = mean + torch.einsum("ldp,p->ld", basis, theta)
        z0 = transform_points(X, R, t)[:, 2].clamp(min=1e-6)  # (L,) camera depth
        J = torch.einsum("lkd,ldp->lkp", MR, basis) / z0[:, None, None]  # (L, 2, P)
        c = (torch.einsum("lkd,ld->lk", MR, mean) + Mt) / z0[:, None]  # (L, 2)
        J = J.reshape(-1, p)
        c = c.reshape(-1)
        H = J.T @ J + torch.diag(prior_precision)
        g = -J.T @ c
        theta = box_qp(H, g, lo, hi)
    return theta
