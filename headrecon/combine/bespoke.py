"""Bespoke models: a combined model built from a labelled subset of its scans.

The paper (Sec. 4, Fig. 5b) builds CFHMs for sub-populations (ethnicity, age) from the
reconstructions of the matching MeIn3D scans. Here the per-scan heads of CFHM-reg and
CFHM-ref (:attr:`CombinationResult.reconstructions`, in scan order) are regrouped by a
label per scan (:attr:`FaceScan.label`, e.g. the synthetic population's group, sex or age
band) and each group gets its own PCA on the same template, with the parent model's
expressions, landmarks and regions.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from ..errors import InvalidInputError
from ..model import Model
from ..pca import fit_pca
from .api import CombinationResult

__all__ = ["bespoke_model", "bespoke_models"]


def _recon(result: CombinationResult) -> np.ndarray:
    if result.reconstructions is None:
        method = result.report.get("method", "?")
        raise InvalidInputError(
            f"result of CFHM-{method}: has no per-scan reconstructions (bespoke models need "
            "CFHM-reg or CFHM-ref)"
        )
    return result.reconstructions


def bespoke_model(
    result: CombinationResult,
    select: Sequence[int] | np.ndarray,
    *,
    label: str,
    n_components: int | None = None,
) -> Model:
    """PCA of the reconstructions ``select`` (indices or an (n_scans,) bool mask).

    Args:
        result: a CFHM-reg or CFHM-ref result.
        select: which scans.
        label: the subset's name (goes into the model name and ``info.extra``).
        n_components: at most this many modes (default: all, i.e. subset size - 1).

    Returns:
        A model on ``result.model``'s template named ``<parent>-<label>``.
    """
    recon = _recon(result)
    sel = np.asarray(select)
    if sel.dtype == bool:
        if sel.shape != (len(recon),):
            raise InvalidInputError(
                f"select: expected a ({len(recon)},) mask, got shape {sel.shape}")
        sel = np.nonzero(sel)[0]
    sel = sel.astype(np.int64)
    if sel.size and (sel.min() < 0 or sel.max() >= len(recon)):
        raise InvalidInputError(f"select: expected scan indices in [0, {len(recon)})")
    if len(sel) < 2:
        raise InvalidInputError(f"label {label!r}: expected at least 2 scans, got {len(sel)}")
    k = None if n_components is None else min(n_components, len(sel) - 1)
    shape = fit_pca(recon[sel], result.model.faces, n_components=k)
    parent = result.model
    extra = dict(parent.info.extra)
    extra["bespoke"] = {"label": label, "n_scans": int(len(sel)),
                        "of_scans": int(len(recon)), "parent": parent.info.name}
    from ..provenance import recipe_source_id, source_id_of

    h = hashlib.sha256(np.ascontiguousarray(sel, dtype=np.int64).tobytes()).hexdigest()
    info = replace(parent.info, name=f"{parent.info.name}-{label}",
                   source_id=recipe_source_id(
                       "bespoke", "1", {"label": label, "scans_sha256": h,
                                        "n_components": k}, [source_id_of(parent)]),
                   provenance=f"bespoke {label!r} model: PCA of {len(sel)} of the "
                   f"{len(recon)} reconstructions of {parent.info.provenance}",
                   extra=extra)
    return parent.replace(shape=shape, info=info)


def bespoke_models(
    result: CombinationResult,
    labels: Sequence[str | None],
    *,
    n_components: int | None = None,
    min_scans: int = 2,
) -> dict[str, Model]:
    """One bespoke model per distinct label (scans labelled ``None`` are left out).

    Args:
        labels: (n_scans,) a label per scan, in scan order (e.g. ``[s.label for s in
            scans]``).
        min_scans: labels with fewer scans are skipped (a PCA needs at least 2).

    Returns:
        ``{label: model}`` in sorted label order.
    """
    recon = _recon(result)
    if len(labels) != len(recon):
        raise InvalidInputError(
            f"labels: expected one per scan ({len(recon)}), got {len(labels)}")
    if min_scans < 2:
        raise InvalidInputError(f"min_scans: expected >= 2, got {min_scans}")
    lab = np.array([("" if x is None else str(x)) for x in labels], dtype=object)
    out = {}
    for name in sorted({x for x in lab if x}):
        ids = np.nonzero(lab == name)[0]
        if len(ids) >= min_scans:
            out[name] = bespoke_model(result, ids, label=name, n_components=n_components)
    return out
