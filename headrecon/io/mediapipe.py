"""MediaPipe's canonical face mesh (Apache-2.0, ``mediapipe/modules/face_geometry/data/``).

Two files of that folder hold the canonical mesh:

* ``geometry_pipeline_metadata_landmarks.pbtxt``: the mesh of the face-geometry pipeline
  as a text protobuf — ``vertex_buffer`` (5 floats per vertex: x, y, z in cm, then u, v)
  and ``index_buffer`` (3 per triangle). Its vertex *i* is face-mesh landmark *i*: this is
  what the pipeline's ``procrustes_landmark_basis { landmark_id: ... }`` indexes.
* ``canonical_face_model.obj``: in the copy distributed here (an "Apple ModelIO OBJ
  File"), the vertices are **not** in landmark order (they follow the faces: the first
  triangle is ``1 2 3``), and the positions differ from the pbtxt's by more than a
  similarity (0.67 cm after Umeyama); only its texture coordinates match the pbtxt's
  (v flipped), one to one. It is therefore not used for the landmark order.

:func:`read_canonical_face_mesh` reads the pbtxt and returns the mesh in millimetres,
+y up, +z towards the viewer, x towards the subject's left (the model frame of
``docs/conventions.md``), triangles counter-clockwise seen from the front.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..mesh import Mesh

__all__ = ["read_canonical_face_mesh", "CANONICAL_PBTXT"]

CANONICAL_PBTXT = "geometry_pipeline_metadata_landmarks.pbtxt"
_FLOAT = r"([-+0-9.eE]+)"


def read_canonical_face_mesh(path: str | os.PathLike[str]) -> Mesh:
    """The 468-vertex canonical face mesh, vertex *i* = face-mesh landmark *i*.

    Args:
        path: ``geometry_pipeline_metadata_landmarks.pbtxt``, or the folder holding it.

    Returns:
        :class:`~headrecon.Mesh` with (468, 3) vertices in mm, (898, 3) faces and (468, 2)
        UVs with the origin bottom-left (the pbtxt's v is flipped to the OBJ's).
    """
    p = Path(path)
    if p.is_dir():
        p = p / CANONICAL_PBTXT
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(p, f"cannot read: {exc}") from exc
    body = text.split("canonical_mesh", 1)
    if len(body) != 2:
        raise FileFormatError(p, "expected a 'canonical_mesh' block (MediaPipe's face "
                                 "geometry pipeline metadata)")
    vb = np.array([float(x) for x in re.findall(r"vertex_buffer:\s*" + _FLOAT, body[1])])
    ib = np.array([int(x) for x in re.findall(r"index_buffer:\s*(\d+)", body[1])], np.int64)
    if vb.size != 468 * 5 or ib.size % 3:
        raise FileFormatError(p, f"expected 468 x 5 vertex_buffer values and a multiple of 3 "
                                 f"index_buffer values, got {vb.size} and {ib.size}")
    vb = vb.reshape(468, 5)
    faces = ib.reshape(-1, 3)
    if faces.max() >= 468:
        raise FileFormatError(p, f"index_buffer: expected indices < 468, got {faces.max()}")
    uv = np.stack([vb[:, 3], 1.0 - vb[:, 4]], axis=1)
    return Mesh(vb[:, :3] * 10.0, faces, uv=uv, uv_faces=faces)
