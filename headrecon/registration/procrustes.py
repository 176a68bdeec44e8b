"""Rigid and similarity Procrustes alignment of corresponding point sets, plain and trimmed.

The closed-form least-squares similarity of Umeyama (1991), "Least-squares estimation of
transformation parameters between two point patterns", IEEE TPAMI 13(4), Eqs. (34)–(43),
with per-point weights: minimise ``sum_i w_i || y_i - (s R x_i + t) ||^2`` over a rotation
``R`` (det +1), a scale ``s > 0`` and a translation ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .._validate import as_array
from ..errors import InvalidInputError, ShapeMismatchError
from ._arrays import from_numpy_like, to_numpy

__all__ = [
    "SimilarityTransform",
    "TrimmedProcrustes",
    "procrustes",
    "rigid_procrustes",
    "trimmed_procrustes",
]


@dataclass(frozen=True, eq=False)
class SimilarityTransform:
    """The map ``x -> scale * rotation @ x + translation`` (``b_from_a``).

    Attributes:
        rotation: (3, 3) float64 proper rotation (det +1; det -1 only when a reflection
            was explicitly allowed).
        translation: (3,) float64, mm, in the output frame.
        scale: float > 0.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0

    def __post_init__(self) -> None:
        r = as_array(self.rotation, "rotation", shape=(3, 3))
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise InvalidInputError("rotation: expected an orthogonal 3x3 matrix")
        t = as_array(self.translation, "translation", shape=(3,))
        s = float(self.scale)
        if not (np.isfinite(s) and s > 0):
            raise InvalidInputError(f"scale: expected a finite value > 0, got {self.scale}")
        for arr in (r, t):
            arr.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "scale", s)

    @classmethod
    def identity(cls) -> SimilarityTransform:
        return cls(np.eye(3), np.zeros(3), 1.0)

    @classmethod
    def from_matrix(cls, matrix: object) -> SimilarityTransform:
        """From a (4, 4) homogeneous matrix ``[[s R, t], [0, 1]]``."""
        m = as_array(matrix, "matrix", shape=(4, 4))
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise InvalidInputError(f"matrix: expected last row [0, 0, 0, 1], got {m[3]}")
        a = m[:3, :3]
        s = float(np.cbrt(abs(np.linalg.det(a))))
        if not s > 0:
            raise InvalidInputError("matrix: expected a non-singular linear part")
        return cls(a / s, m[:3, 3], s)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points):
        """Transform points ``(..., 3)`` (numpy array or torch tensor; same type back)."""
        p, like = to_numpy(points, "points")
        if p.shape[-1:] != (3,):
            raise ShapeMismatchError(f"points: expected shape (..., 3), got {tuple(p.shape)}")
        out = self.scale * p @ self.rotation.T + self.translation
        return from_numpy_like(out, like)

    def inverse(self) -> SimilarityTransform:
        """``a_from_b`` for this ``b_from_a``."""
        rt = self.rotation.T
        return SimilarityTransform(rt, -(rt @ self.translation) / self.scale, 1.0 / self.scale)

    def compose(self, other: SimilarityTransform) -> SimilarityTransform:
        """``self ∘ other``: apply ``other`` first, then ``self`` (``c_from_a = c_from_b ∘
        b_from_a``)."""
        return SimilarityTransform(
            self.rotation @ other.rotation,
            self.scale * self.rotation @ other.translation + self.translation,
            self.scale * other.scale,
        )

    def __matmul__(self, other: SimilarityTransform) -> SimilarityTransform:
        return self.compose(other)

    def to_dict(self) -> dict:
        return {
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "scale": self.scale,
        }


