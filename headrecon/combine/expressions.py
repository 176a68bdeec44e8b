"""Expressions on the combined head: blendshapes carried onto the combined template.

The paper fits the combined identity model together with FaceWarehouse blendshapes; here
the expression offsets of a source model (ICT-FaceKit's 53 ARKit shapes for the real
models, the procedural ones for the synthetic default) are moved onto the combined
template through each template vertex's barycentric position on the source template, so
``MorphableModel`` gives CFHM identity + expressions.

Blendshapes of a *face* model cover only the face region of the combined template; cut
off at its rim they leave a step (the full expression offset, e.g. a jaw drop, between
neighbouring vertices). They are faded into the head with the weight the identity transfer
of CFHM-reg's stage 3 uses (:func:`headrecon.combine.reg.transfer_fade`: 0 at the rim,
rising linearly to 1 over ``transfer_blend_mm``, 25 mm by default).
"""

from __future__ import annotations

import numpy as np

from ..blendshapes import Blendshapes
from ..errors import InvalidInputError
from .gp import BarycentricMap

__all__ = ["transfer_blendshapes"]


def transfer_blendshapes(
    blend: Blendshapes, bmap: BarycentricMap, fade: np.ndarray | None = None
) -> Blendshapes:
    """Offsets interpolated at the mapped points; rows the map marks invalid get zero
    offsets (those vertices do not move with the expression).

    Args:
        blend: blendshapes on the source template (E, V_src, 3), mm.
        bmap: each target vertex on the source template (N rows).
        fade: optional (N,) weights in [0, 1] multiplying each target vertex's offsets
            (:func:`headrecon.combine.reg.transfer_fade` for a face model's blendshapes).

    Returns:
        blendshapes (E, N, 3) on the target template, mm.
    """
    # offsets[:, tri] is (E, N, 3, 3): expression, target vertex, corner, xyz
    off = np.einsum("nk,enkd->end", bmap.weights, blend.offsets[:, bmap.triangles])
    off[:, ~bmap.valid] = 0.0
    if fade is not None:
        w = np.asarray(fade, np.float64)
        if w.shape != (len(bmap),) or not np.all((w >= 0) & (w <= 1)):
            raise InvalidInputError(
                f"fade: expected ({len(bmap)},) weights in [0, 1], got shape {w.shape}")
        off *= w[None, :, None]
    return Blendshapes(blend.names, off)
