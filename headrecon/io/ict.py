"""ICT-FaceKit (ICT Face Model "Light") importer.

Layout read (the ``FaceXModel/`` folder exactly as distributed by
github.com/ICT-VGL/ICT-FaceKit)::

    FaceXModel/
      generic_neutral_mesh.obj      v (cm), vt, f (quads and triangles, v/vt corners)
      identity000.obj ... identity099.obj
                                    same topology; identityNNN - neutral is identity mode
                                    NNN, already scaled so its coefficient is N(0, 1)
      <expression>.obj              one per name in vertex_indices.json "expressions"
                                    (53 ARKit shapes; cheekRaiser_L/R and PupilDilate_L/R
                                    are in the folder but not in the list and are skipped)
      vertex_indices.json           {"expressions": [53 names], "idx_to_landmark_verts":
                                    [68 vertex ids in iBUG-68 order, 0-based],
                                    "idx_to_fitting_verts", "idx_to_rigid_verts", ...}

What the importer makes of it:

* Vertices in file order (26,719), cm -> mm (x 10). Frame of the files: y up, z out of
  the face, x towards the subject's left (iBUG 1, the subject's right jaw, has x < 0).
* Faces: quads fan-triangulated as (0, 1, 2), (0, 2, 3), in file order.
* Identity: modes ``m_i = 10 (identity_i - neutral)``. On the distributed files they are
  pairwise orthogonal to max |cos| ~ 7.5e-5 (the OBJs carry 6 significant digits), so the
  basis is ``m_i / |m_i|`` with variance ``|m_i|^2`` and
  ``model.shape.instance(c) == neutral + sum_i c_i m_i`` for the same ``c``
  (see :func:`headrecon.io._common.pca_from_scaled_modes`; ``orthonormalize=True``
  forces an exactly orthonormal SVD basis, which rotates the coefficients).
* Expressions: the 53 listed shapes as :class:`~headrecon.blendshapes.Blendshapes`,
  offsets ``10 (expression - neutral)`` mm; weights are ARKit-style in [0, 1].
* Landmarks ``ibug01`` .. ``ibug68`` from ``idx_to_landmark_verts`` (checked on the
  template: ibug01 lies on the subject's right, x < 0).
* Regions: the ICT segments (``ict_face`` 0-9408, ``ict_narrow_face`` 0-6705,
  ``ict_head_neck`` 9409-11247, ``ict_mouth_socket``, ``ict_eye_socket_left/right``,
  ``ict_gums_tongue``, ``ict_teeth``, ``ict_eyeball_left/right``, ``ict_lacrimal_left/
  right``, ``ict_eye_blend_left/right``, ``ict_eye_occlusion_left/right``,
  ``ict_eyelashes_left/right``, from the ICT README), ``skin`` (0-11247, the outer
  surface), ``ict_fitting`` / ``ict_rigid`` (the json's vertex sets) and the standard
  regions, which partition ``skin``:

  - ``ears``: skin vertices of the outer face ring (6706-9408, i.e. ``ict_face`` minus
    ``ict_narrow_face``) lateral to the head, |x| > 66 mm, inside the box
    -25 < y < 38 mm, -35 < z < 22 mm on the neutral template (the ears sit behind the
    jaw-contour landmarks ibug01/17 at z = 36.6 mm and below the temples);
  - ``neck``: the remaining skin vertices below the plane through 5 mm under the chin
    landmark ibug09 that rises 0.078 mm per mm towards the back (so it meets the nape at
    y ~ -95 mm, z = -80 mm);
  - ``face``: the rest of ``ict_face``; ``cranium``: the rest of ``ict_head_neck``;
  - ``face_inner`` (inside ``face``, for the face+ear regressor): ``ict_narrow_face``
    without neck vertices.

  The rule was checked on scatter plots of the template (front, side, back).
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..blendshapes import Blendshapes
from ..errors import FileFormatError, HeadreconError, ModelNotFoundError
from ..landmarks import LandmarkSet, ibug_name
from ..model import Model, ModelInfo
from ..provenance import files_source_id
from ._common import pca_from_scaled_modes
from .mesh_io import _parse_obj, _read_bytes, read_obj_vertices

__all__ = ["load_ict_facekit", "ICT_SEGMENTS", "ICT_N_VERTICES"]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER = "ict-facekit"
IMPORTER_VERSION = "1"

log = logging.getLogger(__name__)

ICT_N_VERTICES = 26719
CM_TO_MM = 10.0
NEUTRAL = "generic_neutral_mesh.obj"
INDICES = "vertex_indices.json"

# Inclusive vertex ranges from the ICT-FaceKit README.
ICT_SEGMENTS: dict[str, tuple[int, int]] = {
    "ict_face": (0, 9408),
    "ict_narrow_face": (0, 6705),
    "ict_head_neck": (9409, 11247),
    "ict_mouth_socket": (11248, 13293),
    "ict_eye_socket_left": (13294, 13677),
    "ict_eye_socket_right": (13678, 14061),
    "ict_gums_tongue": (14062, 17038),
    "ict_teeth": (17039, 21450),
    "ict_eyeball_left": (21451, 23020),
    "ict_eyeball_right": (23021, 24590),
    "ict_lacrimal_left": (24591, 24794),
    "ict_lacrimal_right": (24795, 24998),
    "ict_eye_blend_left": (24999, 25022),
    "ict_eye_blend_right": (25023, 25046),
    "ict_eye_occlusion_left": (25047, 25198),
    "ict_eye_occlusion_right": (25199, 25350),
    "ict_eyelashes_left": (25351, 26034),
    "ict_eyelashes_right": (26035, 26718),
    "skin": (0, 11247),
}

# Ear / neck rule on the neutral template (mm), see the module docstring.
EAR_RING = (6706, 9408)
EAR_MIN_ABS_X = 66.0
EAR_Y = (-25.0, 38.0)
EAR_Z = (-35.0, 22.0)
NECK_BELOW_CHIN_MM = 5.0
NECK_SLOPE = 0.078

_IDENTITY_RE = re.compile(r"^identity(\d{3})\.obj$")


def find_facex_dir(path: str | os.PathLike[str]) -> Path:
    """The ``FaceXModel`` folder given it or the folder that contains it."""
    p = Path(path).expanduser()
    for cand in (p, p / "FaceXModel"):
        if (cand / NEUTRAL).is_file():
            return cand
    if p.is_file():
        raise ModelNotFoundError(f"{p}: expected the FaceXModel/ directory, got a file")
    raise ModelNotFoundError(
        f"{p}: expected an ICT-FaceKit FaceXModel/ directory (with {NEUTRAL}), found none"
    )


def _read_indices(path: Path) -> dict:
    try:
        meta = json.loads(_read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(path, f"not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise FileFormatError(path, f"expected a JSON object, got {type(meta).__name__}")
    names = meta.get("expressions")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise FileFormatError(path, "expected 'expressions': a list of names")
    lms = meta.get("idx_to_landmark_verts")
    if not isinstance(lms, list) or len(lms) != 68 or not all(isinstance(i, int) for i in lms):
        raise FileFormatError(path, "expected 'idx_to_landmark_verts': a list of 68 vertex ids")
    for key in ("idx_to_fitting_verts", "idx_to_rigid_verts"):
        v = meta.get(key, [])
        if not isinstance(v, list) or not all(isinstance(i, int) for i in v):
            raise FileFormatError(path, f"expected {key!r}: a list of vertex ids")
    return meta


def ict_standard_regions(neutral_mm: np.ndarray, chin_vertex: int) -> dict[str, np.ndarray]:
    """``face``, ``cranium``, ``ears``, ``neck`` (and ``face_inner``) on the ICT template
    (rule in the module docstring).

    Args:
        neutral_mm: (26719, 3) neutral template, mm.
        chin_vertex: vertex id of ibug09 (chin bottom).
    """
    lo, hi = ICT_SEGMENTS["skin"]
    s = neutral_mm[lo:hi + 1]
    idx = np.arange(lo, hi + 1)
    ears = (
        (idx >= EAR_RING[0]) & (idx <= EAR_RING[1])
        & (np.abs(s[:, 0]) > EAR_MIN_ABS_X)
        & (s[:, 1] > EAR_Y[0]) & (s[:, 1] < EAR_Y[1])
        & (s[:, 2] > EAR_Z[0]) & (s[:, 2] < EAR_Z[1])
    )
    chin = neutral_mm[chin_vertex]
    y_cut = chin[1] - NECK_BELOW_CHIN_MM + NECK_SLOPE * (s[:, 2] - chin[2])
    neck = (s[:, 1] < y_cut) & ~ears
    face_end = ICT_SEGMENTS["ict_face"][1]
    face = (idx <= face_end) & ~ears & ~neck
    cranium = (idx > face_end) & ~ears & ~neck
    inner = face & (idx <= ICT_SEGMENTS["ict_narrow_face"][1])
    return {"face": idx[face], "face_inner": idx[inner], "cranium": idx[cranium],
            "ears": idx[ears], "neck": idx[neck]}


class _Reader:
    """Reads vertex blocks of OBJs that must share the neutral mesh's topology."""

    def __init__(self, neutral: Path) -> None:
        data = _read_bytes(neutral)
        self.vertices, self.tail = read_obj_vertices(neutral, data)
        self.parsed = _parse_obj(neutral, data)
        self.n = len(self.vertices)

    def read(self, path: Path) -> np.ndarray:
        data = _read_bytes(path)
        v, tail = read_obj_vertices(path, data)
        if len(v) != self.n:
            raise FileFormatError(
                path, f"expected {self.n} vertices (as {NEUTRAL}), got {len(v)}: a different "
                "topology"
            )
        if tail != self.tail:  # byte-identical face block is the common case; else compare
            faces = _parse_obj(path, data)["faces"]
            if not np.array_equal(faces, self.parsed["faces"]):
                raise FileFormatError(path, f"face list differs from {NEUTRAL}")
        return v


