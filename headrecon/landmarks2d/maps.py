"""Landmark maps: MediaPipe mesh → iBUG-68, and iBUG-68 → model vertices.

* ``headrecon/data/mediapipe_to_ibug68.toml`` (committed; public knowledge) gives, for each
  iBUG point ``ibug01..ibug68``, the MediaPipe mesh vertices whose mean is its equivalent.
* Model correspondences say which model vertex each iBUG point is:

  - the synthetic default model carries landmarks named ``ibug01..ibug68`` on its
    template, so its correspondence is by name (:func:`ibug68_by_name`);
  - ICT-FaceKit lists 68 iBUG vertices in ``vertex_indices.json``
    (``idx_to_landmark_verts``, in iBUG order), read where the user keeps it
    (:func:`ict_ibug68_landmarks`);
  - the Surrey Face Model's ``ibug_to_sfm.txt`` (eos, TOML) maps 50 of the 68 (the jaw
    contour, iBUG 1–8 and 10–17, and the inner mouth corners 61 and 65 are not fixed
    vertices there), read where the user keeps it (:func:`sfm_ibug68_landmarks`).

  Nothing derived from ICT or SFM files is committed; :func:`write_correspondence_toml`
  writes such a correspondence into the cache at run time.
"""

from __future__ import annotations

import functools
import json
import os
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from ..errors import FileFormatError, InvalidInputError
from ..landmarks import IBUG68, LandmarkSet
from ..mesh import Mesh

__all__ = [
    "canonical_face_mesh",
    "mesh_mirror_indices",
    "mesh_to_ibug68_indices",
    "mesh_to_ibug68_matrix",
    "mesh_to_ibug68",
    "ibug68_by_name",
    "ict_ibug68_landmarks",
    "sfm_ibug68_landmarks",
    "correspondence_toml",
    "write_correspondence_toml",
    "MESH_RIGHT_EYE",
    "MESH_LEFT_EYE",
    "mesh_eye_centres",
]


_CANONICAL = "data/mediapipe/canonical_face_mesh.npz"


def canonical_face_mesh() -> Mesh:
    """MediaPipe's canonical face mesh (Apache-2.0): (468, 3) mm, vertex *i* = face-mesh
    point *i*, 898 triangles, +y up, +z towards the viewer, x to the subject's left.

    Committed in ``headrecon/data/mediapipe/`` (made by
    ``scripts/make_canonical_face_mesh.py`` from MediaPipe's
    ``geometry_pipeline_metadata_landmarks.pbtxt``, see :mod:`headrecon.io.mediapipe`).
    """
    ref = resources.files("headrecon").joinpath(_CANONICAL)
    with ref.open("rb") as f, np.load(f, allow_pickle=False) as z:
        return Mesh(z["vertices"], z["faces"])


@functools.cache
def mesh_mirror_indices() -> np.ndarray:
    """(468,) int64: ``m[i]`` is the face-mesh point that is point *i*'s mirror image
    (itself on the midline), from the canonical mesh, which is left-right symmetric to the
    last digit. Points of a mirrored face, re-indexed by ``m``, are in the mesh's order."""
    v = canonical_face_mesh().vertices
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    d = np.linalg.norm(mirrored[:, None] - v[None], axis=2)
    m = d.argmin(1)
    if d[np.arange(len(v)), m].max() > 1e-6 or not (m[m] == np.arange(len(v))).all():
        raise FileFormatError(_CANONICAL, "expected a left-right symmetric face mesh")
    m.setflags(write=False)
    return m


@functools.cache
def mesh_to_ibug68_indices() -> tuple[tuple[int, ...], ...]:
    """68 tuples of 0-based mesh indices, in ``IBUG68`` order (from the committed TOML)."""
    text = resources.files("headrecon").joinpath("data/mediapipe_to_ibug68.toml").read_text(
        encoding="utf-8")
    data = tomllib.loads(text)
    table = data.get("ibug68", {})
    missing = [n for n in IBUG68 if n not in table]
    if missing or data.get("format_version") != 1:
        raise FileFormatError("headrecon/data/mediapipe_to_ibug68.toml",
                              f"expected format_version 1 and all of ibug01..ibug68, "
                              f"missing {missing}")
    out = []
    for n in IBUG68:
        ids = tuple(int(i) for i in table[n])
        if not ids or min(ids) < 0 or max(ids) >= 468:
            raise FileFormatError("headrecon/data/mediapipe_to_ibug68.toml",
                                  f"{n}: expected mesh indices in [0, 468), got {ids}")
        out.append(ids)
    return tuple(out)


@functools.cache
def _matrix(n_points: int) -> np.ndarray:
    m = np.zeros((68, n_points))
    for row, ids in enumerate(mesh_to_ibug68_indices()):
        m[row, list(ids)] = 1.0 / len(ids)
    m.setflags(write=False)
    return m


