"""Generalized Procrustes analysis of meshes in correspondence.

Gower (1975), "Generalized Procrustes analysis", Psychometrika 40(1); the alternating form
of Dryden & Mardia, *Statistical Shape Analysis* (2016), Sec. 7.3: align every shape to the
current mean by (weighted) Procrustes (Umeyama 1991), re-estimate the mean as the average
of the aligned shapes, repeat until the mean stops moving.

The mean's gauge (its position, orientation and size, which the GPA cost leaves free) is
fixed so that results stay in millimetres in a meaningful frame: the mean is kept rigidly
aligned to the reference shape (the first input unless given) and, with ``scale=True``, its
centroid size is the average centroid size of the inputs.

:func:`generalized_procrustes_stream` is the same algorithm over a
:class:`~headrecon.shape_source.ShapeSource`: one pass over the shapes per iteration, a
batch in memory at a time, keeping only the running mean and (in the last pass) the
per-shape transforms.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .._validate import as_array
from ..errors import InvalidInputError, ShapeMismatchError
from ..shape_source import ShapeSource
from .procrustes import SimilarityTransform, procrustes

__all__ = ["GPAResult", "StreamingGPAResult", "generalized_procrustes",
           "generalized_procrustes_stream"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class GPAResult:
    """Result of :func:`generalized_procrustes`.

    Attributes:
        aligned: (N, V, 3) float64 shapes in the mean's frame, mm.
        mean: (V, 3) float64 Procrustes mean, mm.
        transforms: N transforms, ``mean_frame_from_shape_i``.
        n_iterations: iterations run.
        converged: whether the mean moved less than the tolerance.
        rms: root-mean-square distance of the aligned shapes to the mean, mm.
    """

    aligned: np.ndarray
    mean: np.ndarray
    transforms: tuple[SimilarityTransform, ...]
    n_iterations: int
    converged: bool
    rms: float


def _batch_procrustes(x: np.ndarray, y: np.ndarray, w: np.ndarray, scale: bool):
    """Umeyama (1991) for every shape of ``x`` (N, V, 3) onto ``y`` (V, 3) at once.

    Returns ``(R (N, 3, 3), s (N,), t (N, 3))`` with ``y ≈ s R x + t``.
    """
    wn = w / w.sum()
    mx = np.einsum("v,nvd->nd", wn, x)
    my = wn @ y
    xc = x - mx[:, None]
    yc = y - my
    cov = np.einsum("v,vi,nvj->nij", wn, yc, xc)  # Sigma_xy, Umeyama Eq. (38)
    u, d, vt = np.linalg.svd(cov)
    sgn = np.ones((len(x), 3))
    sgn[:, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sgn[sgn == 0] = 1.0
    r = np.einsum("nij,nj,njk->nik", u, sgn, vt)
    if scale:
        var_x = np.einsum("v,nvd->n", wn, xc**2)
        if not (var_x > 0).all():
            raise InvalidInputError("shapes: expected shapes whose points are not all coincident")
        c = (d * sgn).sum(1) / var_x
    else:
        c = np.ones(len(x))
    t = my - c[:, None] * np.einsum("nij,nj->ni", r, mx)
    return r, c, t


def _apply(r, c, t, x):
    return c[:, None, None] * np.einsum("nij,nvj->nvi", r, x) + t[:, None]


def _centroid_size(x: np.ndarray, w: np.ndarray) -> float:
    c = w @ x / w.sum()
    return float(np.sqrt(w @ ((x - c) ** 2).sum(1) / w.sum()))


def _fix_gauge(m: np.ndarray, ref: np.ndarray, w: np.ndarray, scale: bool,
               target_size: float) -> np.ndarray:
    """The mean's gauge: rigid pose from the reference; with ``scale``, centroid size set
    to ``target_size`` (the average input size)."""
    t = procrustes(m, ref, weights=w, scale=False)
    m = t.apply(m)
    if scale:
        c = w @ m / w.sum()
        m = c + (m - c) * (target_size / _centroid_size(m, w))
    return m


def _check_options(tolerance: float, max_iterations: int) -> None:
    if not tolerance > 0:
        raise InvalidInputError(f"tolerance: expected > 0, got {tolerance}")
    if max_iterations < 1:
        raise InvalidInputError(f"max_iterations: expected >= 1, got {max_iterations}")


def generalized_procrustes(
    shapes: object,
    *,
    weights: object | None = None,
    scale: bool = True,
    reference: object | None = None,
    tolerance: float = 1e-7,
    max_iterations: int = 100,
) -> GPAResult:
    """Align ``N`` shapes in correspondence to their common Procrustes mean.

    Args:
        shapes: (N, V, 3) vertices, mm, in correspondence.
        weights: optional (V,) non-negative per-vertex weights of the alignment (e.g. 0 on
            vertices that should not drive the pose).
        scale: also remove scale (similarity GPA); ``False`` aligns rigidly.
        reference: optional (V, 3) shape fixing the mean's position and orientation
            (default: ``shapes[0]``).
        tolerance: stop when the mean moves less than ``tolerance`` times its centroid
            size (RMS over vertices).
        max_iterations: at most this many alternations.

    Returns:
        :class:`GPAResult`.
    """
    x = as_array(shapes, "shapes")
    if x.ndim != 3 or x.shape[2] != 3:
        raise ShapeMismatchError(f"shapes: expected shape (N, V, 3), got {tuple(x.shape)}")
    n, v, _ = x.shape
    if n < 1:
        raise InvalidInputError("shapes: expected at least one shape, got 0")
    w = np.ones(v) if weights is None else as_array(weights, "weights", shape=(v,))
    if (w < 0).any() or int((w > 0).sum()) < 3:
        raise InvalidInputError("weights: expected >= 0 with at least 3 positive entries")
    ref = x[0] if reference is None else as_array(reference, "reference", shape=(v, 3))
    _check_options(tolerance, max_iterations)

    target_size = (
        float(np.mean([_centroid_size(s, w) for s in x])) if scale else _centroid_size(ref, w)
    )

    def fix_gauge(m: np.ndarray) -> np.ndarray:
        return _fix_gauge(m, ref, w, scale, target_size)

    mean = fix_gauge(x.mean(0) if reference is not None else ref)
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        aligned = _apply(*_batch_procrustes(x, mean, w, scale), x)
        new_mean = fix_gauge(aligned.mean(0))
        change = float(np.sqrt((w @ ((new_mean - mean) ** 2).sum(1)) / w.sum()))
        mean = new_mean
        log.debug("GPA iteration %d: mean moved %.3g mm", it, change)
        if change <= tolerance * target_size:
            converged = True
            break
    # Final alignment to the converged mean so aligned/transforms/mean agree exactly.
    r, c, t = _batch_procrustes(x, mean, w, scale)
    aligned = _apply(r, c, t, x)
    transforms = [SimilarityTransform(r[i], t[i], float(c[i])) for i in range(n)]
    rms = float(np.sqrt(((aligned - mean) ** 2).sum(-1).mean()))
    for arr in (aligned, mean):
        arr.setflags(write=False)
    return GPAResult(aligned, mean, tuple(transforms), it, converged, rms)


@dataclass(frozen=True, eq=False)
class StreamingGPAResult:
    """Result of :func:`generalized_procrustes_stream` (no aligned shapes: see
    :meth:`aligned`).

    Attributes:
        mean: (V, 3) float64 Procrustes mean, mm (the gauge of :func:`generalized_procrustes`).
        rotations: (N, 3, 3), scales: (N,), translations: (N, 3) mm — shape ``i`` in the
            mean's frame is ``scales[i] * rotations[i] @ x + translations[i]``.
        aligned_mean: (V, 3) float64 average of the aligned shapes, mm (the sample mean a
            PCA of them uses; equal to ``mean`` at convergence up to the gauge).
        n_iterations: iterations run (one pass over the shapes each, plus a final one).
        converged: whether the mean moved less than the tolerance.
        rms: root-mean-square distance of the aligned shapes to the mean, mm.
    """

    mean: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    translations: np.ndarray
    aligned_mean: np.ndarray
    n_iterations: int
    converged: bool
    rms: float

    @property
    def transforms(self) -> tuple[SimilarityTransform, ...]:
        """N transforms ``mean_frame_from_shape_i``."""
        return tuple(SimilarityTransform(r, t, float(c)) for r, c, t in
                     zip(self.rotations, self.scales, self.translations, strict=True))

    def aligned(self, source: ShapeSource) -> ShapeSource:
        """``source`` (the shapes this result was computed from) in the mean's frame."""
        if len(source) != len(self.scales):
            raise ShapeMismatchError(f"source: expected {len(self.scales)} shapes, got "
                                     f"{len(source)}")
        return source.transformed(self.rotations, self.scales, self.translations)


