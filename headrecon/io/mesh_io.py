"""Mesh files: Wavefront OBJ and Stanford PLY, read and written without re-ordering.

3DMM correspondence lives in the vertex order, so these readers keep vertices exactly in
file order and never merge duplicates (unlike trimesh's default ``process=True``).

OBJ (read)
    ``v x y z [r g b]`` (optional per-vertex colours in [0, 1]), ``vt u v [w]``, ``f`` with
    ``i``, ``i/j``, ``i/j/k`` or ``i//k`` corners, 1-based or negative (relative)
    indices. Polygons are fan-triangulated ``(0, i, i+1)`` in their file order; ``vn``,
    ``o``, ``g``, ``s``, ``usemtl``, ``mtllib``, ``l``, ``p`` are ignored. UVs are kept when
    every face has them; when only some faces do, they are dropped with a warning.
OBJ (write)
    ``v`` with 17 significant digits (repr precision: a float64 round-trips exactly), the
    colours on the same line when present, ``vt`` and ``f v/vt`` when the mesh has UVs.
PLY (read)
    ``ascii 1.0``, ``binary_little_endian 1.0`` and ``binary_big_endian 1.0``; element
    ``vertex`` with ``x y z`` (any numeric type), optional ``red green blue`` (integer
    types are divided by 255; float types taken as [0, 1]) and optional per-vertex UVs
    (``s t``, ``u v`` or ``texture_u texture_v``); element ``face`` with a list property
    ``vertex_indices`` (or ``vertex_index``), fan-triangulated, and an optional
    ``texcoord`` float list (2 per corner, MeshLab style). Other elements and properties
    are skipped.
PLY (write)
    ``binary_little_endian``: ``float x y z`` (or ``double`` with ``double=True``),
    ``uchar red green blue`` when the mesh has colours, ``float s t`` when the UVs are
    per vertex (``uv_faces == faces``), else a per-face ``texcoord`` list;
    ``list uchar int vertex_indices``.

All writers are atomic (:mod:`headrecon.io.atomic`). All readers raise
:class:`~headrecon.errors.FileFormatError` naming the file and the problem.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, HeadreconError
from ..mesh import Mesh
from .atomic import atomic_path

__all__ = ["read_mesh", "write_mesh", "read_obj", "read_ply", "write_obj", "write_ply"]

log = logging.getLogger(__name__)


def _ext(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in (".obj", ".ply"):
        raise FileFormatError(path, f"expected a .obj or .ply file, got suffix {ext!r}")
    return ext


def read_mesh(path: str | os.PathLike[str]) -> Mesh:
    """Read an OBJ or PLY mesh (by suffix), vertices in file order, mm assumed.

    Raises:
        FileFormatError: the file is missing, truncated or malformed.
    """
    path = Path(path)
    ext = _ext(path)
    return read_obj(path) if ext == ".obj" else read_ply(path)


def write_mesh(mesh: Mesh, path: str | os.PathLike[str], **kwargs) -> Path:
    """Write ``mesh`` as OBJ or PLY (by suffix), atomically; returns the path.

    Keyword arguments go to :func:`write_obj` / :func:`write_ply`.
    """
    path = Path(path)
    ext = _ext(path)
    return write_obj(mesh, path, **kwargs) if ext == ".obj" else write_ply(mesh, path, **kwargs)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except IsADirectoryError:
        raise FileFormatError(path, "expected a file, got a directory") from None
    except OSError as exc:
        raise FileFormatError(path, f"cannot read ({exc.strerror or exc})") from exc


def _make_mesh(path: Path, vertices, faces, uv=None, uv_faces=None, colors=None) -> Mesh:
    try:
        return Mesh(vertices, faces, uv=uv, uv_faces=uv_faces, colors=colors)
    except HeadreconError as exc:
        raise FileFormatError(path, str(exc)) from exc


# ---------------------------------------------------------------------------------- OBJ
_V_LINE = re.compile(rb"^v[ \t]+([^\r\n]*)", re.M)


def _obj_index(path, lineno: int, token: str, n: int, what: str) -> int:
    """The 0-based index of an OBJ ``f`` corner's 1-based (or negative, from the end)
    ``token`` into ``n`` vertices or uvs; an index outside 1..n (or 0) is a format error."""
    k = int(token)
    k = k - 1 if k > 0 else n + k
    if k < 0 or k >= n or token in ("0", "-0"):
        raise FileFormatError(path, f"line {lineno}: {what} index {token} outside 1..{n}")
    return k


def _fan(n: int) -> list[tuple[int, int, int]]:
    return [(0, i, i + 1) for i in range(1, n - 1)]


def _parse_obj(path: Path, data: bytes) -> dict:
    """Full OBJ parse: vertices, colours, uv, triangulated faces and uv faces."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileFormatError(path, f"not UTF-8 text at byte {exc.start} (not an OBJ?)") from None
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    uv_faces: list[tuple[int, int, int]] = []
    faces_with_uv = 0
    n_vcols = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        parts = line.split()
        tag = parts[0]
        try:
            if tag == "v":
                vals = [float(x) for x in parts[1:]]
                if len(vals) not in (3, 4, 6, 7):
                    raise FileFormatError(
                        path, f"line {lineno}: expected 3 or 6 numbers after 'v', got {len(vals)}"
                    )
                if len(vals) == 4:  # x y z w (homogeneous): w is ignored, as most tools do
                    vals = vals[:3]
                if len(vals) == 7:
                    vals = vals[:6]
                n_vcols = len(vals) if n_vcols is None else n_vcols
                if len(vals) != n_vcols:
                    raise FileFormatError(
                        path, f"line {lineno}: vertices mix 3 and 6 values (colours on some only)"
                    )
                verts.append(vals)
            elif tag == "vt":
                vals = [float(x) for x in parts[1:]]
                if len(vals) < 2:
                    raise FileFormatError(
                        path, f"line {lineno}: expected 2 numbers after 'vt', got {len(vals)}"
                    )
                uvs.append(vals[:2])
            elif tag == "f":
                corners = parts[1:]
                if len(corners) < 3:
                    raise FileFormatError(
                        path, f"line {lineno}: expected at least 3 corners, got {len(corners)}"
                    )
                vi: list[int] = []
                ti: list[int] = []
                nv, nt = len(verts), len(uvs)
                for c in corners:
                    sub = c.split("/")
                    vi.append(_obj_index(path, lineno, sub[0], nv, "vertex"))
                    if len(sub) > 1 and sub[1]:
                        ti.append(_obj_index(path, lineno, sub[1], nt, "uv"))
                if ti and len(ti) != len(vi):
                    raise FileFormatError(path, f"line {lineno}: uv index on some corners only")
                for a, b, c in _fan(len(vi)):
                    faces.append((vi[a], vi[b], vi[c]))
                    if ti:
                        uv_faces.append((ti[a], ti[b], ti[c]))
                if ti:
                    faces_with_uv += 1
        except FileFormatError:
            raise
        except ValueError:
            raise FileFormatError(
                path, f"line {lineno}: cannot parse {raw.strip()[:60]!r}"
            ) from None
    v = np.array(verts, dtype=np.float64).reshape(-1, n_vcols or 3)
    out = {"vertices": v[:, :3], "colors": v[:, 3:6] if n_vcols == 6 else None}
    out["faces"] = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if uv_faces and len(uv_faces) == len(faces):
        out["uv"] = np.array(uvs, dtype=np.float64).reshape(-1, 2)
        out["uv_faces"] = np.array(uv_faces, dtype=np.int64).reshape(-1, 3)
    else:
        if uv_faces:
            log.warning("%s: only %d faces have uv indices; dropping the UVs", path, faces_with_uv)
        out["uv"] = out["uv_faces"] = None
    return out


