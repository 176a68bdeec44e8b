"""The HTML viewers: the page carries its data exactly and needs nothing beside it; a real
headless Chromium draws the head in its colours, the camera where the docstring says; the
batch index shows the heads and the failures of the latest run."""

from __future__ import annotations

import base64
import html
import io
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from headrecon.errors import InvalidInputError, ShapeMismatchError
from headrecon.mesh import Mesh
from headrecon.render.viewer import (
    INDEX_FILE,
    MAX_PHOTO_PX,
    VIEWER_FILE,
    read_viewer_data,
    viewer_html,
    write_batch_index,
    write_viewer,
)
from headrecon.runner import TASK_FILE

from ..conftest import require_program

BACKGROUND = np.array([232, 235, 237])  # the canvas's clear colour (0.91, 0.92, 0.93)
WINDOW = (1000, 700)
# the canvas: right of the 300 px side panel, below the header; the scale bar sits in its
# bottom-right corner, so the pixel checks read a box clear of both
CANVAS_BOX = (slice(90, 600), slice(330, 960))  # rows, columns


def _ellipsoid(rows: int = 40, cols: int = 60, axes=(75.0, 100.0, 90.0)) -> Mesh:
    """A closed head-sized ellipsoid (mm, centred at the origin), faces counter-clockwise
    seen from outside."""
    theta = np.linspace(0, np.pi, rows + 1)[1:-1]           # polar angle from +y
    phi = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], -1)
    v = np.concatenate([[[0, 1, 0]], ring.reshape(-1, 3), [[0, -1, 0]]]) * axes
    idx = 1 + np.arange((rows - 1) * cols).reshape(rows - 1, cols)
    nxt = np.roll(idx, -1, axis=1)
    f = [[0, idx[0, j], nxt[0, j]] for j in range(cols)]
    for i in range(rows - 2):
        for j in range(cols):
            a, b, c, d = idx[i, j], nxt[i, j], idx[i + 1, j], nxt[i + 1, j]
            f += [[a, c, d], [a, d, b]]
    last = len(v) - 1
    f += [[last, nxt[-1, j], idx[-1, j]] for j in range(cols)]
    faces = np.asarray(f, dtype=np.int64)
    # counter-clockwise from outside: each face's normal points away from the centre
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (np.einsum("fi,fi->f", n, tri.mean(1)) > 0).all()
    return Mesh(v, faces)


def _photo(h: int = 600, w: int = 800) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _image(uri: str) -> np.ndarray:
    from PIL import Image

    head, b64 = uri.split(",", 1)
    assert head == "data:image/jpeg;base64"
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))).convert("RGB"))


def test_viewer_page_carries_the_meshes_std_and_photos_exactly(tmp_path):
    head = _ellipsoid()
    smile = head.with_vertices(head.vertices + [0.5, -1.25, 2.0])
    std = np.linspace(1.0, 9.0, head.n_vertices)
    path = write_viewer(tmp_path, head, smile, std, _photo(), overlay=_photo(300, 200),
                        title="me.jpg", facts={"ears": "lifted-right"})
    assert path == tmp_path / VIEWER_FILE
    page = path.read_text(encoding="utf-8")
    data = read_viewer_data(page)
    # float32 round trips: the page holds the float32 nearest each value, no more
    np.testing.assert_array_equal(data["vertices"], head.vertices.astype(np.float32))
    np.testing.assert_array_equal(data["vertices_expression"],
                                  smile.vertices.astype(np.float32))
    np.testing.assert_array_equal(data["faces"], head.faces)
    assert data["faces"].dtype == np.uint32 and data["vertices"].dtype == np.float32
    np.testing.assert_array_equal(data["std_mm"], std.astype(np.float32))
    assert data["n_vertices"] == head.n_vertices and data["n_faces"] == head.n_faces
    # the colour map: from the smallest std to its 95th percentile (larger ones clipped)
    np.testing.assert_allclose(data["std_range"], [1.0, np.percentile(std, 95)])
    assert data["std_clipped"] is True
    # photos downscaled to MAX_PHOTO_PX a side, aspect kept; a small one not enlarged
    assert _image(data["images"]["photo"]).shape == (384, MAX_PHOTO_PX, 3)
    assert _image(data["images"]["overlay"]).shape == (300, 200, 3)
    assert "<dt>ears</dt><dd>lifted-right</dd>" in page and "<h1>me.jpg</h1>" in page
    # offline: nothing is loaded from anywhere (no URL, no fetch, no module import)
    assert "://" not in page and "fetch(" not in page and "import " not in page


def test_viewer_page_without_expression_std_or_photo_still_draws_a_head(tmp_path):
    head = _ellipsoid(8, 10)
    data = read_viewer_data(viewer_html(head))
    assert set(data) >= {"vertices", "faces"}
    assert not {"vertices_expression", "std_mm", "std_range"} & set(data)
    assert data["images"] == {}


