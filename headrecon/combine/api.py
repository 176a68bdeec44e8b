"""One entry point per combination method, and :func:`combine` to choose by name.

Each returns a :class:`CombinationResult`: the combined model on the template ``S_t``
(identity PCA + transferred expressions + the template's landmarks and regions) and a
report of what was done and measured along the way.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import InvalidInputError
from ..model import Model, ModelInfo
from ..pca import fit_pca
from ..provenance import recipe_source_id, source_id_of
from .expressions import transfer_blendshapes
from .gp import gp_blend
from .ref import RefConfig, cfhm_ref_pass_iter
from .reg import (
    TRANSFER_BLEND_MM,
    RegConfig,
    cfhm_reg_iter,
    fit_head_from_face,
    transfer_fade,
)
from .scans import FaceScan, scans_from_face_model
from .setup import CombinationSetup, SetupConfig, prepare

__all__ = ["CombinationResult", "cfhm_gp", "cfhm_reg", "cfhm_ref", "combine", "METHODS"]

#: Bump when a combination makes another model from the same inputs and settings.
COMBINE_VERSION = "1"

log = logging.getLogger(__name__)

METHODS = ("reg", "gp", "ref")
Progress = Callable[[str, int, int], None] | None


@dataclass(frozen=True, eq=False)
class CombinationResult:
    """A combined model and the facts of its construction.

    Attributes:
        model: the CFHM on the combined template.
        report: JSON-friendly dict (method, sizes, timings, regression errors, ...).
        reconstructions: (n_scans, N_t, 3) the per-scan heads the PCA was built from
            (reg, ref), else ``None``.
    """

    model: Model
    report: dict
    reconstructions: np.ndarray | None = None


def _finish(
    setup: CombinationSetup,
    shape,
    method: str,
    report: dict,
    head: Model,
    face: Model,
    blend_mm: float = TRANSFER_BLEND_MM,
) -> Model:
    tpl = setup.template
    if head.expressions is not None:
        expressions = transfer_blendshapes(head.expressions, setup.template_to_head)
        expr_src = head.info.name
    elif face.expressions is not None:
        # The face's blendshapes end at the face region's rim: fade them into the head
        # as stage 3 fades the identity, so no vertex pair across the rim tears apart.
        expressions = transfer_blendshapes(setup.face.expressions, setup.template_to_face,
                                           fade=transfer_fade(setup, blend_mm))
        expr_src = face.info.name
    else:
        expressions, expr_src = None, None
    report["expressions_from"] = expr_src
    # The recipe: the inputs' declared ids and the method's discrete settings (counts,
    # choices); timings and fitted floats are left out (they are measurements).
    recipe = {k: v for k, v in report.items()
              if isinstance(v, (str, int, bool)) and not k.startswith("seconds")}
    info = ModelInfo(
        source_id=recipe_source_id(
            f"cfhm-{method}", COMBINE_VERSION, recipe,
            [source_id_of(head), source_id_of(face), source_id_of(tpl)]),
        name=f"cfhm-{method}",
        source_format="headrecon-combine",
        licence=f"derived from {head.info.name} ({head.info.licence}) and "
        f"{face.info.name} ({face.info.licence})",
        provenance=f"CFHM-{method} (Ploumpis et al. CVPR 2019) of head model "
        f"{head.info.name!r} and face model {face.info.name!r}",
        extra={"combine": report, **_synthetic_tags(tpl)},
    )
    regions = dict(tpl.regions)
    regions["face_model"] = np.nonzero(setup.template_face_mask)[0]
    return Model(
        shape=shape,
        expressions=expressions,
        landmarks=tpl.landmarks,
        regions=regions,
        uv=tpl.uv,
        uv_faces=tpl.uv_faces,
        info=info,
    )


def _synthetic_tags(template: Model) -> dict:
    """The synthetic default's tags of the template (the combined model lives on it), so
    evaluation can find the matching held-out heads; empty for other templates."""
    extra = template.info.extra
    return {k: extra[k] for k in ("synthetic_template", "synthetic_config", "build_version")
            if k in extra and "synthetic_template" in extra}


def _scans(setup: CombinationSetup, scans, n_scans: int, generator) -> list[FaceScan]:
    if scans is None:
        return scans_from_face_model(setup.face, n_scans, generator)
    return list(scans)


def cfhm_gp(
    head: Model,
    face: Model,
    *,
    template: Model | None = None,
    n_components: int | None = None,
    setup: CombinationSetup | None = None,
    setup_config: SetupConfig | None = None,
) -> CombinationResult:
    """CFHM-GP (Sec. 3.2): the blended covariance as a PCA model (see ``gp.py``)."""
    t0 = time.perf_counter()
    setup = setup or prepare(head, face, template=template, config=setup_config)
    blend = gp_blend(
        setup.head.shape, setup.face.shape, setup.template_to_head, setup.template_to_face,
        setup.rho, setup.template.faces, n_components=n_components,
    )
    report = {
        "method": "gp",
        "template_vertices": setup.template.n_vertices,
        "face_covered_vertices": int(setup.template_face_mask.sum()),
        "rank": int(blend.factor.shape[1]),
        "components": blend.model.n_components,
        "seconds": time.perf_counter() - t0,
    }
    return CombinationResult(_finish(setup, blend.model, "gp", report, head, face), report)


def cfhm_reg(
    head: Model,
    face: Model,
    *,
    scans: Sequence[FaceScan] | None = None,
    n_scans: int = 200,
    template: Model | None = None,
    config: RegConfig | None = None,
    setup: CombinationSetup | None = None,
    setup_config: SetupConfig | None = None,
    generator=None,
    progress: Progress = None,
) -> CombinationResult:
    """CFHM-reg (Sec. 3.1): regression, merge, register, PCA (see ``reg.py``).

    Args:
        scans: face scans in the *head* frame (default: ``n_scans`` face-model samples).
    """
    cfg = config or RegConfig()
    t0 = time.perf_counter()
    setup = setup or prepare(head, face, template=template, config=setup_config)
    stage1 = fit_head_from_face(
        setup, cfg, generator,
        progress=(lambda i, n: progress("reg stage 1", i, n)) if progress else None,
    )
    t1 = time.perf_counter()
    scans = _scans(setup, scans, n_scans, generator)
    recon = np.empty((len(scans), setup.template.n_vertices, 3))
    for state in cfhm_reg_iter(setup, scans, stage1, cfg):
        recon[state.index] = state.vertices
        if progress:
            progress("reg", state.index + 1, state.total)
    t2 = time.perf_counter()
    shape = fit_pca(recon, setup.template.faces, n_components=_k(cfg.n_components, len(scans)))
    report = {
        "method": "reg",
        "n_random_heads": cfg.n_random_heads,
        "stage1": cfg.stage1,
        "stage3": cfg.stage3,
        "regression_used": cfg.regression,
        "ridge_alpha": stage1.ridge.ridge,
        "stage1_holdout": stage1.holdout_rmse,
        "n_scans": len(scans),
        "components": shape.n_components,
        "seconds_stage1": t1 - t0,
        "seconds_stages23": t2 - t1,
        "seconds_per_scan": (t2 - t1) / max(len(scans), 1),
        "seconds": time.perf_counter() - t0,
    }
    model = _finish(setup, shape, "reg", report, head, face, cfg.transfer_blend_mm)
    return CombinationResult(model, report, recon)


def _k(n_components: int | None, n: int) -> int | None:
    if n_components is None:
        return None
    return min(n_components, n - 1)


def cfhm_ref(
    head: Model,
    face: Model,
    *,
    scans: Sequence[FaceScan] | None = None,
    n_scans: int = 200,
    template: Model | None = None,
    config: RefConfig | None = None,
    gp_model: Model | None = None,
    setup: CombinationSetup | None = None,
    setup_config: SetupConfig | None = None,
    generator=None,
    progress: Progress = None,
) -> CombinationResult:
    """CFHM-ref (Sec. 3.3): GP regression + ICP per scan, two passes, PCA (see ``ref.py``).

    Args:
        gp_model: a CFHM-GP result to start from (built here when ``None``).
    """
    cfg = config or RefConfig()
    if cfg.passes < 1:
        raise InvalidInputError(f"passes: expected >= 1, got {cfg.passes}")
    t0 = time.perf_counter()
    setup = setup or prepare(head, face, template=template, config=setup_config)
    if gp_model is None:
        gp_model = cfhm_gp(head, face, setup=setup).model
    gp = gp_model.shape.truncate(min(cfg.gp_components, gp_model.shape.n_components))
    scans = _scans(setup, scans, n_scans, generator)
    recon = np.empty((len(scans), setup.template.n_vertices, 3))
    pass_seconds = []
    for p in range(cfg.passes):
        tp = time.perf_counter()
        for state in cfhm_ref_pass_iter(gp, setup, scans, cfg, p):
            recon[state.index] = state.vertices
            if progress:
                progress(f"ref pass {p + 1}", state.index + 1, state.total)
        pass_seconds.append(time.perf_counter() - tp)
        # The refined sample covariance drives the next pass (Sec. 3.3, last paragraph).
        gp = fit_pca(recon, setup.template.faces)
    shape = fit_pca(recon, setup.template.faces, n_components=_k(cfg.n_components, len(scans)))
    report = {
        "method": "ref",
        "gp_components": cfg.gp_components,
        "passes": cfg.passes,
        "n_scans": len(scans),
        "components": shape.n_components,
        "seconds_per_pass": pass_seconds,
        "seconds": time.perf_counter() - t0,
    }
    model = _finish(setup, shape, "ref", report, head, face)
    return CombinationResult(model, report, recon)


def combine(
    method: Literal["reg", "gp", "ref"],
    head: Model,
    face: Model,
    **kwargs,
) -> CombinationResult:
    """Dispatch to :func:`cfhm_reg`, :func:`cfhm_gp` or :func:`cfhm_ref`."""
    fns = {"reg": cfhm_reg, "gp": cfhm_gp, "ref": cfhm_ref}
    if method not in fns:
        raise InvalidInputError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    return fns[method](head, face, **kwargs)


