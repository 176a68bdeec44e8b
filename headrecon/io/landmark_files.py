"""Landmark files a user brings: definitions on a model (``headrecon models prepare
--landmarks``) and 3D points on a mesh made elsewhere (``headrecon complete --landmarks``).

:func:`read_landmark_definitions` reads them onto a model's mean as barycentric points
(:class:`headrecon.LandmarkSet`), positions snapped to the closest point of the mean
surface; :func:`read_landmark_points` reads the 3D positions alone (``{name: (3,)}``, the
file's units), for a mesh with no topology of ours. Formats, by suffix:

* ``.pts``   menpo / iBUG 3D points: ``version: 1``, ``n_points: N``, ``{``, ``x y z`` per
  line, ``}``.
* ``.ljson`` menpo's landmark JSON: ``{"landmarks": {"points": [[x, y, z], ...]}}``.
* ``.json``  an object ``{"name": vertex id | [x, y, z] | {"triangle": [a, b, c],
  "weights": [u, v, w]}}``, or a list of vertex ids / positions.
* ``.csv``   one landmark a row: ``name,vertex``, ``name,x,y,z`` or
  ``name,a,b,c,u,v,w`` (triangle and barycentric weights), or unnamed ``x,y,z`` rows; a
  header row is skipped.
* ``.npz`` / ``.pkl`` FLAME's landmark embedding (``lmk_face_idx`` + ``lmk_b_coords``, or
  ``static_lmk_faces_idx`` + ``static_lmk_bary_coords``): faces of the model and
  barycentric weights; the ``.pkl`` through the restricted unpickler of
  :mod:`headrecon.io.flame`.

Unnamed points (``.pts``, ``.ljson``, lists, FLAME) are named by their count: 68 →
``ibug01..ibug68``, 51 → ``ibug18..ibug68`` (FLAME's static embedding), 40 →
``ear_left_01..20, ear_right_01..20``, 108 → both. Positions in mm, the model file's frame
(the same as its mean's).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..landmarks import IBUG68, LandmarkSet
from ..mesh import Mesh

__all__ = ["LANDMARK_SUFFIXES", "names_for_count", "read_landmark_definitions",
           "read_landmark_points", "read_region_definitions"]

LANDMARK_SUFFIXES = (".pts", ".ljson", ".json", ".csv", ".npz", ".pkl")
#: The formats that hold 3D positions (FLAME's embedding holds faces of its own mesh).
POINT_SUFFIXES = LANDMARK_SUFFIXES[:4]


def _ear_names() -> list[str]:
    return [f"ear_{s}_{i:02d}" for s in ("left", "right") for i in range(1, 21)]


def names_for_count(n: int) -> tuple[str, ...] | None:
    """The landmark names of ``n`` unnamed points (module docstring), or ``None``."""
    return {68: IBUG68, 51: IBUG68[17:], 40: tuple(_ear_names()),
            108: IBUG68 + tuple(_ear_names())}.get(n)


def _named(path: Path, n: int) -> tuple[str, ...]:
    names = names_for_count(n)
    if names is None:
        raise FileFormatError(path, f"expected 68, 51, 40 or 108 unnamed points (iBUG-68, "
                                    f"its inner 51, 20 per ear, both), got {n}; name them "
                                    f"in a .json or .csv instead")
    return names


class _Builder:
    """Collects landmarks of the three kinds and snaps positions to the mesh (``mesh``
    ``None``: positions only, :meth:`points`)."""

    def __init__(self, path: Path, mesh: Mesh | None) -> None:
        self.path, self.mesh = path, mesh
        self.names: list[str] = []
        self.tri: list[list[int]] = []
        self.w: list[list[float]] = []
        self.positions: list[tuple[int, np.ndarray]] = []

    def vertex(self, name: str, v: int) -> None:
        self._add(name, [v, v, v], [1.0, 0.0, 0.0])

    def barycentric(self, name: str, tri, w) -> None:
        w = [float(x) for x in w]
        s = sum(w)
        if len(tri) != 3 or len(w) != 3 or not abs(s - 1.0) < 1e-4:
            raise FileFormatError(self.path, f"landmark {name!r}: expected a triangle of 3 "
                                             f"vertex ids and 3 weights summing to 1, got "
                                             f"{list(tri)} / {w}")
        self._add(name, [int(x) for x in tri], [x / s for x in w])

    def position(self, name: str, p) -> None:
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise FileFormatError(self.path, f"landmark {name!r}: expected x, y, z in mm, "
                                             f"got {p.tolist()}")
        self.positions.append((len(self.names), p))
        self._add(name, [0, 0, 0], [1.0, 0.0, 0.0])

    def points(self) -> dict[str, np.ndarray]:
        if not self.names:
            raise FileFormatError(self.path, "expected at least one landmark, got none")
        if len(set(self.names)) != len(self.names):
            raise FileFormatError(self.path, "expected unique landmark names")
        return {self.names[i]: p for i, p in self.positions}

    def _add(self, name: str, tri, w) -> None:
        if self.mesh is None:
            if len(self.positions) == len(self.names):  # not a position
                raise FileFormatError(self.path, f"landmark {name!r}: expected a 3D position "
                                                 f"[x, y, z] (vertex ids and barycentric "
                                                 f"points need the model's mesh)")
            self.names.append(str(name))
            return
        n = self.mesh.n_vertices
        if any(not 0 <= int(t) < n for t in tri):
            raise FileFormatError(self.path, f"landmark {name!r}: expected vertex ids in "
                                             f"[0, {n}), got {list(tri)}")
        self.names.append(str(name))
        self.tri.append([int(t) for t in tri])
        self.w.append(list(w))

    def build(self) -> LandmarkSet:
        from ..registration import closest_point_on_surface

        tri = np.array(self.tri, dtype=np.int64).reshape(-1, 3)
        w = np.array(self.w, dtype=np.float64).reshape(-1, 3)
        if self.positions:
            rows = [i for i, _ in self.positions]
            cp = closest_point_on_surface(np.stack([p for _, p in self.positions]), self.mesh)
            tri[rows] = self.mesh.faces[cp.face_ids]
            w[rows] = cp.barycentric
        if not self.names:
            raise FileFormatError(self.path, "expected at least one landmark, got none")
        try:
            return LandmarkSet(tuple(self.names), tri, w)
        except Exception as exc:  # repeated names
            raise FileFormatError(self.path, str(exc)) from None


def _number(x: str) -> float:
    return float(x.strip())


def _numbers(cells: list[str]) -> bool:
    try:
        [_number(c) for c in cells]
    except ValueError:
        return False
    return True


def _read_pts(path: Path, b: _Builder) -> None:
    text = path.read_text()
    if "{" not in text or "}" not in text:
        raise FileFormatError(path, "expected a .pts file with points between '{' and '}'")
    body = text[text.index("{") + 1:text.rindex("}")]
    rows = [line.split() for line in body.splitlines() if line.strip()]
    if any(len(r) != 3 for r in rows):
        raise FileFormatError(path, "expected 3D points (x y z per line), got a row of "
                                    f"{next(len(r) for r in rows if len(r) != 3)} numbers")
    pts = np.array([[float(x) for x in r] for r in rows])
    for name, p in zip(_named(path, len(pts)), pts, strict=True):
        b.position(name, p)


def _read_json(path: Path, b: _Builder) -> None:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"invalid JSON: {exc}") from None
    if path.suffix.lower() == ".ljson" or (isinstance(doc, dict) and "landmarks" in doc
                                           and isinstance(doc["landmarks"], dict)):
        pts = doc.get("landmarks", {}).get("points") if isinstance(doc, dict) else None
        if not isinstance(pts, list):
            raise FileFormatError(path, "expected menpo .ljson: {\"landmarks\": {\"points\": "
                                        "[[x, y, z], ...]}}")
        doc = [p for p in pts]
    if isinstance(doc, list):
        items = list(zip(_named(path, len(doc)), doc, strict=True))
    elif isinstance(doc, dict):
        items = list(doc.items())
    else:
        raise FileFormatError(path, f"expected a JSON object or list, got {type(doc).__name__}")
    for name, val in items:
        if isinstance(val, bool):
            raise FileFormatError(path, f"landmark {name!r}: expected a vertex id, a position "
                                        f"or a triangle + weights, got {val!r}")
        if isinstance(val, int):
            b.vertex(name, val)
        elif isinstance(val, list) and len(val) == 3:
            b.position(name, val)
        elif isinstance(val, dict) and "triangle" in val and "weights" in val:
            b.barycentric(name, val["triangle"], val["weights"])
        else:
            raise FileFormatError(path, f"landmark {name!r}: expected a vertex id, [x, y, z] "
                                        f"or {{\"triangle\": [..], \"weights\": [..]}}, "
                                        f"got {val!r}")


def _read_csv(path: Path, b: _Builder) -> None:
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    if rows and not _numbers(rows[0][1:]):
        rows = rows[1:]  # a header
    if rows and all(len(r) == 3 and _numbers(r) for r in rows):  # unnamed x,y,z rows
        for name, r in zip(_named(path, len(rows)), rows, strict=True):
            b.position(name, [_number(c) for c in r])
        return
    for i, row in enumerate(rows):
        name, vals = row[0].strip(), [c.strip() for c in row[1:]]
        try:
            nums = [_number(v) for v in vals]
        except ValueError:
            raise FileFormatError(path, f"row {i + 1}: expected numbers after the name, "
                                        f"got {vals}") from None
        if len(nums) == 1 and float(nums[0]).is_integer():
            b.vertex(name, int(nums[0]))
        elif len(nums) == 3:
            b.position(name, nums)
        elif len(nums) == 6:
            b.barycentric(name, [int(x) for x in nums[:3]], nums[3:])
        else:
            raise FileFormatError(path, f"row {i + 1}: expected name,vertex or name,x,y,z "
                                        f"or name,a,b,c,u,v,w, got {len(nums)} numbers")


def _read_flame_embedding(path: Path, b: _Builder) -> None:
    if path.suffix.lower() == ".pkl":
        from .flame import restricted_unpickle

        doc = restricted_unpickle(path)
        if not isinstance(doc, dict):
            raise FileFormatError(path, f"expected a dict of arrays, got {type(doc).__name__}")
    else:
        with np.load(path, allow_pickle=False) as z:
            doc = {k: z[k] for k in z.files}
    for fk, bk in (("lmk_face_idx", "lmk_b_coords"),
                   ("static_lmk_faces_idx", "static_lmk_bary_coords")):
        if fk in doc and bk in doc:
            faces = np.asarray(doc[fk], dtype=np.int64).reshape(-1)
            bary = np.asarray(doc[bk], dtype=np.float64).reshape(-1, 3)
            break
    else:
        raise FileFormatError(path, "expected FLAME's landmark embedding: lmk_face_idx and "
                                    f"lmk_b_coords, got keys {sorted(doc)[:8]}")
    if len(faces) != len(bary):
        raise FileFormatError(path, f"expected one barycentric row per face, got "
                                    f"{len(faces)} faces and {len(bary)} rows")
    nf = len(b.mesh.faces)
    if faces.size and (faces.min() < 0 or faces.max() >= nf):
        raise FileFormatError(path, f"expected face ids in [0, {nf}), got range "
                                    f"[{faces.min()}, {faces.max()}]")
    for name, f, w in zip(_named(path, len(faces)), faces, bary, strict=True):
        b.barycentric(name, b.mesh.faces[f], w)


def read_landmark_definitions(path: str | os.PathLike[str], mesh: Mesh) -> LandmarkSet:
    """The landmarks of ``path`` on ``mesh`` (a model's mean; formats in the module
    docstring).

    Args:
        path: a ``.pts``, ``.ljson``, ``.json``, ``.csv``, ``.npz`` or ``.pkl`` file.
        mesh: the model's mean in its file frame, mm.

    Returns:
        :class:`~headrecon.LandmarkSet` on ``mesh``'s vertices.
    """
    b = _read(path, mesh, LANDMARK_SUFFIXES)
    return b.build()


def read_landmark_points(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """3D landmarks ``{name: (3,) float64}`` of a ``.pts``, ``.ljson``, ``.json`` or
    ``.csv`` file (module docstring; positions only), in the file's units, file order."""
    return _read(path, None, POINT_SUFFIXES).points()


