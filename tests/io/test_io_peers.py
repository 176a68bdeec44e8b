"""Model files against the tools that read and write them: eos-py, scalismo, statismo.

* eos: a file written by eos-py 1.5.0 itself (``data/eos_py_1.5.0_small.bin``, see
  ``data/README.md``) is read; the full round trip through eos-py (headrecon writes,
  eos-py loads; eos-py writes, headrecon loads) runs ``benchmarks/formats_peers.py``
  when its eos-py venv exists and is skipped, saying so, otherwise.
* statismo / scalismo: no peer runs here (scalismo needs a JVM and its jars, statismo a
  C++ build), so files are built field by field as scalismo's ``writeStatismoPDM`` and
  statismo's ``SaveStatisticalModel`` write them, and headrecon's files are checked
  field by field against what their readers require. Each check names the rule it
  follows: [SC] scalismo ``src/main/scala/scalismo/io/statisticalmodel/StatismoIO.scala``,
  [ST] statismo ``modules/core/include/statismo/core/IO.h``, ``StatisticalModel.hxx``,
  ``modules/core/src/ModelInfo.cxx``,
  ``modules/VTK/src/vtkStandardMeshRepresenter.cxx``.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from headrecon import FileFormatError, Model, PCAModel
from headrecon.io import load_sfm, load_statismo, read_eos_model, save_eos, save_statismo
from headrecon.io.eos import eos_from_model

DATA = Path(__file__).parent / "data"
REPO = Path(__file__).resolve().parents[2]
EOS_PY = REPO / ".cache" / "envs" / "eos-py-1.5.0" / "bin" / "python"


def _cov_max_diff(a: np.ndarray, b: np.ndarray, block: int = 700) -> tuple[float, float]:
    """(max |A A^T - B B^T|, max |A A^T|) without forming the 3N x 3N matrices at once."""
    diff = scale = 0.0
    for i in range(0, len(a), block):
        ca = a[i:i + block] @ a.T
        diff = max(diff, float(np.abs(ca - b[i:i + block] @ b.T).max()))
        scale = max(scale, float(np.abs(ca).max()))
    return diff, scale


# ------------------------------------------------------------------------------------ eos
def test_reads_the_file_eos_py_wrote():
    src = np.load(DATA / "eos_py_1.5.0_small.npz")
    meta = json.loads(bytes(src["meta.json"]).decode())
    m = load_sfm(DATA / "eos_py_1.5.0_small.bin")
    assert m.info.extra["eos_class_version"] == 4  # what eos 1.5.0's save_model writes
    assert m.info.extra["basis_reorthonormalized"] is False
    # eos stores float32; the arrays handed to eos-py were float32: exact.
    np.testing.assert_array_equal(m.shape.mean.reshape(-1), src["mean"])
    np.testing.assert_array_equal(m.shape.basis, src["basis"])
    np.testing.assert_array_equal(m.shape.variances, src["eigenvalues"])
    np.testing.assert_array_equal(m.faces, src["triangles"])
    assert m.expression_names == tuple(meta["expression_names"])
    np.testing.assert_array_equal(m.expressions.offsets.reshape(2, -1), src["expressions"])
    ids = dict(zip(m.landmarks.names, m.landmarks.vertex_ids().tolist(), strict=True))
    assert ids == meta["landmarks"]
    # eos' texture origin is top-left, headrecon's bottom-left
    tc = src["texture_coordinates"]
    np.testing.assert_array_equal(m.uv, np.stack([tc[:, 0], 1.0 - tc[:, 1]], axis=1))


def test_headrecon_writes_what_eos_py_wrote():
    # Re-exported, the eos-py file comes back field for field (eos writes its landmark
    # map in hash order, so fields, not bytes, are compared).
    m = load_sfm(DATA / "eos_py_1.5.0_small.bin")
    theirs = read_eos_model(DATA / "eos_py_1.5.0_small.bin")
    ours = eos_from_model(m)
    for a, b in ((ours.shape.mean, theirs.shape.mean), (ours.shape.basis, theirs.shape.basis),
                 (ours.shape.eigenvalues, theirs.shape.eigenvalues),
                 (ours.shape.triangles, theirs.shape.triangles),
                 (ours.expression.offsets, theirs.expression.offsets),
                 (ours.texture_coordinates, theirs.texture_coordinates),
                 (ours.texture_triangles, theirs.texture_triangles)):
        np.testing.assert_array_equal(a, b)
    assert ours.landmark_definitions == theirs.landmark_definitions
    assert ours.version == theirs.version and ours.color.is_empty and theirs.color.is_empty


def test_round_trip_through_eos_py(tmp_path):
    if not EOS_PY.exists():
        pytest.skip(f"eos-py venv not found at {EOS_PY}: run `.venv/bin/python "
                    "benchmarks/formats_peers.py` once (installs eos-py 1.5.0 from PyPI) to "
                    "check headrecon's eos files with eos-py itself")
    out = tmp_path / "peers.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "formats_peers.py"),
                        "--models", "synthetic-head", "--eos-python", str(EOS_PY), "--json",
                        str(out)], capture_output=True, text=True, cwd=REPO,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())["models"]["synthetic-head"]
    a, b = res["headrecon_to_eos"], res["eos_to_headrecon"]
    for key in ("mean_vs_float32", "basis_vs_float32", "eigenvalues_vs_float32",
                "expressions_vs_float32"):
        assert a[key] == 0.0 and b[key] == 0.0, key  # identical numbers both ways
    assert a["triangles_equal"] and b["triangles_equal"] and a["expression_names_equal"]
    # eos draws instances in float32: |x| ~ 100 mm -> ~1e-5 mm from headrecon's float64
    assert a["instance_vs_headrecon_mm"] < 1e-3
    assert b["fields_identical_to_headrecon_writer"]


def _cv_mat(m: np.ndarray) -> bytes:
    """A cv::Mat as eos' mat_cerealisation.hpp saves it: rows, cols, type, continuous, data."""
    m = np.asarray(m, "<f4")
    m = m.reshape(-1, 1) if m.ndim == 1 else m
    return struct.pack("<iii?", m.shape[0], m.shape[1], 5, True) + m.tobytes()  # 5 = CV_32F