def read_obj(path: str | os.PathLike[str]) -> Mesh:
    """Read a Wavefront OBJ (see the module docstring for what is kept)."""
    path = Path(path)
    p = _parse_obj(path, _read_bytes(path))
    if len(p["vertices"]) == 0:
        raise FileFormatError(path, "expected 'v' lines, found none (not an OBJ?)")
    return _make_mesh(path, p["vertices"], p["faces"], p["uv"], p["uv_faces"], p["colors"])


def read_obj_vertices(
    path: str | os.PathLike[str], data: bytes | None = None
) -> tuple[np.ndarray, bytes]:
    """Only the vertex positions of an OBJ, fast (numpy parses the ``v`` lines).

    Returns:
        ``(V, 3)`` float64 vertices in file order, and the file's bytes after the last
        ``v`` line (faces and UVs), so that a caller can compare topology cheaply.

    Used for ICT-FaceKit's 160 OBJs of one topology; falls back to the full parser when
    the ``v`` lines are not one block of ``v x y z`` lines.
    """
    path = Path(path)
    if data is None:
        data = _read_bytes(path)
    start = 0 if data.startswith(b"v ") else data.find(b"\nv ")
    if start >= 0:
        last = data.rfind(b"\nv ")
        last = start if last < 0 else last
        end = data.find(b"\n", last + 1)
        end = len(data) if end < 0 else end
        block = data[start:end]
        n = block.count(b"\nv ") + (1 if start == 0 else 0)
        # One contiguous block: every newline inside it starts another 'v ' line.
        newlines = block.count(b"\n") - (0 if start == 0 else 1)
        if newlines == n - 1:
            try:
                text = block.replace(b"\nv ", b"\n").lstrip(b"v \n").decode("ascii")
                vals = np.array(text.split(), dtype=np.float64)
            except (UnicodeDecodeError, ValueError):
                vals = None
            if vals is not None and vals.size == 3 * n:
                return vals.reshape(n, 3), data[end:]
    p = _parse_obj(path, data)
    if len(p["vertices"]) == 0:
        raise FileFormatError(path, "expected 'v' lines, found none (not an OBJ?)")
    m = _V_LINE.search(data)
    tail = data[m.end():] if m else b""
    return p["vertices"], tail


