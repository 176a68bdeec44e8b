"""Offscreen rendering throughput: frames per second for a 26,719-vertex head at 640×480.

The head is ICT-FaceKit's neutral mesh when it can be found (``$HEADRECON_TEST_CACHE`` or
``.cache/tests`` unpacked by the test fixtures, or ``../shared/data/ict-facekit``), else a
latitude-longitude sphere of about the same vertex count; the first line says which.

    .venv/bin/python -m benchmarks render [--frames 30]

Prints ``render fps (V vertices, 640x480): X`` for the same mesh re-rendered at changing
yaws (the turntable case), then the same with a new vertex set each frame (the
``headrecon render`` case: buffers re-uploaded), then with 3× supersampling, then the median
``visible_points`` share of a frame. The time to build the synthetic default belongs to
``headrecon.synthetic`` (``--synthetic`` is accepted once that module exists).
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from headrecon.camera import Camera, distance_to_fit
from headrecon.mesh import Mesh

REPO = Path(__file__).resolve().parents[1]


def _read_obj(path: Path) -> Mesh:
    """An ICT OBJ (cm) as a mesh in mm, vertex order kept (headrecon.io.read_mesh)."""
    from headrecon.io import read_mesh

    m = read_mesh(path)
    return Mesh(m.vertices * 10.0, m.faces)


def load_head() -> tuple[Mesh, str]:
    cache = Path(os.environ.get("HEADRECON_TEST_CACHE", REPO / ".cache" / "tests"))
    obj = cache / "ict-facekit" / "FaceXModel" / "generic_neutral_mesh.obj"
    if obj.exists():
        return _read_obj(obj), f"ICT-FaceKit neutral ({obj})"
    archive = REPO.parent / "shared" / "data" / "ict-facekit" / "FaceXModel.tar.xz"
    if archive.exists():
        with tempfile.TemporaryDirectory() as tmp, tarfile.open(archive) as tar:
            member = tar.getmember("FaceXModel/generic_neutral_mesh.obj")
            tar.extract(member, tmp, filter="data")
            return _read_obj(Path(tmp) / member.name), f"ICT-FaceKit neutral ({archive})"
    n_lat, n_lon = 164, 164  # (n_lat - 1) * n_lon + 2 = 26,734 vertices
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 1, 0]], v, [[0, -1, 0]]]) * np.array([75.0, 110.0, 95.0])
    faces = []
    ring = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append([0, ring(0, j), ring(0, j + 1)])
        faces.append([len(v) - 1, ring(n_lat - 2, j + 1), ring(n_lat - 2, j)])
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces += [[a, c, b], [b, c, d]]
    return Mesh(v, np.asarray(faces)), "lat-long ellipsoid (ICT-FaceKit not found)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--synthetic", action="store_true",
                    help="also time building the synthetic default (needs headrecon.synthetic)")
    args = ap.parse_args()
    from headrecon.render import Renderer, visible_points

    mesh, what = load_head()
    w, h = 640, 480
    print(f"head: {what}; PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM', '(auto)')}")
    centre = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2
    radius = float(np.linalg.norm(mesh.vertices - centre, axis=1).max())
    f = 1.5 * w
    dist = distance_to_fit(radius, f, h, 0.85)
    yaws = np.linspace(-20, 20, args.frames)
    cams = [Camera.orbit(y, 0.0, dist, centre, f, w, h) for y in yaws]
    v = mesh.n_vertices

    def timed(r: Renderer, meshes) -> float:
        r.render(meshes[0], cams[0])  # warm-up: shader compilation, buffer upload
        t0 = time.perf_counter()
        for m, c in zip(meshes, cams, strict=True):
            r.render(m, c)
        return len(cams) / (time.perf_counter() - t0)

    with Renderer(w, h) as r:
        same = [mesh] * len(cams)
        print(f"render fps ({v} vertices, {w}x{h}): {timed(r, same):.1f}")
        rng = np.random.default_rng(0)
        fresh = [mesh.with_vertices(mesh.vertices + rng.normal(0, 0.1, mesh.vertices.shape))
                 for _ in cams]
        print(f"render fps, new vertices every frame ({v} vertices, {w}x{h}): "
              f"{timed(r, fresh):.1f}")
        res = r.render(mesh, cams[0])
        t0 = time.perf_counter()
        for _ in range(10):
            visible_points(mesh.vertices, mesh.vertex_normals, cams[0], res.depth_mm)
        t_vis = (time.perf_counter() - t0) / 10
        t0 = time.perf_counter()
        for _ in range(10):
            r.render(mesh, cams[0])
        t_frame = (time.perf_counter() - t0) / 10
        print(f"vertex visibility share of a frame: {t_vis / t_frame:.2f} "
              f"({1000 * t_vis:.1f} ms of {1000 * t_frame:.1f} ms)")
    with Renderer(w, h, supersample=3) as r:
        print(f"render fps, supersample 3 ({v} vertices, {w}x{h}): {timed(r, same):.1f}")
    if args.synthetic:
        try:
            import headrecon.synthetic  # noqa: F401
        except ImportError:
            print("synthetic default: headrecon.synthetic not available in this checkout")
        else:
            # MARK: the synthetic helper's build-time measurement goes here.
            print("synthetic default: timed by the synthetic module's own benchmark")


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("render", main))