def test_eos_class_version_0_opencv_layout(tmp_path, rng):
    # eos < 0.7 (MorphableModel class version 0): cv::Mat matrices, PcaModel
    # = (mean, normalised = rescaled basis, unnormalised = orthonormal basis, eigenvalues,
    # triangles), texture coordinates as cv::Vec2f (float32 pairs).
    n, k = 6, 3
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    ev = np.array([9.0, 4.0, 1.0])
    mean = rng.normal(size=3 * n) * 10
    tri = np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]], np.int32)
    tc = rng.uniform(size=(n, 2)).astype(np.float32)
    empty = _cv_mat(np.zeros((0, 0)))

    def pca(mean, rescaled, ortho, eig, tri):
        return (_cv_mat(mean) + _cv_mat(rescaled) + _cv_mat(ortho) + _cv_mat(eig)
                + struct.pack("<Q", len(tri)) + tri.astype("<i4").tobytes())

    data = (struct.pack("<I", 0) + pca(mean, q * np.sqrt(ev), q, ev, tri)
            + empty * 4 + struct.pack("<Q", 0)  # empty colour model
            + struct.pack("<Q", n) + tc.astype("<f4").tobytes())
    p = tmp_path / "old.bin"
    p.write_bytes(data)
    m = load_sfm(p)
    assert m.info.extra["eos_class_version"] == 0
    np.testing.assert_allclose(m.shape.basis, q.astype(np.float32), atol=0)
    np.testing.assert_allclose(m.shape.variances, ev, atol=0)
    np.testing.assert_allclose(m.shape.mean.reshape(-1), mean.astype(np.float32), atol=0)
    np.testing.assert_array_equal(m.uv[:, 1], 1.0 - tc[:, 1].astype(np.float64))


