"""Optimal-step non-rigid ICP (NICP), with per-vertex stiffness and data weights.

Amberg, Romdhani & Vetter, "Optimal Step Nonrigid ICP Algorithms for Surface
Registration", CVPR 2007. Every source vertex ``v_i`` gets an affine map ``X_i`` (4 × 3), so
the deformed vertex is ``X_i^T [v_i; 1]``; for a fixed set of correspondences ``u_i`` on the
target the cost (their Eqs. (2)–(12))::

    E(X) = || W (D X - U) ||^2  +  alpha^2 || (M ⊗ G) X ||^2  +  beta^2 || D_L X - U_L ||^2

is quadratic in ``X`` (4V × 3) and minimised exactly by one sparse linear solve. ``D`` (V ×
4V) holds ``[v_i^T, 1]`` in block ``i``; ``M`` is the node–arc incidence matrix of the source
edges (Eq. 10), ``G = diag(1, 1, 1, gamma)`` weighs the rotational/skew part against the
translation; ``W = diag(w_i)`` are data weights; ``D_L``, ``U_L`` tie landmark points of
the source (barycentric points, any triangle) to target positions. Outer loop: a decreasing
stiffness schedule ``alpha_1 > alpha_2 > ...`` (each with its own landmark weight
``beta_k``); inner loop: closest points -> solve -> repeat until ``||X^j - X^{j-1}||`` is
small.

The weighted variant used by the paper (de Smet & Van Gool, ACCV 2010; Booth et al.,
"A 3D Morphable Model learnt from 10,000 faces", CVPR 2016) scales each edge's stiffness by
per-vertex weights (here the mean of the edge's two vertex weights), e.g. high on the inner
face and low on the outside (:func:`stiffness_from_distance` from the nose tip), or
decreasing from the head's centre of mass (Ploumpis et al. 2019, Sec. 3.1, stages 2–3).

Data weights drop correspondences (Amberg Sec. 3.2): whose closest point lies on the
target's open boundary, whose normals differ by more than an angle, or that are farther
than a distance threshold. A vertex subset can be kept fixed (identity transforms,
eliminated from the system).

Everything runs in float64 numpy/scipy in a normalised frame (source centred on its
centroid and scaled by its bounding-box diagonal, as trimesh does), so the stiffness
schedule does not depend on units. The normal equations ``(A^T A) X = A^T B`` are
symmetric positive definite and always have the same sparsity pattern; they are factored
by CHOLMOD (``scikit-sparse``, optional) re-using one symbolic analysis for all
iterations, or else by SuperLU (scipy) re-using one fill-reducing ordering. Runs of one
source onto many targets can share the numeric factors too (:class:`NICPFactorCache`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Generator
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .._validate import as_array, check_faces
from ..errors import DependencyError, InvalidInputError, ShapeMismatchError
from ..landmarks import LandmarkSet
from ..mesh import edges as mesh_edges
from ..mesh import vertex_normals
from ._arrays import from_numpy_like, to_numpy
from .correspondence import ClosestPoints, OpenBoundary, SurfaceIndex
from .procrustes import SimilarityTransform, procrustes

__all__ = [
    "NICPConfig",
    "NICPFactorCache",
    "NICPState",
    "NICPResult",
    "nricp",
    "nricp_iter",
    "stiffness_from_distance",
    "surface_centroid",
    "cholmod_available",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- config
@dataclass(frozen=True, kw_only=True)
class NICPConfig:
    """Settings of :func:`nricp` (all keyword-only).

    Attributes:
        stiffness: the decreasing schedule ``alpha_k`` (normalised frame: the source
            scaled to a unit bounding-box diagonal; menpo3d's default schedule).
        landmark_weights: ``beta_k``, one per stiffness step (ignored without landmarks).
            The default decreases but stays at 2: on the synthetic ground-truth problem
            of the tests, a final weight of 0.5 (menpo3d's schedule goes to 0) left
            landmarks 0.8 mm off, 2 leaves them within 0.07 mm and lowers the dense
            error too. Lower it for noisy landmarks.
        gamma: weight of the translation part in ``G = diag(1, 1, 1, gamma)`` (Eq. 10).
        max_iterations: ICP iterations per stiffness step.
        tolerance: a step ends when ``||X^j - X^{j-1}||_F / sqrt(V)`` falls below this
            (normalised units: ~ a displacement of ``tolerance`` × bbox diagonal).
        distance_threshold: drop correspondences farther than this, mm (``None``: keep).
        normal_threshold_deg: drop correspondences whose source and target normals differ
            by more than this angle, degrees (``None``: keep).
        drop_boundary: drop correspondences whose closest point lies on the target's open
            boundary (an edge used by one face, or a vertex on one).
        initial_alignment: with at least 3 landmarks, first align the source to the target
            landmarks by this Procrustes fit (``"similarity"``, ``"rigid"`` or ``"none"``).
        solver: ``"auto"`` (CHOLMOD when scikit-sparse imports, else SuperLU),
            ``"cholmod"`` or ``"superlu"``.
        damping: Tikhonov term ``damping * ||X - X^{j-1}||^2`` keeping the system
            positive definite where a connected part has no data, landmark or fixed vertex.
    """

    stiffness: tuple[float, ...] = (50.0, 20.0, 5.0, 2.0, 0.8, 0.5, 0.35, 0.2)
    landmark_weights: tuple[float, ...] = (10.0, 5.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0)
    gamma: float = 1.0
    max_iterations: int = 10
    tolerance: float = 1e-3
    distance_threshold: float | None = None
    normal_threshold_deg: float | None = 60.0
    drop_boundary: bool = True
    initial_alignment: Literal["similarity", "rigid", "none"] = "similarity"
    solver: Literal["auto", "cholmod", "superlu"] = "auto"
    damping: float = 1e-8

    def __post_init__(self) -> None:
        stiff = tuple(float(a) for a in self.stiffness)
        lw = tuple(float(b) for b in self.landmark_weights)
        if not stiff or any(not (math.isfinite(a) and a > 0) for a in stiff):
            raise InvalidInputError(
                f"stiffness: expected a non-empty list of values > 0, got {stiff}"
            )
        if len(lw) != len(stiff):
            raise InvalidInputError(
                f"landmark_weights: expected {len(stiff)} values (one per stiffness step), "
                f"got {len(lw)}"
            )
        if any(not (math.isfinite(b) and b >= 0) for b in lw):
            raise InvalidInputError(f"landmark_weights: expected values >= 0, got {lw}")
        object.__setattr__(self, "stiffness", stiff)
        object.__setattr__(self, "landmark_weights", lw)
        if not self.gamma > 0:
            raise InvalidInputError(f"gamma: expected > 0, got {self.gamma}")
        if self.max_iterations < 1:
            raise InvalidInputError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if not self.tolerance >= 0:
            raise InvalidInputError(f"tolerance: expected >= 0, got {self.tolerance}")
        if self.distance_threshold is not None and not self.distance_threshold > 0:
            raise InvalidInputError(
                f"distance_threshold: expected > 0 mm or None, got {self.distance_threshold}"
            )
        if self.normal_threshold_deg is not None and not 0 < self.normal_threshold_deg <= 180:
            raise InvalidInputError(
                f"normal_threshold_deg: expected (0, 180] or None, got {self.normal_threshold_deg}"
            )
        if self.initial_alignment not in ("similarity", "rigid", "none"):
            raise InvalidInputError(
                "initial_alignment: expected 'similarity', 'rigid' or 'none', "
                f"got {self.initial_alignment!r}"
            )
        if self.solver not in ("auto", "cholmod", "superlu"):
            raise InvalidInputError(
                f"solver: expected 'auto', 'cholmod' or 'superlu', got {self.solver!r}"
            )
        if not self.damping >= 0:
            raise InvalidInputError(f"damping: expected >= 0, got {self.damping}")

    def to_dict(self) -> dict:
        return {
            "stiffness": list(self.stiffness),
            "landmark_weights": list(self.landmark_weights),
            "gamma": self.gamma,
            "max_iterations": self.max_iterations,
            "tolerance": self.tolerance,
            "distance_threshold": self.distance_threshold,
            "normal_threshold_deg": self.normal_threshold_deg,
            "drop_boundary": self.drop_boundary,
            "initial_alignment": self.initial_alignment,
            "solver": self.solver,
            "damping": self.damping,
        }


@dataclass(frozen=True, eq=False)
class NICPState:
    """One ICP iteration of :func:`nricp_iter` (after its linear solve).

    Attributes:
        step: index into the stiffness schedule.
        stiffness: ``alpha`` of this step.
        landmark_weight: ``beta`` of this step.
        iteration: iteration within the step (0-based).
        vertices: (V, 3) deformed source, mm, target frame (numpy, or torch like the input).
        residual: mean distance of the updated vertices to the correspondences they were
            fitted to, over valid correspondences, mm.
        n_valid: number of correspondences with weight > 0.
        change: ``||X^j - X^{j-1}||_F / sqrt(V)`` (normalised units).
    """

    step: int
    stiffness: float
    landmark_weight: float
    iteration: int
    vertices: object
    residual: float
    n_valid: int
    change: float


@dataclass(frozen=True, eq=False)
class NICPResult:
    """Result of :func:`nricp`.

    Attributes:
        vertices: (V, 3) registered source vertices, mm, target frame (numpy or torch like
            the input).
        alignment: the initial ``target_from_source`` similarity (identity when none).
        correspondence: closest points of ``vertices`` on the target surface (numpy).
        valid: (V,) bool, correspondences that pass the data-weight tests at the end.
        distances: (V,) mm, distance of each vertex to the target surface.
        landmark_errors: (L,) mm, distance of each source landmark to its target (empty
            without landmarks).
        n_iterations: total ICP iterations.
        residual: mean distance to the target surface over valid vertices, mm.
        solver: the factorisation used (``"cholmod"`` or ``"superlu"``).
        seconds: wall time.
    """

    vertices: object
    alignment: SimilarityTransform
    correspondence: ClosestPoints
    valid: np.ndarray
    distances: np.ndarray
    landmark_errors: np.ndarray
    n_iterations: int
    residual: float
    solver: str
    seconds: float


# --------------------------------------------------------------------------- weights
def surface_centroid(vertices: object, faces: object) -> np.ndarray:
    """Area-weighted centroid of a triangle surface (its centre of mass as a shell), (3,) mm.

    Args:
        vertices: (V, 3) mm.
        faces: (F, 3).
    """
    v = as_array(vertices, "vertices", shape=(None, 3))
    f = check_faces(faces, len(v))
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise InvalidInputError("faces: expected a surface with non-zero area")
    return (area[:, None] * tri.mean(1)).sum(0) / area.sum()


def stiffness_from_distance(
    vertices: object,
    centre: object,
    *,
    inner: float = 1.0,
    outer: float = 0.1,
    radius: float | None = None,
    profile: Literal["linear", "smooth", "gaussian"] = "smooth",
):
    """Per-vertex stiffness weights that decrease with distance from a centre.

    The paper's two schemes (Sec. 3.1, after de Smet & Van Gool 2010): distance from the
    nose tip (stiff inner face, free outer parts, stage 2) and distance from the head's
    centre of mass (stage 3; see :func:`surface_centroid`). With ``t = d / radius``::

        w = outer + (inner - outer) * f(t)
        linear: f = 1 - min(t, 1); smooth: f = 1 - smoothstep(min(t, 1));
        gaussian: f = exp(-t^2 / 2)

    Args:
        vertices: (V, 3) mm (numpy or torch).
        centre: (3,) mm, e.g. the nose tip or the centre of mass.
        inner: weight at the centre (> 0).
        outer: weight at ``radius`` and beyond (> 0).
        radius: mm; default the largest distance of a vertex from ``centre``.
        profile: fall-off shape.

    Returns:
        (V,) weights (numpy, or torch like ``vertices``), for ``nricp(stiffness_weights=...)``.
    """
    v, like = to_numpy(vertices, "vertices")
    v = as_array(v, "vertices", shape=(None, 3))
    c, _ = to_numpy(centre, "centre")
    c = as_array(c, "centre", shape=(3,))
    if not (inner > 0 and outer > 0):
        raise InvalidInputError(f"inner/outer: expected > 0, got {inner}, {outer}")
    d = np.linalg.norm(v - c, axis=1)
    r = float(d.max()) if radius is None else float(radius)
    if not r > 0:
        raise InvalidInputError(f"radius: expected > 0 mm, got {r}")
    t = d / r
    if profile == "linear":
        f = 1.0 - np.minimum(t, 1.0)
    elif profile == "smooth":
        s = np.minimum(t, 1.0)
        f = 1.0 - s * s * (3.0 - 2.0 * s)
    elif profile == "gaussian":
        f = np.exp(-0.5 * t * t)
    else:
        raise InvalidInputError(
            f"profile: expected 'linear', 'smooth' or 'gaussian', got {profile!r}"
        )
    return from_numpy_like(outer + (inner - outer) * f, like)


# --------------------------------------------------------------------------- solver
def cholmod_available() -> bool:
    """Whether ``scikit-sparse`` (CHOLMOD) imports."""
    try:
        import sksparse.cholmod  # noqa: F401
    except ImportError:
        return False
    return True


_SIMPLICIAL_MAX_UNKNOWNS = 40_000
"""Up to this many unknowns CHOLMOD's simplicial factorisation is used, beyond it the
supernodal one: on the NICP systems of ``benchmarks/nricp.py`` (2-core machine, one BLAS
thread) simplicial was 0.09 s against 0.12 s at 6,204 unknowns and on a par at 24,600."""


def _analyze(analyze, a):
    """CHOLMOD symbolic analysis with a METIS nested-dissection ordering.

    The normal equations have the pattern of the source mesh's vertex graph (4 × 4 blocks),
    a planar-like graph, for which nested dissection gives 20-40 % less fill than AMD
    (CHOLMOD's default pick here) and halves the numeric factorisation (measured on
    ``benchmarks/nricp.py``: 0.17 -> 0.09 s at 6,204 unknowns, 2.0 -> 0.84 s at 24,600).
    Falls back to CHOLMOD's default ordering where it was built without METIS.
    """
    mode = "simplicial" if a.shape[0] <= _SIMPLICIAL_MAX_UNKNOWNS else "supernodal"
    try:
        return analyze(a, mode=mode, ordering_method="metis")
    except Exception as exc:  # CholmodError when METIS is not compiled in
        log.debug("CHOLMOD METIS ordering unavailable (%s); using the default", exc)
        return analyze(a, mode=mode)


class _SPDSolver:
    """Repeated solves with SPD matrices that share one sparsity pattern.

    A stiffness step changes the matrix a lot (``alpha``); iterations within a step change
    only the data weights of the few correspondences that become valid or invalid. So the
    matrix is factored at the start of each step, and later solves in the step use that
    factor directly when the matrix is unchanged, or as the preconditioner of a block
    conjugate-gradient solve (to a relative residual of ``1e-7``) when it changed; if that
    does not converge quickly, the matrix is re-factored. CHOLMOD's symbolic analysis is
    done once for the whole run (the pattern never changes).
    """

    def __init__(self, kind: str) -> None:
        if kind == "auto":
            kind = "cholmod" if cholmod_available() else "superlu"
        if kind == "cholmod" and not cholmod_available():
            raise DependencyError(
                "solver 'cholmod': scikit-sparse is not installed "
                "(pip install 'headrecon[cholmod]'; needs libsuitesparse-dev)"
            )
        self.kind = kind
        self._symbolic = None
        self._solve = None  # solve with the current factor
        self._data = None  # values of the factored matrix
        self.n_factorizations = 0
        self.n_cg_iterations = 0

    def _factorize(self, a) -> None:
        if self.kind == "cholmod":
            from sksparse.cholmod import analyze

            if self._symbolic is None:  # once: the pattern is fixed
                self._symbolic = _analyze(analyze, a)
            self._symbolic.cholesky_inplace(a)
            f = self._symbolic
            self._solve = lambda r: np.asarray(f(r))
        else:
            from scipy.sparse.linalg import splu

            lu = splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options={"SymmetricMode": True})
            self._solve = lu.solve
        self._data = a.data.copy()
        self.n_factorizations += 1

    def solve(self, a, rhs: np.ndarray, *, refactor: bool, x0: np.ndarray) -> np.ndarray:
        if refactor or self._solve is None:
            self._factorize(a)
            return self._solve(rhs)
        if np.array_equal(a.data, self._data):
            return self._solve(rhs)
        x, ok = self._pcg(a, rhs, x0)
        if ok:
            return x
        self._factorize(a)
        return self._solve(rhs)

    def _pcg(self, a, b: np.ndarray, x0: np.ndarray, rtol: float = 1e-7, maxiter: int = 20):
        """Block preconditioned CG, columns independent (Hestenes–Stiefel)."""
        x = x0.copy()
        r = b - a @ x
        bnorm = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
        z = self._solve(r)
        p = z.copy()
        rz = np.einsum("ij,ij->j", r, z)
        for _ in range(maxiter):
            if (np.linalg.norm(r, axis=0) <= rtol * bnorm).all():
                return x, True
            self.n_cg_iterations += 1
            ap = a @ p
            pap = np.einsum("ij,ij->j", p, ap)
            step = np.divide(rz, pap, out=np.zeros_like(rz), where=pap > 0)
            x += step * p
            r -= step * ap
            z = self._solve(r)
            rz_new = np.einsum("ij,ij->j", r, z)
            beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
            p = z + beta * p
            rz = rz_new
        return x, bool((np.linalg.norm(r, axis=0) <= rtol * bnorm).all())


class NICPFactorCache:
    """Factorisations shared by NICP runs of one source onto many targets.

    With the same source (vertices, faces, stiffness and data weights, landmarks, fixed
    set) and the same schedule, the normal equations of stiffness step ``k`` differ from
    one target to the next only by the data weights of the correspondences that are
    dropped (boundary, normals, distance): a few rows. Pass one cache to every
    :func:`nricp` call of such a batch (e.g. CFHM-reg stage 1: the face template onto
    each of ``n_r`` heads) and step ``k`` re-uses the factor of the first run's step ``k``
    — directly where the matrix is identical, else as the preconditioner of the block CG
    solve of :class:`_SPDSolver`, re-factoring only if that does not converge. The
    answer is that of an uncached run to the CG tolerance (relative residual 1e-7).

    A run whose source or settings differ resets the cache (so a wrong reuse is not
    possible, only a wasted one). Not thread-safe: one cache per worker.

    Attributes:
        n_runs: runs that used the cache; n_reused: of those, runs that found its factors.
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._system = None
        self._solvers: dict[int, _SPDSolver] = {}
        self.n_runs = 0
        self.n_reused = 0

    @property
    def n_factorizations(self) -> int:
        """Numeric factorisations done by all runs that used the cache."""
        return sum(s.n_factorizations for s in self._solvers.values())

    def _bind(self, key: tuple, build) -> tuple:
        """The cached ``(system, solvers)`` for ``key`` (arrays and scalars), rebuilt if
        the key differs from the stored one."""
        self.n_runs += 1
        same = self._key is not None and len(key) == len(self._key) and all(
            (np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b)
            for a, b in zip(key, self._key, strict=True)
        )
        if same:
            self.n_reused += 1
        else:
            self._key = tuple(np.array(k, copy=True) if isinstance(k, np.ndarray) else k
                              for k in key)
            self._system = build()
            self._solvers = {}
        return self._system, self._solvers


class _NormalEquations:
    """``N = alpha^2 K_s + K_D(w) + beta^2 K_L + mu I`` on a fixed CSC pattern.

    Unknowns are ordered per vertex (4 rows each) and restricted to free vertices; the
    contribution of fixed vertices (identity transforms) moves to the right-hand side.
    """

    def __init__(
        self,
        d: np.ndarray,  # (V, 4) [v, 1], normalised frame
        edges: np.ndarray,  # (E, 2)
        edge_weights: np.ndarray,  # (E,)
        gamma: float,
        lm_rows: tuple[np.ndarray, np.ndarray, np.ndarray],  # (L,3) tri, (L,3) w
        free: np.ndarray,  # (V,) bool
    ) -> None:
        import scipy.sparse as sp

        nv = len(d)
        n = 4 * nv
        self.nv = nv
        # Stiffness: (M^T S^2 M) ⊗ G^2, M the node-arc incidence (Eq. 10).
        m = sp.coo_matrix(
            (
                np.concatenate([edge_weights, -edge_weights]),
                (np.tile(np.arange(len(edges)), 2), np.concatenate([edges[:, 0], edges[:, 1]])),
            ),
            shape=(len(edges), nv),
        ).tocsr()
        lap = (m.T @ m).tocoo()
        g2 = np.array([1.0, 1.0, 1.0, gamma * gamma])
        ks_r = (4 * lap.row[:, None] + np.arange(4)).ravel()
        ks_c = (4 * lap.col[:, None] + np.arange(4)).ravel()
        ks_v = (lap.data[:, None] * g2).ravel()
        # Data: per-vertex 4x4 blocks d_i d_i^T (values scaled by w_i^2 per iteration).
        a4 = np.arange(4)
        kd_r = (4 * np.arange(nv)[:, None, None] + a4[None, :, None] + 0 * a4).ravel()
        kd_c = (4 * np.arange(nv)[:, None, None] + 0 * a4[:, None] + a4[None, None, :]).ravel()
        self._dd = np.einsum("va,vb->vab", d, d).reshape(nv, 16)
        # Landmarks: row r_l = sum_k b_lk e_{t_lk} ⊗ d_{t_lk}; K_L = sum_l r_l r_l^T.
        tri, bw, _ = lm_rows
        if len(tri):
            cols = (4 * tri[:, :, None] + a4).reshape(len(tri), 12)  # (L, 12)
            vals = (bw[:, :, None] * d[tri]).reshape(len(tri), 12)
            kl_r = np.repeat(cols, 12, axis=1).ravel()
            kl_c = np.tile(cols, (1, 12)).ravel()
            kl_v = (vals[:, :, None] * vals[:, None, :]).ravel()
            self._lm_cols, self._lm_vals = cols, vals
        else:
            kl_r = kl_c = np.zeros(0, np.int64)
            kl_v = np.zeros(0)
            self._lm_cols = np.zeros((0, 12), np.int64)
            self._lm_vals = np.zeros((0, 12))
        diag = np.arange(n)
        rows = np.concatenate([ks_r, kd_r, kl_r, diag])
        cols_ = np.concatenate([ks_c, kd_c, kl_c, diag])
        self._n_s, self._n_d, self._n_l = len(ks_r), len(kd_r), len(kl_r)
        self._ks_v, self._kl_v = ks_v, kl_v
        key = cols_.astype(np.int64) * n + rows
        uniq, self._inv = np.unique(key, return_inverse=True)
        r_u, c_u = uniq % n, uniq // n
        # Restriction to free unknowns, and the free-by-fixed coupling.
        free4 = np.repeat(free, 4)
        new_id = np.full(n, -1, np.int64)
        new_id[free4] = np.arange(int(free4.sum()))
        keep = free4[r_u] & free4[c_u]
        self._keep = keep
        self._ff_r = new_id[r_u[keep]]
        cc = new_id[c_u[keep]]
        self.n_free = int(free4.sum())
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(cc, minlength=self.n_free))])
        # Entries coupling free rows to fixed columns; fixed X is the identity [I; 0].
        coup = free4[r_u] & ~free4[c_u]
        self._coup = coup
        self._coup_r = new_id[r_u[coup]]
        ident = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (nv, 1))  # (4V, 3)
        self._coup_x = ident[c_u[coup]]
        self._free4 = free4
        self._ident = ident

    def matrix(self, alpha: float, beta: float, w2: np.ndarray, mu: float):
        import scipy.sparse as sp

        vals = np.concatenate(
            [
                alpha * alpha * self._ks_v,
                (w2[:, None] * self._dd).ravel(),
                beta * beta * self._kl_v,
                np.full(4 * self.nv, mu),
            ]
        )
        data = np.bincount(self._inv, weights=vals)
        nf = self.n_free
        a = sp.csc_matrix((data[self._keep], self._ff_r, self._indptr), shape=(nf, nf))
        coupling = np.zeros((nf, 3))
        if self._coup.any():
            np.add.at(coupling, self._coup_r, data[self._coup][:, None] * self._coup_x)
        return a, coupling

    def rhs(self, d: np.ndarray, w2: np.ndarray, u: np.ndarray, beta: float,
            u_l: np.ndarray, mu: float, x_prev: np.ndarray) -> np.ndarray:
        """Full-length (4V, 3) ``A^T B`` (+ ``mu X_prev``)."""
        b = (w2[:, None, None] * d[:, :, None] * u[:, None, :]).reshape(4 * self.nv, 3)
        if len(u_l) and beta > 0:
            np.add.at(
                b,
                self._lm_cols.ravel(),
                beta * beta * (self._lm_vals[:, :, None] * u_l[:, None, :]).reshape(-1, 3),
            )
        return b + mu * x_prev


