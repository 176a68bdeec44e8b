"""Helpers shared by the model importers (internal)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, HeadreconError
from ..pca import ORTHONORMAL_TOL, PCAModel

log = logging.getLogger(__name__)


def checked(path: Path, arr: object, name: str, *, ndim: int | None = None) -> np.ndarray:
    """``arr`` as a finite float64 array, else :class:`FileFormatError` naming ``path``."""
    try:
        a = np.asarray(arr)
    except Exception as exc:  # pragma: no cover - numpy raises many types
        raise FileFormatError(path, f"{name}: not an array ({exc})") from exc
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise FileFormatError(path, f"{name}: expected a numeric array, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if ndim is not None and a.ndim != ndim:
        raise FileFormatError(path, f"{name}: expected {ndim} dimensions, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise FileFormatError(
            path, f"{name}: expected finite values, got {int((~np.isfinite(a)).sum())} NaN/inf"
        )
    return a


def faces_from(path: Path, arr: object, n_vertices: int, *, one_based: bool, name="faces"):
    """A triangle list ``(F, 3)`` int64 (0-based) from ``(F, 3)`` or ``(3, F)`` data."""
    f = checked(path, arr, name, ndim=2)
    if f.shape[1] != 3 and f.shape[0] == 3:
        f = f.T
    if f.shape[1] != 3:
        raise FileFormatError(path, f"{name}: expected shape (F, 3), got {f.shape}")
    if not np.array_equal(f, np.round(f)):
        raise FileFormatError(path, f"{name}: expected integer vertex indices")
    f = f.astype(np.int64)
    if one_based:
        if f.size and f.min() < 1:
            raise FileFormatError(
                path, f"{name}: expected 1-based indices (min 1), got min {f.min()}"
            )
        f = f - 1
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise FileFormatError(
            path, f"{name}: expected vertex indices in [0, {n_vertices}), "
            f"got [{f.min()}, {f.max()}]"
        )
    return f


def flat_to_vertices(path: Path, flat: np.ndarray, name: str) -> np.ndarray:
    """``(3N,)`` xyzxyz to ``(N, 3)``."""
    flat = np.asarray(flat).reshape(-1)
    if flat.size % 3:
        raise FileFormatError(path, f"{name}: expected a length divisible by 3, got {flat.size}")
    return flat.reshape(-1, 3)


def pca_from_orthonormal(
    path: Path,
    mean: np.ndarray,
    basis: np.ndarray,
    variances: np.ndarray,
    faces: np.ndarray,
    *,
    tol: float = ORTHONORMAL_TOL,
) -> PCAModel:
    """A PCA model from an orthonormal basis ``(3N, K)`` and variances ``(K,)``.

    Raises :class:`FileFormatError` when the basis is not orthonormal to ``tol`` (the
    file then holds something else, e.g. a scaled basis) or the pieces disagree.
    """
    err = _basis_error(path, mean, basis, variances, "basis")
    if err > tol:  # huge values give err = inf: refused too
        raise FileFormatError(
            path, f"basis: expected orthonormal columns (to {tol:g}), got max |U^T U - I| = "
            f"{err:.3g} (a scaled basis?)"
        )
    return _pca(path, mean, basis, variances, faces)


def _basis_error(path: Path, mean: np.ndarray, basis: np.ndarray, variances: np.ndarray,
                 what: str) -> float:
    """max |U^T U - I| of ``basis`` U (3N, K) (inf where it overflows, 0 for K = 0), after
    checking its shape against ``mean`` (N, 3) and ``variances`` (K,), >= 0."""
    n = len(mean)
    if basis.ndim != 2 or basis.shape[0] != 3 * n:
        raise FileFormatError(
            path, f"{what}: expected shape ({3 * n}, K) for {n} vertices, got {basis.shape}"
        )
    k = basis.shape[1]
    if variances.shape != (k,):
        raise FileFormatError(path, f"variances: expected shape ({k},), got {variances.shape}")
    if (variances < 0).any():
        raise FileFormatError(path, f"variances: expected >= 0, got min {variances.min():.3g}")
    if not k:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        err = float(np.abs(basis.T @ basis - np.eye(k)).max())
    return err if np.isfinite(err) else float("inf")


def _pca(path: Path, mean, basis, variances, faces) -> PCAModel:
    """:class:`PCAModel`, its validation errors reported as the file's format errors."""
    try:
        return PCAModel(mean, basis, variances, faces)
    except HeadreconError as exc:
        raise FileFormatError(path, str(exc)) from exc