def test_viewer_title_cannot_break_the_page():
    head = _ellipsoid(8, 10)
    title = "</script><b>x</b> /*DATA*/ & more"
    page = viewer_html(head, title=title)
    assert page.count("</script>") == 2  # the data block's and the script's own
    assert "<b>x</b>" not in page and "/*DATA*/" in page
    assert read_viewer_data(page)["title"] == title


def test_viewer_refuses_mismatched_meshes_and_bad_values():
    head = _ellipsoid(8, 10)
    other = _ellipsoid(9, 10)
    with pytest.raises(ShapeMismatchError, match="head_expression"):
        viewer_html(head, other)
    flipped = Mesh(head.vertices, head.faces[:, ::-1])
    with pytest.raises(ShapeMismatchError, match="other faces"):
        viewer_html(head, flipped)
    with pytest.raises(ShapeMismatchError, match="std_mm"):
        viewer_html(head, std_mm=np.ones(head.n_vertices + 1))
    with pytest.raises(InvalidInputError, match=">= 0"):
        viewer_html(head, std_mm=-np.ones(head.n_vertices))
    with pytest.raises(InvalidInputError, match="uint8"):
        viewer_html(head, photo=np.zeros((10, 10, 3)))
    with pytest.raises(InvalidInputError, match="Mesh"):
        viewer_html(head.vertices)
    with pytest.raises(InvalidInputError, match="faces"):
        viewer_html(Mesh(head.vertices, np.zeros((0, 3), np.int64)))


# ----------------------------------------------------------------------------- Chromium


def screenshot(page: Path, png: Path, fragment: str = "") -> np.ndarray:
    """``page`` opened from ``file://`` in headless Chromium (SwiftShader's software
    WebGL, no GPU), as an (H, W, 3) uint8 screenshot of a 1000x700 window."""
    from PIL import Image

    browser = require_program("chromium", "chromium-browser", "google-chrome",
                              why="the viewer test opens viewer.html in a real browser")
    # --no-sandbox: root (a container) cannot start the sandbox; the page is our own
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--hide-scrollbars", "--no-first-run",
           f"--user-data-dir={png.parent / 'chromium-profile'}",
           "--virtual-time-budget=5000", f"--screenshot={png}",
           f"--window-size={WINDOW[0]},{WINDOW[1]}", page.resolve().as_uri() + fragment]
    png.unlink(missing_ok=True)
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0 and png.exists(), run.stderr[-2000:]
    return np.asarray(Image.open(png).convert("RGB"))


def _drawn(shot: np.ndarray) -> np.ndarray:
    """(h, w) bool: pixels of the canvas box that are not the clear colour."""
    box = shot[CANVAS_BOX].astype(int)
    return np.abs(box - BACKGROUND).max(-1) > 12