# --------------------------------------------------------------------------- main loop
def _landmark_rows(source_landmarks, n_vertices: int):
    """(tri (L,3), weights (L,3), names) from vertex ids or a LandmarkSet."""
    if isinstance(source_landmarks, LandmarkSet):
        source_landmarks.check_vertices(n_vertices)
        return (
            np.asarray(source_landmarks.triangles, np.int64),
            np.asarray(source_landmarks.weights, np.float64),
            source_landmarks.names,
        )
    arr, _ = to_numpy(source_landmarks, "source_landmarks")
    if arr.ndim != 1 or (arr.size and not np.allclose(arr, np.round(arr))):
        raise InvalidInputError(
            f"source_landmarks: expected (L,) vertex ids or a LandmarkSet, got shape "
            f"{tuple(arr.shape)}"
        )
    ids = np.round(arr).astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n_vertices):
        raise InvalidInputError(f"source_landmarks: expected vertex ids in [0, {n_vertices})")
    w = np.zeros((len(ids), 3))
    w[:, 0] = 1.0
    return np.repeat(ids[:, None], 3, 1), w, tuple(str(i) for i in ids)


def _faces(x, n_vertices: int, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return check_faces(x, n_vertices, name)


def nricp_iter(
    source_vertices,
    source_faces,
    target_vertices,
    target_faces,
    *,
    source_landmarks=None,
    target_landmarks=None,
    stiffness_weights=None,
    data_weights=None,
    fixed_vertices=None,
    config: NICPConfig | None = None,
    cache: NICPFactorCache | None = None,
) -> Generator[NICPState, None, NICPResult]:
    """Run optimal-step NICP, yielding a :class:`NICPState` after every linear solve.

    Args:
        source_vertices: (V, 3) mm, the template to deform (numpy or torch; states give
            vertices back in the same type, dtype and device).
        source_faces: (F, 3) int.
        target_vertices: (W, 3) mm.
        target_faces: (G, 3) int (the target must be a triangle surface).
        source_landmarks: optional (L,) vertex ids or a :class:`~headrecon.LandmarkSet`
            (barycentric points) on the source.
        target_landmarks: (L, 3) mm target positions of those landmarks.
        stiffness_weights: optional (V,) > 0 per-vertex stiffness multipliers (see
            :func:`stiffness_from_distance`); an edge uses the mean of its two vertices.
        data_weights: optional (V,) >= 0 per-vertex data weights (0: the vertex follows
            its neighbours only).
        fixed_vertices: optional (K,) vertex ids, or a (V,) bool mask, of source vertices
            that keep their (initially aligned) position.
        config: :class:`NICPConfig` (default settings when ``None``).
        cache: optional :class:`NICPFactorCache` shared by runs of this same source
            onto other targets (the factorisations are re-used across runs).

    Yields:
        :class:`NICPState` per iteration.

    Returns:
        (as the generator's return value, once exhausted) the :class:`NICPResult`.
    """
    t0 = time.perf_counter()
    cfg = config or NICPConfig()
    src, like = to_numpy(source_vertices, "source_vertices")
    src = as_array(src, "source_vertices", shape=(None, 3))
    nv = len(src)
    sf = _faces(source_faces, nv, "source_faces")
    tgt = as_array(to_numpy(target_vertices, "target_vertices")[0], "target_vertices",
                   shape=(None, 3))
    tf = _faces(target_faces, len(tgt), "target_faces")
    if len(sf) == 0 or len(tf) == 0:
        raise InvalidInputError("source_faces/target_faces: expected at least one triangle each")

    # Landmarks.
    if (source_landmarks is None) != (target_landmarks is None):
        raise InvalidInputError("source_landmarks/target_landmarks: expected both or neither")
    if source_landmarks is not None:
        lm_tri, lm_w, _ = _landmark_rows(source_landmarks, nv)
        u_l = as_array(to_numpy(target_landmarks, "target_landmarks")[0], "target_landmarks",
                       shape=(len(lm_tri), 3))
    else:
        lm_tri, lm_w = np.zeros((0, 3), np.int64), np.zeros((0, 3))
        u_l = np.zeros((0, 3))
    n_lm = len(lm_tri)

    # Weights and fixed set.
    if stiffness_weights is None:
        sw = np.ones(nv)
    else:
        sw = as_array(to_numpy(stiffness_weights, "stiffness_weights")[0], "stiffness_weights",
                      shape=(nv,))
        if (sw <= 0).any():
            raise InvalidInputError(f"stiffness_weights: expected values > 0, got min {sw.min()}")
    if data_weights is None:
        dw = np.ones(nv)
    else:
        dw = as_array(to_numpy(data_weights, "data_weights")[0], "data_weights", shape=(nv,))
        if (dw < 0).any():
            raise InvalidInputError(f"data_weights: expected values >= 0, got min {dw.min()}")
    fixed = np.zeros(nv, bool)
    if fixed_vertices is not None:
        fv = np.asarray(
            fixed_vertices.detach().cpu().numpy() if hasattr(fixed_vertices, "detach")
            else fixed_vertices
        )
        if fv.dtype == bool:
            if fv.shape != (nv,):
                raise ShapeMismatchError(
                    f"fixed_vertices: expected a ({nv},) bool mask, got shape {fv.shape}"
                )
            fixed = fv.copy()
        else:
            ids = as_array(fv, "fixed_vertices", shape=(None,), dtype=np.int64)
            if ids.size and (ids.min() < 0 or ids.max() >= nv):
                raise InvalidInputError(f"fixed_vertices: expected ids in [0, {nv})")
            fixed[ids] = True
    if fixed.all():
        raise InvalidInputError("fixed_vertices: expected at least one free vertex")

    # Initial alignment on landmarks (target_from_source).
    alignment = SimilarityTransform.identity()
    if n_lm >= 3 and cfg.initial_alignment != "none":
        src_lm = np.einsum("lk,lkd->ld", lm_w, src[lm_tri])
        alignment = procrustes(src_lm, u_l, scale=cfg.initial_alignment == "similarity")
    src_aligned = alignment.apply(src)

    # Normalised frame: centred on the aligned source, unit bbox diagonal.
    centre = src_aligned.mean(0)
    scale = float(np.linalg.norm(src_aligned.max(0) - src_aligned.min(0)))
    if not scale > 0:
        raise InvalidInputError("source_vertices: expected a mesh with non-zero extent")
    v0 = (src_aligned - centre) / scale
    tn = (tgt - centre) / scale
    u_l_n = (u_l - centre) / scale
    dist_thr = None if cfg.distance_threshold is None else cfg.distance_threshold / scale
    cos_thr = (None if cfg.normal_threshold_deg is None
               else math.cos(math.radians(cfg.normal_threshold_deg)))

    # Fixed-structure pieces.
    d = np.hstack([v0, np.ones((nv, 1))])  # (V, 4) rows of D (Eq. 8)
    e = mesh_edges(sf)
    ew = 0.5 * (sw[e[:, 0]] + sw[e[:, 1]])
    def build_system():
        return _NormalEquations(d, e, ew, cfg.gamma, (lm_tri, lm_w, None), ~fixed)

    if cache is None:
        system, step_solvers = build_system(), None
        solver = _SPDSolver(cfg.solver)
    else:
        key = (d, sf, ew, lm_tri, lm_w, fixed, cfg.gamma, cfg.damping, cfg.solver,
               cfg.stiffness, cfg.landmark_weights if n_lm else None)
        system, step_solvers = cache._bind(key, build_system)
        solver = step_solvers.setdefault(0, _SPDSolver(cfg.solver))
    index = SurfaceIndex(tn, tf)
    t_vnormals = vertex_normals(tn, tf)
    boundary = OpenBoundary.of(tf, len(tn))
    free4 = np.repeat(~fixed, 4)

    x = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (nv, 1))  # (4V, 3) identity
    verts = v0.copy()
    hint = None
    n_iter = 0
    log.info("NICP: %d source vertices, %d target faces, %d landmarks, solver %s",
             nv, len(tf), n_lm, solver.kind)

    active = dw > 0
    n_active = int(active.sum())

    def correspondences(vn: np.ndarray, hint_faces, every_vertex: bool = False):
        if every_vertex or n_active == nv:
            cp = index.query(vn, hint_faces=hint_faces)
        else:
            # A vertex of data weight 0 follows its neighbours only: it needs no closest
            # point (placeholders: itself, face 0), except in the final evaluation.
            sub = index.query(vn[active],
                              hint_faces=None if hint_faces is None else hint_faces[active])
            pts, fid = vn.copy(), np.zeros(nv, np.int64)
            bary, dist = np.zeros((nv, 3)), np.zeros(nv)
            bary[:, 0] = 1.0
            pts[active], fid[active] = sub.points, sub.face_ids
            bary[active], dist[active] = sub.barycentric, sub.distances
            cp = ClosestPoints(pts, fid, bary, dist)
        valid = active.copy()
        if cfg.drop_boundary:
            valid &= ~boundary.contains(cp)
        if dist_thr is not None:
            valid &= cp.distances <= dist_thr
        if cos_thr is not None:
            sn = vertex_normals(vn, sf)
            tnorm = np.einsum("pk,pkd->pd", cp.barycentric, t_vnormals[tf[cp.face_ids]])
            tnorm /= np.maximum(np.linalg.norm(tnorm, axis=1, keepdims=True), 1e-300)
            valid &= np.einsum("pd,pd->p", sn, tnorm) >= cos_thr
        return cp, valid

    for step, (alpha, beta) in enumerate(zip(cfg.stiffness, cfg.landmark_weights, strict=True)):
        beta_eff = beta if n_lm else 0.0
        fresh = True  # factor at the step's first solve (unless the cache has a factor)
        if step_solvers is not None:
            fresh = step not in step_solvers or step_solvers[step].n_factorizations == 0
            solver = step_solvers.setdefault(step, _SPDSolver(cfg.solver))
        for it in range(cfg.max_iterations):
            cp, valid = correspondences(verts, hint)
            hint = cp.face_ids
            w = np.where(valid, dw, 0.0)
            w2 = w * w
            a, coupling = system.matrix(alpha, beta_eff, w2, cfg.damping)
            b = system.rhs(d, w2, cp.points, beta_eff, u_l_n, cfg.damping, x)
            rhs = b[free4] - coupling
            x_new = x.copy()
            x_new[free4] = solver.solve(a, rhs, refactor=fresh and it == 0, x0=x[free4])
            change = float(np.linalg.norm(x_new - x) / math.sqrt(nv))
            x = x_new
            verts = np.einsum("va,vad->vd", d, x.reshape(nv, 4, 3))
            n_iter += 1
            nval = int((w > 0).sum())
            resid = (float(np.linalg.norm(verts[w > 0] - cp.points[w > 0], axis=1).mean()) * scale
                     if nval else float("nan"))
            log.debug("NICP step %d (alpha %.3g) it %d: residual %.4g mm, %d valid, change %.3g",
                      step, alpha, it, resid, nval, change)
            yield NICPState(
                step=step,
                stiffness=alpha,
                landmark_weight=beta_eff,
                iteration=it,
                vertices=from_numpy_like(verts * scale + centre, like),
                residual=resid,
                n_valid=nval,
                change=change,
            )
            if change < cfg.tolerance:
                break

    cp, valid = correspondences(verts, hint, every_vertex=True)
    out = verts * scale + centre
    cp_mm = ClosestPoints(cp.points * scale + centre, cp.face_ids, cp.barycentric,
                          cp.distances * scale)
    lm_err = (np.linalg.norm(np.einsum("lk,lkd->ld", lm_w, out[lm_tri]) - u_l, axis=1)
              if n_lm else np.zeros(0))
    resid = float(cp_mm.distances[valid].mean()) if valid.any() else float("nan")
    return NICPResult(
        vertices=from_numpy_like(out, like),
        alignment=alignment,
        correspondence=cp_mm,
        valid=valid,
        distances=cp_mm.distances,
        landmark_errors=lm_err,
        n_iterations=n_iter,
        residual=resid,
        solver=solver.kind,
        seconds=time.perf_counter() - t0,
    )


def nricp(
    source_vertices,
    source_faces,
    target_vertices,
    target_faces,
    *,
    source_landmarks=None,
    target_landmarks=None,
    stiffness_weights=None,
    data_weights=None,
    fixed_vertices=None,
    config: NICPConfig | None = None,
    cache: NICPFactorCache | None = None,
) -> NICPResult:
    """Register a source mesh onto a target surface by optimal-step NICP.

    Runs :func:`nricp_iter` to the end (same arguments) and evaluates the final fit.

    Returns:
        :class:`NICPResult` (vertices in the input's array type).

    Example:
        >>> res = nricp(template.vertices, template.faces, scan.vertices, scan.faces,
        ...             source_landmarks=lm_ids, target_landmarks=scan_lm)  # doctest: +SKIP
        >>> res.residual, res.landmark_errors.max()  # doctest: +SKIP
    """
    gen = nricp_iter(
        source_vertices,
        source_faces,
        target_vertices,
        target_faces,
        source_landmarks=source_landmarks,
        target_landmarks=target_landmarks,
        stiffness_weights=stiffness_weights,
        data_weights=data_weights,
        fixed_vertices=fixed_vertices,
        config=config,
        cache=cache,
    )
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value
