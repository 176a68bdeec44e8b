"""Robust location of a point cloud: the geometric median by Weiszfeld's algorithm."""

from __future__ import annotations

import numpy as np

from ..errors import InvalidInputError, ShapeMismatchError

__all__ = ["geometric_median"]


def geometric_median(points: np.ndarray, *, iterations: int = 50, eps: float = 1e-9,
                     tol: float = 1e-7) -> np.ndarray:
    """The point minimising the sum of Euclidean distances to ``points`` (N, 3).

    Weiszfeld (1937), as in Vardi & Zhang (2000), Eq. (1.2): ``m <- sum_i w_i x_i / sum_i
    w_i`` with ``w_i = 1 / max(|x_i - m|, eps)``, started from the coordinate-wise median.
    The floor ``eps`` keeps an iterate that lands on a data point finite (Weiszfeld's
    division by zero); the loop stops when a step moves less than ``tol``.

    Args:
        points: (N, 3) float, any unit (mm in the callers); N >= 1.
        iterations: the most Weiszfeld steps.
        eps: floor on the distances, in the points' unit.
        tol: the step below which the iteration has converged, in the points' unit.

    Returns:
        (3,) float64, in the points' unit and frame.
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ShapeMismatchError(f"points: expected shape (N, 3), got {x.shape}")
    if len(x) == 0:
        raise InvalidInputError("points: expected at least one point, got 0")
    m = np.median(x, axis=0)
    for _ in range(iterations):
        w = 1.0 / np.maximum(np.linalg.norm(x - m, axis=1), eps)
        new = (w[:, None] * x).sum(0) / w.sum()
        if np.linalg.norm(new - m) < tol:
            return new
        m = new
    return m