def _fmt_rows(arr: np.ndarray, prefix: str) -> str:
    if arr.size == 0:
        return ""
    # repr precision: 17 significant digits round-trip any float64 exactly.
    body = "\n".join(prefix + " ".join(repr(float(x)) for x in row) for row in arr)
    return body + "\n"


def write_obj(mesh: Mesh, path: str | os.PathLike[str], *, header: str | None = None) -> Path:
    """Write ``mesh`` as OBJ (17 significant digits, colours and UVs when present)."""
    path = Path(path)
    lines = []
    if header:
        lines.extend(f"# {h}\n" for h in header.splitlines())
    v = mesh.vertices if mesh.colors is None else np.hstack([mesh.vertices, mesh.colors])
    lines.append(_fmt_rows(v, "v "))
    f1 = mesh.faces + 1
    if mesh.uv is not None:
        lines.append(_fmt_rows(mesh.uv, "vt "))
        t1 = mesh.uv_faces + 1
        lines.append(
            "".join(
                f"f {a}/{ta} {b}/{tb} {c}/{tc}\n"
                for (a, b, c), (ta, tb, tc) in zip(f1.tolist(), t1.tolist(), strict=True)
            )
        )
    else:
        lines.append("".join(f"f {a} {b} {c}\n" for a, b, c in f1.tolist()))
    with atomic_path(path) as tmp:
        tmp.write_text("".join(lines), encoding="ascii")
    return path