def mesh_to_ibug68_matrix(n_points: int = 468) -> np.ndarray:
    """(68, n_points) averaging matrix: ``ibug = M @ mesh``."""
    if n_points < 468:
        raise InvalidInputError(f"mesh points: expected at least 468, got {n_points}")
    return _matrix(int(n_points))


def mesh_to_ibug68(points: np.ndarray) -> np.ndarray:
    """iBUG-68 equivalents ``(..., 68, D)`` of mesh points ``(..., N, D)``, N ∈ {468, 478}."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 2:
        raise InvalidInputError(f"mesh points: expected shape (..., N, D), got {p.shape}")
    return np.einsum("ln,...nd->...ld", mesh_to_ibug68_matrix(p.shape[-2]), p)


def ibug68_by_name(landmarks: LandmarkSet) -> LandmarkSet:
    """The ``ibug01..ibug68`` landmarks of a template, in iBUG order (e.g. the synthetic
    default's). Raises :class:`InvalidInputError` naming any that are missing."""
    missing = [n for n in IBUG68 if n not in landmarks]
    if missing:
        raise InvalidInputError(f"template landmarks: expected ibug01..ibug68, missing "
                                f"{missing[:5]}{'...' if len(missing) > 5 else ''}")
    return landmarks.subset(IBUG68)


def ict_ibug68_landmarks(ict_dir: str | os.PathLike[str]) -> LandmarkSet:
    """The 68 iBUG vertices of ICT-FaceKit from its ``vertex_indices.json``.

    Args:
        ict_dir: the ``FaceXModel/`` folder (or the JSON file itself).
    """
    p = Path(ict_dir)
    path = p / "vertex_indices.json" if p.is_dir() else p
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        ids = [int(v) for v in data["idx_to_landmark_verts"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise FileFormatError(path, f"expected ICT-FaceKit's vertex_indices.json with "
                                    f"'idx_to_landmark_verts': {exc}") from exc
    if len(ids) != 68:
        raise FileFormatError(path, f"idx_to_landmark_verts: expected 68 entries, got "
                                    f"{len(ids)}")
    return LandmarkSet.from_vertex_ids(list(zip(IBUG68, ids, strict=True)))


def sfm_ibug68_landmarks(mapping_file: str | os.PathLike[str]) -> LandmarkSet:
    """iBUG landmarks of the Surrey Face Model from eos's ``ibug_to_sfm.txt``.

    Args:
        mapping_file: the file, or the folder holding it.
    Returns:
        The defined subset (50 points) in iBUG order.
    """
    p = Path(mapping_file)
    path = p / "ibug_to_sfm.txt" if p.is_dir() else p
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))["landmark_mappings"]
        pairs = sorted((int(k), int(v)) for k, v in table.items())
    except (OSError, ValueError, KeyError, TypeError, tomllib.TOMLDecodeError) as exc:
        raise FileFormatError(path, f"expected eos's ibug_to_sfm.txt ([landmark_mappings] "
                                    f"ibug = vertex): {exc}") from exc
    bad = [k for k, _ in pairs if not 1 <= k <= 68]
    if bad:
        raise FileFormatError(path, f"expected iBUG numbers 1..68, got {bad}")
    return LandmarkSet.from_vertex_ids([(IBUG68[k - 1], v) for k, v in pairs])


def correspondence_toml(landmarks: LandmarkSet, model: str, source: str) -> str:
    """A commented TOML text ``[ibug68] ibugNN = vertex`` for one model's correspondence."""
    lines = [
        f"# iBUG-68 -> {model} template vertices (0-based), derived from {source}.",
        "# Written by headrecon.landmarks2d.maps; keys are headrecon landmark names.",
        "format_version = 1",
        f'model = "{model}"',
        "",
        "[ibug68]",
    ]
    for name, vid in zip(landmarks.names, landmarks.vertex_ids(), strict=True):
        lines.append(f"{name} = {int(vid)}")
    return "\n".join(lines) + "\n"


def write_correspondence_toml(path: str | os.PathLike[str], landmarks: LandmarkSet,
                              model: str, source: str) -> Path:
    """Write :func:`correspondence_toml` atomically to ``path``."""
    atomic_write_text(path, correspondence_toml(landmarks, model, source))
    return Path(path)


# Eye contours of the mesh (MediaPipe's FACEMESH_RIGHT_EYE / FACEMESH_LEFT_EYE vertices);
# right/left are the subject's. The 468-point mesh has no iris: the contour's centroid is
# the pupil estimate used by :func:`mesh_eye_centres`.
MESH_RIGHT_EYE = (33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246)
MESH_LEFT_EYE = (263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388,
                 466)


def mesh_eye_centres(points: np.ndarray) -> np.ndarray:
    """(..., 2, D) centroids of the subject's right and left eye contours (pupil estimates)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., MESH_RIGHT_EYE, :].mean(-2), p[..., MESH_LEFT_EYE, :].mean(-2)],
                    axis=-2)
