"""Linear maps between latent spaces: least squares (paper Eq. 5–6), ridge with
cross-validation, and the conditional Gaussian.

Used twice by the paper: CFHM-reg's ``W_hf`` from face to head parameters (Sec. 3.1), and
the face+ear → head regressor of the single-image reconstruction (Sec. 5). Samples are
stacked as rows here (``X (n, d_in)``, ``Y (n, d_out)``); the paper's column matrices are
``C_f = X^T``, ``C_h = Y^T``, so ``W_hf = C_h C_f^T (C_f C_f^T)^-1 = (X^+ Y)^T``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._validate import as_array
from .errors import InvalidInputError, ShapeMismatchError

__all__ = ["LinearMap", "fit_least_squares", "fit_ridge", "fit_ridge_cv", "fit_floored_gaussian",
           "ConditionalGaussian", "condition_gaussian"]


@dataclass(frozen=True, eq=False)
class LinearMap:
    """``y = W x + b``.

    Attributes:
        weight: (d_out, d_in) ``W`` (the paper's ``W_hf`` when x = face, y = head params).
        bias: (d_out,); zero for the paper's plain least squares (no intercept), which
            suits standard-normal coefficients with zero mean.
        ridge: the ridge strength used (0 for least squares).
        cv_errors: mean squared validation error per candidate strength, if chosen by CV.
        alphas: the candidate strengths, if chosen by CV.
    """

    weight: np.ndarray
    bias: np.ndarray
    ridge: float = 0.0
    cv_errors: np.ndarray | None = None
    alphas: np.ndarray | None = None

    @property
    def d_in(self) -> int:
        return self.weight.shape[1]

    @property
    def d_out(self) -> int:
        return self.weight.shape[0]

    def __call__(self, x: object) -> np.ndarray:
        """Apply to (d_in,) or (n, d_in)."""
        x = as_array(x, "x")
        if x.shape[-1] != self.d_in:
            raise ShapeMismatchError(f"x: expected last dimension {self.d_in}, got {x.shape}")
        return x @ self.weight.T + self.bias


def _gram_solve(x: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
    """``(X^T X + alpha I)^+ X^T Y`` through the d_in x d_in Gram matrix.

    Samples usually far outnumber features here, and LAPACK's SVD/QR of tall matrices is
    pathologically slow on some machines (minutes where these GEMMs take milliseconds);
    directions with (numerically) zero variance get zero weight, as with ``lstsq``.
    """
    ev, v = np.linalg.eigh(x.T @ x)
    ev = np.clip(ev, 0.0, None)
    keep = ev + alpha > ev.max(initial=0.0) * 1e-12
    inv = np.where(keep, 1.0 / np.where(keep, ev + alpha, 1.0), 0.0)
    return v @ (inv[:, None] * (v.T @ (x.T @ y)))


def _check_xy(x: object, y: object) -> tuple[np.ndarray, np.ndarray]:
    x = as_array(x, "x")
    y = as_array(y, "y")
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ShapeMismatchError(
            f"x, y: expected (n, d_in) and (n, d_out) with the same n, got {x.shape}, {y.shape}"
        )
    return x, y


def fit_least_squares(x: object, y: object, *, intercept: bool = False) -> LinearMap:
    """The paper's normal-equation solution (Eq. 6), computed stably by ``lstsq``.

    With ``n >= d_in`` and full column rank this equals ``C_h C_f^T (C_f C_f^T)^-1``.
    """
    x, y = _check_xy(x, y)
    if intercept:
        mx, my = x.mean(0), y.mean(0)
    else:
        mx, my = np.zeros(x.shape[1]), np.zeros(y.shape[1])
    w = _gram_solve(x - mx, y - my, 0.0)
    return LinearMap(w.T, my - mx @ w, 0.0)


def fit_ridge(x: object, y: object, alpha: float, *, intercept: bool = False) -> LinearMap:
    """Ridge regression ``W = Y^T X (X^T X + alpha I)^-1``."""
    x, y = _check_xy(x, y)
    if alpha < 0:
        raise InvalidInputError(f"alpha: expected >= 0, got {alpha}")
    mx = x.mean(0) if intercept else np.zeros(x.shape[1])
    my = y.mean(0) if intercept else np.zeros(y.shape[1])
    w = _gram_solve(x - mx, y - my, float(alpha))
    return LinearMap(w.T, my - mx @ w, float(alpha))


def fit_ridge_cv(
    x: object,
    y: object,
    *,
    alphas: Sequence[float] | None = None,
    folds: int = 5,
    generator=None,
    intercept: bool = False,
) -> LinearMap:
    """Ridge with the strength chosen by k-fold cross-validation (mean squared error).

    Args:
        alphas: candidates (default: 25 values log-spaced over 1e-6..1e4 times the mean
            squared singular value of ``x``).
        generator: torch.Generator for the fold split.
    """
    import torch

    x, y = _check_xy(x, y)
    n = len(x)
    if folds < 2 or folds > n:
        raise InvalidInputError(f"folds: expected 2..{n}, got {folds}")
    if alphas is None:
        scale = float((x**2).sum() / max(min(x.shape), 1))
        alphas = scale * np.logspace(-6, 4, 25)
    alphas = np.asarray(alphas, dtype=np.float64)
    perm = torch.randperm(n, generator=generator).numpy()
    parts = np.array_split(perm, folds)
    errs = np.zeros(len(alphas))
    for k in range(folds):
        val = parts[k]
        tr = np.concatenate([parts[j] for j in range(folds) if j != k])
        xt, yt = x[tr], y[tr]
        mx = xt.mean(0) if intercept else np.zeros(x.shape[1])
        my = yt.mean(0) if intercept else np.zeros(y.shape[1])
        xc = xt - mx
        ev, v = np.linalg.eigh(xc.T @ xc)  # X^T X = V diag(ev) V^T
        ev = np.clip(ev, 0.0, None)
        vty = v.T @ (xc.T @ (yt - my))
        xv = (x[val] - mx) @ v
        for i, a in enumerate(alphas):
            inv = np.where(ev + a > ev.max(initial=0.0) * 1e-12, 1.0 / (ev + a), 0.0)
            pred = xv @ (inv[:, None] * vty) + my
            errs[i] += ((pred - y[val]) ** 2).sum()
    errs /= n * y.shape[1]
    best = float(alphas[int(np.argmin(errs))])
    fitted = fit_ridge(x, y, best, intercept=intercept)
    return LinearMap(fitted.weight, fitted.bias, best, errs, alphas)


def fit_floored_gaussian(x: object, y: object, *, floor: float = 1.0,
                         intercept: bool = True) -> LinearMap:
    """Linear MMSE map ``W = Σ_yx Σ_x⁻¹`` with the input covariance floored at ``floor``.

    For inputs that, where the map is *used*, carry variation the training pairs lack.
    CFHM-reg's stage 1 is the case: its pairs are noise-free (the face ``x = p_f`` is an
    exact linear function of the head ``y = p_h``), so least squares inverts directions
    in which a head barely moves the face (sample variance ``λ ≪ 1``) with weights
    ``∝ 1/√λ`` — and a real scan's coefficients, which are N(0, I) under the face model
    and thus have variance ≈ 1 in *every* direction, get amplified (measured on the
    synthetic default: scans of ``|p_f| ≈ 10`` mapped to heads of ``|p_h| ≈ 50-70``, the
    ears pulled 14 mm into the head). Modelling a scan as the head-induced face plus
    independent detail whose total covariance is the face model's own prior, floored so
    that it is never below what the heads induce,

        Σ_x = U diag(max(λ_i, floor)) Uᵀ   (``U, λ`` the eigen-decomposition of the
                                             sample covariance of x),

    the best linear predictor is ``W = Σ_yx Σ_x⁻¹`` (sample cross-covariance): directions
    the heads move strongly (λ ≥ floor) are inverted exactly as by least squares; weak
    ones are shrunk in proportion to how little they tell. ``floor`` is the prior variance
    of the inputs (1 for standard-normal model coefficients).
    """
    x, y = _check_xy(x, y)
    if not floor > 0:
        raise InvalidInputError(f"floor: expected > 0, got {floor}")
    mx = x.mean(0) if intercept else np.zeros(x.shape[1])
    my = y.mean(0) if intercept else np.zeros(y.shape[1])
    xc, yc = x - mx, y - my
    n = len(x)
    ev, u = np.linalg.eigh(xc.T @ xc / n)
    inv = 1.0 / np.maximum(np.clip(ev, 0.0, None), floor)
    cxy = xc.T @ yc / n  # (d_in, d_out) = Σ_xy
    w = u @ (inv[:, None] * (u.T @ cxy))  # Σ_x⁻¹ Σ_xy
    return LinearMap(w.T, my - mx @ w, 0.0)


@dataclass(frozen=True, eq=False)
class ConditionalGaussian:
    """The joint Gaussian of (x, y) estimated from samples, conditioned on x.

    ``y | x ~ N(mu_y + S_yx S_xx^-1 (x - mu_x), S_yy - S_yx S_xx^-1 S_xy)``. The mean is the
    least-squares regression with intercept; the covariance is what the face and ears do
    not determine (e.g. the back of the cranium), which ``cov_y`` exposes.

    Attributes:
        regression: the conditional-mean map.
        cov_y: (d_out, d_out) conditional covariance (independent of x).
    """

    regression: LinearMap
    cov_y: np.ndarray

    @classmethod
    def fit(cls, x: object, y: object, *, jitter: float = 1e-9) -> ConditionalGaussian:
        x, y = _check_xy(x, y)
        n = len(x)
        mx, my = x.mean(0), y.mean(0)
        xc, yc = x - mx, y - my
        sxx = xc.T @ xc / (n - 1) + jitter * np.eye(x.shape[1])
        sxy = xc.T @ yc / (n - 1)
        syy = yc.T @ yc / (n - 1)
        w = np.linalg.solve(sxx, sxy)  # (d_in, d_out)
        cov = syy - sxy.T @ w
        cov = (cov + cov.T) / 2
        return cls(LinearMap(w.T, my - mx @ w), cov)

    def mean(self, x: object) -> np.ndarray:
        return self.regression(x)

    def __call__(self, x: object) -> np.ndarray:
        return self.regression(x)


def condition_gaussian(
    mean_h: object,
    mean_y: object,
    cov_hh: object,
    cov_hy: object,
    cov_yy: object,
    y: object,
    noise: object | None = None,
    *,
    jitter: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray]:
    """``h | y`` for jointly Gaussian ``(h, y*)`` observed with additive noise ``y = y* + ε``,
    ``ε ~ N(0, R)`` independent of ``h`` (DESIGN.md, "Regression with observation noise"):

        h | y ~ N(μ_h + Σ_hy (Σ_yy + R)⁻¹ (y − μ_y),  Σ_hh − Σ_hy (Σ_yy + R)⁻¹ Σ_yh).

    ``R = 0`` (``noise=None``) is the noise-free conditional (:class:`ConditionalGaussian`
    with the same ``jitter``); ``R → ∞`` returns the prior ``(μ_h, Σ_hh)``.

    Args:
        mean_h, mean_y: (d_h,), (d_y,) prior means.
        cov_hh, cov_hy, cov_yy: (d_h, d_h), (d_h, d_y), (d_y, d_y) prior covariances.
        y: (d_y,) or (n, d_y) observations (a known noise mean should be subtracted first).
        noise: (d_y, d_y) ``R`` (symmetric positive semi-definite) or ``None``.
        jitter: added to the diagonal of ``Σ_yy + R`` (a singular ``Σ_yy``, e.g. the same
            quantity observed twice, needs ``R`` or the jitter to be invertible).

    Returns:
        mean (d_h,) or (n, d_h), covariance (d_h, d_h).
    """
    mh, my = as_array(mean_h, "mean_h"), as_array(mean_y, "mean_y")
    shh, shy, syy = (as_array(cov_hh, "cov_hh"), as_array(cov_hy, "cov_hy"),
                     as_array(cov_yy, "cov_yy"))
    dh, dy = len(mh), len(my)
    for name, m, shape in (("cov_hh", shh, (dh, dh)), ("cov_hy", shy, (dh, dy)),
                           ("cov_yy", syy, (dy, dy))):
        if m.shape != shape:
            raise ShapeMismatchError(f"{name}: expected {shape}, got {m.shape}")
    yv = as_array(y, "y")
    if yv.shape[-1] != dy:
        raise ShapeMismatchError(f"y: expected last dimension {dy}, got {yv.shape}")
    s = syy + jitter * np.eye(dy)
    if noise is not None:
        r = as_array(noise, "noise")
        if r.shape != (dy, dy):
            raise ShapeMismatchError(f"noise: expected {(dy, dy)}, got {r.shape}")
        s = s + (r + r.T) / 2
    gain = np.linalg.solve(s, shy.T).T  # Σ_hy (Σ_yy + R)⁻¹, (d_h, d_y)
    mean = mh + (yv - my) @ gain.T
    cov = shh - gain @ shy.T
    return mean, (cov + cov.T) / 2
