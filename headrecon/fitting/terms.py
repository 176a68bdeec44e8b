"""Pure loss terms of the fit: landmark likelihoods and priors.

Every term is a negative log-likelihood ``½ Σ ρ(|r|²)`` of a residual ``r`` already
expressed in noise units. For a landmark ``l`` with detected position ``y_l`` (px) and
2D error covariance ``Σ_l`` (px²), the residual is ``r_l = W_l (π(X_l) - y_l)`` with a
whitening matrix ``W_l`` such that ``W_lᵀ W_l = Σ_l⁻¹``:

* isotropic noise ``σ s`` (``σ`` in units of the face size ``s`` in pixels):
  ``W_l = I / (σ s)``;
* sliding landmarks (points placed along a curve by spacing, not at a feature — the nose
  ridge): ``W_l = (n nᵀ + t tᵀ / f) / (σ s)`` with the detected curve's tangent ``t`` and
  normal ``n`` (:func:`sliding_whitening`);
* measured per-point covariances (dense landmarks, :mod:`.dense`), stored in units of
  ``s²``: ``W_l = Σ_l^{-½} / s`` (:func:`covariance_whitening`).

``ρ`` is Geman-McClure (Geman & McClure 1987): ``ρ(x²) = x² k² / (k² + x²)``, quadratic
below ``k`` and saturating at ``k²``, so a few gross detector errors do not pull the fit.
Priors: ``½ |α|²`` (identity, standard normal), ``½ |w / σ_w|²`` (expressions),
``½ ((log f - log f₀) / σ_f)²`` (focal length).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["geman_mcclure", "geman_mcclure_weight", "sliding_whitening",
           "covariance_whitening", "robust_sum", "prior_terms"]


def geman_mcclure(x2: torch.Tensor, k: float) -> torch.Tensor:
    """Geman-McClure ``ρ`` of squared normalised residuals: ``x² k² / (k² + x²)``."""
    k2 = k * k
    return x2 * k2 / (k2 + x2)


def geman_mcclure_weight(x2: torch.Tensor, k: float) -> torch.Tensor:
    """``dρ/d(x²) = k⁴ / (k² + x²)²``: the IRLS weight of a residual (1 at x = 0)."""
    k2 = k * k
    return (k2 / (k2 + x2)) ** 2


def robust_sum(r: torch.Tensor, k: float) -> torch.Tensor:
    """``½ Σ_l ρ(|r_l|²)`` over the points of whitened residuals ``r`` (B, L, 2) -> (B,)."""
    return 0.5 * geman_mcclure((r ** 2).sum(-1), k).sum(-1)


def sliding_whitening(y: torch.Tensor, names: Sequence[str],
                      groups: Sequence[Sequence[str]], factor: float) -> torch.Tensor:
    """(B, L, 2, 2) unit-σ whitening matrices of landmarks ``y`` (B, L, 2) named ``names``.

    Identity, except for the landmarks of each group in ``groups`` (at least two of its
    names present): ``n nᵀ + t tᵀ / factor`` with ``t`` the unit tangent of the group's
    detected polyline at the point (central difference, one-sided at the ends) and ``n``
    its normal (``factor = inf``: free along the curve).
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


def covariance_whitening(covariance: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """``Σ^{-½}`` of symmetric positive-definite 2×2 covariances (..., 2, 2).

    Args:
        covariance: (..., 2, 2), in any units (the whitened residual is in their σ).
        floor: eigenvalues are raised to at least ``floor`` first (keeps a point that the
            calibration saw as nearly exact from dominating the fit).

    The symmetric square root (``V diag(λ^{-½}) Vᵀ``) keeps ``W`` symmetric, so the
    whitened residual of an isotropic covariance is the plain scaled residual.
    """
    lam, vec = torch.linalg.eigh(covariance)
    lam = lam.clamp(min=max(floor, 1e-12))
    return (vec * lam.rsqrt()[..., None, :]) @ vec.transpose(-1, -2)


def prior_terms(identity: torch.Tensor, expression: torch.Tensor, log_focal: torch.Tensor,
                *, expression_sigma: float, log_f0: torch.Tensor,
                focal_sigma: float) -> dict[str, torch.Tensor]:
    """The three prior energies, each (B,)."""
    return {
        "identity_prior": 0.5 * (identity ** 2).sum(1),
        "expression_prior": 0.5 * (expression ** 2).sum(1) / expression_sigma ** 2,
        "focal_prior": 0.5 * ((log_focal - log_f0) / focal_sigma) ** 2,
    }
