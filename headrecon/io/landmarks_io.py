"""Reading 3D landmark files: ``.pts``, menpo ``.ljson``, ``.json`` and ``.csv``.

Every reader returns ``{name: (3,) float64}`` in the file's own units. Files without names
(a ``.pts``, an ``.ljson`` without labels, a JSON list, a CSV of bare triples) name their
points by position: 68 points are the iBUG-68 scheme (``ibug01`` .. ``ibug68``, the
300-W order), any other count is refused (the order would be a guess).

Formats::

    face.pts     version: 1 / n_points: 68 / { x y z ... }   (iBUG/300-W, 3 columns)
    face.ljson   {"landmarks": {"points": [[x, y, z], ...]}, "labels": [...]}   (menpo)
    face.json    {"ibug31": [x, y, z], ...}  or  [[x, y, z], ...]  (headrecon scan-landmarks)
    face.csv     name,x,y,z  or  x,y,z  rows (a header row is skipped)
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from ..landmarks import IBUG68

__all__ = ["LANDMARK_SUFFIXES", "read_landmarks"]

LANDMARK_SUFFIXES = (".pts", ".ljson", ".json", ".csv")


def _by_position(path: Path, pts: list) -> dict[str, np.ndarray]:
    arr = _points(path, pts)
    if len(arr) != 68:
        raise FileFormatError(path, f"expected 68 unnamed points (iBUG-68) or named ones, "
                                    f"got {len(arr)} unnamed")
    return {n: arr[i] for i, n in enumerate(IBUG68)}


def _points(path: Path, pts: list) -> np.ndarray:
    try:
        arr = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError):
        raise FileFormatError(path, "expected numeric [x, y, z] points") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise FileFormatError(path, f"expected 3D points (N, 3), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise FileFormatError(path, "expected finite coordinates")
    return arr


def _read_pts(path: Path, text: str) -> dict[str, np.ndarray]:
    body = text.split("{", 1)[-1].split("}", 1)[0] if "{" in text else text
    rows = [ln.split() for ln in body.splitlines() if ln.strip()]
    return _by_position(path, rows)


def _read_ljson(path: Path, text: str) -> dict[str, np.ndarray]:
    data = _json(path, text)
    try:
        pts = data["landmarks"]["points"]
    except (KeyError, TypeError):
        raise FileFormatError(path, "expected menpo ljson {\"landmarks\": {\"points\": "
                                    "[...]}}") from None
    return _by_position(path, pts)


def _json(path: Path, text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"expected JSON, got a parse error: {exc}") from None


def _read_json(path: Path, text: str) -> dict[str, np.ndarray]:
    data = _json(path, text)
    if isinstance(data, dict) and "landmarks" in data:
        return _read_ljson(path, text)
    if isinstance(data, list):
        return _by_position(path, data)
    if not isinstance(data, dict):
        raise FileFormatError(path, f"expected an object name -> [x, y, z] or a list of "
                                    f"points, got {type(data).__name__}")
    arr = _points(path, list(data.values())) if data else np.zeros((0, 3))
    return {str(k): arr[i] for i, k in enumerate(data)}


def _read_csv(path: Path, text: str) -> dict[str, np.ndarray]:
    rows = [[c.strip() for c in ln.split(",")] for ln in text.splitlines() if ln.strip()]
    if rows and not _numeric(rows[0][-3:]):
        rows = rows[1:]  # header
    if not rows:
        raise FileFormatError(path, "expected rows name,x,y,z or x,y,z, got none")
    width = {len(r) for r in rows}
    if width == {3}:
        return _by_position(path, rows)
    if width == {4}:
        arr = _points(path, [r[1:] for r in rows])
        return {r[0]: arr[i] for i, r in enumerate(rows)}
    raise FileFormatError(path, f"expected rows of 3 (x,y,z) or 4 (name,x,y,z) columns, "
                                f"got {sorted(width)}")


def _numeric(cells: list[str]) -> bool:
    try:
        [float(c) for c in cells]
    except ValueError:
        return False
    return True


def read_landmarks(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """3D landmarks ``{name: (3,)}`` from a ``.pts``, ``.ljson``, ``.json`` or ``.csv``
    file (see the module docstring), in the file's units."""
    p = Path(path)
    suffix = p.suffix.lower()
    readers = {".pts": _read_pts, ".ljson": _read_ljson, ".json": _read_json,
               ".csv": _read_csv}
    if suffix not in readers:
        raise FileFormatError(p, f"expected a landmark file {', '.join(LANDMARK_SUFFIXES)}, "
                                 f"got {suffix or 'no suffix'}")
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileFormatError(p, "no such landmark file") from None
    except UnicodeDecodeError:
        raise FileFormatError(p, "expected a UTF-8 text file") from None
    out = readers[suffix](p, text)
    if not out:
        raise FileFormatError(p, "expected at least one landmark, got none")
    return out
