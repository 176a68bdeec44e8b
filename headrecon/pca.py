"""Linear (PCA) shape models.

A :class:`PCAModel` is the point distribution model of Blanz & Vetter (1999) written as in
the paper's Eq. (2)/(3): ``S(p) = m + U p`` with an orthonormal basis ``U`` and eigenvalues
``lambda``. Here coefficients are always in standard-normal units (see
``docs/conventions.md``)::

    x = mean + U · diag(sqrt(lambda)) · c,      c ~ N(0, I)

The model is an immutable value in numpy float64; every method returns a new value. The
torch layer for optimisation is :class:`headrecon.morphable.MorphableModel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._validate import as_array, check_faces
from .errors import InvalidInputError, ShapeMismatchError
from .rng import standard_normal
from .shape_source import ShapeSource

__all__ = ["PCAModel", "fit_pca", "fit_pca_stream"]

# Tolerance on ||U^T U - I|| accepted at construction; loaders of float32 files land
# around 1e-6, so 1e-4 leaves room without admitting a non-orthonormal basis.
ORTHONORMAL_TOL = 1e-4


@dataclass(frozen=True, eq=False)
class PCAModel:
    """A PCA shape model.

    Attributes:
        mean: (V, 3) float64, mm.
        basis: (3V, K) float64 with orthonormal columns; row ``3*v + d`` is coordinate
            ``d`` of vertex ``v`` (xyzxyz layout).
        variances: (K,) float64 eigenvalues, mm², non-negative.
        faces: (F, 3) int64 triangle list.
    """

    mean: np.ndarray
    basis: np.ndarray
    variances: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        mean = as_array(self.mean, "mean", shape=(None, 3))
        n = len(mean)
        basis = as_array(self.basis, "basis", shape=(3 * n, None))
        k = basis.shape[1]
        var = as_array(self.variances, "variances", shape=(k,))
        if (var < 0).any():
            raise InvalidInputError(f"variances: expected non-negative values, got min {var.min()}")
        faces = check_faces(self.faces, n)
        for name, arr in (("mean", mean), ("basis", basis), ("variances", var), ("faces", faces)):
            arr = np.ascontiguousarray(arr)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    # ------------------------------------------------------------------ properties
    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    @property
    def n_components(self) -> int:
        return self.basis.shape[1]

    @property
    def std(self) -> np.ndarray:
        """(K,) standard deviations, mm."""
        return np.sqrt(self.variances)

    @property
    def scaled_basis(self) -> np.ndarray:
        """(3V, K) ``U · diag(sqrt(lambda))``: maps standard-normal coefficients to mm."""
        return self.basis * self.std[None, :]

    def explained_variance_ratio(self) -> np.ndarray:
        """(K,) cumulative share of the retained variance explained by the first k modes."""
        total = self.variances.sum()
        return np.cumsum(self.variances) / total if total > 0 else np.zeros(self.n_components)

    def orthonormality_error(self) -> float:
        """max |U^T U - I|."""
        g = self.basis.T @ self.basis
        return float(np.abs(g - np.eye(self.n_components)).max()) if self.n_components else 0.0

    # ------------------------------------------------------------------ evaluation
    def _check_coefficients(self, c: object) -> np.ndarray:
        c = as_array(c, "coefficients")
        if c.ndim not in (1, 2) or c.shape[-1] != self.n_components:
            raise ShapeMismatchError(
                f"coefficients: expected shape (K,) or (N, K) with K={self.n_components}, "
                f"got {tuple(c.shape)}"
            )
        return c

    def instance(self, coefficients: object) -> np.ndarray:
        """Shape for standard-normal coefficients (Eq. 2).

        Args:
            coefficients: (K,) or (N, K).

        Returns:
            (V, 3) or (N, V, 3) vertices, mm.
        """
        c = self._check_coefficients(coefficients)
        flat = self.mean.reshape(-1) + (c * self.std) @ self.basis.T
        return flat.reshape(*c.shape[:-1], self.n_vertices, 3)

    def coefficients(
        self, vertices: object, *, noise_variance: float = 0.0
    ) -> np.ndarray:
        """Standard-normal coefficients that best explain ``vertices``.

        With ``noise_variance == 0`` this is the least-squares projection
        ``c = diag(lambda)^-1/2 U^T (x - m)``. With ``sigma^2 > 0`` it is the posterior
        mean under the prior ``c ~ N(0, I)`` and isotropic noise (probabilistic PCA,
        Tipping & Bishop 1999): ``c = (A^T A + sigma^2 I)^-1 A^T (x - m)``,
        ``A = U diag(sqrt(lambda))``.

        Args:
            vertices: (V, 3) or (N, V, 3), mm, in the model's frame and correspondence.

        Returns:
            (K,) or (N, K).
        """
        x = as_array(vertices, "vertices")
        if x.ndim not in (2, 3) or x.shape[-2:] != (self.n_vertices, 3):
            raise ShapeMismatchError(
                f"vertices: expected shape ({self.n_vertices}, 3) or (N, {self.n_vertices}, 3), "
                f"got {tuple(x.shape)}"
            )
        if noise_variance < 0:
            raise InvalidInputError(f"noise_variance: expected >= 0, got {noise_variance}")
        d = x.reshape(*x.shape[:-2], -1) - self.mean.reshape(-1)
        proj = d @ self.basis  # (..., K) = U^T (x - m)
        std = self.std
        if noise_variance == 0.0:
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(std > 0, proj / np.where(std > 0, std, 1.0), 0.0)
        # U orthonormal => A^T A = diag(lambda): the solve is diagonal.
        return proj * std / (self.variances + noise_variance)

    def project(self, vertices: object, *, noise_variance: float = 0.0) -> np.ndarray:
        """Closest model instance to ``vertices`` (V, 3) or (N, V, 3)."""
        return self.instance(self.coefficients(vertices, noise_variance=noise_variance))

    def sample(self, n: int, generator=None) -> np.ndarray:
        """Draw ``n`` shapes ``(n, V, 3)`` from the model (``generator``: torch.Generator)."""
        return self.instance(standard_normal((n, self.n_components), generator))

    def log_prob(self, coefficients: object) -> np.ndarray | float:
        """Log density of standard-normal coefficients under the model prior.

        This is the density in coefficient space, ``log N(c; 0, I)``; it ranks shapes by
        Mahalanobis distance from the mean.
        """
        c = self._check_coefficients(coefficients)
        val = -0.5 * (c**2).sum(-1) - 0.5 * self.n_components * math.log(2 * math.pi)
        return float(val) if np.ndim(val) == 0 else val

    # ------------------------------------------------------------------ new models
    def posterior(
        self,
        vertex_ids: object,
        positions: object,
        noise_variance: float = 1.0,
    ) -> PCAModel:
        """Gaussian-process regression: the model conditioned on observed vertex positions.

        The low-rank GP ``u = A c``, ``c ~ N(0, I)``, ``A = U diag(sqrt(lambda))``, observed
        at vertices ``X`` with i.i.d. noise ``N(0, sigma^2 I)`` (paper Sec. 3.3,
        Eqs. 17–18; Lüthi et al. 2017). In coefficient space, with ``A_X`` the observed
        rows and ``y = positions - mean_X``::

            Sigma = (I + A_X^T A_X / sigma^2)^-1,    mu = Sigma A_X^T y / sigma^2

        which equals ``K_X^T (K_XX + sigma^2 I)^-1 y`` for the mean of Eq. 17 by the
        push-through identity, at the cost of a K×K solve instead of a 3|X|×3|X| one. The
        result is again a PCA model: mean ``m + A mu``, covariance ``A Sigma A^T``
        re-orthonormalised (``A Sigma^1/2`` by thin SVD).

        Args:
            vertex_ids: (L,) observed vertices.
            positions: (L, 3) their observed positions, mm.
            noise_variance: sigma^2, mm^2 (> 0).
        """
        ids = as_array(vertex_ids, "vertex_ids", shape=(None,), dtype=np.int64)
        y = as_array(positions, "positions", shape=(len(ids), 3))
        if not noise_variance > 0:
            raise InvalidInputError(f"noise_variance: expected > 0, got {noise_variance}")
        mu, chol = self._posterior_coefficients(ids, y, noise_variance)
        a = self.scaled_basis
        mean = self.mean.reshape(-1) + a @ mu
        u, s = orthonormal_factor(a @ chol)
        return PCAModel(mean.reshape(-1, 3), u, s**2, self.faces)

    def posterior_coefficients(
        self, vertex_ids: object, positions: object, noise_variance: float = 1.0
    ) -> np.ndarray:
        """Posterior mean coefficients ``mu`` (K,) of :meth:`posterior` (no new model)."""
        ids = as_array(vertex_ids, "vertex_ids", shape=(None,), dtype=np.int64)
        y = as_array(positions, "positions", shape=(len(ids), 3))
        if not noise_variance > 0:
            raise InvalidInputError(f"noise_variance: expected > 0, got {noise_variance}")
        return self._posterior_coefficients(ids, y, noise_variance)[0]

    def _posterior_coefficients(
        self, ids: np.ndarray, y: np.ndarray, noise_variance: float
    ) -> tuple[np.ndarray, np.ndarray]:
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_vertices):
            raise InvalidInputError(f"vertex_ids: expected indices in [0, {self.n_vertices})")
        rows = (3 * ids[:, None] + np.arange(3)[None, :]).reshape(-1)
        ax = self.scaled_basis[rows]  # (3L, K)
        resid = (y - self.mean[ids]).reshape(-1)
        prec = np.eye(self.n_components) + ax.T @ ax / noise_variance
        # Cholesky of the precision: Sigma = P^-1 = (L L^T)^-1, so Sigma^1/2 = L^-T.
        low = np.linalg.cholesky(prec)
        rhs = ax.T @ resid / noise_variance
        mu = np.linalg.solve(low.T, np.linalg.solve(low, rhs))
        sigma_half = np.linalg.solve(low.T, np.eye(self.n_components))
        return mu, sigma_half

    def truncate(self, n_components: int) -> PCAModel:
        """The model with the first ``n_components`` modes."""
        if not 0 <= n_components <= self.n_components:
            raise InvalidInputError(
                f"n_components: expected 0..{self.n_components}, got {n_components}"
            )
        return PCAModel(
            self.mean, self.basis[:, :n_components], self.variances[:n_components], self.faces
        )

    def marginal(self, vertex_ids: object) -> PCAModel:
        """The model's distribution over a vertex subset.

        The rows of ``U diag(sqrt(lambda))`` for ``vertex_ids`` define the same Gaussian
        over the subset; they are re-orthonormalised by a thin SVD so the result is again
        a PCA model (its coefficients are *not* those of the parent). Faces are those whose
        three vertices are all kept.
        """
        ids = as_array(vertex_ids, "vertex_ids", shape=(None,), dtype=np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_vertices):
            raise InvalidInputError(f"vertex_ids: expected indices in [0, {self.n_vertices})")
        rows = (3 * ids[:, None] + np.arange(3)[None, :]).reshape(-1)
        u, s = orthonormal_factor(self.scaled_basis[rows])
        lookup = np.full(self.n_vertices, -1, dtype=np.int64)
        lookup[ids] = np.arange(len(ids))
        faces = lookup[self.faces]
        faces = faces[(faces >= 0).all(axis=1)]
        return PCAModel(self.mean[ids], u, s**2, faces)

    def transform(
        self,
        rotation: object | None = None,
        translation: object | None = None,
        scale: float = 1.0,
    ) -> PCAModel:
        """The model under the similarity ``x -> scale * R x + t``.

        Each vertex's 3-block of the basis is rotated, which keeps the columns
        orthonormal; variances scale by ``scale**2``.
        """
        r = np.eye(3) if rotation is None else as_array(rotation, "rotation", shape=(3, 3))
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise InvalidInputError("rotation: expected a proper rotation matrix")
        t = np.zeros(3) if translation is None else as_array(translation, "translation", shape=(3,))
        if not scale > 0:
            raise InvalidInputError(f"scale: expected > 0, got {scale}")
        mean = scale * self.mean @ r.T + t
        b = self.basis.reshape(self.n_vertices, 3, -1)
        b = np.einsum("ij,vjk->vik", r, b).reshape(3 * self.n_vertices, -1)
        return PCAModel(mean, b, self.variances * scale**2, self.faces)


def _lowdin(rows: np.ndarray) -> np.ndarray:
    """Symmetric (Löwdin) re-orthonormalisation of nearly orthonormal rows ``(r, D)``:
    ``G^-1/2 rows`` with ``G = rows rows^T``. Only GEMMs and an r x r eigh: LAPACK's QR of
    a tall matrix is pathologically slow on some machines (96 s for 36,000 x 500 here)."""
    ev, w = np.linalg.eigh(rows @ rows.T)
    return (w / np.sqrt(np.clip(ev, 1e-300, None))) @ w.T @ rows


def _descending(ev: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(ev, sqrt(ev), v)`` of ``np.linalg.eigh``'s output in descending order, the
    round-off negatives of a PSD matrix's eigenvalues clipped to 0."""
    order = np.argsort(ev)[::-1]
    ev = np.clip(ev[order], 0.0, None)
    return ev, np.sqrt(ev), v[:, order]