def test_eos_non_orthonormal_basis_keeps_eos_covariance(tmp_path, rng, caplog):
    # eos samples mean + U diag(sqrt(lambda)) c with the stored U as it is.
    from headrecon.io.eos import EosMorphableModel, EosPcaModel, empty_pca, write_eos_model

    n, k = 10, 4
    u = rng.normal(size=(3 * n, k)).astype(np.float32)
    ev = np.array([5.0, 3.0, 2.0, 0.5], np.float32)
    tri = np.array([[i, i + 1, i + 2] for i in range(n - 2)], np.int32)
    pca = EosPcaModel(rng.normal(size=3 * n).astype(np.float32), u, ev, tri)
    p = write_eos_model(EosMorphableModel(4, pca, empty_pca(), None, None, np.zeros((0, 2)),
                                          np.zeros((0, 3), np.int32)), tmp_path / "u.bin")
    with caplog.at_level("INFO"):
        m = load_sfm(p)
    assert "thin SVD" in caplog.text and m.info.extra["basis_reorthonormalized"]
    w = u.astype(np.float64) * np.sqrt(ev.astype(np.float64))
    d, s = _cov_max_diff(m.shape.scaled_basis, w)
    assert d <= 1e-12 * s


# ------------------------------------------------------------------------------- statismo
def _grid_mesh(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    pts = np.stack([x.ravel() * 3, y.ravel() * 3, np.sin(x.ravel() / 4) * 10], axis=1)
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            faces += [[a, a + 1, a + nx], [a + 1, a + nx + 1, a + nx]]
    return pts, np.array(faces)


def _write_like_scalismo(path, mean, basis, variances, faces, *, reference=None):
    """A file as scalismo's writeStatismoPDM writes it (float32, [SC] field by field)."""
    ref = mean if reference is None else reference
    with h5py.File(path, "w") as f:
        f["model/mean"] = mean.reshape(-1).astype(np.float32)           # [SC] model/mean
        f["model/noiseVariance"] = np.array([0.0], np.float32)          # [SC] Array(0f)
        f["model/pcaBasis"] = basis.astype(np.float32)                  # [SC] (rows, cols)
        f["model/pcaVariance"] = variances.astype(np.float32)           # [SC] /model/pcaVariance
        f["modelinfo/build-time"] = np.bytes_(b"Thu Dec 17 00:00:00 UTC 2026")
        rep = f["model"].parent.create_group("representer")
        rep.attrs["name"] = "itkStandardMeshRepresenter"                # [SC] writeRepresenter..
        rep.attrs["version/majorVersion"] = "0"
        rep.attrs["version/minorVersion"] = "9"
        rep.attrs["datasetType"] = "POLYGON_MESH"
        rep["points"] = ref.T.astype(np.float32)                        # [SC] (dim, N)
        rep["cells"] = faces.T.astype(np.int32)                         # [SC] writeCells
        f["version/majorVersion"] = 0                                   # [SC] /version/...
        f["version/minorVersion"] = 9
        b = f.create_group("modelinfo/modelBuilder-0")
        b["buildTime"] = np.bytes_(b"Thu Dec 17 00:00:00 UTC 2026")
        b["builderName"] = np.bytes_(b"This is a useless info.")
        b.create_group("parameters")
        b.create_group("dataInfo")


def test_scalismo_09_non_orthonormal_basis_loads_with_the_files_covariance(tmp_path, rng,
                                                                          caplog):
    # The case of the issue: scalismo 0.9, 1,400 points, 50 components, a stored basis far
    # from orthonormal (max |U^T U - I| ~ 1e3). [SC] readStandardPCAbasis: (0, 9) =>
    # "Success(pcaBasisMatrix)", the basis as it is; [ST] StatisticalModel: W = U sqrt(D).
    pts, faces = _grid_mesh(35, 40)
    assert len(pts) == 1400
    q, _ = np.linalg.qr(rng.normal(size=(3 * len(pts), 50)))
    lam = np.geomspace(1500.0, 0.5, 50)
    basis = q @ (np.diag(np.sqrt(lam)) + 0.3 * rng.normal(size=(50, 50)))
    p = tmp_path / "scalismo.h5"
    _write_like_scalismo(p, pts, basis, lam, faces)
    with caplog.at_level("INFO"):
        m = load_statismo(p)
    err = m.info.extra["basis_orthonormality_error"]
    assert err > 1e2 and m.info.extra["basis_reorthonormalized"] is True
    assert "not orthonormal" in caplog.text and "thin SVD" in caplog.text
    assert m.shape.n_components == 50 and m.shape.orthonormality_error() < 1e-10
    # The file's Gaussian, from the float32 values it stores, in float64:
    with h5py.File(p) as f:
        b = f["model/pcaBasis"][()].astype(np.float64)
        v = f["model/pcaVariance"][()].astype(np.float64)
        np.testing.assert_array_equal(m.shape.mean.reshape(-1), f["model/mean"][()])
    w = b * np.sqrt(v)
    d, s = _cov_max_diff(m.shape.scaled_basis, w)
    assert d <= 1e-12 * s, (d, s)  # the import itself is exact (float64 SVD rounding only)
    # Written back as float32 (what scalismo and statismo store) and read again: float32
    # rounding of a re-decomposed basis, relative 1e-6 at most (float32 eps 1.2e-7).
    back = load_statismo(save_statismo(m, tmp_path / "again.h5"))
    d32, _ = _cov_max_diff(back.shape.scaled_basis, w)
    assert d32 <= 1e-6 * s, d32 / s


def test_statismo_writer_fields_as_scalismo_and_statismo_read_them(tmp_path, rng):
    n, k = 9, 3
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8]])
    src = Model(shape=PCAModel(rng.normal(size=(n, 3)) * 50, q, np.array([4.0, 2.0, 1.0]),
                               faces))
    p = save_statismo(src, tmp_path / "out.h5", noise_variance=0.25)
    with h5py.File(p) as f:
        # [SC] readStandardPCAbasis reads /version/majorVersion + minorVersion at the file
        # root; [ST] LoadStatisticalModel opens modelRoot/version: the root here. 0.9 =>
        # both take pcaBasis as the orthonormal U ([ST] "s_currentFileVersion").
        assert int(f["version/majorVersion"][()]) == 0
        assert int(f["version/minorVersion"][()]) == 9
        rep = f["representer"]
        # [SC] readStatismoPDM dispatches on the representer attribute datasetType;
        # POLYGON_MESH -> readStandardMeshRepresentation.
        assert rep.attrs["datasetType"] == b"POLYGON_MESH"
        # [SC]/[ST] the name must not be a legacy representer (vtkPolyDataRepresenter /
        # itkMeshRepresenter), which would switch to the embedded-VTK LoadRefLegacy.
        assert rep.attrs["name"] not in (b"vtkPolyDataRepresenter", b"itkMeshRepresenter")
        assert "version" in rep.attrs  # [ST] WriteStringAttribute(representerGroup, "version")
        # [SC] readStandardPointsFromRepresenterGroup: dims(0) == 3, one column a point;
        # [ST] vtkStandardMeshRepresenter::LoadRef: vertexMat(d, i).
        np.testing.assert_allclose(rep["points"][()], src.shape.mean.T.astype(np.float32))
        # [SC] readNDArrayInt(representer/cells); [ST] ReadMatrixOfType<unsigned int>
        # (cells, (cellDim, nCells)), cellDim 3 = triangles, 0-based.
        assert rep["cells"].dtype.kind in "iu" and rep["cells"].shape == (3, len(faces))
        np.testing.assert_array_equal(rep["cells"][()].T, faces)
        mg = f["model"]
        # [SC] readStandardMeanVector / [ST] ReadVector(model/mean): (3N,), xyzxyz,
        # the mean points (scalismo subtracts the reference to get the mean deformation).
        assert mg["mean"].shape == (3 * n,)
        np.testing.assert_allclose(mg["mean"][()], src.shape.mean.reshape(-1).astype(np.float32))
        # [SC] ndFloatArrayToDoubleMatrix(dims(0) rows x dims(1) cols), row-major;
        # [ST] ReadMatrix: (3N, K).
        assert mg["pcaBasis"].shape == (3 * n, k)
        u = mg["pcaBasis"][()].astype(np.float64)
        assert np.abs(u.T @ u - np.eye(k)).max() < 1e-6  # float32 rounding of an orthonormal U
        assert mg["pcaVariance"].shape == (k,)
        # [ST] ReadFloat(model/noiseVariance) is required (scalismo ignores it).
        assert float(mg["noiseVariance"][()]) == 0.25
        info = f["modelinfo"]
        # [ST] ModelInfo::Load opens ./modelinfo (required); scores optional, 1x1 zero =
        # "no scores"; each modelBuilder-i needs builderName, buildTime, dataInfo/,
        # parameters/ whose entries are all strings.
        assert info["scores"].shape == (1, 1) and float(info["scores"][0, 0]) == 0.0
        b = info["modelBuilder-0"]
        assert {"builderName", "buildTime", "dataInfo", "parameters"} <= set(b.keys())
        for key in b["parameters"]:
            assert b["parameters"][key].dtype.kind == "S"
    back = load_statismo(p)
    assert back.info.extra["noise_variance_mm2"] == 0.25
    assert back.info.extra["statismo_version"] == "0.9"


