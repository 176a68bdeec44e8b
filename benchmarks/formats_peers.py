"""eos .bin files through eos-py 1.5.0 itself: headrecon -> eos-py and eos-py -> headrecon.

For each model (default: the embedded ``synthetic-head``, plus the Surrey Face Model 3448
with its blendshapes when ``../shared/data/sfm`` is there):

1. **headrecon writes, eos-py reads**: ``headrecon.io.save_eos`` writes the model;
   eos-py's ``eos.morphablemodel.load_model`` loads it in a throw-away venv; the mean,
   orthonormal basis, eigenvalues, triangles, blendshapes, landmark definitions and
   texture coordinates eos-py returns are compared with the model's float32 values
   (eos stores float32: the expected difference is 0) and with the float64 model (the
   float32 rounding), and eos's own ``draw_sample(c)`` with headrecon's
   ``instance(c)`` for random standard-normal ``c``.
2. **eos-py writes, headrecon reads**: eos-py builds the same model with its
   constructors and ``save_model``; headrecon's ``load_sfm`` reads that file and its
   values are compared the same way; the two writers' files are also compared byte for
   byte.
3. **the file eos ships** (``sfm_shape_3448.bin``, when present): read by both.

The venv is ``.cache/envs/eos-py-1.5.0`` (``benchmarks/_envs.py``; created on first use,
needs PyPI), or ``--eos-python``.

Run: ``.venv/bin/python benchmarks/formats_peers.py [--models synthetic-head,sfm]
[--json OUT.json]``. Prints a Markdown table; ``--json`` also writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import _envs

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
RUNNER = Path(__file__).resolve().parent / "_eos_formats_runner.py"
EOS_ENV = ("eos-py-1.5.0", ["eos-py==1.5.0", "numpy"])


def _max_abs(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise AssertionError(f"shapes differ: {a.shape} vs {b.shape}")
    return float(np.abs(a - b).max(initial=0.0))


def _load_model(name: str):
    from headrecon.io import load_sfm
    from headrecon.io.resolve import resolve_model

    if name == "sfm":
        return load_sfm(SHARED / "sfm")
    return resolve_model(name)


def _expected(model):
    """What eos should hold for ``model``: float32 arrays, eos uv convention."""
    from headrecon.io.eos import eos_from_model

    return eos_from_model(model)


def _compare(model, got: dict, meta: dict, coeffs: np.ndarray) -> dict:
    """Figures for eos-py's view ``got`` of ``model``."""
    e = _expected(model)
    s = model.shape
    r = {
        "mean_vs_float32": _max_abs(got["mean"], e.shape.mean),
        "basis_vs_float32": _max_abs(got["basis"], e.shape.basis),
        "eigenvalues_vs_float32": _max_abs(got["eigenvalues"], e.shape.eigenvalues),
        "mean_vs_float64_mm": _max_abs(got["mean"], s.mean.reshape(-1)),
        "basis_vs_float64": _max_abs(got["basis"], s.basis),
        "eigenvalues_vs_float64_rel": float(np.abs(got["eigenvalues"] - s.variances).max()
                                            / s.variances.max()),
        "triangles_equal": bool(np.array_equal(got["triangles"], s.faces)),
        "instance_vs_headrecon_mm": _max_abs(
            got["samples"], np.stack([s.instance(c).reshape(-1) for c in coeffs])),
    }
    names = meta.get("expression_names", [])
    if model.expressions is not None:
        r["expression_names_equal"] = list(names) == list(model.expression_names)
        r["expressions_vs_float32"] = _max_abs(
            got["expressions"], e.expression.offsets.reshape(len(names), -1))
    want_lm = e.landmark_definitions or {}
    r["landmarks_equal"] = dict(meta.get("landmarks") or {}) == want_lm
    r["landmarks_written"] = len(want_lm)
    if model.uv is not None:
        r["texcoords_vs_headrecon"] = _max_abs(got["texture_coordinates"],
                                               e.texture_coordinates)
    return r


def _run(py: Path, *args) -> None:
    p = subprocess.run([str(py), str(RUNNER), *map(str, args)], capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"eos-py runner {args[0]} failed: {p.stderr.strip()[-1500:]}")


def _npz(path: Path) -> tuple[dict, dict]:
    with np.load(path) as d:
        got = {k: d[k] for k in d.files if k != "meta.json"}
        meta = json.loads(bytes(d["meta.json"]).decode())
    return got, meta