def pca_from_basis(
    path: Path,
    mean: np.ndarray,
    basis: np.ndarray,
    variances: np.ndarray,
    faces: np.ndarray,
    *,
    what: str = "basis",
    tol: float = ORTHONORMAL_TOL,
) -> tuple[PCAModel, dict]:
    """A PCA model for the Gaussian ``N(mean, U diag(lambda) U^T)`` a file defines.

    ``basis`` ``U`` (3N, K) and ``variances`` ``lambda`` (K,) are what the file stores,
    already interpreted by its format's rules (e.g. statismo 0.8's scaled basis divided by
    ``sqrt(lambda)``). Files of the peers (scalismo, statismo, eos, menpo) use ``U`` as it
    is, orthonormal or not: their samples are ``mean + U diag(sqrt(lambda)) c``.

    * ``U`` orthonormal to ``tol`` (max |U^T U - I|): kept as it is.
    * Otherwise the same Gaussian is re-decomposed exactly: the thin SVD
      ``U diag(sqrt(lambda)) = W S V^T`` gives the basis ``W`` (orthonormal) and variances
      ``S^2``, so ``W diag(S^2) W^T = U diag(lambda) U^T`` (the covariance is kept; the
      coefficients are rotated, ``c' = V^T c``; K stays, directions the file's basis
      does not span get variance 0). Logged at INFO, never refused.

    Returns:
        the model and facts for ``ModelInfo.extra``: ``basis_orthonormality_error`` (max
        |U^T U - I| of the file's basis) and ``basis_reorthonormalized`` (bool).

    Raises:
        FileFormatError: shapes disagree, a variance is negative, or values overflow.
    """
    err = _basis_error(path, mean, basis, variances, what)
    if not np.isfinite(err):
        raise FileFormatError(path, f"{what}: values too large (U^T U overflows)")
    facts = {"basis_orthonormality_error": err, "basis_reorthonormalized": err > tol}
    if err > tol:
        log.info(
            "%s: %s is not orthonormal (max |U^T U - I| = %.3g > %g); re-decomposing the same "
            "Gaussian by a thin SVD of U diag(sqrt(lambda)): covariance U diag(lambda) U^T kept, "
            "coefficients rotated", path, what, err, tol)
        w, s, _ = np.linalg.svd(basis * np.sqrt(variances)[None, :], full_matrices=False)
        basis, variances = w, s**2
    return _pca(path, mean, basis, variances, faces), facts


def pca_from_scaled_modes(
    path: Path,
    mean: np.ndarray,
    modes: np.ndarray,
    faces: np.ndarray,
    *,
    orthonormalize: bool | None = None,
    tol: float = ORTHONORMAL_TOL,
) -> tuple[PCAModel, dict]:
    """A PCA model from modes already scaled to standard-normal coefficients.

    The source model is ``x = mean + sum_i c_i m_i`` with ``c ~ N(0, I)`` and modes
    ``m_i`` ``(3N,)`` (columns of ``modes`` ``(3N, K)``).

    * If the modes are pairwise orthogonal to ``tol`` (max |cos| between modes) and
      ``orthonormalize`` is not True, the basis is ``m_i / |m_i|`` and the variance
      ``|m_i|^2``: then ``PCAModel.instance(c)`` equals ``mean + sum_i c_i m_i`` for the
      *same* coefficients, and the distribution is the source's exactly.
    * Otherwise (or with ``orthonormalize=True``) the thin SVD ``M = W S V^T`` gives basis
      ``W`` and variances ``S^2``: the same Gaussian ``N(mean, M M^T)``, but coefficients
      are rotated (``c' = V^T c``). ``orthonormalize=False`` with non-orthogonal modes
      raises instead.

    Returns:
        the model and facts for ``ModelInfo.extra`` (``modes_max_abs_cos``,
        ``orthonormalized``).
    """
    n = len(mean)
    if modes.ndim != 2 or modes.shape[0] != 3 * n:
        raise FileFormatError(
            path, f"modes: expected shape ({3 * n}, K) for {n} vertices, got {modes.shape}"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(modes, axis=0)
    if not np.isfinite(norms).all():
        raise FileFormatError(path, "modes: values too large (norm overflows)")
    if (norms == 0).any():
        raise FileFormatError(path, f"modes: {int((norms == 0).sum())} modes are all zero")
    k = modes.shape[1]
    u = modes / norms
    max_cos = float(np.abs(u.T @ u - np.eye(k)).max()) if k else 0.0
    orthogonal = max_cos <= tol
    facts = {"modes_max_abs_cos": max_cos}
    if orthonormalize is False and not orthogonal:
        raise FileFormatError(
            path, f"modes: expected pairwise orthogonal modes (|cos| <= {tol:g}), got {max_cos:.3g}"
        )
    if orthogonal and not orthonormalize:
        basis, var = u, norms**2
        facts["orthonormalized"] = False
    else:
        log.info("%s: modes not orthogonal (max |cos| %.3g); orthonormalising by SVD",
                 path, max_cos)
        w, s, _ = np.linalg.svd(modes, full_matrices=False)
        basis, var = w, s**2
        facts["orthonormalized"] = True
    return _pca(path, mean, basis, var, faces), facts


def as_path(path: str | os.PathLike[str]) -> Path:
    return Path(os.fspath(path)).expanduser()