def _write_statismo(path, *, mean, basis, var, faces=None, version=(0, 9), version_attrs=False,
                    dataset_type="POLYGON_MESH", name="vtkStandardMeshRepresenter",
                    points=True):
    """A file as statismo's SaveStatisticalModel writes it ([ST] IO.h), with knobs."""
    with h5py.File(path, "w") as f:
        if version is not None:
            v = f.create_group("version")
            if version_attrs:
                v.attrs["majorVersion"], v.attrs["minorVersion"] = version
            else:
                v["majorVersion"], v["minorVersion"] = version
        rep = f.create_group("representer")
        rep.attrs["name"] = name
        rep.attrs["version"] = "0.1"
        if dataset_type is not None:
            rep.attrs["datasetType"] = dataset_type
        if points:
            rep["points"] = mean.T
        if faces is not None:
            rep["cells"] = faces.T.astype(np.uint32)
        m = f.create_group("model")
        m["pcaBasis"], m["pcaVariance"], m["mean"] = basis, var, mean.reshape(-1)
        m["noiseVariance"] = np.float32(0.0)
        f.create_group("modelinfo")["scores"] = np.zeros((1, 1))


@pytest.fixture
def small(rng):
    n, k = 8, 3
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    return {"mean": rng.normal(size=(n, 3)) * 20, "basis": q, "var": np.array([9.0, 4.0, 0.0]),
            "faces": np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [5, 6, 7]])}