# ---------------------------------------------------------------------------------- PLY
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_header(path: Path, data: bytes) -> tuple[str, list, int]:
    if not data.startswith(b"ply"):
        raise FileFormatError(path, "expected the magic 'ply' at the start (not a PLY file?)")
    end = data.find(b"end_header")
    if end < 0:
        raise FileFormatError(path, "no 'end_header' line (truncated or not a PLY header)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise FileFormatError(path, "truncated after 'end_header'")
    body_start = nl + 1
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise FileFormatError(path, "PLY header is not ASCII text") from None
    fmt = None
    elements: list = []  # [name, count, [(prop_name, dtype) | (prop_name, count_dt, item_dt)]]
    for lineno, line in enumerate(header.splitlines()[1:], 2):
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        try:
            if parts[0] == "format":
                fmt = parts[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise FileFormatError(path, f"header line {lineno}: unknown format {fmt!r}")
            elif parts[0] == "element":
                count = int(parts[2])
                if count < 0:
                    raise ValueError
                elements.append([parts[1], count, []])
            elif parts[0] == "property":
                if not elements:
                    raise FileFormatError(path, f"header line {lineno}: property before element")
                if parts[1] == "list":
                    elements[-1][2].append((parts[4], _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]]))
                else:
                    elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            else:
                raise FileFormatError(path, f"header line {lineno}: unexpected {parts[0]!r}")
        except FileFormatError:
            raise
        except (IndexError, ValueError, KeyError):
            raise FileFormatError(path, f"header line {lineno}: cannot parse {line!r}") from None
    if fmt is None:
        raise FileFormatError(path, "no 'format' line in the PLY header")
    return fmt, elements, body_start


class _Tokens:
    """ASCII PLY body as a stream of numbers."""

    def __init__(self, path: Path, body: bytes) -> None:
        self.path = path
        try:
            self.tok = body.decode("ascii").split()
        except UnicodeDecodeError:
            raise FileFormatError(path, "ASCII PLY body holds non-ASCII bytes") from None
        self.pos = 0

    def take(self, n: int, what: str) -> np.ndarray:
        if self.pos + n > len(self.tok):
            raise FileFormatError(
                self.path, f"truncated: expected {n} more numbers for {what}, "
                f"got {len(self.tok) - self.pos}"
            )
        try:
            out = np.array(self.tok[self.pos:self.pos + n], dtype=np.float64)
        except ValueError:
            raise FileFormatError(self.path, f"non-numeric value in {what}") from None
        self.pos += n
        return out


def _read_element_ascii(tok: _Tokens, name: str, count: int, props: list) -> dict:
    if all(len(p) == 2 for p in props):
        vals = tok.take(count * len(props), f"element {name!r}").reshape(count, len(props))
        return {p[0]: vals[:, i] for i, p in enumerate(props)}
    out: dict[str, list] = {p[0]: [] for p in props}
    for r in range(count):
        for p in props:
            if len(p) == 2:
                out[p[0]].append(tok.take(1, f"element {name!r} row {r}")[0])
            else:
                n = tok.take(1, f"element {name!r} row {r}")[0]
                if n != int(n) or n < 0:
                    raise FileFormatError(tok.path, f"element {name!r} row {r}: bad list size {n}")
                out[p[0]].append(tok.take(int(n), f"element {name!r} row {r}"))
    return out


