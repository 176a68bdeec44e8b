"""Cumulative error distributions (CED), their area (AUC) and failure rate.

The protocol behind the paper's Tables 1–2 (as in iBUG's in-the-wild 3DMM evaluation): per
ground-truth vertex the distance to the reconstructed surface, divided by the ground
truth's outer-eye-corner distance, pooled over all vertices of all test heads; the CED is
evaluated on [0, 0.105]; AUC is its integral over that range divided by 0.105; the failure
rate is 1 - CED(0.105).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import as_array
from ..errors import InvalidInputError

__all__ = ["CEDCurve", "ced", "auc", "failure_rate", "DEFAULT_THRESHOLD"]

DEFAULT_THRESHOLD = 0.105


@dataclass(frozen=True)
class CEDCurve:
    """A cumulative error distribution sampled on ``thresholds``.

    Attributes:
        thresholds: (T,) increasing error values (normalised units or mm).
        fraction: (T,) share of errors <= each threshold.
        auc_simpson: AUC by Simpson's rule on a 0.01-step grid (the customary value).
        auc_fine: AUC on a fine grid (exact integral of the empirical CED up to 1e-5).
        failure_rate: 1 - CED(max threshold).
        n: number of pooled errors.
    """

    thresholds: np.ndarray
    fraction: np.ndarray
    auc_simpson: float
    auc_fine: float
    failure_rate: float
    n: int


def _errors(errors: object) -> np.ndarray:
    """Non-negative errors; ``+inf`` marks a failed reconstruction, NaN is refused."""
    e = as_array(errors, "errors", finite=False).ravel()
    if np.isnan(e).any():
        raise InvalidInputError(f"errors: expected numbers, got {int(np.isnan(e).sum())} NaN "
                                "(use +inf for a failed reconstruction)")
    if (e < 0).any():
        raise InvalidInputError("errors: expected non-negative values")
    return e


def ced(errors: object, thresholds: object) -> np.ndarray:
    """Fraction of ``errors`` at or below each threshold, (T,); ``+inf`` errors (failed
    reconstructions) count as above every threshold."""
    e = np.sort(_errors(errors))
    t = as_array(thresholds, "thresholds").ravel()
    if e.size == 0:
        raise InvalidInputError("errors: expected at least one value")
    return np.searchsorted(e, t, side="right") / e.size


def _simpson(y: np.ndarray, dx: float) -> float:
    from scipy.integrate import simpson

    return float(simpson(y, dx=dx))


def auc(errors: object, max_error: float = DEFAULT_THRESHOLD, step: float = 0.01) -> float:
    """Area under the CED on [0, max_error] divided by max_error, Simpson's rule on a grid
    of ``step`` (the grid is snapped so it ends exactly at ``max_error``)."""
    n = max(2, int(round(max_error / step)) + 1)
    t = np.linspace(0.0, max_error, n)
    return _simpson(ced(errors, t), t[1] - t[0]) / max_error


def failure_rate(errors: object, max_error: float = DEFAULT_THRESHOLD) -> float:
    """Share of errors above ``max_error``."""
    return float(1.0 - ced(errors, [max_error])[0])


def ced_curve(errors: object, max_error: float = DEFAULT_THRESHOLD) -> CEDCurve:
    """The full CED summary used in reports and plots."""
    e = _errors(errors)
    t = np.linspace(0.0, max_error, 1001)
    # Exact area of the empirical (step) CED: integral of P(e <= t) dt over [0, T]
    # equals T - mean(min(e, T)) (errors are non-negative).
    exact = float(max_error - np.minimum(e, max_error).mean()) / max_error
    return CEDCurve(
        thresholds=t,
        fraction=ced(e, t),
        auc_simpson=auc(e, max_error, 0.01),
        auc_fine=exact,
        failure_rate=failure_rate(e, max_error),
        n=int(e.size),
    )