def test_statismo_versions_1x_and_attribute_form(tmp_path, small):
    for version, attrs in (((1, 0), False), ((1, 3), True), ((0, 9), True)):
        p = tmp_path / f"v{version}{attrs}.h5"
        _write_statismo(p, **small, version=version, version_attrs=attrs)
        m = load_statismo(p)  # [SC] (1, _) and (0, 9): the stored basis as it is
        np.testing.assert_array_equal(m.shape.basis, small["basis"])
        assert m.info.extra["statismo_version"] == f"{version[0]}.{version[1]}"


def test_statismo_08_and_unversioned_divide_the_scaled_basis(tmp_path, small, caplog):
    # [SC] extractOrthonormalPCABasisMatrix: U = B / sqrt(lambda), 0 where sqrt(lambda)
    # <= 1e-8; [ST] no /version => "Assuming version 0.8".
    scaled = small["basis"] * np.sqrt(small["var"])
    for version in ((0, 8), None):
        p = tmp_path / f"{version}.h5"
        _write_statismo(p, **{**small, "basis": scaled}, version=version)
        with caplog.at_level("WARNING"):
            m = load_statismo(p)
        # the zero-variance column is 0 in U: re-decomposed, the same covariance
        d, s = _cov_max_diff(m.shape.scaled_basis, scaled)
        assert d <= 1e-12 * s and m.info.extra["statismo_version"] == "0.8"
        np.testing.assert_allclose(m.shape.variances, small["var"], atol=1e-12)
    assert "assuming statismo 0.8" in caplog.text


