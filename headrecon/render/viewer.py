"""Self-contained HTML viewers: ``viewer.html`` beside a reconstruction, ``index.html``
over a batch.

A viewer is one file that any browser opens from ``file://`` without a network: its
WebGL code (``headrecon/data/viewer/viewer.js``: a few hundred lines, no library), the
meshes and the uncertainty inline as base64 little-endian arrays in a
``<script type="application/json" id="headrecon-data">`` block, the photos as ``data:``
URIs (browsers refuse ``fetch()`` and module imports of local files, so nothing is read
beside it). It shows the head shaded or coloured by its per-vertex std (mm; viridis from
the smallest std to the 95th percentile, with its scale bar, and the std under the
cursor read out), with or without the expression, orbit / pan / zoom, and the photo (or
the fit's overlay) beside it. Plain WebGL rather than three.js: three.js r188 ships no
minified build, and its module and core (2.1 MB) would go into every page.

The data block (format version :data:`VIEWER_FORMAT`; :func:`read_viewer_data` decodes it)::

    vertices             (V, 3) float32, mm, model frame (docs/conventions.md), base64
    vertices_expression  (V, 3) float32, the same with the expression, or absent
    faces                (F, 3) uint32, counter-clockwise seen from outside
    std_mm               (V,) float32, or absent
    std_range            [min, 95th percentile] of std_mm, mm: the colour map's ends
    std_clipped          whether larger stds (drawn in the top colour) exist
    images               {"photo": data URI, "overlay": data URI}, each <= 512 px a side

An ``index.html`` (:func:`write_batch_index`) lists a batch's ``manifest.jsonl``: a grid
of the heads (each folder's ``turntable.png``, linking to its ``viewer.html``) and the
inputs that failed, with their errors. It links to the folders' files, so it stays small.

Example:
    >>> from headrecon.render.viewer import write_viewer       # doctest: +SKIP
    >>> write_viewer("out", rec.head, rec.head_expression, rec.std_mm, photo,
    ...              title="photo.jpg")                         # doctest: +SKIP
    PosixPath('out/viewer.html')
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from urllib.parse import quote

import numpy as np

from .._validate import as_array
from ..atomic import atomic_write_text
from ..errors import InvalidInputError, ShapeMismatchError
from ..mesh import Mesh

__all__ = [
    "INDEX_FILE",
    "VIEWER_FILE",
    "VIEWER_FORMAT",
    "batch_index_html",
    "read_viewer_data",
    "viewer_html",
    "write_batch_index",
    "write_viewer",
]

VIEWER_FILE = "viewer.html"
INDEX_FILE = "index.html"
VIEWER_FORMAT = 1
MAX_PHOTO_PX = 512
STD_TOP_PERCENTILE = 95.0  # the colour map's top, of std_mm
_ASSETS = Path(__file__).resolve().parents[1] / "data" / "viewer"
_DATA_OPEN = '<script type="application/json" id="headrecon-data">'


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def _image_uri(image: np.ndarray, name: str, max_px: int) -> str:
    """An (H, W, 3) uint8 RGB image as a JPEG ``data:`` URI, downscaled to ``max_px`` a
    side (never up)."""
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise InvalidInputError(f"{name}: expected an (H, W, 3) uint8 RGB image, got "
                                f"{a.dtype} {a.shape}")
    im = Image.fromarray(a)
    im.thumbnail((max_px, max_px), Image.Resampling.LANCZOS)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=85)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _json_in_script(obj) -> str:
    """JSON that cannot end its ``<script>`` element early."""
    return json.dumps(obj, separators=(",", ":")).replace("<", "\\u003c")


def _asset(name: str) -> str:
    return (_ASSETS / name).read_text(encoding="utf-8")


def _script() -> str:
    js = _asset("viewer.js")
    if "</script" in js.lower():  # would end the inline <script> early
        raise AssertionError("viewer.js: expected no '</script', got one")
    return js


def viewer_html(
    head: Mesh,
    head_expression: Mesh | None = None,
    std_mm: np.ndarray | None = None,
    photo: np.ndarray | None = None,
    *,
    overlay: np.ndarray | None = None,
    title: str = "headrecon",
    facts: Mapping[str, str] | None = None,
    max_photo_px: int = MAX_PHOTO_PX,
) -> str:
    """The viewer page of one reconstruction (see the module docstring).

    Args:
        head: the neutral head, (V, 3) mm, model frame.
        head_expression: the same head with the fitted expression: same V and faces.
        std_mm: (V,) per-vertex std, mm, finite and >= 0.
        photo: (H, W, 3) uint8 RGB input photo; overlay: the fit drawn over it, the same.
        title: the page's heading (the photo's name).
        facts: more ``label: value`` lines for the side panel (model, ear source, ...).
        max_photo_px: the photos' longest side in the page, px (downscaled, never up).

    Returns:
        The HTML text.
    """
    if not isinstance(head, Mesh):
        raise InvalidInputError(f"head: expected a Mesh, got {type(head).__name__}")
    if max_photo_px < 1:
        raise InvalidInputError(f"max_photo_px: expected >= 1, got {max_photo_px}")
    nv = head.n_vertices
    if not head.n_faces:
        raise InvalidInputError("head: expected a mesh with faces, got none")
    if nv >= 2**32:  # pragma: no cover - far beyond any head
        raise InvalidInputError(f"head: expected < 2**32 vertices, got {nv}")
    data: dict = {"format": VIEWER_FORMAT, "title": str(title),
                  "n_vertices": nv, "n_faces": head.n_faces,
                  "vertices": _b64(head.vertices, "<f4"), "faces": _b64(head.faces, "<u4")}
    if head_expression is not None:
        if head_expression.n_vertices != nv or not np.array_equal(head_expression.faces,
                                                                  head.faces):
            raise ShapeMismatchError(
                f"head_expression: expected the head's {nv} vertices and {head.n_faces} "
                f"faces, got {head_expression.n_vertices} vertices and "
                f"{head_expression.n_faces} faces (or other faces)")
        data["vertices_expression"] = _b64(head_expression.vertices, "<f4")
    rows = {"vertices": f"{nv}", "faces": f"{head.n_faces}"}
    if std_mm is not None:
        std = as_array(std_mm, "std_mm", shape=(nv,))
        if std.min() < 0:
            raise InvalidInputError(f"std_mm: expected values >= 0, got {std.min()}")
        data["std_mm"] = _b64(std, "<f4")
        lo, hi = float(std.min()), float(std.max())
        # the colour map's top at the 95th percentile: the neck's cut and the ears' tips
        # would otherwise leave the rest of the head in one colour
        top = float(np.percentile(std, STD_TOP_PERCENTILE))
        data["std_range"] = [lo, top if top > lo else lo + 1.0]
        data["std_clipped"] = hi > top
        rows["std, median"] = f"{np.median(std):.2f} mm"
        rows["std, range"] = f"{lo:.2f} – {hi:.2f} mm"
    rows.update({str(k): str(v) for k, v in (facts or {}).items()})
    images = {k: _image_uri(a, k, max_photo_px)
              for k, a in (("photo", photo), ("overlay", overlay)) if a is not None}
    data["images"] = images
    choices = "".join(
        f'<label><input type="radio" name="photo" value="{k}"{" checked" if i == 0 else ""}>'
        f" {k}</label> " for i, k in enumerate(images))
    photos = (f'    <div class="photos">{choices}</div>\n' if len(images) > 1 else "") + (
        '    <img id="photo" alt="the input photo">' if images else
        '    <img id="photo" alt="" hidden>')
    if len(images) == 1:  # one image: its radio button hidden, still read by the script
        photos = f'    <div hidden>{choices}</div>\n' + photos
    facts_html = "\n".join(f"      <dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd>"
                           for k, v in rows.items())
    from .. import __version__

    values = {"STYLE": _asset("viewer.css"), "SCRIPT": _script(),
              "TITLE": html.escape(str(title)), "VERSION": __version__, "PHOTOS": photos,
              "FACTS": facts_html, "DATA": _json_in_script(data)}
    # one pass over the template: a title holding a marker stays as it is
    return re.sub(r"/\*([A-Z]+)\*/", lambda m: values[m.group(1)], _asset("viewer.html"))


def write_viewer(
    out_dir: str | os.PathLike[str],
    head: Mesh,
    head_expression: Mesh | None = None,
    std_mm: np.ndarray | None = None,
    photo: np.ndarray | None = None,
    *,
    overlay: np.ndarray | None = None,
    title: str = "headrecon",
    facts: Mapping[str, str] | None = None,
    max_photo_px: int = MAX_PHOTO_PX,
) -> Path:
    """Write :func:`viewer_html` to ``out_dir/viewer.html`` atomically; return its path."""
    path = Path(out_dir) / VIEWER_FILE
    atomic_write_text(path, viewer_html(head, head_expression, std_mm, photo,
                                        overlay=overlay, title=title, facts=facts,
                                        max_photo_px=max_photo_px))
    return path


def read_viewer_data(page: str) -> dict:
    """The data block of a viewer page, arrays decoded: ``vertices`` (V, 3) float32,
    ``vertices_expression`` likewise (when present), ``faces`` (F, 3) uint32, ``std_mm``
    (V,) float32 (when present); the other entries as written."""
    start = page.find(_DATA_OPEN)
    end = page.find("</script>", start)
    if start < 0 or end < 0:
        raise InvalidInputError("page: expected a headrecon viewer (its data block), got "
                                "none")
    data = json.loads(page[start + len(_DATA_OPEN):end])
    for key, dtype, width in (("vertices", "<f4", 3), ("vertices_expression", "<f4", 3),
                              ("faces", "<u4", 3), ("std_mm", "<f4", 1)):
        if key in data:
            a = np.frombuffer(base64.b64decode(data[key]), dtype=dtype)
            data[key] = a.reshape(-1, 3) if width == 3 else a
    return data


# ----------------------------------------------------------------------------- batches

_INDEX_CSS = """
body { margin: 0; padding: 16px 20px; font: 14px/1.4 system-ui, sans-serif; color: #222;
       background: #e8eaed; }
h1 { margin: 0 0 4px; font-size: 18px; }
h2 { font-size: 15px; margin: 22px 0 8px; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(420px, 1fr));
        gap: 12px; }