def _read_element_binary(
    path: Path, data: bytes, pos: int, name: str, count: int, props: list, bo: str
) -> tuple[dict, int]:
    if all(len(p) == 2 for p in props):
        dt = np.dtype([(f"p{i}", bo + p[1]) for i, p in enumerate(props)])
        need = dt.itemsize * count
        if pos + need > len(data):
            raise FileFormatError(
                path, f"truncated: element {name!r} needs {need} bytes, {len(data) - pos} left"
            )
        arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
        return {p[0]: arr[f"p{i}"] for i, p in enumerate(props)}, pos + need
    # Fast path: one list property whose rows all have the same length as the first.
    if len(props) == 1 and count > 0:
        pname, cdt, idt = props[0]
        cdt_, idt_ = np.dtype(bo + cdt), np.dtype(bo + idt)
        if pos + cdt_.itemsize > len(data):
            raise FileFormatError(path, f"truncated: element {name!r} has no data")
        k = int(np.frombuffer(data, dtype=cdt_, count=1, offset=pos)[0])
        row = np.dtype([("n", cdt_), ("i", idt_, (k,))])
        if k >= 0 and pos + row.itemsize * count <= len(data):
            arr = np.frombuffer(data, dtype=row, count=count, offset=pos)
            if (arr["n"] == k).all():
                return {pname: arr["i"]}, pos + row.itemsize * count
    out: dict[str, list] = {p[0]: [] for p in props}
    for r in range(count):
        for p in props:
            if len(p) == 2:
                dt = np.dtype(bo + p[1])
                if pos + dt.itemsize > len(data):
                    raise FileFormatError(path, f"truncated in element {name!r} row {r}")
                out[p[0]].append(np.frombuffer(data, dtype=dt, count=1, offset=pos)[0])
                pos += dt.itemsize
            else:
                cdt, idt = np.dtype(bo + p[1]), np.dtype(bo + p[2])
                if pos + cdt.itemsize > len(data):
                    raise FileFormatError(path, f"truncated in element {name!r} row {r}")
                n = int(np.frombuffer(data, dtype=cdt, count=1, offset=pos)[0])
                pos += cdt.itemsize
                if n < 0 or pos + n * idt.itemsize > len(data):
                    raise FileFormatError(
                        path, f"truncated or bad list size {n} in element {name!r} row {r}"
                    )
                out[p[0]].append(np.frombuffer(data, dtype=idt, count=n, offset=pos))
                pos += n * idt.itemsize
    return out, pos


def _triangulate_lists(path: Path, lists, n_vertices: int, uv_lists=None):
    if isinstance(lists, np.ndarray) and lists.ndim == 2:
        k = lists.shape[1]
        if k < 3:
            raise FileFormatError(path, f"faces: expected at least 3 corners, got {k}")
        idx = np.array(_fan(k), dtype=np.int64)
        faces = lists[:, idx].reshape(-1, 3).astype(np.int64)
        uvf = None
    else:
        tri: list = []
        for r, poly in enumerate(lists):
            poly = np.asarray(poly)
            if len(poly) < 3:
                raise FileFormatError(
                    path, f"face {r}: expected at least 3 corners, got {len(poly)}"
                )
            tri.extend(poly[list(t)] for t in _fan(len(poly)))
        faces = np.array(tri, dtype=np.float64).reshape(-1, 3)
        if not np.array_equal(faces, np.round(faces)):
            raise FileFormatError(path, "faces: non-integer vertex indices")
        faces = faces.astype(np.int64)
        uvf = None
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise FileFormatError(
            path, f"faces: vertex index range [{faces.min()}, {faces.max()}] outside "
            f"[0, {n_vertices})"
        )
    uv = None
    if uv_lists is not None:
        corners: list = []
        sizes = [len(p) for p in (lists if not isinstance(lists, np.ndarray) else lists)]
        for r, (t, k) in enumerate(zip(uv_lists, sizes, strict=True)):
            t = np.asarray(t, dtype=np.float64)
            if t.size != 2 * k:
                raise FileFormatError(
                    path, f"face {r}: expected {2 * k} texcoord values, got {t.size}"
                )
            t = t.reshape(k, 2)
            corners.extend(t[list(f)] for f in _fan(k))
        uv = np.array(corners, dtype=np.float64).reshape(-1, 2)
        uvf = np.arange(len(uv), dtype=np.int64).reshape(-1, 3)
    return faces, uv, uvf