def headrecon_to_eos(py: Path, model, tmp: Path, coeffs: np.ndarray) -> dict:
    from headrecon.io import save_eos

    f = save_eos(model, tmp / "headrecon.bin")
    np.save(tmp / "c.npy", coeffs)
    _run(py, "load", f, tmp / "c.npy", tmp / "eos_view.npz")
    got, meta = _npz(tmp / "eos_view.npz")
    return _compare(model, got, meta, coeffs)


def eos_to_headrecon(py: Path, model, tmp: Path) -> dict:
    from headrecon.io import load_sfm

    e = _expected(model)
    arrays = {"mean": e.shape.mean, "basis": e.shape.basis, "eigenvalues": e.shape.eigenvalues,
              "triangles": e.shape.triangles}
    meta: dict = {"landmarks": e.landmark_definitions}
    if model.expressions is not None:
        arrays["expressions"] = e.expression.offsets.reshape(e.expression.n_expressions, -1)
        meta["expression_names"] = list(e.expression.names)
    if model.uv is not None:
        arrays["texture_coordinates"] = e.texture_coordinates
    arrays["meta.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp / "arrays.npz", **arrays)
    _run(py, "save", tmp / "arrays.npz", tmp / "eos.bin")
    back = load_sfm(tmp / "eos.bin")
    r = {
        "mean_vs_float32": _max_abs(back.shape.mean.reshape(-1), e.shape.mean),
        "basis_vs_float32": _max_abs(back.shape.basis, e.shape.basis),
        "eigenvalues_vs_float32": _max_abs(back.shape.variances, e.shape.eigenvalues),
        "triangles_equal": bool(np.array_equal(back.faces, model.faces)),
        "basis_reorthonormalized": back.info.extra["basis_reorthonormalized"],
        "eos_class_version": back.info.extra["eos_class_version"],
    }
    if model.expressions is not None:
        r["expressions_vs_float32"] = _max_abs(back.expressions.offsets, e.expression.offsets)
        r["expression_names_equal"] = back.expression_names == model.expression_names
    if e.landmark_definitions:
        ids = dict(zip(back.landmarks.names, back.landmarks.vertex_ids().tolist(), strict=True))
        r["landmarks_equal"] = ids == e.landmark_definitions
    if model.uv is not None:
        r["texcoords_vs_model"] = _max_abs(back.uv, model.uv)
    ours = tmp / "headrecon.bin"
    if ours.exists():
        theirs = (tmp / "eos.bin").read_bytes()
        r["bytes_identical_to_headrecon_writer"] = ours.read_bytes() == theirs
        r["fields_identical_to_headrecon_writer"] = _same_fields(ours, tmp / "eos.bin")
    return r


def _same_fields(a: Path, b: Path) -> bool:
    """Both files parse to the same values (eos writes its landmark map in hash order)."""
    from headrecon.io import read_eos_model

    x, y = read_eos_model(a), read_eos_model(b)

    def arrays(m):
        out = [m.version, m.shape.mean, m.shape.basis, m.shape.eigenvalues, m.shape.triangles,
               m.color.mean, m.texture_coordinates, m.texture_triangles]
        if m.expression is not None:
            out += [m.expression.names, m.expression.offsets]
        return out

    same = all(np.array_equal(np.asarray(p), np.asarray(q))
               for p, q in zip(arrays(x), arrays(y), strict=True))
    return same and x.landmark_definitions == y.landmark_definitions


def make_test_data(py: Path, folder: Path) -> Path:
    """A small eos-py-written model (seeded random values, 12 vertices, 4 components, 2
    blendshapes, 3 landmarks, per-vertex uv) for tests/io: ``eos_py_1.5.0_small.bin`` and
    the arrays it was made from, ``eos_py_1.5.0_small.npz``."""
    rng = np.random.default_rng(19)
    n, k = 12, 4
    q, _ = np.linalg.qr(rng.standard_normal((3 * n, k)))
    arrays = {"mean": (rng.standard_normal(3 * n) * 40).astype(np.float32),
              "basis": q.astype(np.float32),
              "eigenvalues": np.array([16.0, 9.0, 4.0, 1.0], np.float32),
              "triangles": np.array([[i, i + 1, i + 2] for i in range(n - 2)], np.int32),
              "expressions": (rng.standard_normal((2, 3 * n)) * 2).astype(np.float32),
              "texture_coordinates": rng.uniform(size=(n, 2))}
    meta = {"expression_names": ["smile", "jaw_open"],
            "landmarks": {"nose_tip": 3, "chin": 7, "eye.right.outer_corner": 10}}
    folder.mkdir(parents=True, exist_ok=True)
    src = folder / "eos_py_1.5.0_small.npz"
    np.savez(src, **arrays, **{"meta.json": np.frombuffer(json.dumps(meta).encode(), np.uint8)})
    _run(py, "save", src, folder / "eos_py_1.5.0_small.bin")
    return folder / "eos_py_1.5.0_small.bin"


def shipped_sfm(py: Path, tmp: Path, coeffs: np.ndarray) -> dict | None:
    from headrecon.io import load_sfm

    f = SHARED / "sfm" / "sfm_shape_3448.bin"
    if not f.is_file():
        return None
    model = load_sfm(f)
    np.save(tmp / "c.npy", coeffs)
    _run(py, "load", f, tmp / "c.npy", tmp / "shipped.npz")
    got, _ = _npz(tmp / "shipped.npz")
    s = model.shape
    return {
        "mean_mm": _max_abs(got["mean"], s.mean.reshape(-1)),
        "basis": _max_abs(got["basis"], s.basis),
        "eigenvalues": _max_abs(got["eigenvalues"], s.variances),
        "triangles_equal": bool(np.array_equal(got["triangles"], s.faces)),
        "instance_mm": _max_abs(got["samples"],
                                np.stack([s.instance(c).reshape(-1) for c in coeffs])),
        "eos_class_version": model.info.extra["eos_class_version"],
    }


def statismo_non_orthonormal(tmp: Path, seed: int = 1234) -> dict:
    """No statismo/scalismo runs here: a file laid out as scalismo's writeStatismoPDM writes
    it (version 0.9, float32, 1,400 points, 50 components, a basis far from orthonormal),
    imported; its covariance against the file's (float64 from the stored float32), then
    after writing it back as float32 statismo and reading again."""
    import h5py

    from headrecon.io import load_statismo, save_statismo

    rng = np.random.default_rng(seed)
    nx, ny = 35, 40
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    pts = np.stack([x.ravel() * 3, y.ravel() * 3, np.sin(x.ravel() / 4) * 10], axis=1)
    faces = np.array([f for j in range(ny - 1) for i in range(nx - 1)
                      for a in [j * nx + i] for f in ([a, a + 1, a + nx],
                                                      [a + 1, a + nx + 1, a + nx])])
    q, _ = np.linalg.qr(rng.normal(size=(3 * len(pts), 50)))
    lam = np.geomspace(1500.0, 0.5, 50)
    basis = q @ (np.diag(np.sqrt(lam)) + 0.3 * rng.normal(size=(50, 50)))
    p = tmp / "scalismo_like.h5"
    with h5py.File(p, "w") as f:
        f["model/mean"] = pts.reshape(-1).astype(np.float32)
        f["model/noiseVariance"] = np.array([0.0], np.float32)
        f["model/pcaBasis"] = basis.astype(np.float32)
        f["model/pcaVariance"] = lam.astype(np.float32)
        rep = f.create_group("representer")
        rep.attrs["name"] = "itkStandardMeshRepresenter"
        rep.attrs["datasetType"] = "POLYGON_MESH"
        rep["points"] = pts.T.astype(np.float32)
        rep["cells"] = faces.T.astype(np.int32)
        f["version/majorVersion"], f["version/minorVersion"] = 0, 9
        f["modelinfo/build-time"] = np.bytes_(b"2026-12-17")
    with h5py.File(p) as f:
        w = f["model/pcaBasis"][()].astype(np.float64) * np.sqrt(
            f["model/pcaVariance"][()].astype(np.float64))

    def cov_diff(a):
        diff = scale = 0.0
        for i in range(0, len(a), 700):
            ca = w[i:i + 700] @ w.T
            diff = max(diff, float(np.abs(a[i:i + 700] @ a.T - ca).max()))
            scale = max(scale, float(np.abs(ca).max()))
        return diff, scale

    m = load_statismo(p)
    d64, scale = cov_diff(m.shape.scaled_basis)
    back = load_statismo(save_statismo(m, tmp / "again.h5"))
    d32, _ = cov_diff(back.shape.scaled_basis)
    return {"points": len(pts), "components": 50,
            "file_max_abs_UtU_minus_I": m.info.extra["basis_orthonormality_error"],
            "reorthonormalized": m.info.extra["basis_reorthonormalized"],
            "cov_max_abs_mm2": scale, "import_cov_max_abs_diff_mm2": d64,
            "import_cov_rel": d64 / scale, "float32_rewrite_cov_max_abs_diff_mm2": d32,
            "float32_rewrite_cov_rel": d32 / scale}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default=None,
                    help="comma-separated: synthetic-head, synthetic-face, sfm, or a native "
                    ".npz (default: synthetic-head, and sfm when the data is there)")
    ap.add_argument("--eos-python", default=None, help="python of an env with eos-py 1.5.0")
    ap.add_argument("--samples", type=int, default=5, help="random instances compared")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--make-test-data", default=None, metavar="DIR",
                    help="only write the small eos-py model of tests/io/data into DIR")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    py = Path(args.eos_python) if args.eos_python else _envs.venv(*EOS_ENV, check=["eos"])
    if args.make_test_data:
        print(f"wrote {make_test_data(py, Path(args.make_test_data))}")
        return 0
    names = (args.models.split(",") if args.models else
             ["synthetic-head"] + (["sfm"] if (SHARED / "sfm").is_dir() else []))
    rng = np.random.default_rng(0)
    out: dict = {"eos_py": "1.5.0", "models": {}}
    with tempfile.TemporaryDirectory() as td:
        for name in names:
            model = _load_model(name)
            tmp = Path(td) / name.replace("/", "_")
            tmp.mkdir()
            coeffs = rng.standard_normal((args.samples, model.shape.n_components))
            out["models"][name] = {
                "vertices": model.n_vertices, "components": model.shape.n_components,
                "expressions": len(model.expression_names),
                "headrecon_to_eos": headrecon_to_eos(py, model, tmp, coeffs),
                "eos_to_headrecon": eos_to_headrecon(py, model, tmp),
            }
        shipped = shipped_sfm(py, Path(td), rng.standard_normal((args.samples, 63)))
        if shipped is not None:
            out["shipped_sfm_shape_3448"] = shipped
        st = out["statismo_non_orthonormal"] = statismo_non_orthonormal(Path(td))
    print("| model | direction | mean | basis | eigenvalues | other | instance (mm) |")
    print("|---|---|---|---|---|---|---|")
    for name, m in out["models"].items():
        a, b = m["headrecon_to_eos"], m["eos_to_headrecon"]
        other = (f"triangles equal {a['triangles_equal']}; blendshapes "
                 f"{a.get('expressions_vs_float32', '-')}; landmarks equal {a['landmarks_equal']}"
                 f" ({a['landmarks_written']})")
        print(f"| {name} ({m['vertices']} v, {m['components']} c, {m['expressions']} e) | "
              f"headrecon → eos-py | {a['mean_vs_float32']:.3g} | {a['basis_vs_float32']:.3g} | "
              f"{a['eigenvalues_vs_float32']:.3g} | {other} | "
              f"{a['instance_vs_headrecon_mm']:.2g} |")
        print(f"| {name} | eos-py → headrecon | {b['mean_vs_float32']:.3g} | "
              f"{b['basis_vs_float32']:.3g} | {b['eigenvalues_vs_float32']:.3g} | file identical "
              f"to headrecon's: bytes {b['bytes_identical_to_headrecon_writer']}, fields "
              f"{b['fields_identical_to_headrecon_writer']}; blendshapes "
              f"{b.get('expressions_vs_float32', '-')} | - |")
    if shipped is not None:
        print(f"| sfm_shape_3448.bin as shipped (class {shipped['eos_class_version']}) | read by "
              f"both | {shipped['mean_mm']:.3g} | {shipped['basis']:.3g} | "
              f"{shipped['eigenvalues']:.3g} | triangles equal {shipped['triangles_equal']} | "
              f"{shipped['instance_mm']:.2g} |")
    print(f"\nstatismo 0.9 (scalismo layout), {st['points']} points, {st['components']} "
          f"components, file basis max |U^T U - I| = {st['file_max_abs_UtU_minus_I']:.3g}: "
          f"covariance max |diff| / max |C| = {st['import_cov_rel']:.2g} on import, "
          f"{st['float32_rewrite_cov_rel']:.2g} after a float32 statismo rewrite "
          f"(max |C| = {st['cov_max_abs_mm2']:.4g} mm^2)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("formats_peers", main))
