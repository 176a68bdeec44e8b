"""Give any imported head or face model what ``fit``, ``combine`` and ``reconstruct`` need.

A model from a release (LYHM, LSFM, BFM/statismo, FLAME) arrives with no landmarks and no
regions, in a topology nobody here has seen. :func:`prepare_model`:

1. puts it in headrecon's frame (:func:`orient_model`: mm, +y up, +z forward, from the
   user's ``up`` / ``forward`` / ``scale`` where the file differs; checked, with an error
   that says what to pass, :class:`~headrecon.registration.transfer.FrameError`);
2. carries the iBUG-68 landmarks, for a head the 20 ear points per ear
   (:mod:`headrecon.ears.definitions`) and the regions ``face``, ``face_inner``,
   ``cranium``, ``ears``, ``neck`` from an annotated reference head onto its mean
   (:func:`~headrecon.registration.transfer.transfer_annotations`: similarity alignment,
   a fit of the reference model, optimal-step NICP); a face model gets iBUG-68,
   ``face`` and ``face_inner``;
3. keeps, by name, the user's landmarks and regions (they win), then the model's own
   (a release's landmark map), then the transferred ones;
4. sets the expression bounds that fit its expressions (:func:`expression_bounds`):
   symmetric for a PCA expression space, [0, 1] for a blendshape rig;
5. says what it did (:attr:`PreparedModel.report`).

The result is the annotated :class:`~headrecon.Model` only: artifacts built for a model
(dense maps, regressors, noise calibrations) are a later step, keyed by the model's
provenance (``info.extra["prepared"]`` records the reference and the settings).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .blendshapes import Blendshapes
from .errors import InvalidInputError
from .landmarks import IBUG68, LandmarkSet
from .model import Model
from .provenance import recipe_source_id, source_id_of
from .registration.transfer import (
    AnnotationTransfer,
    TransferConfig,
    axes_rotation,
    transfer_annotations,
)

__all__ = ["PrepareConfig", "PreparedModel", "expression_bounds", "orient_model",
           "prepare_model", "PCA_EXPRESSION_BOUNDS", "RIG_EXPRESSION_BOUNDS"]

log = logging.getLogger(__name__)

#: Version of the prepare recipe in a prepared model's source id: bump it when the transfer
#: changes what it writes, so that artifacts built for older prepared models are not reused.
PREPARE_VERSION = "1"

#: Bounds of PCA expression coefficients (standard-normal units: ±3 sd).
PCA_EXPRESSION_BOUNDS = (-3.0, 3.0)
#: Bounds of blendshape-rig weights (ICT-FaceKit, ARKit: 0 neutral, 1 full).
RIG_EXPRESSION_BOUNDS = (0.0, 1.0)


@dataclass(frozen=True, kw_only=True)
class PrepareConfig:
    """Settings of :func:`prepare_model` (keyword-only).

    Attributes:
        up, forward: the model file's axes that point up and forward (``"+y"``,
            ``"-z"``...; headrecon's frame is +y up, +z forward).
        scale: multiplies positions to get mm (10 for cm, 1000 for m).
        ear_points: a head's 20 points per ear: ``"transfer"`` (from the reference),
            ``"rule"`` (the project's geometric rule on the model's own ears,
            :func:`headrecon.ears.ear_landmarks_from_geometry`, from the carried iBUG-68)
            or ``"auto"``: the rule when the reference is the synthetic head (its ears are
            not a real ear's shape: on the ICT-FaceKit stand-in of
            ``benchmarks/prepare.py`` 11.6 mm by transfer, 4.4 mm by the rule), the
            transfer from a real head (0.8 mm against 3.5 mm).
        transfer: the annotation transfer's settings (``kind``: head / face / auto).
    """

    up: str = "+y"
    forward: str = "+z"
    scale: float = 1.0
    ear_points: str = "auto"
    transfer: TransferConfig = field(default_factory=TransferConfig)

    def __post_init__(self) -> None:
        axes_rotation(self.up, self.forward)  # validates
        if self.ear_points not in ("auto", "transfer", "rule"):
            raise InvalidInputError(f"ear_points: expected 'auto', 'transfer' or 'rule', got "
                                    f"{self.ear_points!r}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise InvalidInputError(f"scale: expected > 0, got {self.scale}")

    def to_dict(self) -> dict:
        return {"up": self.up, "forward": self.forward, "scale": self.scale,
                "ear_points": self.ear_points, "transfer": self.transfer.to_dict()}


@dataclass(frozen=True, eq=False)
class PreparedModel:
    """Result of :func:`prepare_model`.

    Attributes:
        model: the annotated model (mm, +y up, +z forward).
        transfer: what the transfer found (``None`` when nothing needed transferring).
        report: JSON-friendly account of what was done (frame, kind, sources of every
            landmark group and region, expression bounds, timings).
    """

    model: Model
    transfer: AnnotationTransfer | None
    report: dict


def orient_model(model: Model, *, up: str = "+y", forward: str = "+z",
                 scale: float = 1.0) -> Model:
    """``model`` in headrecon's frame: positions scaled by ``scale`` and rotated so that
    the file's ``up`` axis becomes +y and its ``forward`` axis +z (identity, expressions
    and the mean; landmarks and regions are unchanged, being barycentric / vertex ids)."""
    r = axes_rotation(up, forward)
    if np.allclose(r, np.eye(3)) and scale == 1.0:
        return model
    shape = model.shape.transform(rotation=r, scale=scale)
    expr = model.expressions
    if expr is not None:
        expr = Blendshapes(expr.names, scale * np.einsum("ij,evj->evi", r, expr.offsets))
    frame = {"up": up, "forward": forward, "scale": scale}
    info = dataclasses.replace(model.info, extra={**model.info.extra, "oriented": frame},
                               source_id=recipe_source_id("orient", PREPARE_VERSION, frame,
                                                          [source_id_of(model)]))
    return model.replace(shape=shape, expressions=expr, info=info)


def _annotation_digest(landmarks: LandmarkSet, regions: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of the user's landmarks and regions as read from their files (exact values:
    a file reads the same on every machine)."""
    h = hashlib.sha256()
    for n in landmarks.names:
        h.update(n.encode() + b"\0")
    h.update(np.ascontiguousarray(landmarks.triangles, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(landmarks.weights, dtype="<f8").tobytes())
    for k in sorted(regions):
        h.update(k.encode() + b"\0")
        h.update(np.ascontiguousarray(regions[k], dtype="<i8").tobytes())
    return h.hexdigest()[:16]


def expression_bounds(model: Model) -> tuple[tuple[float, float] | None, str]:
    """The box for ``model``'s expression weights and why.

    A PCA expression space (FLAME, FaceWarehouse-like: mutually orthogonal offsets, the
    largest |cosine| between two below 0.05) gets :data:`PCA_EXPRESSION_BOUNDS`; a
    blendshape rig (ICT-FaceKit, ARKit-like: overlapping shapes, weights 0..1) gets
    :data:`RIG_EXPRESSION_BOUNDS`. No expressions: ``None``.
    """
    if model.expressions is None or not model.expressions.n_expressions:
        return None, "no expressions"
    if model.info.source_format == "ict-facekit":
        return RIG_EXPRESSION_BOUNDS, "blendshape rig (ICT-FaceKit)"
    m = model.expressions.offsets.reshape(model.expressions.n_expressions, -1)
    norm = np.linalg.norm(m, axis=1)
    if (norm == 0).any():
        return RIG_EXPRESSION_BOUNDS, "blendshape rig (some offsets are zero)"
    g = (m @ m.T) / np.outer(norm, norm)
    np.fill_diagonal(g, 0.0)
    worst = float(np.abs(g).max(initial=0.0))
    if worst < 0.05:
        return PCA_EXPRESSION_BOUNDS, f"PCA expression space (offsets orthogonal, max " \
                                      f"|cos| {worst:.3f})"
    return RIG_EXPRESSION_BOUNDS, f"blendshape rig (offsets overlap, max |cos| {worst:.2f})"


def _default_reference() -> Model:
    from .synthetic import default_models

    return default_models().head_model


def _with_ear_points(reference: Model) -> Model:
    """A reference head with iBUG-68 and an ``ears`` region but no ear points (an
    ICT-FaceKit import) gets them by the project's rule."""
    from .ears import ear_names, with_ear_landmarks

    names = [n for side in ("left", "right") for n in ear_names(side)]
    if (all(n in reference.landmarks for n in names) or "ears" not in reference.regions
            or not all(n in reference.landmarks for n in IBUG68)):
        return reference
    return with_ear_landmarks(reference)


def _group(name: str) -> str:
    return "ibug" if name.startswith("ibug") else name.rsplit("_", 1)[0]


def prepare_model(model: Model, reference: Model | None = None, *,
                  landmarks: LandmarkSet | None = None,
                  regions: Mapping[str, object] | None = None,
                  guide_landmarks: Mapping[str, object] | None = None,
                  config: PrepareConfig | None = None) -> PreparedModel:
    """``model`` with everything ``fit``, ``combine`` and ``reconstruct`` need (steps in
    the module docstring).

    Args:
        model: an imported head or face model (any topology; mm after ``config.scale``).
        reference: the annotated head the landmarks and regions come from (default: the
            synthetic default head, :func:`headrecon.synthetic.default_models`; an
            ICT-FaceKit import is closer to real heads, docs/guide/own-model.md).
        landmarks: the user's landmarks on ``model``'s vertices; they win by name.
        regions: the user's regions (name -> vertex ids); they win by name.
        guide_landmarks: optional name -> (3,) mm points found on the mean *after* the
            orientation of ``config`` (``headrecon models prepare`` renders the mean and
            detects the face, :func:`headrecon.render.scan_landmarks.scan_landmarks`):
            the coarse alignment (see
            :func:`~headrecon.registration.transfer.transfer_annotations`).
        config: :class:`PrepareConfig`.

    Returns:
        :class:`PreparedModel`.

    Raises:
        FrameError: the mean is not in mm, +y up, +z forward after ``config``.

    Example:
        >>> prepared = prepare_model(load_lyhm("LYHM_global.mat"))  # doctest: +SKIP
        >>> prepared.model.landmarks.names[:2], prepared.report["kind"]  # doctest: +SKIP
    """
    t0 = time.perf_counter()
    cfg = config or PrepareConfig()
    user_lm = landmarks if landmarks is not None else LandmarkSet.empty()
    user_lm.check_vertices(model.n_vertices)
    user_regions = {str(k): np.asarray(v, dtype=np.int64) for k, v in (regions or {}).items()}
    oriented = orient_model(model, up=cfg.up, forward=cfg.forward, scale=cfg.scale)
    ref = _with_ear_points(_default_reference() if reference is None else reference)
    tr = transfer_annotations(ref, oriented.template, guide_landmarks=guide_landmarks,
                              config=cfg.transfer)
    tr_landmarks, ear_source = tr.landmarks, "transferred"
    rule = cfg.ear_points == "rule" or (cfg.ear_points == "auto"
                                        and ref.info.source_format == "synthetic")
    if tr.kind == "head" and rule and all(n in tr.registered_landmarks for n in IBUG68):
        from .ears import ear_landmarks_from_geometry

        # the rule's head frame from the iBUG-68 on the registered reference (also
        # those not carried: a point at an eye's rim)
        ibug = np.stack([tr.registered_landmarks[n] for n in IBUG68])
        ears = ear_landmarks_from_geometry(oriented.shape.mean, oriented.faces, ibug)
        keep = [n for n in tr.landmarks.names if not n.startswith("ear_")]
        tr_landmarks, ear_source = tr.landmarks.subset(keep).merge(ears), "rule"

    # landmarks: the user's, then the model's own, then the transferred ones, by name
    sources: dict[str, str] = {}
    picked: list[tuple[str, LandmarkSet]] = []
    for source, lm in (("user", user_lm), ("model", oriented.landmarks),
                       ("transferred", tr_landmarks)):
        new = [n for n in lm.names if n not in sources]
        for n in new:
            sources[n] = ("ear rule" if source == "transferred" and ear_source == "rule"
                          and n.startswith("ear_") else source)
        if new:
            picked.append((source, lm.subset(new)))
    merged = LandmarkSet.empty()
    for _, lm in picked:
        merged = merged.merge(lm)
    order = [n for n in IBUG68 if n in merged] + [n for n in merged.names if n not in IBUG68]
    merged = merged.subset(order)
    region_sources: dict[str, str] = {}
    out_regions: dict[str, np.ndarray] = {}
    for source, regs in (("user", user_regions), ("model", dict(oriented.regions)),
                         ("transferred", tr.regions)):
        for k, v in regs.items():
            if k not in out_regions:
                out_regions[k] = np.asarray(v, dtype=np.int64)
                region_sources[k] = source
    bounds, why = expression_bounds(oriented)
    groups: dict[str, dict[str, int]] = {}
    for n in merged.names:
        g = groups.setdefault(_group(n), {})
        g[sources[n]] = g.get(sources[n], 0) + 1
    report = {
        "model": model.info.name, "reference": ref.info.name, "kind": tr.kind,
        "frame": {"up": cfg.up, "forward": cfg.forward, "scale": cfg.scale,
                  "extent_mm": [float(x) for x in np.ptp(oriented.shape.mean, axis=0)]},
        "landmarks": groups, "regions": {k: {"vertices": int(len(v)),
                                             "source": region_sources[k]}
                                         for k, v in out_regions.items()},
        "expression_bounds": None if bounds is None else list(bounds),
        "expression_space": why, "transfer": tr.summary(),
        "seconds": 0.0,
    }
    extra = dict(oriented.info.extra)
    extra["prepared"] = {"reference": ref.info.name, "reference_provenance":
                         ref.info.provenance, "config": cfg.to_dict(), "kind": tr.kind,
                         "landmark_sources": groups}
    if bounds is not None:
        extra["expression_bounds"] = list(bounds)
    # a prepared model is a recipe of its input, the reference, the settings and the
    # user's own annotations (never of computed floats: docs/guide/own-model.md)
    source_id = recipe_source_id(
        "prepare", PREPARE_VERSION,
        {"config": cfg.to_dict(), "user_annotations": _annotation_digest(user_lm, user_regions)},
        [source_id_of(model), source_id_of(ref)])
    info = dataclasses.replace(oriented.info, extra=extra, source_id=source_id)
    out = oriented.replace(landmarks=merged, regions=out_regions, info=info)
    report["seconds"] = time.perf_counter() - t0
    log.info("prepared %r from %r: %s, %d landmarks, regions %s", model.info.name,
             ref.info.name, tr.kind, len(merged), ", ".join(out_regions))
    return PreparedModel(out, tr, report)