def read_ply(path: str | os.PathLike[str]) -> Mesh:
    """Read a PLY mesh (see the module docstring)."""
    path = Path(path)
    data = _read_bytes(path)
    fmt, elements, pos = _ply_header(path, data)
    tok = _Tokens(path, data[pos:]) if fmt == "ascii" else None
    bo = "<" if fmt == "binary_little_endian" else ">"
    got: dict[str, dict] = {}
    for name, count, props in elements:
        if tok is not None:
            vals = _read_element_ascii(tok, name, count, props)
        else:
            vals, pos = _read_element_binary(path, data, pos, name, count, props, bo)
        got[name] = vals
    if "vertex" not in got:
        raise FileFormatError(path, "no 'vertex' element")
    vx = got["vertex"]
    vprops = {p[0]: p for p in next(e[2] for e in elements if e[0] == "vertex")}
    missing = [a for a in "xyz" if a not in vx]
    if missing:
        raise FileFormatError(path, f"vertex element lacks properties {missing}")
    vertices = np.stack([np.asarray(vx[a], dtype=np.float64) for a in "xyz"], axis=1)
    colors = None
    if all(c in vx for c in ("red", "green", "blue")):
        c = np.stack([np.asarray(vx[a], dtype=np.float64) for a in ("red", "green", "blue")], 1)
        colors = c / 255.0 if np.dtype(vprops["red"][1]).kind in "iu" else c
    faces = np.zeros((0, 3), dtype=np.int64)
    uv = uv_faces = None
    if "face" in got and got["face"]:
        fe = got["face"]
        key = "vertex_indices" if "vertex_indices" in fe else "vertex_index"
        if key not in fe:
            raise FileFormatError(path, "face element lacks a 'vertex_indices' list")
        faces, uv, uv_faces = _triangulate_lists(
            path, fe[key], len(vertices), fe.get("texcoord")
        )
    if uv is None:
        for su, sv in (("s", "t"), ("u", "v"), ("texture_u", "texture_v")):
            if su in vx and sv in vx:
                uv = np.stack([np.asarray(vx[su], np.float64), np.asarray(vx[sv], np.float64)], 1)
                uv_faces = faces
                break
    return _make_mesh(path, vertices, faces, uv, uv_faces, colors)


def write_ply(mesh: Mesh, path: str | os.PathLike[str], *, double: bool = False) -> Path:
    """Write ``mesh`` as binary little-endian PLY (float32 positions unless ``double``)."""
    path = Path(path)
    fdt = "<f8" if double else "<f4"
    per_vertex_uv = (
        mesh.uv is not None
        and len(mesh.uv) == mesh.n_vertices
        and np.array_equal(mesh.uv_faces, mesh.faces)
    )
    vfields = [("x", fdt), ("y", fdt), ("z", fdt)]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by headrecon (vertex order as in the source)",
        f"element vertex {mesh.n_vertices}",
        *(f"property {'double' if double else 'float'} {a}" for a in "xyz"),
    ]
    if mesh.colors is not None:
        vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += [f"property uchar {c}" for c in ("red", "green", "blue")]
    if per_vertex_uv:
        vfields += [("s", "<f4"), ("t", "<f4")]
        header += ["property float s", "property float t"]
    header += [f"element face {mesh.n_faces}", "property list uchar int vertex_indices"]
    ffields = [("n", "u1"), ("i", "<i4", (3,))]
    if mesh.uv is not None and not per_vertex_uv:
        header.append("property list uchar float texcoord")
        ffields += [("nt", "u1"), ("t", "<f4", (6,))]
    header.append("end_header")
    v = np.empty(mesh.n_vertices, dtype=np.dtype(vfields))
    for i, a in enumerate("xyz"):
        v[a] = mesh.vertices[:, i]
    if mesh.colors is not None:
        c = np.clip(np.round(mesh.colors * 255.0), 0, 255).astype(np.uint8)
        v["red"], v["green"], v["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if per_vertex_uv:
        v["s"], v["t"] = mesh.uv[:, 0], mesh.uv[:, 1]
    f = np.empty(mesh.n_faces, dtype=np.dtype(ffields))
    f["n"] = 3
    if mesh.faces.size and mesh.faces.max() > np.iinfo(np.int32).max:
        raise HeadreconError(f"{path}: too many vertices for int32 PLY indices")
    f["i"] = mesh.faces
    if "nt" in f.dtype.names:
        f["nt"] = 6
        f["t"] = mesh.uv[mesh.uv_faces].reshape(-1, 6)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())
    return path
