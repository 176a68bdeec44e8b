"""Peak memory and time of ``headrecon models build`` over 2,000 ICT-size meshes (issue 17).

The meshes: 26,719 vertices each. With ``../shared/data`` present, samples of the
ICT-FaceKit identity model (its 100 modes, standard-normal coefficients; the data are not
committed, see ``data/README.md``); without it (or with ``--synthetic``), samples of a
synthetic 77 x 347-vertex ellipsoid grid with 60 smooth random modes. Each sample gets a
random pose (rotation ~10 deg, translation ~20 mm) and 0.2 mm of per-vertex noise (as a
registration leaves), and is written as binary PLY to a temporary folder under
``.cache/`` that is deleted afterwards.

Measured, each build in its own ``python -m headrecon models build`` process: wall time
and the process's peak resident set (``ru_maxrss`` from ``os.wait4``, so each child is
measured alone):

* the streaming build (the CLI's default) of all N meshes, every component kept;
* for comparison, the in-memory build (``--in-memory``, the pre-streaming path) and the
  streaming build of the first ``--subset`` meshes, and how far apart their models are
  (mean, eigenvalues, principal subspace, components up to sign).

Run: ``.venv/bin/python benchmarks/build_scale.py [--n 2000] [--subset 125,250]
[--batch-size 64] [--block-size 512] [--synthetic]``. Prints ``peak memory MB: X`` for the
streaming build of the N meshes (target <= 4,000) and its time.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _data

REPO = _data.REPO
N_VERTICES = 26_719
GRID = (77, 347)  # 77 * 347 = 26,719


def _rotation(rng: np.random.Generator, sd_deg: float) -> np.ndarray:
    w = rng.normal(size=3) * np.deg2rad(sd_deg)
    th = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def _synthetic(rng: np.random.Generator):
    """(mean (V, 3), scaled basis (3V, 60), faces): an ellipsoid grid with smooth modes."""
    rows, cols = GRID
    th, ph = np.meshgrid(np.linspace(0.15, np.pi - 0.15, rows),
                         np.linspace(0, 2 * np.pi, cols, endpoint=False), indexing="ij")
    dirs = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    dirs = dirs.reshape(-1, 3)
    mean = dirs * np.array([80.0, 95.0, 110.0])
    modes = []
    for k in range(60):  # radial Gaussian bumps, sd decaying from 6 mm
        centres = rng.normal(size=(3, 3))
        centres /= np.linalg.norm(centres, axis=1, keepdims=True)
        width = rng.uniform(0.3, 0.8)
        amp = (dirs @ centres.T - 1.0) / width**2
        field = np.exp(amp).sum(1) * rng.choice([-1.0, 1.0])
        field /= np.abs(field).max()
        modes.append((dirs * field[:, None] * 6.0 / (1 + 0.15 * k)).ravel())
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :], np.roll(idx, -1, axis=1)[:-1, :]
    c, d = idx[1:, :], np.roll(idx, -1, axis=1)[1:, :]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                            np.stack([b, c, d], -1).reshape(-1, 3)])
    return mean, np.stack(modes, 1), faces


def make_meshes(folder: Path, n: int, synthetic: bool, seed: int = 0) -> str:
    """Write ``n`` posed, noisy samples as binary PLY; returns what they were made from."""
    from headrecon import Mesh
    from headrecon.io import write_mesh

    rng = np.random.default_rng(seed)
    ict = None if synthetic else _data.ict_model()
    if ict is not None:
        mean, basis, faces = ict.shape.mean, ict.shape.scaled_basis, ict.faces
        what = (f"ICT-FaceKit identity samples ({ict.shape.n_components} modes, "
                f"{ict.n_vertices} vertices)")
    else:
        mean, basis, faces = _synthetic(rng)
        what = f"a synthetic {GRID[0]}x{GRID[1]} ellipsoid grid (60 modes)"
    if len(mean) != N_VERTICES:
        raise SystemExit(f"expected {N_VERTICES} vertices, got {len(mean)}")
    for i in range(n):
        x = mean + (basis @ rng.standard_normal(basis.shape[1])).reshape(-1, 3)
        x = x @ _rotation(rng, 10.0).T + rng.normal(size=3) * 20.0
        x += rng.normal(scale=0.2, size=x.shape)
        write_mesh(Mesh(x, faces), folder / f"m{i:05d}.ply")
    return what


def run_build(inputs: list[str], out: Path, extra: list[str]) -> dict:
    """``headrecon models build`` in a child process: seconds and its own peak RSS."""
    cmd = [sys.executable, "-m", "headrecon", "models", "build", *inputs, "-o", str(out),
           *extra]
    # Output to files, not pipes: nobody reads a pipe while waiting, and the progress bars
    # would fill it.
    with tempfile.TemporaryFile() as out_f, tempfile.TemporaryFile() as err_f:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out_f, stderr=err_f)
        # wait4 gives this child's own rusage (RUSAGE_CHILDREN would be the max over all).
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        out_f.seek(0)
        err_f.seek(0)
        stdout, stderr = out_f.read().decode(), err_f.read().decode(errors="replace")
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd[:6])} ... failed:\n{stderr[-3000:]}")
    return {"seconds": seconds, "peak_mb": usage.ru_maxrss / 1024.0,
            "stdout": stdout.strip()}


def compare(a_path: Path, b_path: Path, top: int = 50) -> dict:
    """How far apart two models of the same meshes are."""
    from scipy.linalg import subspace_angles

    from headrecon.io import load_model

    a, b = load_model(a_path).shape, load_model(b_path).shape
    k = min(top, a.n_components, b.n_components)
    dots = np.abs((a.basis[:, :k] * b.basis[:, :k]).sum(0))
    return {
        "components": (a.n_components, b.n_components),
        "mean_mm": float(np.abs(a.mean - b.mean).max()),
        "eig_rel": float(np.abs(b.variances / a.variances - 1).max())
        if a.n_components == b.n_components else float("nan"),
        "top": k,
        "sin_angle": float(np.sin(subspace_angles(a.basis[:, :k], b.basis[:, :k])).max()),
        "dot": float(np.abs(1 - dots).max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="meshes (default 2000)")
    ap.add_argument("--subset", default="125,250",
                    help="comma-separated sizes of the in-memory comparison (default 125,250)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--block-size", type=int, default=512)
    ap.add_argument("--synthetic", action="store_true",
                    help="the synthetic mesh even when ICT-FaceKit is present")
    args = ap.parse_args()
    subsets = [int(s) for s in args.subset.split(",") if s]
    cache = REPO / ".cache"
    cache.mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="build_scale-", dir=cache))
    flags = ["--batch-size", str(args.batch_size), "--block-size", str(args.block_size)]
    try:
        meshes = work / "meshes"
        meshes.mkdir()
        t0 = time.perf_counter()
        what = make_meshes(meshes, args.n, args.synthetic)
        size = sum(p.stat().st_size for p in meshes.iterdir()) / 2**20
        print(f"meshes: {args.n} x {N_VERTICES} vertices from {what}; random pose, 0.2 mm "
              f"noise; binary PLY ({size:.0f} MB) written in {time.perf_counter() - t0:.0f} s")
        print(f"machine: {os.cpu_count()} cores (shared), load average "
              f"{os.getloadavg()[0]:.1f}; OPENBLAS_NUM_THREADS="
              f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
        paths = sorted(str(p) for p in meshes.iterdir())
        for m in subsets:
            mem = run_build(paths[:m], work / f"mem{m}.npz", ["--in-memory"])
            st = run_build(paths[:m], work / f"stream{m}.npz", flags)
            c = compare(work / f"mem{m}.npz", work / f"stream{m}.npz")
            print(f"{m} meshes: in-memory build {mem['seconds']:.1f} s, peak {mem['peak_mb']:.0f}"
                  f" MB; streaming build {st['seconds']:.1f} s, peak {st['peak_mb']:.0f} MB")
            print(f"  streaming vs in-memory: components {c['components'][1]} vs "
                  f"{c['components'][0]}, mean max |diff| {c['mean_mm']:.2e} mm, eigenvalues "
                  f"max rel diff {c['eig_rel']:.2e}, first {c['top']} components: max sin "
                  f"subspace angle {c['sin_angle']:.2e}, max 1-|cos| {c['dot']:.2e}")
            for name in (f"mem{m}.npz", f"stream{m}.npz"):
                (work / name).unlink()
        full = run_build([str(meshes)], work / "full.npz", flags)
        print(f"streaming build of {args.n} meshes (batch {args.batch_size}, block "
              f"{args.block_size}): {full['stdout'].splitlines()[-1]}")
        print(f"time s: {full['seconds']:.0f}")
        print(f"peak memory MB: {full['peak_mb']:.0f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("build_scale", main))