def load_ict_facekit(
    path: str | os.PathLike[str],
    *,
    orthonormalize: bool | None = None,
    on_file: Callable[[str], None] | None = None,
) -> Model:
    """Import ICT-FaceKit's ``FaceXModel/`` folder (see the module docstring).

    Args:
        path: the ``FaceXModel`` folder or the folder containing it.
        orthonormalize: ``None`` (default) keeps the modes as they are when they are
            orthogonal to 1e-4, else orthonormalises by SVD; ``True`` always uses SVD;
            ``False`` raises when they are not orthogonal.
        on_file: called with each file name as it is read (progress reporting).

    Returns:
        The model: 26,719 vertices in mm, 100 identity modes, 53 expressions, 68 iBUG
        landmarks, UVs, regions.

    Raises:
        ModelNotFoundError: no FaceXModel folder at ``path``.
        FileFormatError: a file is missing, malformed, or has another topology.
    """
    t0 = time.perf_counter()
    root = find_facex_dir(path)
    meta = _read_indices(root / INDICES)
    tick = on_file or (lambda name: None)

    reader = _Reader(root / NEUTRAL)
    tick(NEUTRAL)
    n = reader.n
    neutral = reader.vertices * CM_TO_MM
    parsed = reader.parsed

    ids = sorted(
        (int(m.group(1)), p) for p in root.iterdir() if (m := _IDENTITY_RE.match(p.name))
    )
    if not ids:
        raise FileFormatError(root, "expected identity000.obj ... identityNNN.obj, found none")
    numbers = [i for i, _ in ids]
    if numbers != list(range(len(numbers))):
        missing = sorted(set(range(max(numbers) + 1)) - set(numbers))
        raise FileFormatError(root, f"identity modes are not contiguous: missing {missing[:5]}")
    modes = np.empty((3 * n, len(ids)))
    for k, (_, p) in enumerate(ids):
        modes[:, k] = ((reader.read(p) * CM_TO_MM) - neutral).reshape(-1)
        tick(p.name)

    names = list(meta["expressions"])
    offsets = np.empty((len(names), n, 3))
    for e, name in enumerate(names):
        p = root / f"{name}.obj"
        if not p.is_file():
            raise FileFormatError(p, f"expression {name!r} listed in {INDICES} but missing")
        offsets[e] = reader.read(p) * CM_TO_MM - neutral
        tick(p.name)

    shape, facts = pca_from_scaled_modes(root / NEUTRAL, neutral, modes, parsed["faces"],
                                         orthonormalize=orthonormalize)
    lm_ids = np.asarray(meta["idx_to_landmark_verts"], dtype=np.int64)
    if lm_ids.min() < 0 or lm_ids.max() >= n:
        raise FileFormatError(root / INDICES, f"landmark vertex ids outside [0, {n})")
    landmarks = LandmarkSet.from_vertex_ids([(ibug_name(i + 1), int(v)) for i, v in
                                             enumerate(lm_ids)])

    regions: dict[str, np.ndarray] = {}
    if n == ICT_N_VERTICES:
        for name, (lo, hi) in ICT_SEGMENTS.items():
            regions[name] = np.arange(lo, hi + 1)
        regions.update(ict_standard_regions(neutral, int(lm_ids[8])))
    else:
        log.warning("%s: %d vertices, not %d; ICT segment regions not set", root, n,
                    ICT_N_VERTICES)
    for key, region in (("idx_to_fitting_verts", "ict_fitting"), ("idx_to_rigid_verts",
                                                                  "ict_rigid")):
        v = np.asarray(meta.get(key, []), dtype=np.int64)
        if v.size:
            if v.min() < 0 or v.max() >= n:
                raise FileFormatError(root / INDICES, f"{key}: vertex ids outside [0, {n})")
            regions[region] = v

    read = [root / INDICES, root / NEUTRAL, *(p for _, p in ids),
            *(root / f"{name}.obj" for name in names)]
    settings = {} if orthonormalize is None else {"orthonormalize": bool(orthonormalize)}
    info = ModelInfo(
        source_id=files_source_id(IMPORTER, IMPORTER_VERSION, read, root, settings),
        name="ict-facekit",
        source_format="ict-facekit",
        licence="MIT (ICT-FaceKit)",
        provenance=(
            "ICT-FaceKit FaceXModel (github.com/ICT-VGL/ICT-FaceKit, USC ICT), imported by "
            f"headrecon from {root}; cm -> mm x10; quads fan-triangulated; vertex order as in "
            "the OBJs"
        ),
        extra={
            "identity_modes": len(ids),
            "expression_weights": "ARKit blendshape weights in [0, 1]",
            "frame": "y up, z out of the face, x towards the subject's left",
            **facts,
            "region_rule": {
                "ears": f"ring {EAR_RING}, |x|>{EAR_MIN_ABS_X}, y in {EAR_Y}, z in {EAR_Z} mm",
                "neck": f"below ibug09 - {NECK_BELOW_CHIN_MM} mm + {NECK_SLOPE} (z - z_chin)",
            },
        },
    )
    try:
        model = Model(
            shape=shape,
            expressions=Blendshapes(tuple(names), offsets),
            landmarks=landmarks,
            regions=regions,
            uv=parsed["uv"],
            uv_faces=parsed["uv_faces"],
            info=info,
        )
    except HeadreconError as exc:
        raise FileFormatError(root, f"inconsistent model: {exc}") from exc
    log.info("loaded ICT-FaceKit from %s in %.1f s", root, time.perf_counter() - t0)
    return model
