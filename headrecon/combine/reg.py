"""CFHM-reg: combination by latent regression (paper Sec. 3.1, Fig. 2).

Stage 1 — regression matrix. Draw ``n_r`` heads ``p_h ~ N(0, I)`` from the head model,
register the face model's mean onto each head's face region, project the registered face
onto the face model to get ``p_f``, and solve ``W_hf`` from the pairs (Eq. 5–6; ridge with
cross-validation beside it). The pairs are noise-free — ``p_f`` is an exact linear function
of ``p_h`` — so Eq. 6 inverts directions in which a head barely moves the face, and a real
scan, whose coefficients vary in every direction, is mapped to a head far outside the prior
(synthetic default: ``|p_h|`` 45-72 for scans of ``|p_f|`` ≈ 10, ears pulled up to 14 mm
into the head). The default map is therefore the linear MMSE estimator with the face
covariance floored at the face model's prior (``regression="gaussian"``,
:func:`headrecon.regression.fit_floored_gaussian`); ``"lstsq"`` is the paper's.

Stage 2 — model combination. For each face scan: ``p_h = W_hf p_f`` predicts its head;
the head's face region is replaced by the detailed scan, merged by an NICP of the scan onto
the predicted head whose stiffness falls (and data weight rises) with distance from the
nose tip, so only the outer face bends to meet the cranium.

Stage 3 — registration to the head template. NICP of the combined template onto each
merged mesh, with stiffness weights from the distance to the head's centre of mass and the
ear landmarks controlling the ears; PCA of the results gives the model.

Face registration in stage 1 (``RegConfig.stage1``): ``"nicp"`` registers the face
template onto every head sample by NICP with the shared landmarks, as the paper does;
``"transfer"`` (default) moves the face mean registered once onto the head *mean* with
each head sample through its barycentric coordinates. Because all heads share the head
template's correspondence, the transferred face is exactly where a perfect registration
would put it. The NICP starts from that one registration onto the head mean (a warm
start, the same source for every head), so all ``n_r`` runs share their factorisations
(:class:`~headrecon.registration.NICPFactorCache`) and need only a short schedule
(``RegConfig.stage1_nicp``); what remains is the closest-point search and a few
preconditioned solves per iteration.

Stage 3 (``RegConfig.stage3``): ``"nicp"`` is :func:`register_template`, the paper's
NICP of the combined template onto the merged mesh with stiffness rising with distance
from the head's centre of mass and the ear landmarks; it works for merged meshes of any
topology. ``"transfer"`` places the template by barycentric coordinates (exact for scans in
the face model's topology, as every merged mesh here is).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..errors import InvalidInputError
from ..mesh import Mesh
from ..registration import (
    NICPConfig,
    NICPFactorCache,
    nricp,
    stiffness_from_distance,
    surface_centroid,
)
from ..regression import LinearMap, fit_floored_gaussian, fit_least_squares, fit_ridge, fit_ridge_cv
from .scans import FaceScan
from .setup import NOSE_TIP, CombinationSetup, shared_landmarks

__all__ = [
    "RegConfig",
    "RegressionStage",
    "fit_head_from_face",
    "transfer_faces",
    "register_faces",
    "merge_scan",
    "register_template",
    "template_landmark_targets",
    "transfer_to_template",
    "cfhm_reg_iter",
]

log = logging.getLogger(__name__)

TRANSFER_BLEND_MM = 25.0
"""Default width (mm) over which what the face model brings (identity in stage 3 by
transfer, and its expressions, :mod:`headrecon.combine.expressions`) fades into the head."""


@dataclass(frozen=True, kw_only=True)
class RegConfig:
    """Settings of CFHM-reg.

    Attributes:
        n_random_heads: ``n_r``, head samples for the regression (stage 1).
        stage1: how the face template is registered onto each head sample in stage 1:
            ``"transfer"`` (default) or ``"nicp"`` (the paper's; see the module docstring).
        stage1_nicp: NICP settings of stage 1 (``stage1="nicp"``). The source starts on
            the head mean, so the default schedule is short (three stiffness steps of up to
            two iterations), chosen on four validation heads of the synthetic default
            against the exact transfer (``docs/evaluation.md``). A stiff first step
            matters: without it the face slides along the head (2.2-2.9 mm from the
            transfer against 1.3 mm). No correspondence is dropped (the face lies inside a
            whole head: no boundary or normal test), so every head's normal equations
            are the same matrix and one factorisation per step serves all ``n_r`` heads.
        stage1_data_spacing_mm: in stage 1 by NICP, only one face vertex per cube of
            this side (mm) carries a data term (:func:`register_faces`): the face
            template is denser than the head it is registered onto (synthetic default:
            13,618 vertices onto 5,761), and the closest-point search is most of an
            iteration's cost. 0: every vertex.
        regression: which ``W_hf`` drives stage 2: ``"lstsq"`` (the paper's),
            ``"ridge"`` (strength by 5-fold CV on the pairs) or ``"gaussian"`` (default:
            the linear MMSE map with the face covariance floored at the face model's
            prior, :func:`headrecon.regression.fit_floored_gaussian` — the pairs are
            noise-free, so both others amplify what a real scan has beyond the head
            model's face). All three are fitted and reported.
        merge_nicp: NICP settings of stage 2.
        merge_inner_stiffness, merge_outer_stiffness: stage-2 stiffness at the nose tip
            and at the rim of the face.
        stage3: ``"nicp"`` registers the combined template onto each merged mesh (the
            paper's stage 3, needed for scans of arbitrary topology); ``"transfer"`` places
            the template through its barycentric coordinates on the head (outside the face)
            and on the merged face (inside), exact when the scans are in the face model's
            topology, and ~10x faster. ``"auto"`` picks transfer for face-topology scans.
        final_nicp: NICP settings of stage 3.
        centre_inner_stiffness, centre_outer_stiffness: stage-3 stiffness at the head's
            centre of mass and at the farthest vertex (the neck), higher far away.
        n_components: components of the final model (default: all).
        holdout: share of the stage-1 pairs kept aside to report the regression error.
        intercept: fit ``p_h = W p_f + b``. The paper's Eq. 5 has no intercept, but the face
            registered onto the head mean is not the face model's mean, so the training
            ``p_f`` carry an offset that real scans do not; the intercept absorbs it.
        merge_fixed_share: in stage 2, the scan vertices nearer the nose tip than this
            share of the largest nose distance stay fixed, so only the outer face bends.
        transfer_blend_mm: stage 3 by transfer: the move from the head to the merged
            face fades out linearly over this distance before the template vertices the
            face does not cover (0: no fade). Without it a face that reaches beyond the
            head's face region leaves a step at its rim (up to ~30 mm at the cheek sides
            for the Surrey face on ICT-FaceKit, seen on renders).
    """

    n_random_heads: int = 500
    stage1: Literal["transfer", "nicp"] = "transfer"
    stage1_nicp: NICPConfig = field(
        default_factory=lambda: NICPConfig(
            stiffness=(50.0, 5.0, 0.5), landmark_weights=(10.0, 2.0, 2.0), max_iterations=2,
            initial_alignment="none", drop_boundary=False, normal_threshold_deg=None,
        )
    )
    stage1_data_spacing_mm: float = 3.0
    regression: Literal["lstsq", "ridge", "gaussian"] = "gaussian"
    merge_nicp: NICPConfig = field(
        default_factory=lambda: NICPConfig(
            stiffness=(10.0, 2.0, 0.5), landmark_weights=(0.0, 0.0, 0.0),
            max_iterations=3, initial_alignment="none",
        )
    )
    merge_inner_stiffness: float = 20.0
    merge_outer_stiffness: float = 0.5
    final_nicp: NICPConfig = field(
        default_factory=lambda: NICPConfig(
            stiffness=(10.0, 3.0, 1.0, 0.5), landmark_weights=(2.0, 1.0, 0.5, 0.5),
            max_iterations=5, initial_alignment="none",
        )
    )
    stage3: Literal["auto", "nicp", "transfer"] = "auto"
    centre_inner_stiffness: float = 1.0
    centre_outer_stiffness: float = 5.0
    n_components: int | None = None
    holdout: float = 0.2
    intercept: bool = True
    merge_fixed_share: float = 0.5
    transfer_blend_mm: float = TRANSFER_BLEND_MM

    def __post_init__(self) -> None:
        if self.stage1 not in ("transfer", "nicp"):
            raise InvalidInputError(
                f"RegConfig.stage1: expected 'transfer' or 'nicp', got {self.stage1!r}")
        if self.stage3 not in ("auto", "nicp", "transfer"):
            raise InvalidInputError(
                f"RegConfig.stage3: expected 'auto', 'nicp' or 'transfer', got {self.stage3!r}")
        if self.n_random_heads < 2:
            raise InvalidInputError(
                f"RegConfig.n_random_heads: expected >= 2, got {self.n_random_heads}")


@dataclass(frozen=True, eq=False)
class RegressionStage:
    """Stage 1 result.

    Attributes:
        lstsq: the paper's least-squares ``W_hf`` (face -> head coefficients).
        ridge: ridge regression with CV-chosen strength.
        gaussian: the floored-covariance MMSE map (``RegConfig.regression``).
        used: the map stage 2 uses.
        holdout_rmse: {"lstsq": ..., "ridge": ...} RMSE of predicted head coefficients on
            held-out pairs (standard-normal units), and the same in mm of head vertices.
        p_h, p_f: (n_r, n_h), (n_r, n_f) the pairs.
    """

    lstsq: LinearMap
    ridge: LinearMap
    gaussian: LinearMap
    used: LinearMap
    holdout_rmse: dict
    p_h: np.ndarray
    p_f: np.ndarray


def transfer_faces(setup: CombinationSetup, heads: np.ndarray) -> np.ndarray:
    """(n, N_f, 3) mm: the face template on each head (n, N_h, 3) by the barycentric
    coordinates of its registration onto the head mean (``setup.face_to_head``)."""
    fmap = setup.face_to_head
    # heads[:, tri] is (n, N_f, 3, 3): sample, face vertex, triangle corner, xyz
    return np.einsum("fk,nfkd->nfd", fmap.weights, heads[:, fmap.triangles])


def spread_subset(vertices: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(V,) bool: one vertex per ``spacing_mm`` cube of a grid (the first in vertex order),
    a well-spread subset of a dense mesh; every vertex for ``spacing_mm <= 0``."""
    v = np.asarray(vertices, np.float64)
    if spacing_mm <= 0:
        return np.ones(len(v), bool)
    keys = np.floor((v - v.min(0)) / spacing_mm).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    mask = np.zeros(len(v), bool)
    mask[first] = True
    return mask


def register_faces(
    setup: CombinationSetup, heads: np.ndarray, config: NICPConfig,
    progress: Callable[[int, int], None] | None = None, data_spacing_mm: float = 0.0,
) -> np.ndarray:
    """Stage 1 by NICP: the face template registered onto each head, (n, N_f, 3) mm.

    Source: the face mean as registered onto the head mean (``setup.face_on_head``), the
    same for every head, so one :class:`~headrecon.registration.NICPFactorCache` serves
    all runs; landmarks: those the face and head models share (face points -> the head
    sample's points); ``config.initial_alignment`` should be ``"none"`` (the source is
    already in the head frame; a per-head alignment would change the source per run and
    defeat the cache).

    Args:
        heads: (n, N_h, 3) head samples, mm, head frame.
        config: the NICP settings (``RegConfig.stage1_nicp``).
        progress: optional ``(done, total)`` callback after each head.
        data_spacing_mm: only a spread subset of the face vertices, one per cube of
            this side (:func:`spread_subset`), carries a data term; the others follow by
            stiffness and need no closest point (0: every vertex).
    """
    face, head = setup.face, setup.head
    heads = np.asarray(heads, np.float64)
    if heads.ndim != 3 or heads.shape[1:] != (head.n_vertices, 3):
        raise InvalidInputError(
            f"heads: expected (n, {head.n_vertices}, 3), got {tuple(heads.shape)}"
        )
    names = shared_landmarks(face.landmarks, head.landmarks)
    src_lm, head_lm = face.landmarks.subset(names), head.landmarks.subset(names)
    cache = NICPFactorCache()
    data_w = spread_subset(setup.face_on_head, data_spacing_mm).astype(np.float64)
    out = np.empty((len(heads), face.n_vertices, 3))
    residual = np.empty(len(heads))
    for i, h in enumerate(heads):
        res = nricp(
            setup.face_on_head, face.faces, h, head.faces,
            source_landmarks=src_lm, target_landmarks=head_lm.positions(h),
            data_weights=data_w, config=config, cache=cache,
        )
        out[i] = np.asarray(res.vertices)
        residual[i] = res.residual
        if progress:
            progress(i + 1, len(heads))
    log.info("stage 1 NICP: %d heads, mean residual %.3f mm, %d factorisations",
             len(heads), float(residual.mean()), cache.n_factorizations)
    return out


def _face_on_heads(setup: CombinationSetup, heads: np.ndarray, config: RegConfig,
                   progress=None) -> np.ndarray:
    """(n, N_f, 3) the face template registered onto each head (n, N_h, 3)."""
    if config.stage1 == "transfer":
        return transfer_faces(setup, heads)
    if config.stage1 != "nicp":
        raise InvalidInputError(
            f"RegConfig.stage1: expected 'transfer' or 'nicp', got {config.stage1!r}"
        )
    return register_faces(setup, heads, config.stage1_nicp, progress,
                          config.stage1_data_spacing_mm)


def fit_head_from_face(
    setup: CombinationSetup, config: RegConfig, generator=None,
    progress: Callable[[int, int], None] | None = None,
) -> RegressionStage:
    """Stage 1: pairs (p_h, p_f) from random heads and the regression ``W_hf``.

    ``progress(done, total)`` is called per head when stage 1 registers by NICP."""
    head, face = setup.head, setup.face
    n = config.n_random_heads
    if n < 2 * face.shape.n_components:
        log.warning(
            "n_random_heads=%d is small for %d face components; the least-squares W_hf "
            "will over-fit (ridge is safer)", n, face.shape.n_components,
        )
    from ..rng import standard_normal

    p_h = standard_normal((n, head.shape.n_components), generator)
    heads = head.shape.instance(p_h)
    faces = _face_on_heads(setup, heads, config, progress)
    p_f = face.shape.coefficients(faces)
    n_val = max(1, int(round(config.holdout * n)))
    tr, va = slice(n_val, None), slice(0, n_val)
    rmse: dict[str, float] = {}
    maps = {}
    for name, fit in (("lstsq", fit_least_squares), ("ridge", None),
                      ("gaussian", fit_floored_gaussian)):
        if fit:
            m = fit(p_f[tr], p_h[tr], intercept=config.intercept)
        else:
            m = fit_ridge_cv(p_f[tr], p_h[tr], generator=generator, intercept=config.intercept)
        pred = m(p_f[va])
        rmse[name] = float(np.sqrt(((pred - p_h[va]) ** 2).mean()))
        dv = head.shape.instance(pred) - heads[va]
        rmse[f"{name}_vertex_mm"] = float(np.linalg.norm(dv, axis=-1).mean())
        maps[name] = m
    # Refit on all pairs for use; keep the CV-chosen ridge strength.
    lstsq = fit_least_squares(p_f, p_h, intercept=config.intercept)
    ridge_full = fit_ridge(p_f, p_h, maps["ridge"].ridge, intercept=config.intercept)
    ridge = LinearMap(ridge_full.weight, ridge_full.bias, maps["ridge"].ridge,
                      maps["ridge"].cv_errors, maps["ridge"].alphas)
    gaussian = fit_floored_gaussian(p_f, p_h, intercept=config.intercept)
    maps_full = {"lstsq": lstsq, "ridge": ridge, "gaussian": gaussian}
    if config.regression not in maps_full:
        raise InvalidInputError(f"RegConfig.regression: expected one of {list(maps_full)}, "
                                f"got {config.regression!r}")
    used = maps_full[config.regression]
    log.info("stage 1: held-out RMSE lstsq %.3f, ridge %.3f (alpha %.3g), gaussian %.3f",
             rmse["lstsq"], rmse["ridge"], ridge.ridge, rmse["gaussian"])
    return RegressionStage(lstsq, ridge, gaussian, used, rmse, p_h, p_f)


def merge_scan(
    setup: CombinationSetup, scan: FaceScan, head_vertices: np.ndarray, config: RegConfig
) -> tuple[Mesh, np.ndarray]:
    """Stage 2: the scan merged into a predicted head.

    Returns:
        the merged mesh (both surfaces, scan vertices first) and the deformed scan
        vertices (in the scan's topology).

    The scan is registered onto the head by NICP with stiffness falling and data weight
    rising with distance from the nose tip, then joined with the part of the head the face
    does not cover.
    """
    head = setup.head
    sv = scan.mesh.vertices
    nose = scan.landmark_positions([NOSE_TIP])[0] if NOSE_TIP in scan.landmark_names else None
    if nose is None:
        raise InvalidInputError(f"scan {scan.name!r}: needs the nose-tip landmark {NOSE_TIP}")
    stiff = stiffness_from_distance(
        sv, nose, inner=config.merge_inner_stiffness, outer=config.merge_outer_stiffness
    )
    r = np.linalg.norm(sv - nose, axis=1)
    t = np.clip(r / r.max(), 0, 1)
    data_w = t * t * (3 - 2 * t)  # 0 at the nose (keep the scan), 1 at the rim (meet the head)
    fixed = t < config.merge_fixed_share
    res = nricp(
        sv, scan.mesh.faces, head_vertices, head.faces,
        stiffness_weights=stiff, data_weights=data_w, fixed_vertices=fixed,
        config=config.merge_nicp,
    )
    merged_face = np.asarray(res.vertices)
    keep = ~setup.head_face_mask[head.faces].all(axis=1)
    head_faces = head.faces[keep] + len(merged_face)
    mesh = Mesh(
        np.concatenate([merged_face, head_vertices]),
        np.concatenate([scan.mesh.faces, head_faces]),
    )
    return mesh, merged_face


def template_landmark_targets(
    setup: CombinationSetup, head_vertices: np.ndarray, merged_face: np.ndarray
) -> dict[str, np.ndarray]:
    """Stage-3 landmark targets, name -> (3,) mm: the face landmarks read off the merged
    face (the outer face moved in the merge) and the ear landmarks off the predicted
    head (the face scan has no ears)."""
    face, head, tpl = setup.face, setup.head, setup.template
    lm = face.landmarks.positions(merged_face)
    targets = dict(zip(face.landmarks.names, lm, strict=True))
    ear_names = [n for n in tpl.landmarks.names if n.startswith("ear_") and n in head.landmarks]
    if ear_names:
        ear_pos = head.landmarks.subset(ear_names).positions(head_vertices)
        targets.update(dict(zip(ear_names, ear_pos, strict=True)))
    return targets


def register_template(
    setup: CombinationSetup,
    merged: Mesh,
    landmark_targets: dict[str, np.ndarray],
    config: RegConfig,
    cache: NICPFactorCache | None = None,
) -> np.ndarray:
    """Stage 3: NICP of the combined template onto a merged mesh, (N_t, 3) mm.

    The paper's stage 3 (Sec. 3.1): the template as registered onto the head mean is the
    source; its stiffness weights rise from ``centre_inner_stiffness`` at the head's
    centre of mass (:func:`~headrecon.registration.surface_centroid`) to
    ``centre_outer_stiffness`` at the farthest vertex; the template landmarks found in
    ``landmark_targets`` (:func:`template_landmark_targets`: face points and ears) are
    tied to their targets. ``merged`` may have any topology (two surfaces joined at the
    face rim, as :func:`merge_scan` makes, or a scan). The source is the same for every
    scan: pass one ``cache`` to all calls to share the factorisations.
    """
    tpl = setup.template
    names = [n for n in tpl.landmarks.names if n in landmark_targets]
    src = setup.template_on_head
    centre = surface_centroid(src, tpl.faces)
    stiff = stiffness_from_distance(
        src, centre, inner=config.centre_inner_stiffness, outer=config.centre_outer_stiffness
    )
    res = nricp(
        src, tpl.faces, merged.vertices, merged.faces,
        source_landmarks=tpl.landmarks.subset(names),
        target_landmarks=np.stack([landmark_targets[n] for n in names]),
        stiffness_weights=stiff, config=config.final_nicp, cache=cache,
    )
    return np.asarray(res.vertices)


def transfer_fade(setup: CombinationSetup, blend_mm: float) -> np.ndarray:
    """(N_t,) weight of the merged face in :func:`transfer_to_template`: 0 outside the
    covered template vertices, rising linearly to 1 at ``blend_mm`` from the nearest
    uncovered vertex (on the template as placed on the head)."""
    from scipy.spatial import cKDTree

    covered = np.asarray(setup.template_to_face.valid, bool)
    if blend_mm <= 0 or covered.all():
        return covered.astype(np.float64)
    tpl = setup.template_on_head
    dist, _ = cKDTree(tpl[~covered]).query(tpl)
    return np.where(covered, np.clip(dist / blend_mm, 0.0, 1.0), 0.0)


def transfer_to_template(
    setup: CombinationSetup, head_vertices: np.ndarray, merged_face: np.ndarray,
    fade: np.ndarray | None = None,
) -> np.ndarray:
    """Stage 3 by transfer: template vertices the face covers take their barycentric
    position on the merged face, the others their position on the head, (N_t, 3); with
    ``fade`` (:func:`transfer_fade`) the covered ones blend from the head to the face."""
    out = setup.template_to_head.apply(head_vertices)
    fmap = setup.template_to_face
    on_face = np.einsum("nk,nkd->nd", fmap.weights, merged_face[fmap.triangles])
    if fade is None:
        out[fmap.valid] = on_face[fmap.valid]
        return out
    w = np.asarray(fade, np.float64)[:, None]
    return np.where(fmap.valid[:, None], out + w * (on_face - out), out)


@dataclass(frozen=True, eq=False)
class RegProgress:
    """A state of :func:`cfhm_reg_iter`: the scan just finished and its result."""

    index: int
    total: int
    scan: str
    vertices: np.ndarray


def cfhm_reg_iter(
    setup: CombinationSetup,
    scans: Sequence[FaceScan],
    stage1: RegressionStage,
    config: RegConfig,
) -> Iterator[RegProgress]:
    """Stages 2–3 over the scans, one state per scan (the caller builds the PCA)."""
    head, face = setup.head, setup.face
    fade = transfer_fade(setup, config.transfer_blend_mm)
    cache = NICPFactorCache()  # stage 3 by NICP: one source for every scan
    for i, scan in enumerate(scans):
        scan_v = scan.mesh.vertices
        if scan.mesh.n_vertices == face.n_vertices:
            p_f = face.shape.coefficients(scan_v)
        else:
            raise InvalidInputError(
                f"scan {scan.name!r}: expected the face model's topology "
                f"({face.n_vertices} vertices) to read its face coefficients, got "
                f"{scan.mesh.n_vertices}"
            )
        p_h = stage1.used(p_f)
        head_v = head.shape.instance(p_h)
        merged, merged_face = merge_scan(setup, scan, head_v, config)
        if config.stage3 in ("auto", "transfer"):
            v = transfer_to_template(setup, head_v, merged_face, fade)
            yield RegProgress(i, len(scans), scan.name, v)
            continue
        targets = template_landmark_targets(setup, head_v, merged_face)
        v = register_template(setup, merged, targets, config, cache)
        yield RegProgress(i, len(scans), scan.name, v)


ProgressFn = Callable[[int, int], None]
