"""The full head from a face mesh made elsewhere: the posterior shape model.

Another tool's face fit (eos in the Surrey topology, a FLAME or BFM face, MediaPipe's
468/478-point face mesh, a raw face scan) observes part of a head. Completing it is the
regression with a partial, noisy observation: the head model conditioned on the observed
vertices only (Gaussian-process regression with the low-rank model, paper Sec. 3.3,
Eqs. 17–18; Lüthi et al., "Gaussian Process Morphable Models", PAMI 2017 — scalismo's
posterior shape model; Albrecht et al., "Posterior shape models", MedIA 2013)::

    c | y ~ N(mu, Sigma),  Sigma = (I + A_X^T A_X / sigma^2)^-1,
                            mu = Sigma A_X^T (y - m_X) / sigma^2

with ``A_X`` the rows of ``U diag(sqrt(lambda))`` of the observed vertices ``X`` and ``y``
their observed positions (:meth:`headrecon.pca.PCAModel.posterior`).

Steps (:func:`complete_head_iter` yields a :class:`CompletionState` after each round):

1. **Units and pose.** The input's landmarks (iBUG-68 names, or any the model's landmark
   set or ``surface_points`` carries, e.g. the dense map's ``mp000``..) are paired with
   the model's by name. The outer-eye-corner distance (iBUG 37–46, ~90–100 mm on an adult)
   says whether the input is in mm, cm or m (:data:`UNITS`); in known units the input is
   scaled to mm and aligned *rigidly* (Umeyama 1991 without scale: the person's size is
   the model's to explain); in unknown units (e.g. MediaPipe's pixel-space points) the
   similarity's scale is taken and reported.
2. **Correspondence.** Each vertex of the model's ``config.region`` on the current head
   estimate gets its closest point on the aligned input; pairs are dropped when the point
   lies on the input's open boundary, is farther than the round's distance threshold
   (``max_distance_mm`` tightened to ``final_distance_mm``) or the normals differ by more
   than ``normal_deg``.
3. **Posterior.** The head coefficients given those pairs with noise ``noise_mm`` along
   the normal (posterior mean and covariance, above); the pose is then refined by a
   (rigid or similarity) Procrustes of the pairs onto the new estimate, as in ICP with a
   shape model (Blanz & Vetter 1999; Amberg et al. 2008). With the measured noise of a
   kind of input (``noise=``, :mod:`.complete_noise`: a MediaPipe mesh, a fit of another
   model to an image), each pair's input point is taken less the kind's bias at that
   vertex, with its measured spread added to ``noise_mm``, and vertices the kind does
   not observe are left out (the pose's Procrustes likewise, weighted by the noise).
4. **Output.** The posterior mean head, with the vertices observed in the last round
   (with a measured noise: only those where the kind is within ``keep_mm`` of the truth)
   moved onto their input points and the offset carried outward over ``rim_mm`` of
   graph distance with a smooth (cubic) fall-off, so the observed face is kept where it
   was observed and meets the completed head without a step.

Frames and units: the model frame is the model's (mm). The result's ``head`` is in the
*input's* frame, in mm (the input times ``mm_per_unit``), so that the kept face lies where
the input put it; ``head_model_frame`` is the same head in the model frame.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from .._validate import as_array, check_faces
from ..errors import InvalidInputError
from ..landmarks import IBUG_OUTER_EYE_CORNERS, LandmarkSet
from ..mesh import Mesh, edges, vertex_normals
from ..model import Model
from ..registration import OpenBoundary, SimilarityTransform, SurfaceIndex, procrustes

if TYPE_CHECKING:
    from .complete_noise import InputNoise

__all__ = [
    "UNITS",
    "CompleteConfig",
    "Completion",
    "CompletionState",
    "complete_head",
    "complete_head_iter",
    "infer_units",
    "mediapipe_landmarks",
    "topology_landmarks",
]

log = logging.getLogger(__name__)

# unit name -> millimetres per unit; an adult's outer-eye-corner distance is ~85-105 mm
# (the synthetic population's 88-101 mm), so a range of 60-140 mm after conversion tells
# the three apart with a wide margin (each is 10x the next).
UNITS: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
EYE_RANGE_MM = (60.0, 140.0)


@dataclass(frozen=True, kw_only=True)
class CompleteConfig:
    """Settings of :func:`complete_head` (lengths in mm, angles in degrees).

    Attributes:
        region: the model region that an input face is matched to (its vertices are the
            candidate observations).
        noise_mm: sigma of the observation noise along the input's normal. Measured on
            held-out heads 0-5 of the synthetic default (head error, mm, face-model
            topology / MediaPipe topology): 1 mm 1.31 / 1.70, 2 mm 1.19 / 1.58, 3 mm
            1.28 / 1.62 (tangential factor 3); the mean head 1.97. The landmarks only
            align: adding them as observations (1-8 mm) made both worse (1.20-1.74 /
            1.61-6.1), the two models' landmark conventions differ by millimetres.
        iterations: correspondence / posterior / pose rounds.
        max_distance_mm: correspondence distance threshold of the first round...
        final_distance_mm: ...tightened linearly to this in the last (also the
            distance within which a vertex counts as observed and is kept).
        normal_deg: drop pairs whose normals differ by more than this.
        tangential_factor: the noise along the input's surface, as a multiple of
            ``noise_mm`` (closest points slide along the surface; 1: isotropic, measured
            1.29 / 1.65 mm at 2 mm against 1.19 / 1.58 with 3).
        rim_mm: graph distance over which the observed face's offset fades into the
            posterior head.
        units: ``"auto"`` (from the eye-corner distance), one of :data:`UNITS`, or
            ``"similarity"`` (unknown units: take the landmark similarity's scale).
        min_landmarks: landmarks shared with the model needed for the alignment.
        keep_mm: with a measured input noise (:mod:`.complete_noise`), the input is kept
            only at the vertices where that kind of input is within this of the truth
            (root mean square over the calibration views); elsewhere the head is the
            regression's. Without one, every observed vertex is kept.
    """

    region: str = "face"
    noise_mm: float = 2.0
    iterations: int = 4
    max_distance_mm: float = 10.0
    final_distance_mm: float = 4.0
    normal_deg: float = 60.0
    tangential_factor: float = 3.0
    rim_mm: float = 15.0
    units: str = "auto"
    min_landmarks: int = 6
    keep_mm: float = 1.0

    def __post_init__(self) -> None:
        for name in ("noise_mm", "max_distance_mm", "final_distance_mm", "rim_mm",
                     "tangential_factor", "keep_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name}: expected a number > 0, got {v!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise InvalidInputError(f"iterations: expected an integer >= 1, got "
                                    f"{self.iterations!r}")
        if not 0 < self.normal_deg <= 180:
            raise InvalidInputError(f"normal_deg: expected (0, 180], got {self.normal_deg}")
        if self.units not in ("auto", "similarity", *UNITS):
            raise InvalidInputError(f"units: expected auto, similarity or one of "
                                    f"{list(UNITS)}, got {self.units!r}")
        if not (isinstance(self.min_landmarks, int) and self.min_landmarks >= 3):
            raise InvalidInputError(f"min_landmarks: expected an integer >= 3, got "
                                    f"{self.min_landmarks!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class CompletionState:
    """One round of :func:`complete_head_iter`.

    Attributes:
        iteration: 0-based round.
        coefficients: (K,) posterior mean, standard-normal units.
        model_from_input: the pose, input mm -> model frame.
        observed: (V,) bool, region vertices with a kept correspondence this round.
        median_distance_mm: median distance of the kept pairs (before the update).
    """

    iteration: int
    coefficients: np.ndarray
    model_from_input: SimilarityTransform
    observed: np.ndarray
    median_distance_mm: float


@dataclass(frozen=True, eq=False)
class Completion:
    """A full head completed from a face mesh.

    Attributes:
        head: the completed head, the model's topology, mm, the input's frame (scaled to
            mm): the posterior mean with the observed face kept and blended at the rim.
        head_model_frame: the same head in the model frame, mm.
        posterior_head: the posterior mean alone (no kept face), model frame, mm.
        coefficients: (K,) posterior mean coefficients, standard-normal units.
        coefficient_cov: (K, K) their posterior covariance.
        std_mm: (V,) per-vertex posterior std (root of the trace of each vertex's 3x3
            covariance), mm.
        observed: (V,) bool, vertices taken from the input.
        blend_weight: (V,) 1 on the observed vertices, falling to 0 at ``rim_mm``.
        units: the input's units (``"mm"``, ``"cm"``, ``"m"`` or ``"unknown"``).
        mm_per_unit: the scale applied to the input to get mm (for ``"unknown"``: the
            landmark similarity's scale, which makes the face the model's size).
        eye_distance_input: the input's outer-eye-corner distance in its own units
            (without iBUG 37/46 on the input: the model mean's over the landmark
            similarity's scale; ``nan`` when neither has them).
        model_from_input: the final pose, input mm -> model frame.
        landmark_names: landmarks used for the first alignment.
        landmark_rms_mm: their RMS residual after it, mm.
        face_deviation_mm: mean, p95 and max distance of the kept vertices to the input
            surface, and mean / p95 distance of the input points near the kept face to
            the output surface (the detail the model's resolution cannot carry), mm;
            ``None`` when nothing was kept.
        n_observed: number of observed vertices; ``n_region`` of the region.
        timings: stage -> seconds.
        config: the settings used.
        noise_source: the observation noise: ``"isotropic"`` (``config.noise_mm``) or
            the measured noise's kind and source.
        n_used: vertices the last round's posterior was conditioned on (with a measured
            noise, more than the kept ``n_observed``).
    """

    head: Mesh
    head_model_frame: Mesh
    posterior_head: Mesh
    coefficients: np.ndarray
    coefficient_cov: np.ndarray
    std_mm: np.ndarray
    observed: np.ndarray
    blend_weight: np.ndarray
    units: str
    mm_per_unit: float
    eye_distance_input: float
    model_from_input: SimilarityTransform
    landmark_names: tuple[str, ...]
    landmark_rms_mm: float
    face_deviation_mm: dict
    n_observed: int
    n_region: int
    timings: dict
    config: CompleteConfig
    noise_source: str = "isotropic"
    n_used: int = 0

    def parameters(self) -> dict:
        """JSON-ready facts (the CLI's ``parameters.json``)."""
        return {
            "format": "headrecon-completion",
            "format_version": 1,
            "identity": self.coefficients.tolist(),
            "units": self.units,
            "mm_per_unit": self.mm_per_unit,
            "eye_distance_input": self.eye_distance_input,
            "model_from_input": self.model_from_input.to_dict(),
            "landmarks": list(self.landmark_names),
            "landmark_rms_mm": self.landmark_rms_mm,
            "observed_vertices": self.n_observed,
            "conditioned_vertices": self.n_used,
            "region_vertices": self.n_region,
            "face_deviation_mm": dict(self.face_deviation_mm),
            "timings_s": dict(self.timings),
            "config": self.config.to_dict(),
            "noise": self.noise_source,
        }


# --------------------------------------------------------------------------- landmarks
def topology_landmarks(vertices: object, faces: object, topology: Model) -> dict[str, np.ndarray]:
    """Landmarks of a mesh in a known model's topology (an eos fit in the Surrey
    topology, a FLAME or BFM face): ``topology``'s landmark set evaluated on
    ``vertices`` (V, 3). Raises :class:`InvalidInputError` unless the vertex count and
    the triangles match ``topology``'s."""
    v = as_array(vertices, "vertices", shape=(None, 3))
    f = np.asarray(faces)
    if len(v) != topology.n_vertices:
        raise InvalidInputError(f"mesh: expected {topology.n_vertices} vertices for "
                                f"{topology.info.name!r}'s topology, got {len(v)}")
    if f.shape != topology.faces.shape or not np.array_equal(f, topology.faces):
        raise InvalidInputError(f"mesh: expected {topology.info.name!r}'s triangles "
                                f"({len(topology.faces)}), got {len(f)} others")
    if not len(topology.landmarks):
        raise InvalidInputError(f"topology {topology.info.name!r}: has no landmarks")
    pos = topology.landmarks.positions(v)
    return {n: pos[i] for i, n in enumerate(topology.landmarks.names)}


def mediapipe_landmarks(vertices: object, dense_map=None
                        ) -> tuple[dict[str, np.ndarray], LandmarkSet | None]:
    """Landmarks of a MediaPipe face mesh (468 or 478 points in its canonical order).

    With a :class:`~headrecon.fitting.dense.DenseMap` of the head model, every mapped
    point is a landmark (``mp000``...; the map's :class:`LandmarkSet` is returned to pass
    as ``surface_points``); the map's points are where the detector puts them on the
    model, so this pairing is the most accurate. Without one, the iBUG-68 equivalents of
    ``headrecon/data/mediapipe_to_ibug68.toml`` (the eyes, nose and mouth; the jaw line,
    the map's most approximate part, is left out).

    Returns:
        (name -> (3,) position in the input's units, surface points or ``None``).
    """
    from ..landmarks2d.maps import mesh_to_ibug68

    v = as_array(vertices, "vertices", shape=(None, 3))
    if len(v) not in (468, 478):
        raise InvalidInputError(f"MediaPipe face mesh: expected 468 or 478 points, got {len(v)}")
    if dense_map is not None:
        from ..fitting.dense import dense_name

        lms = dense_map.landmarks()
        return ({dense_name(i): v[i] for i in dense_map.point_ids}, lms)
    ib = mesh_to_ibug68(v[:468])
    return {f"ibug{i + 1:02d}": ib[i] for i in range(17, 68)}, None


def infer_units(eye_distance: float) -> str | None:
    """The unit (:data:`UNITS`) in which ``eye_distance`` (an outer-eye-corner distance)
    is a human one, or ``None``."""
    for name, k in UNITS.items():
        if EYE_RANGE_MM[0] <= eye_distance * k <= EYE_RANGE_MM[1]:
            return name
    return None


# --------------------------------------------------------------------------- helpers
def _graph_offsets(vertices: np.ndarray, faces: np.ndarray, observed: np.ndarray,
                   offsets: np.ndarray, rim_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Carry ``offsets`` (V, 3; set on ``observed``) outward: each unobserved vertex gets
    the offset of its graph-nearest observed vertex times ``w = s(1 - d / rim)``,
    ``s(x) = 3x² - 2x³`` (C¹ at both ends), ``d`` the edge-length graph distance
    (multi-source Dijkstra). Returns (blended offsets (V, 3), weights (V,))."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    n = len(vertices)
    e = edges(faces)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    g = coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    src = np.nonzero(observed)[0]
    dist, _, source = dijkstra(g, directed=False, indices=src, min_only=True,
                               return_predecessors=True, limit=rim_mm)
    x = np.clip(1.0 - dist / rim_mm, 0.0, 1.0)
    w = np.where(np.isfinite(dist), x * x * (3 - 2 * x), 0.0)
    w[observed] = 1.0
    out = np.zeros_like(offsets)
    reach = source >= 0
    out[reach] = w[reach, None] * offsets[source[reach]]
    return out, w


def _posterior(shape, ids: np.ndarray, y: np.ndarray, normals: np.ndarray, sigma: float,
               sigma_t: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean (K,) and a square root ``S`` (K, K) of the covariance ``S S^T`` of
    standard-normal coefficients given vertices ``ids`` observed at ``y`` (L, 3), each
    with the noise covariance ``sigma² n nᵀ + sigma_t² (I - n nᵀ)`` about its surface
    normal ``n`` (L, 3). With ``sigma_t == sigma`` this is :meth:`PCAModel.posterior`'s
    isotropic conditional; a larger ``sigma_t`` says that a closest point fixes the
    surface's position along the normal better than the point's place along the surface
    (point-to-plane, Chen & Medioni 1992), as closest points slide tangentially::

        P = I + sum_l A_lᵀ W_l A_l,   mu = P⁻¹ sum_l A_lᵀ W_l (y_l - m_l),
        W_l = n nᵀ / sigma² + (I - n nᵀ) / sigma_t²
    """
    a = shape.scaled_basis.reshape(shape.n_vertices, 3, -1)[ids]  # (L, 3, K)
    r = y - shape.mean[ids]
    an = np.einsum("ld,ldk->lk", normals, a)  # (L, K) nᵀ A_l
    sigma = np.broadcast_to(np.asarray(sigma, float), (len(ids),))
    sigma_t = np.broadcast_to(np.asarray(sigma_t, float), (len(ids),))
    wt = 1.0 / sigma_t**2  # (L,)
    ws = 1.0 / sigma**2 - wt
    flat = a.reshape(-1, a.shape[2])
    wflat = np.repeat(wt, 3)
    prec = np.eye(a.shape[2]) + (flat.T * wflat) @ flat + (an.T * ws) @ an
    rhs = (flat.T * wflat) @ r.reshape(-1) + (an.T * ws) @ np.einsum("ld,ld->l", normals, r)
    low = np.linalg.cholesky(prec)
    mu = np.linalg.solve(low.T, np.linalg.solve(low, rhs))
    return mu, np.linalg.solve(low.T, np.eye(len(prec)))


def _pose(src: np.ndarray, dst: np.ndarray, similarity: bool) -> SimilarityTransform:
    return procrustes(src, dst, scale=similarity)


# --------------------------------------------------------------------------- algorithm
def _setup(model: Model, vertices, faces, landmarks, surface_points, cfg):
    v = as_array(vertices, "vertices", shape=(None, 3))
    if not np.isfinite(v).all():
        raise InvalidInputError("vertices: expected finite values")
    f = check_faces(faces, len(v), "faces")
    if not len(f):
        raise InvalidInputError("faces: expected at least one triangle, got none")
    own = model.landmarks if surface_points is None else model.landmarks.merge(surface_points)
    names = tuple(n for n in own.names if n in landmarks)
    if len(names) < cfg.min_landmarks:
        raise InvalidInputError(
            f"landmarks: expected at least {cfg.min_landmarks} shared with the model's "
            f"({', '.join(own.names[:3])}, ...), got {len(names)}")
    target = np.stack([as_array(landmarks[n], f"landmarks[{n!r}]", shape=(3,)) for n in names])
    model_lm = own.subset(names).positions(model.shape.mean)
    eye = float("nan")
    if all(n in landmarks for n in IBUG_OUTER_EYE_CORNERS):
        a, b = (as_array(landmarks[n], n, shape=(3,)) for n in IBUG_OUTER_EYE_CORNERS)
        eye = float(np.linalg.norm(a - b))
    sim = procrustes(target, model_lm, scale=True)  # input units -> model mm
    if cfg.units in UNITS:
        units = cfg.units
    elif cfg.units == "auto":
        if not math.isfinite(eye):
            # no eye corners: the model's eye distance over the similarity's scale
            e_model = float(np.linalg.norm(np.subtract(*own.subset(
                IBUG_OUTER_EYE_CORNERS).positions(model.shape.mean)))) \
                if all(n in own for n in IBUG_OUTER_EYE_CORNERS) else float("nan")
            eye = e_model / sim.scale  # the input's, estimated through the similarity
            units = infer_units(eye) if math.isfinite(eye) else None
        else:
            units = infer_units(eye)
        units = units or "unknown"
    else:
        units = "unknown"
    if units == "unknown":
        k = float(sim.scale)
        log.info("complete: the input's units are unknown (eye-corner distance %.4g); "
                 "scaled by the landmark similarity's %.4g", eye, k)
    else:
        k = UNITS[units]
    vm = v * k
    pose = _pose(target * k, model_lm, similarity=False)  # k already carries the scale
    rms = float(np.sqrt(((pose.apply(target * k) - model_lm) ** 2).sum(1).mean()))
    return v, f, vm, units, k, eye, names, pose, rms


def complete_head_iter(
    model: Model,
    vertices: object,
    faces: object,
    landmarks: Mapping[str, object],
    *,
    surface_points: LandmarkSet | None = None,
    config: CompleteConfig | None = None,
    noise: InputNoise | None = None,
) -> Iterator[CompletionState]:
    """The rounds of :func:`complete_head` (same arguments); the generator's return value
    (``StopIteration.value``) is the :class:`Completion`."""
    cfg = config or CompleteConfig()
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    v_in, f_in, vm, units, k, eye, names, pose, rms = _setup(
        model, vertices, faces, landmarks, surface_points, cfg)
    timings["align"] = time.perf_counter() - t0
    shape = model.shape
    region = model.region(cfg.region)
    boundary = OpenBoundary.of(f_in, len(vm))
    n_in = vertex_normals(vm, f_in)
    index = SurfaceIndex(vm, f_in)  # the input in mm, its own frame
    cos_thr = math.cos(math.radians(cfg.normal_deg))
    c = np.zeros(shape.n_components)
    head = shape.mean
    observed = np.zeros(model.n_vertices, bool)
    target_in = None
    sig_v = bias_v = None
    if noise is not None:  # a kind of input with its measured noise (complete_noise)
        if noise.n_vertices != model.n_vertices:
            raise InvalidInputError(f"noise: measured on {noise.n_vertices} vertices, the "
                                    f"model has {model.n_vertices}")
        sig_v = noise.sigma_mm(cfg.noise_mm)
        bias_v = noise.bias_mm
    t1 = time.perf_counter()
    for it in range(cfg.iterations):
        frac = it / max(cfg.iterations - 1, 1)
        thr = cfg.max_distance_mm * (1 - frac) + cfg.final_distance_mm * frac
        inv = pose.inverse()  # model frame -> input mm
        q = inv.apply(head[region])
        cp = index.query(q)
        keep = ~boundary.contains(cp, tol=1e-9)
        nm = vertex_normals(head, model.faces)[region] @ inv.rotation.T
        ni = np.einsum("pk,pkd->pd", cp.barycentric, n_in[f_in[cp.face_ids]])
        ni /= np.maximum(np.linalg.norm(ni, axis=1, keepdims=True), 1e-300)
        # the raw distance, also with a measured bias: taking the bias off first let in
        # pairs that the threshold keeps out, and measured worse (heads 0-4: Surrey fits
        # 1.77 against 1.70 mm, MediaPipe 1.69 / 1.68; 20 calibration-like heads: 2.34 /
        # 2.32, 2.10 / 2.09)
        keep &= cp.distances <= thr * inv.scale
        keep &= np.einsum("pd,pd->p", nm, ni) >= cos_thr
        if keep.sum() < 10:
            raise InvalidInputError(
                f"complete: only {int(keep.sum())} of the model's {cfg.region!r} vertices "
                f"found the input within {thr:.1f} mm (is it a face, are the landmarks "
                f"right?)")
        if sig_v is not None:  # vertices this kind of input does not observe
            keep &= np.isfinite(sig_v[region])
        ids = region[keep]
        target_in = cp.points[keep]
        normals_in = ni[keep]
        med = float(np.median(cp.distances[keep]) / inv.scale)
        sig = cfg.noise_mm if sig_v is None else sig_v[ids]
        y = pose.apply(target_in)
        if bias_v is not None:  # the input's measured systematic offset along the normal
            y = y - bias_v[ids, None] * (normals_in @ pose.rotation.T)
        c, _ = _posterior(shape, ids, y, normals_in @ pose.rotation.T,
                          sig, sig * cfg.tangential_factor)
        head = shape.instance(c)
        # the pose by Procrustes of the pairs onto the new estimate (ICP with the model)
        dst = head[ids]
        wts = None
        if bias_v is not None:  # the input sits off the head by its measured offset
            dst = dst + bias_v[ids, None] * vertex_normals(head, model.faces)[ids]
            wts = 1.0 / sig**2
        pose = procrustes(target_in, dst, weights=wts, scale=units == "unknown")
        observed = np.zeros(model.n_vertices, bool)
        observed[ids] = True
        yield CompletionState(it, c, pose, observed, med)
    timings["posterior"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    # final covariance and pairs with the final pose
    ids = np.nonzero(observed)[0]
    sig = cfg.noise_mm if sig_v is None else sig_v[ids]
    _, chol = _posterior(shape, ids, pose.apply(target_in), normals_in @ pose.rotation.T,
                         sig, sig * cfg.tangential_factor)
    n_used = len(ids)
    if noise is not None:  # kept only where this kind of input is measured reliable
        sel = noise.rms_mm[ids] <= cfg.keep_mm
        ids, target_in = ids[sel], target_in[sel]
        observed = np.zeros(model.n_vertices, bool)
        observed[ids] = True
    cov = chol @ chol.T
    half = (shape.scaled_basis @ chol).reshape(model.n_vertices, 3, -1)
    std = np.sqrt((half**2).sum(axis=(1, 2)))
    inv = pose.inverse()
    head_in = inv.apply(head)  # posterior mean, input mm frame
    out_in = head_in.copy()
    w = np.zeros(model.n_vertices)
    kept_d = None
    if len(ids):
        cp = index.query(head_in[ids])
        offsets = np.zeros_like(head_in)
        offsets[ids] = cp.points - head_in[ids]
        blended, w = _graph_offsets(head_in, model.faces, observed, offsets, cfg.rim_mm)
        out_in += blended
        out_in[ids] = cp.points  # exactly on the input where observed
        kept_d = SurfaceIndex(vm, f_in).query(out_in[ids]).distances
    # input points whose closest output point lies on the kept face, to the output: the
    # input's detail that the model's resolution cannot carry
    cp_out = SurfaceIndex(out_in, model.faces).query(vm)
    sel = observed[model.faces[cp_out.face_ids]].all(1)
    back = cp_out.distances[sel]
    # None when nothing was kept (no input within keep_mm's reliability)
    dev = {"kept_mean": None, "kept_p95": None, "kept_max": None,
           "input_to_output_mean": None, "input_to_output_p95": None,
           "input_points_compared": int(sel.sum())}
    if kept_d is not None:
        dev.update(kept_mean=float(kept_d.mean()), kept_p95=float(np.quantile(kept_d, 0.95)),
                   kept_max=float(kept_d.max()))
    if len(back):
        dev.update(input_to_output_mean=float(back.mean()),
                   input_to_output_p95=float(np.quantile(back, 0.95)))
    timings["blend"] = time.perf_counter() - t2
    timings["total"] = time.perf_counter() - t0
    log.info("complete: %d of %d %s vertices observed; units %s (x%.4g); %.2f s",
             len(ids), len(region), cfg.region, units, k, timings["total"])
    return Completion(
        head=model.mesh(out_in), head_model_frame=model.mesh(pose.apply(out_in)),
        posterior_head=model.mesh(head), coefficients=c, coefficient_cov=cov, std_mm=std,
        observed=observed, blend_weight=w, units=units, mm_per_unit=float(k),
        eye_distance_input=eye, model_from_input=pose, landmark_names=names,
        landmark_rms_mm=rms, face_deviation_mm=dev, n_observed=len(ids),
        n_region=len(region), timings=timings, config=cfg,
        noise_source="isotropic" if noise is None else f"{noise.kind}: {noise.source}",
        n_used=n_used)


def complete_head(
    model: Model,
    vertices: object,
    faces: object,
    landmarks: Mapping[str, object],
    *,
    surface_points: LandmarkSet | None = None,
    config: CompleteConfig | None = None,
    noise: InputNoise | None = None,
) -> Completion:
    """The full head of ``model`` from a face mesh made by another tool.

    Args:
        model: the head model (its ``config.region`` region and landmarks are used).
        vertices: (P, 3) the input face mesh, in its own frame and units.
        faces: (Q, 3) its triangles.
        landmarks: name -> (3,) position on the input, in its units: iBUG names
            (``ibug01``..``ibug68``) or names of ``surface_points`` (at least
            ``config.min_landmarks`` shared with the model).
        surface_points: further named points on the model's surface (e.g. a dense map's
            :meth:`~headrecon.fitting.dense.DenseMap.landmarks`), paired by name.
        config: :class:`CompleteConfig`.
        noise: the measured noise of this kind of input
            (:func:`~.complete_noise.calibrate_input_noise`: a MediaPipe mesh, a fit of
            another model to an image). Each observed vertex's input point is then taken
            less the kind's bias along the normal, with its measured spread added to
            ``config.noise_mm``; vertices the kind does not observe are left out, and the
            input is kept only where the kind is within ``config.keep_mm`` of the truth.
            ``None``: an input as good as a surface (a scan, an exact fit), isotropic
            ``config.noise_mm``, every observed vertex kept.

    Returns:
        :class:`Completion` (see the module docstring for the method).
    """
    gen = complete_head_iter(model, vertices, faces, landmarks,
                             surface_points=surface_points, config=config, noise=noise)
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value
