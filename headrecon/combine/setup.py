"""The common first step of every combination method: bring the face model into the head
model's frame and find where each template lies on the others (paper Sec. 3.2, Fig. 4).

1. Similarity-align the face model to the head model on their shared iBUG landmarks
   (Umeyama): "both PCA models must be in the same scale space" (Sec. 3.2).
2. Register the face model's mean onto the head model's mean by NICP: every face vertex
   gets a barycentric position on the head surface (``face_to_head``).
3. Register the combined template ``S_t`` onto the head mean (identity when ``S_t`` *is*
   the head template) and locate its vertices on the head (``template_to_head``) and, where
   the registered face covers them, on the face template (``template_to_face``).
4. Head weights ``rho`` from the distance to the nose tip (Eq. 15).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidInputError
from ..landmarks import LandmarkSet
from ..mesh import Mesh
from ..model import Model
from ..pca import PCAModel
from ..registration import (
    NICPConfig,
    SimilarityTransform,
    closest_point_on_surface,
    nricp,
    procrustes,
)
from .gp import BarycentricMap, nose_distance_weights

__all__ = ["CombinationSetup", "SetupConfig", "prepare", "NOSE_TIP"]

log = logging.getLogger(__name__)

NOSE_TIP = "ibug31"  # iBUG 31 (1-based): the tip of the nose


@dataclass(frozen=True, kw_only=True)
class SetupConfig:
    """Settings of :func:`prepare`.

    Attributes:
        scale: estimate a scale in the face-to-head alignment (similarity).
        face_nicp: NICP settings for the face mean onto the head mean.
        template_nicp: NICP settings for a separate combined template onto the head mean.
        coverage_mm: a template vertex counts as covered by the face model when its
            distance to the registered face surface is below this (and the closest point
            is not on the face surface's boundary).
    """

    scale: bool = True
    face_nicp: NICPConfig = field(default_factory=NICPConfig)
    template_nicp: NICPConfig = field(default_factory=NICPConfig)
    coverage_mm: float = 2.0


@dataclass(frozen=True, eq=False)
class CombinationSetup:
    """Everything the combination methods share.

    Attributes:
        head: the head model (its frame is the combined model's frame).
        face: the face model moved into the head frame (``head_from_face`` applied).
        head_from_face: the similarity used.
        face_on_head: (N_f, 3) the face mean registered onto the head mean.
        face_to_head: each face vertex on the head mean surface.
        head_face_mask: (N_h,) head vertices covered by the registered face.
        template: the combined template ``S_t`` (a model whose mean is the template;
            landmarks and regions defined on it).
        template_on_head: (N_t, 3) the template registered onto the head mean.
        template_to_head: each template vertex on the head mean.
        template_to_face: each template vertex on the face template (valid where covered).
        rho: (N_t,) head weight per template vertex (1 outside the face).
        nose_tip: (3,) the template's nose tip on the head mean, mm.
    """

    head: Model
    face: Model
    head_from_face: SimilarityTransform
    face_on_head: np.ndarray
    face_to_head: BarycentricMap
    head_face_mask: np.ndarray
    template: Model
    template_on_head: np.ndarray
    template_to_head: BarycentricMap
    template_to_face: BarycentricMap
    rho: np.ndarray
    nose_tip: np.ndarray

    @property
    def template_face_mask(self) -> np.ndarray:
        return self.template_to_face.valid


def shared_landmarks(a: LandmarkSet, b: LandmarkSet, prefix: str = "ibug") -> list[str]:
    """Names present in both sets (starting with ``prefix``), in ``a``'s order."""
    return [n for n in a.names if n.startswith(prefix) and n in b]


def _locate(points: np.ndarray, mesh: Mesh) -> tuple[BarycentricMap, np.ndarray, np.ndarray]:
    cp = closest_point_on_surface(points, mesh)
    tri = mesh.faces[cp.face_ids]
    on_boundary = mesh.boundary_mask[tri].any(axis=1) & (cp.barycentric.min(axis=1) < 1e-9)
    bmap = BarycentricMap(tri, cp.barycentric, np.ones(len(points), bool))
    return bmap, cp.distances, on_boundary


def _onto_head_mean(model: Model, head: Model, names: list[str], config) -> np.ndarray:
    """(V, 3) ``model``'s mean registered onto ``head``'s mean by NICP guided by the
    landmarks ``names`` both carry (mm, head frame)."""
    res = nricp(
        model.shape.mean,
        model.faces,
        head.shape.mean,
        head.faces,
        source_landmarks=model.landmarks.subset(names),
        target_landmarks=head.landmarks.subset(names).positions(head.shape.mean),
        config=config,
    )
    return np.asarray(res.vertices)


def align_face_to_head(
    head: Model, face: Model, *, scale: bool = True
) -> tuple[Model, SimilarityTransform]:
    """The face model moved into the head frame by a landmark similarity (Umeyama)."""
    names = shared_landmarks(face.landmarks, head.landmarks)
    if len(names) < 4:
        raise InvalidInputError(
            f"face and head models share {len(names)} iBUG landmarks; need at least 4 to align"
        )
    src = face.landmarks.subset(names).positions(face.shape.mean)
    dst = head.landmarks.subset(names).positions(head.shape.mean)
    tf = procrustes(src, dst, scale=scale)
    moved = face.shape.transform(tf.rotation, tf.translation, tf.scale)
    expressions = None
    if face.expressions is not None:
        from ..blendshapes import Blendshapes

        offs = tf.scale * face.expressions.offsets @ tf.rotation.T
        expressions = Blendshapes(face.expressions.names, offs)
    return face.replace(shape=moved, expressions=expressions), tf


def prepare(
    head: Model,
    face: Model,
    *,
    template: Model | None = None,
    config: SetupConfig | None = None,
) -> CombinationSetup:
    """Run steps 1–4 above.

    Args:
        head: the head model (whole head, its own template, with iBUG landmarks).
        face: the face model (face only, another template, with iBUG landmarks).
        template: the combined template ``S_t`` as a model (only its mean, landmarks and
            regions are used); default the head model itself.
        config: :class:`SetupConfig`.
    """
    cfg = config or SetupConfig()
    face_h, tf = align_face_to_head(head, face, scale=cfg.scale)
    names = shared_landmarks(face.landmarks, head.landmarks)
    head_mesh = head.template
    log.info("registering the face mean (%d vertices) onto the head mean", face.n_vertices)
    face_on_head = _onto_head_mean(face_h, head, names, cfg.face_nicp)
    face_to_head, _, _ = _locate(face_on_head, head_mesh)
    face_mesh_on_head = Mesh(face_on_head, face_h.faces)
    # Head vertices the face covers: close to the registered face surface, off its rim.
    _, d_head, rim = _locate(head.shape.mean, face_mesh_on_head)
    head_face_mask = (d_head < cfg.coverage_mm) & ~rim

    if template is None:
        template = head
        template_on_head = head.shape.mean.copy()
        template_to_head = BarycentricMap.identity(head.n_vertices)
    else:
        t_names = [n for n in template.landmarks.names if n in head.landmarks]
        log.info("registering the combined template (%d vertices) onto the head mean",
                 template.n_vertices)
        template_on_head = _onto_head_mean(template, head, t_names, cfg.template_nicp)
        template_to_head, _, _ = _locate(template_on_head, head_mesh)
    fmap, d_face, rim_face = _locate(template_on_head, face_mesh_on_head)
    covered = (d_face < cfg.coverage_mm) & ~rim_face
    template_to_face = BarycentricMap(fmap.triangles, fmap.weights, covered)
    if NOSE_TIP not in template.landmarks:
        raise InvalidInputError(f"template: needs the nose-tip landmark {NOSE_TIP!r}")
    nose = template.landmarks.subset([NOSE_TIP]).positions(template_on_head)[0]
    rho = nose_distance_weights(template_on_head, nose, covered)
    log.info(
        "face covers %d of %d template vertices (%d head vertices)",
        int(covered.sum()), len(covered), int(head_face_mask.sum()),
    )
    return CombinationSetup(
        head=head,
        face=face_h,
        head_from_face=tf,
        face_on_head=face_on_head,
        face_to_head=face_to_head,
        head_face_mask=head_face_mask,
        template=template,
        template_on_head=template_on_head,
        template_to_head=template_to_head,
        template_to_face=template_to_face,
        rho=rho,
        nose_tip=nose,
    )


def template_model(model: Model) -> Model:
    """A zero-component model holding only ``model``'s template, landmarks and regions."""
    shape = PCAModel(model.shape.mean, np.zeros((3 * model.n_vertices, 0)), np.zeros(0),
                     model.faces)
    return model.replace(shape=shape, expressions=None)