def procrustes(
    source: object,
    target: object,
    *,
    weights: object | None = None,
    scale: bool = True,
    allow_reflection: bool = False,
) -> SimilarityTransform:
    """The similarity (or rigid) transform that best maps ``source`` onto ``target``.

    Umeyama (1991), Eqs. (34)–(43), weighted: with weighted means ``mu_x``, ``mu_y``, the
    weighted cross-covariance ``Sigma = sum w (y - mu_y)(x - mu_x)^T / sum w = U D V^T`` and
    ``S = diag(1, 1, sign(det U det V))``: ``R = U S V^T``, ``s = tr(D S) / sigma_x^2``,
    ``t = mu_y - s R mu_x``.

    Args:
        source: (N, 3) points, mm (numpy or torch).
        target: (N, 3) corresponding points, mm.
        weights: optional (N,) non-negative weights (at least three points with
            weight > 0 for a unique rotation).
        scale: estimate the scale (similarity); ``False`` gives the rigid transform.
        allow_reflection: allow det(R) = -1 when it fits better (default: never).

    Returns:
        ``target_from_source``.
    """
    x, _ = to_numpy(source, "source")
    y, _ = to_numpy(target, "target")
    x = as_array(x, "source", shape=(None, 3))
    y = as_array(y, "target", shape=(len(x), 3))
    if weights is None:
        w = np.ones(len(x))
    else:
        w, _ = to_numpy(weights, "weights")
        w = as_array(w, "weights", shape=(len(x),))
        if (w < 0).any():
            raise InvalidInputError(f"weights: expected non-negative values, got min {w.min()}")
    if int((w > 0).sum()) < 3:
        raise InvalidInputError(
            f"source/target: expected at least 3 points with weight > 0, got {int((w > 0).sum())}"
        )
    wsum = w.sum()
    mx = w @ x / wsum
    my = w @ y / wsum
    xc, yc = x - mx, y - my
    cov = (yc * w[:, None]).T @ xc / wsum  # (3, 3) = Sigma_xy of Umeyama Eq. (38)
    u, d, vt = np.linalg.svd(cov)
    s_diag = np.ones(3)
    if not allow_reflection and np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_diag[2] = -1.0
    r = (u * s_diag) @ vt
    if scale:
        var_x = float(w @ (xc**2).sum(1) / wsum)
        if not var_x > 0:
            raise InvalidInputError("source: expected points that are not all coincident")
        c = float((d * s_diag).sum() / var_x)
        if not c > 0:
            raise InvalidInputError("source/target: degenerate configuration (scale <= 0)")
    else:
        c = 1.0
    t = my - c * r @ mx
    return SimilarityTransform(r, t, c)


def rigid_procrustes(
    source: object, target: object, *, weights: object | None = None
) -> SimilarityTransform:
    """:func:`procrustes` with ``scale=False`` (rotation and translation only)."""
    return procrustes(source, target, weights=weights, scale=False)


class TrimmedProcrustes(NamedTuple):
    """Result of :func:`trimmed_procrustes`.

    Attributes:
        transform: ``target_from_source``, fitted on ``inliers``.
        inliers: (N,) bool, the pairs the transform was fitted on.
    """

    transform: SimilarityTransform
    inliers: np.ndarray


def trimmed_procrustes(
    source: np.ndarray,
    target: np.ndarray,
    *,
    keep: float = 0.8,
    rounds: int = 3,
    scale: bool = True,
    min_points: int = 3,
) -> TrimmedProcrustes:
    """:func:`procrustes` refitted on the ``keep`` share of pairs with the smallest residuals.

    A least-trimmed-squares start that one far point cannot move (Rousseeuw 1984's LTS,
    by concentration steps as in Rousseeuw & Van Driessen 2006): fit on all pairs whose
    points are finite, then ``rounds`` times keep the finite pairs whose residual
    ``|T(x) - y|`` is at most the ``keep`` quantile and refit on them. A round that would
    keep fewer than ``min_points`` pairs stops the loop and the previous fit stands.

    Args:
        source: (N, 3) points, mm; rows with a NaN or inf are left out.
        target: (N, 3) corresponding points, mm; the same.
        keep: share of the finite pairs kept in each round, in (0, 1].
        rounds: trimming rounds (0: the plain fit on the finite pairs).
        scale: estimate the scale (similarity); ``False`` gives the rigid transform.
        min_points: the fewest pairs a round may keep (at least 3).

    Returns:
        ``(transform, inliers)``: see :class:`TrimmedProcrustes`.
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1:] != (3,):
        raise ShapeMismatchError(f"source/target: expected two (N, 3) arrays, got {x.shape} "
                                 f"and {y.shape}")
    if not 0 < keep <= 1:
        raise InvalidInputError(f"keep: expected a share in (0, 1], got {keep}")
    if min_points < 3:
        raise InvalidInputError(f"min_points: expected at least 3, got {min_points}")
    ok = np.isfinite(x).all(1) & np.isfinite(y).all(1)
    mask = ok
    t = procrustes(x[mask], y[mask], scale=scale)
    for _ in range(rounds):
        r = np.full(len(x), np.inf)
        r[ok] = np.linalg.norm(t.apply(x[ok]) - y[ok], axis=1)
        trimmed = ok & (r <= np.quantile(r[ok], keep))
        if trimmed.sum() < min_points:
            break
        mask = trimmed
        t = procrustes(x[mask], y[mask], scale=scale)
    return TrimmedProcrustes(t, mask)