.card { background: #fff; border: 1px solid #ccd; border-radius: 4px; padding: 8px; }
.card a { color: inherit; text-decoration: none; }
.card img { display: block; width: 100%; height: auto; background: #f4f4f4; }
.card .name { font-weight: 600; margin: 4px 0 0; }
.card .meta { color: #667; font-size: 12px; }
table { border-collapse: collapse; background: #fff; }
td, th { border: 1px solid #ccd; padding: 4px 8px; text-align: left; vertical-align: top; }
td.error { font-family: ui-monospace, monospace; font-size: 12px; white-space: pre-wrap; }
"""


def _latest(records: Iterable[Mapping]) -> list[Mapping]:
    """The last record of each input (a manifest holds every run), in first-seen order."""
    last: dict[str, Mapping] = {}
    for r in records:
        last[str(r.get("input"))] = r
    return list(last.values())


def _task_summary(folder: Path) -> dict:
    """The summary a finished folder's task file keeps (a skipped input's record has
    none); empty when unreadable."""
    from ..runner import TASK_FILE

    try:
        summary = json.loads((folder / TASK_FILE).read_text(encoding="utf-8"))["summary"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return summary if isinstance(summary, dict) else {}


def _href(out_dir: Path, folder: Path, name: str) -> str | None:
    """A relative, URL-quoted link to ``folder/name`` from ``out_dir``, when it exists."""
    if not (folder / name).is_file():
        return None
    rel = os.path.relpath(folder / name, out_dir)
    return quote(Path(rel).as_posix())


def batch_index_html(out_dir: str | os.PathLike[str], records: Iterable[Mapping], *,
                     title: str = "headrecon batch") -> str:
    """The index page of a batch (see :func:`write_batch_index`)."""
    out = Path(out_dir)
    latest = _latest(records)
    done = [r for r in latest if r.get("status") in ("ok", "skipped") and r.get("output")]
    failed = [r for r in latest if r.get("status") == "failed"]
    cards = []
    for r in done:
        folder = Path(str(r["output"]))
        if not folder.is_absolute():
            folder = out / folder
        viewer = _href(out, folder, VIEWER_FILE)
        thumb = _href(out, folder, "turntable.png")
        img = (f'<img src="{thumb}" alt="{html.escape(folder.name)} turntable" '
               f'loading="lazy">' if thumb else "<p>(no turntable.png)</p>")
        summary = r.get("summary") or _task_summary(folder)
        secs = (r.get("seconds") or {}).get("task")
        meta = [f"input {Path(str(r['input'])).name}"]
        if summary.get("ear_source"):
            meta.append(f"ears {summary['ear_source']}")
        if isinstance(secs, int | float):
            meta.append(f"{secs:.1f} s")
        if r.get("status") == "skipped":
            meta.append("done in an earlier run")
        body = (f'{img}<p class="name">{html.escape(folder.name)}</p>'
                f'<p class="meta">{html.escape(" · ".join(meta))}</p>')
        linked = f'<a href="{viewer}">{body}</a>' if viewer else body
        cards.append(f'<div class="card">{linked}</div>')
    rows = [f"<tr><td>{html.escape(str(r.get('input')))}</td>"
            f'<td class="error">{html.escape(str(r.get("error") or "unknown error"))}</td></tr>'
            for r in failed]
    parts = [f"<h1>{html.escape(title)}</h1>",
             f"<p>{len(done)} done, {len(failed)} failed; the heads open in 3D "
             f"(viewer.html); the runs are in manifest.jsonl.</p>"]
    if cards:
        parts.append(f'<h2>Heads</h2><div class="grid">{"".join(cards)}</div>')
    if rows:
        parts.append("<h2>Failed</h2><table><tr><th>input</th><th>reason</th></tr>"
                     f"{''.join(rows)}</table>")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_INDEX_CSS}</style>\n</head>\n"
            f"<body>\n{chr(10).join(parts)}\n</body>\n</html>\n")


def write_batch_index(out_dir: str | os.PathLike[str], records: Iterable[Mapping], *,
                      title: str = "headrecon batch") -> Path:
    """Write ``out_dir/index.html`` atomically: the heads of a batch in a grid (each
    folder's ``turntable.png`` linking to its ``viewer.html``) and the failed inputs with
    their errors; return its path.

    Args:
        out_dir: the batch's output folder.
        records: its manifest's records (:func:`headrecon.runner.read_manifest`), oldest
            first; the last record of each input counts (``ok`` and ``skipped`` show the
            folder, ``failed`` the error).
    """
    path = Path(out_dir) / INDEX_FILE
    atomic_write_text(path, batch_index_html(out_dir, records, title=title))
    return path