def test_statismo_point_set_has_no_faces(tmp_path, small):
    p = tmp_path / "ps.h5"
    _write_statismo(p, **{**small, "faces": None}, dataset_type="POINT_SET")
    m = load_statismo(p)
    assert m.faces.shape == (0, 3)
    back = save_statismo(m, tmp_path / "ps2.h5")
    with h5py.File(back) as f:
        assert f["representer"].attrs["datasetType"] == b"POINT_SET"
        assert "cells" not in f["representer"]
    np.testing.assert_allclose(load_statismo(back).shape.mean, small["mean"], atol=1e-4)


@pytest.mark.parametrize("knobs, match", [
    ({"version": (2, 0)}, "version 2.0: expected one of 0.8, 0.9, 1.x"),
    ({"version": (0, 7)}, "version 0.7"),
    ({"dataset_type": "VOLUME_MESH"}, "datasetType 'VOLUME_MESH'"),
    ({"dataset_type": "LINE_MESH"}, "datasetType 'LINE_MESH'"),
    ({"dataset_type": None, "name": "vtkPolyDataRepresenter", "points": False},
     "legacy representer"),
    ({"faces": None}, "representer/cells"),
])
def test_statismo_refusals_name_the_problem(tmp_path, small, knobs, match):
    p = tmp_path / "bad.h5"
    _write_statismo(p, **{**small, **{k: v for k, v in knobs.items() if k == "faces"}},
                    **{k: v for k, v in knobs.items() if k != "faces"})
    with pytest.raises(FileFormatError, match=match) as ei:
        load_statismo(p)
    assert str(p) in str(ei.value)


def test_statismo_line_cells_refused(tmp_path, small):
    p = tmp_path / "lines.h5"
    _write_statismo(p, **small, dataset_type=None)
    with h5py.File(p, "r+") as f:
        del f["representer/cells"]
        f["representer/cells"] = np.array([[0, 1], [1, 2]]).T
    with pytest.raises(FileFormatError, match=r"expected shape \(3, F\)"):
        load_statismo(p)


def test_save_eos_refuses_what_an_old_class_version_cannot_hold(tmp_path, small):
    from headrecon import Blendshapes, HeadreconError

    shape = PCAModel(small["mean"], small["basis"], small["var"], small["faces"])
    m = Model(shape=shape, expressions=Blendshapes(("a",), np.ones((1, 8, 3))))
    with pytest.raises(HeadreconError, match="version >= 2|use >= 2"):
        save_eos(m, tmp_path / "v1.bin", version=1)
    with pytest.raises(HeadreconError, match="1..4"):
        save_eos(m, tmp_path / "v5.bin", version=5)
    assert not list(tmp_path.iterdir())
    back = load_sfm(save_eos(m, tmp_path / "v2.bin", version=2))
    assert back.info.extra["eos_class_version"] == 2
    np.testing.assert_allclose(back.expressions.offsets, 1.0)