def _read(path, mesh: Mesh | None, suffixes: tuple[str, ...]) -> _Builder:
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileFormatError(path, "expected a landmark file, got no such file")
    b = _Builder(path, mesh)
    suffix = path.suffix.lower()
    readers = {".pts": _read_pts, ".ljson": _read_json, ".json": _read_json,
               ".csv": _read_csv, ".npz": _read_flame_embedding, ".pkl": _read_flame_embedding}
    if suffix not in suffixes:
        raise FileFormatError(path, f"expected a landmark file ({', '.join(suffixes)}), got "
                                    f"{suffix or 'no suffix'!r}")
    try:
        readers[suffix](path, b)
    except UnicodeDecodeError:
        raise FileFormatError(path, "expected a UTF-8 text file") from None
    return b


def read_region_definitions(path: str | os.PathLike[str], n_vertices: int) -> dict:
    """Regions from a JSON object ``{"name": [vertex ids]}`` or an ``.npz`` of int arrays
    (name -> (R,) ids in ``[0, n_vertices)``)."""
    path = Path(path).expanduser()
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as z:
            doc = {k: z[k] for k in z.files}
    else:
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise FileFormatError(path, f"expected a JSON object of vertex-id lists: {exc}") \
                from None
    if not isinstance(doc, dict):
        raise FileFormatError(path, f"expected an object name -> vertex ids, got "
                                    f"{type(doc).__name__}")
    out = {}
    for k, v in doc.items():
        ids = np.asarray(v)
        if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise FileFormatError(path, f"region {k!r}: expected a list of vertex ids")
        ids = ids.astype(np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= n_vertices):
            raise FileFormatError(path, f"region {k!r}: expected ids in [0, {n_vertices}), "
                                        f"got range [{ids.min()}, {ids.max()}]")
        out[str(k)] = ids
    return out