def _viridis_ends(shot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) bool masks of the canvas box: the colour map's low end (dark purple,
    viridis(0) = (68, 1, 84), shaded) and its high end (yellow, (253, 231, 37))."""
    r, g, b = np.moveaxis(shot[CANVAS_BOX].astype(int), -1, 0)
    low = (b > r) & (r > g + 20) & (g < 60)
    high = (r > 150) & (g > 130) & (b < 90)
    return low, high


def test_chromium_draws_the_head_in_its_uncertainty_colours_face_on(tmp_path):
    """At yaw = pitch = 0 the viewer looks at the face (+z): the subject's left (+x) on the
    image's right, so a std growing with x is purple on the left, yellow on the right;
    the shading view draws the same head in skin colour, without the map's ends; the
    expression (here the head moved 40 mm to its left) replaces the neutral head."""
    head = _ellipsoid()
    moved = head.with_vertices(head.vertices + [40.0, 0.0, 0.0])
    std = head.vertices[:, 0] - head.vertices[:, 0].min()       # 0 at the right ear
    page = write_viewer(tmp_path, head, moved, std, _photo(), title="ellipsoid")
    shot = screenshot(page, tmp_path / "shot.png", "#yaw=0&pitch=0")
    drawn = _drawn(shot)
    # the ellipsoid's outline fills 2/3 of the canvas height: about a third of the box
    assert 0.2 < drawn.mean() < 0.6, drawn.mean()
    low, high = _viridis_ends(shot)
    half = drawn.shape[1] // 2
    assert low[:, :half].sum() > 2000 and high[:, half:].sum() > 2000, (low.sum(), high.sum())
    assert low[:, half:].sum() < 50 and high[:, :half].sum() < 50
    # the photo beside it, downscaled
    assert np.abs(shot[100:350, 15:285].astype(int) - BACKGROUND).max(-1).mean() > 0.5

    shading = screenshot(page, tmp_path / "shading.png", "#view=shading&yaw=0&pitch=0")
    assert _drawn(shading).mean() == pytest.approx(drawn.mean(), abs=0.02)
    low, high = _viridis_ends(shading)
    assert low.sum() < 50 and high.sum() < 50
    r, g, b = np.moveaxis(shading[CANVAS_BOX][_drawn(shading)].astype(int), -1, 0)
    assert np.mean((r > g) & (g > b)) > 0.9  # skin: red over green over blue

    expression = screenshot(page, tmp_path / "expression.png",
                            "#view=shading&expression=1&yaw=0&pitch=0")
    # the framing is the neutral head's: 40 mm at about 1.9 px/mm (the canvas's 638 px
    # over 2 tan(15°) times the camera's 625 mm distance)
    shift = np.nonzero(_drawn(expression))[1].mean() - np.nonzero(_drawn(shading))[1].mean()
    assert 60 < shift < 95, shift


def test_chromium_reads_out_the_std_of_the_front_surface_under_a_point(tmp_path):
    """``headrecon.probe(x, y)`` (the cursor's read-out) names the vertex nearest the
    camera under a canvas point: with std growing towards the face (+z), the canvas's
    centre of a face-on ellipsoid reads the face's tip (180 mm), not its back (0 mm);
    a point beside the head reads nothing."""
    browser = require_program("chromium", "chromium-browser", "google-chrome",
                              why="the viewer test opens viewer.html in a real browser")
    head = _ellipsoid()
    std = head.vertices[:, 2] - head.vertices[:, 2].min()
    page = viewer_html(head, std_mm=std)
    # a script of the test's own, run after the viewer's: its answers into the DOM
    probe = ("<script>const c = document.getElementById('view'); document.body.dataset.probe ="
             " JSON.stringify([headrecon.probe(c.clientWidth / 2, c.clientHeight / 2),"
             " headrecon.probe(5, 5)]);</script>")
    path = tmp_path / "probe.html"
    path.write_text(page.replace("</body>", probe + "\n</body>"), encoding="utf-8")
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--no-first-run",
           f"--user-data-dir={tmp_path / 'chromium-profile'}", "--virtual-time-budget=5000",
           f"--window-size={WINDOW[0]},{WINDOW[1]}", "--dump-dom",
           path.as_uri() + "#yaw=0&pitch=0"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr[-2000:]
    found = re.search(r'data-probe="([^"]*)"', run.stdout)
    assert found, run.stdout[-500:]
    centre, beside = json.loads(html.unescape(found.group(1)))
    tip = int(np.argmax(std))
    assert beside is None
    # within 6 px (about 3 mm) of the tip: its neighbours on the 40 x 60 grid
    assert centre["std_mm"] > 170 and np.linalg.norm(
        head.vertices[centre["vertex"]] - head.vertices[tip]) < 10


# ----------------------------------------------------------------------------- index


def _record(tmp_path, name, status, error=None):
    folder = tmp_path / name
    return {"input": f"/photos/{name}.jpg", "status": status,
            "output": str(folder) if status != "failed" else None, "error": error,
            "seconds": {"task": 2.5} if status == "ok" else {},
            "summary": {"ear_source": "lifted-right"} if status == "ok" else None}


def test_batch_index_shows_the_latest_run_of_each_input(tmp_path):
    for name in ("ann", "bo b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / VIEWER_FILE).write_text("<html></html>")
        (tmp_path / name / "turntable.png").write_bytes(b"png")
    # a skipped input's record has no summary: its folder's task file has
    (tmp_path / "ann" / TASK_FILE).write_text(json.dumps({"summary": {"ear_source": "model"}}))
    records = [_record(tmp_path, "ann", "ok"),
               _record(tmp_path, "bo b", "failed", "FileFormatError: <corrupt> & cut"),
               _record(tmp_path, "cy", "failed", "InvalidInputError: expected a face"),
               _record(tmp_path, "bo b", "ok"),        # a rerun that worked
               _record(tmp_path, "ann", "skipped")]    # done before: still shown
    path = write_batch_index(tmp_path, json.loads(json.dumps(records)))
    assert path == tmp_path / INDEX_FILE
    page = path.read_text(encoding="utf-8")
    assert '<a href="ann/viewer.html">' in page and '<a href="bo%20b/viewer.html">' in page
    assert 'src="ann/turntable.png"' in page and "done in an earlier run" in page
    assert "ears model" in page and "ears lifted-right" in page  # ann's, bo b's
    assert "/photos/cy.jpg" in page and "expected a face" in page
    assert "corrupt" not in page  # bo b's failure was superseded by its rerun
    assert "2 done, 1 failed" in page and "://" not in page


def test_batch_index_escapes_errors_and_skips_missing_files(tmp_path):
    (tmp_path / "ann").mkdir()  # a folder without viewer.html or turntable.png
    page = write_batch_index(tmp_path, [
        _record(tmp_path, "ann", "ok"),
        _record(tmp_path, "x", "failed", "ValueError: <script>alert(1)</script>")]
    ).read_text()
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert "ann/viewer.html" not in page and "(no turntable.png)" in page