def orthonormal_factor(a: np.ndarray, rel_tol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Thin SVD ``a = U S V^T`` of a tall matrix ``(M, r)``, M >> r, by its Gram matrix.

    Returns ``(U (M, k), S (k,))`` for the k singular values above ``rel_tol`` times the
    largest, descending; ``U`` has orthonormal columns (Löwdin-refined). ``U S^2 U^T`` is
    then the covariance ``a a^T`` in PCA form.
    """
    if a.shape[1] == 0:
        return np.zeros((a.shape[0], 0)), np.zeros(0)
    ev, v = np.linalg.eigh(a.T @ a)
    ev, s, v = _descending(ev, v)
    k = int((s > s.max(initial=0.0) * rel_tol).sum())
    u = (a @ (v[:, :k] / s[:k])).T
    return _lowdin(u).T, s[:k]


def _thin_svd(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Singular values and right singular vectors of an ``N x D`` data matrix.

    For wide data (D >> N, the usual case: a few hundred meshes of thousands of vertices)
    the N x N Gram matrix ``d d^T = W S^2 W^T`` is decomposed instead and
    ``U^T = S^-1 W^T d``; LAPACK's SVD of the wide matrix is several times slower here.
    Squaring the singular values limits the relative precision of the smallest ones to
    ~1e-8 (float64), so components below that are treated as numerically zero.

    Returns:
        (s (r,), vt (r, D), rank) with r = min(N, D).
    """
    n, dim = d.shape
    if dim > 4 * n:
        ev, w = np.linalg.eigh(d @ d.T)
        ev, s, w = _descending(ev, w)
        rank = int((s > s.max(initial=0.0) * 1e-7).sum())
        vt = np.zeros((n, dim))
        vt[:rank] = _lowdin((w[:, :rank] / s[:rank]).T @ d)
        return s, vt, rank
    if n > 4 * dim:
        # Tall data (many samples of few coordinates): decompose d^T d (dim x dim).
        ev, v = np.linalg.eigh(d.T @ d)
        ev, s, v = _descending(ev, v)
        s = s[: int((s > s.max(initial=0.0) * 1e-7).sum())]
        vt = np.zeros((min(n, dim), dim))
        vt[: len(s)] = _lowdin(v[:, : len(s)].T)
        s_full = np.zeros(min(n, dim))
        s_full[: len(s)] = s
        return s_full, vt, len(s)
    _, s, vt = np.linalg.svd(d, full_matrices=False)
    rank = int((s > s.max(initial=0.0) * 1e-10).sum())
    return s, vt, rank


def fit_pca(
    samples: object,
    faces: object,
    *,
    n_components: int | None = None,
    variance_ratio: float | None = None,
) -> PCAModel:
    """Build a :class:`PCAModel` from shapes in correspondence by thin SVD.

    Args:
        samples: (N, V, 3) mm, already aligned (see ``registration.generalized_procrustes``).
        faces: (F, 3).
        n_components: keep this many modes (at most N - 1).
        variance_ratio: or keep the fewest modes explaining this share of the variance.

    Returns:
        The model; eigenvalues are the unbiased sample variances (divided by N - 1).
    """
    x = as_array(samples, "samples")
    if x.ndim != 3 or x.shape[2] != 3:
        raise ShapeMismatchError(f"samples: expected shape (N, V, 3), got {tuple(x.shape)}")
    n = x.shape[0]
    if n < 2:
        raise InvalidInputError(f"samples: expected at least 2 shapes, got {n}")
    if n_components is not None and variance_ratio is not None:
        raise InvalidInputError("give n_components or variance_ratio, not both")
    mean = x.mean(0)
    d = (x - mean).reshape(n, -1)
    s, vt, rank = _thin_svd(d)
    var = s**2 / (n - 1)
    k = _n_kept(var, rank, n_components, variance_ratio)
    return PCAModel(mean, vt[:k].T, var[:k], faces)


def _n_kept(var: np.ndarray, rank: int, n_components: int | None,
            variance_ratio: float | None) -> int:
    """How many of the ``rank`` non-degenerate modes (variances ``var``, descending) to keep."""
    if n_components is not None:
        if not 0 < n_components <= rank:
            raise InvalidInputError(f"n_components: expected 1..{rank}, got {n_components}")
        return n_components
    if variance_ratio is not None:
        if not 0 < variance_ratio <= 1:
            raise InvalidInputError(f"variance_ratio: expected (0, 1], got {variance_ratio}")
        ratio = np.cumsum(var[:rank]) / var[:rank].sum()
        return int(np.searchsorted(ratio, variance_ratio - 1e-12) + 1)
    return rank


# Rows of a D x k array updated at a time (4096 x 2000 float64 = 66 MB of temporaries).
_ROW_BLOCK = 4096


def _lowdin_columns(u: np.ndarray, block: int = _ROW_BLOCK) -> None:
    """In-place Löwdin re-orthonormalisation of the nearly orthonormal columns of ``u``
    (D, k): ``u <- u (u^T u)^-1/2``, one block of rows at a time so that no second
    D x k array is allocated."""
    if u.shape[1] == 0:
        return
    g = np.zeros((u.shape[1], u.shape[1]))
    for lo in range(0, len(u), block):
        g += u[lo:lo + block].T @ u[lo:lo + block]
    ev, w = np.linalg.eigh(g)
    m = (w / np.sqrt(np.clip(ev, 1e-300, None))) @ w.T
    for lo in range(0, len(u), block):
        u[lo:lo + block] = u[lo:lo + block] @ m


# Below this relative singular value a mode is numerically zero (as in _thin_svd's Gram
# branch: squaring limits the relative precision of the smallest singular values).
_RANK_TOL = 1e-7


def fit_pca_stream(
    source: ShapeSource,
    faces: object,
    *,
    n_components: int | None = None,
    variance_ratio: float | None = None,
    block_size: int = 512,
) -> PCAModel:
    """:func:`fit_pca` over shapes read batch by batch (never all in memory at once).

    Exact, not approximate: the same eigendecomposition as the in-memory Gram/covariance
    route of :func:`fit_pca`, accumulated in float64 over batches; only the summation
    order differs. Two routes, whichever matrix is smaller:

    * ``D = 3V > N`` (the usual case): the ``N x N`` Gram matrix of the centred data,
      built block by block. ``block_size`` shapes are held while the shapes after them
      stream past in batches, so there are ``ceil(N / block_size)`` outer blocks and
      about ``(N / block_size + 1) / 2`` passes over the data; the Gram matrix of
      ``x_i - x_0`` is double-centred (``H G H``, ``H = I - 11^T/N``), which is the Gram
      matrix of ``x_i - mean`` exactly, with little cancellation as ``x_0`` is a shape of
      the set. ``G = W S^2 W^T``; then one more pass gives the components
      ``U = (X - m)^T W S^-1`` (D x k), re-orthonormalised in place (Löwdin).
      Memory: ``(block_size + batch) x D + N^2 + D x k`` float64.
    * ``D <= N``: the ``D x D`` scatter matrix in one pass (memory ``D^2``).

    Why not incremental or randomized PCA: both approximate the trailing modes unless
    they keep all of them, at a cost of (N + batch)^2 D per batch (incremental) or a
    D x N range basis (randomized); the Gram route is exact with ``N^2`` memory, and
    N (meshes) is small beside D (coordinates) for head models.

    Args:
        source: N >= 2 shapes (V, 3), mm, already aligned (e.g.
            ``generalized_procrustes_stream(src).aligned(src)``).
        faces: (F, 3).
        n_components, variance_ratio: as in :func:`fit_pca`.
        block_size: shapes held at once for the Gram matrix (more: fewer passes, more
            memory).

    Returns:
        The model (eigenvalues divided by N - 1), equal to :func:`fit_pca` on the stacked
        shapes within float rounding: see ``tests/test_pca.py`` for the tolerances.
    """
    if not isinstance(source, ShapeSource):
        raise InvalidInputError(f"source: expected a ShapeSource, got {type(source).__name__}")
    n, dim = len(source), source.dim
    if n < 2:
        raise InvalidInputError(f"source: expected at least 2 shapes, got {n}")
    if n_components is not None and variance_ratio is not None:
        raise InvalidInputError("give n_components or variance_ratio, not both")
    if not isinstance(block_size, (int, np.integer)) or block_size < 1:
        raise InvalidInputError(f"block_size: expected a positive integer, got {block_size!r}")
    faces = check_faces(faces, source.n_vertices)
    if dim <= n:
        return _stream_scatter(source, faces, n_components, variance_ratio)

    # ---- Gram matrix of x_i - x_0, block rows [lo, hi) against columns [lo, N).
    gram = np.zeros((n, n))
    offset_sum = np.zeros(dim)  # sum_i (x_i - x_0)
    x0 = None
    n_blocks = -(-n // block_size)
    for bi, lo in enumerate(range(0, n, block_size)):
        hi = min(lo + block_size, n)
        block = np.empty((hi - lo, dim))
        stage = f"PCA Gram block {bi + 1}/{n_blocks}"
        for start, b in source.batches(stage, lo, n):
            b = b.reshape(len(b), dim)
            if x0 is None:
                x0 = b[0].copy()
            b -= x0
            if bi == 0:
                offset_sum += b.sum(0)
            end = start + len(b)
            cut = min(max(hi - start, 0), len(b))  # b[:cut] belongs to the held block
            if cut:
                block[start - lo:start - lo + cut] = b[:cut]
                if start + cut == hi:
                    gram[lo:hi, lo:hi] = block @ block.T
            if cut < len(b):
                g = block @ b[cut:].T
                gram[lo:hi, start + cut:end] = g
                gram[start + cut:end, lo:hi] = g.T
        del block
    mean = (x0 + offset_sum / n).reshape(-1, 3)
    r = gram.mean(1)
    gram -= r[:, None]
    gram -= r[None, :]
    gram += r.mean()
    ev, w = np.linalg.eigh(gram)
    del gram
    ev, s, w = _descending(ev, w)
    # centred data: rank <= N - 1
    rank = min(int((s > s.max(initial=0.0) * _RANK_TOL).sum()), n - 1)
    var = ev / (n - 1)
    k = _n_kept(var, rank, n_components, variance_ratio)
    coef = w[:, :k] / s[:k]  # (N, k): U = (X - m)^T W S^-1
    u = np.zeros((dim, k))
    flat_mean = mean.reshape(-1)
    for start, b in source.batches("PCA components"):
        b = b.reshape(len(b), dim)
        b -= flat_mean
        c = coef[start:start + len(b)]
        for lo in range(0, dim, _ROW_BLOCK):  # row blocks: no second D x k temporary
            u[lo:lo + _ROW_BLOCK] += b[:, lo:lo + _ROW_BLOCK].T @ c
    _lowdin_columns(u)
    return PCAModel(mean, u, var[:k], faces)


def _stream_scatter(source: ShapeSource, faces: np.ndarray, n_components: int | None,
                    variance_ratio: float | None) -> PCAModel:
    """D <= N: the D x D scatter matrix of ``x_i - x_0`` in one pass."""
    n, dim = len(source), source.dim
    scatter, offset_sum, x0 = np.zeros((dim, dim)), np.zeros(dim), None
    for _, b in source.batches("PCA scatter"):
        b = b.reshape(len(b), dim)
        if x0 is None:
            x0 = b[0].copy()
        b -= x0
        offset_sum += b.sum(0)
        scatter += b.T @ b
    mu = offset_sum / n
    scatter -= n * np.outer(mu, mu)  # sum (x - m)(x - m)^T
    ev, v = np.linalg.eigh(scatter)
    ev, s, v = _descending(ev, v)
    rank = min(int((s > s.max(initial=0.0) * _RANK_TOL).sum()), n - 1)
    var = ev / (n - 1)
    k = _n_kept(var, rank, n_components, variance_ratio)
    u = np.ascontiguousarray(v[:, :k])
    _lowdin_columns(u)
    return PCAModel((x0 + mu).reshape(-1, 3), u, var[:k], faces)