def generalized_procrustes_stream(
    source: ShapeSource,
    *,
    weights: object | None = None,
    scale: bool = True,
    reference: object | None = None,
    tolerance: float = 1e-7,
    max_iterations: int = 100,
) -> StreamingGPAResult:
    """:func:`generalized_procrustes` over shapes read batch by batch.

    The same alternation (Gower 1975; Dryden & Mardia 2016, Sec. 7.3) and gauge: each
    iteration is one pass over ``source`` that aligns every batch to the current mean
    (Umeyama 1991) and sums the aligned shapes in float64; the new mean is their average.
    A final pass aligns to the converged mean and records the per-shape transforms, the
    RMS and the aligned shapes' average. Memory: one batch, the mean and N transforms;
    the shapes are never held together. Passes over the data: ``n_iterations + 1`` (one
    more with ``scale`` or ``reference``, for the input sizes / mean).

    Args:
        source: the N shapes (V, 3), mm.
        weights, scale, reference, tolerance, max_iterations: as in
            :func:`generalized_procrustes`.

    Returns:
        :class:`StreamingGPAResult`; the same mean and transforms as
        :func:`generalized_procrustes` on the stacked shapes up to float rounding.
    """
    if not isinstance(source, ShapeSource):
        raise InvalidInputError(f"source: expected a ShapeSource, got {type(source).__name__}")
    n, v = len(source), source.n_vertices
    if n < 1:
        raise InvalidInputError("source: expected at least one shape, got 0")
    w = np.ones(v) if weights is None else as_array(weights, "weights", shape=(v,))
    if (w < 0).any() or int((w > 0).sum()) < 3:
        raise InvalidInputError("weights: expected >= 0 with at least 3 positive entries")
    _check_options(tolerance, max_iterations)

    if reference is None:
        ref = next(source.batches("GPA reference", 0, 1))[1][0]
    else:
        ref = as_array(reference, "reference", shape=(v, 3))
    start = ref
    if scale or reference is not None:
        # Input sizes (scale) and the plain mean (the starting point with a reference).
        total, sizes = np.zeros((v, 3)), 0.0
        for _, b in source.batches("GPA input sizes"):
            total += b.sum(0)
            sizes += sum(_centroid_size(s, w) for s in b)
        target_size = sizes / n if scale else _centroid_size(ref, w)
        if reference is not None:
            start = total / n
    else:
        target_size = _centroid_size(ref, w)

    mean = _fix_gauge(start, ref, w, scale, target_size)
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        acc = np.zeros((v, 3))
        for _, b in source.batches(f"GPA iteration {it}"):
            acc += _apply(*_batch_procrustes(b, mean, w, scale), b).sum(0)
        new_mean = _fix_gauge(acc / n, ref, w, scale, target_size)
        change = float(np.sqrt((w @ ((new_mean - mean) ** 2).sum(1)) / w.sum()))
        mean = new_mean
        log.debug("GPA iteration %d: mean moved %.3g mm", it, change)
        if change <= tolerance * target_size:
            converged = True
            break
    rot, sc, tr = np.empty((n, 3, 3)), np.empty(n), np.empty((n, 3))
    acc, sq = np.zeros((v, 3)), 0.0
    for lo, b in source.batches("GPA transforms"):
        r, c, t = _batch_procrustes(b, mean, w, scale)
        hi = lo + len(b)
        rot[lo:hi], sc[lo:hi], tr[lo:hi] = r, c, t
        aligned = _apply(r, c, t, b)
        acc += aligned.sum(0)
        sq += float(((aligned - mean) ** 2).sum())
    aligned_mean = acc / n
    for arr in (mean, rot, sc, tr, aligned_mean):
        arr.setflags(write=False)
    return StreamingGPAResult(mean, rot, sc, tr, aligned_mean, it, converged,
                              float(np.sqrt(sq / (n * v))))
