"""LSFM / LYHM .mat, statismo HDF5 and FLAME files written in their documented layouts."""

from __future__ import annotations

import io
import pickle
import sys
import types

import h5py
import numpy as np
import pytest
import scipy.io
import scipy.sparse

from headrecon import FileFormatError, HeadreconError, InvalidInputError, Model, PCAModel
from headrecon.io import (
    import_model,
    load_flame,
    load_lsfm,
    load_lyhm,
    load_statismo,
    save_statismo,
)


@pytest.fixture
def truth(rng):
    """A small model with known mean, orthonormal basis, variances and faces."""
    n, k = 12, 4
    mean = rng.normal(size=(n, 3)) * 30
    basis, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    var = np.array([9.0, 4.0, 1.0, 0.25])
    faces = np.array([[i, i + 1, i + 2] for i in range(n - 2)])
    return PCAModel(mean, basis, var, faces)


def _same(model: Model, truth: PCAModel, atol=1e-12):
    np.testing.assert_allclose(model.shape.mean, truth.mean, atol=atol)
    np.testing.assert_allclose(model.shape.variances, truth.variances, rtol=1e-6)
    # Columns may differ in sign only if the file did; here they must match exactly.
    np.testing.assert_allclose(model.shape.basis, truth.basis, atol=max(atol, 1e-7))
    np.testing.assert_array_equal(model.faces, truth.faces)


# ------------------------------------------------------------------------------ LSFM
@pytest.mark.parametrize("orient", ["KxN", "NxK"])
def test_lsfm_mat(tmp_path, truth, orient):
    comp = truth.basis.T if orient == "KxN" else truth.basis
    p = tmp_path / "lsfm.mat"
    scipy.io.savemat(p, {"mean": truth.mean.reshape(1, -1), "components": comp,
                         "eigenvalues": truth.variances, "trilist": truth.faces})
    m = load_lsfm(p)
    _same(m, truth)
    np.testing.assert_array_equal(m.regions["face"], np.arange(12))
    assert import_model("lsfm", p).shape.n_components == 4


def test_lsfm_non_orthonormal_components_keep_the_files_covariance(tmp_path, truth, caplog):
    # The file defines N(mean, C^T diag(lambda) C) whatever C is (menpo's PCAModel); a C that
    # is not orthonormal (here the scaled basis) is re-decomposed, not refused.
    p = tmp_path / "s.mat"
    c = truth.scaled_basis
    scipy.io.savemat(p, {"mean": truth.mean.reshape(-1), "components": c.T,
                         "eigenvalues": truth.variances, "trilist": truth.faces})
    with caplog.at_level("INFO", logger="headrecon.io._common"):
        m = load_lsfm(p)
    assert "not orthonormal" in caplog.text and "thin SVD" in caplog.text
    assert m.info.extra["basis_reorthonormalized"] is True
    assert m.shape.orthonormality_error() < 1e-12
    want = c @ np.diag(truth.variances) @ c.T
    got = m.shape.scaled_basis @ m.shape.scaled_basis.T
    # float64 throughout: exact up to the SVD's rounding (~1e-15 of the largest entry)
    assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()


def test_lsfm_missing_key_nan_and_bad_faces(tmp_path, truth):
    p = tmp_path / "m.mat"
    scipy.io.savemat(p, {"mean": truth.mean.reshape(-1), "eigenvalues": truth.variances})
    with pytest.raises(FileFormatError, match="components"):
        load_lsfm(p)
    mean = truth.mean.reshape(-1).copy()
    mean[5] = np.nan
    scipy.io.savemat(p, {"mean": mean, "components": truth.basis.T,
                         "eigenvalues": truth.variances, "trilist": truth.faces})
    with pytest.raises(FileFormatError, match="finite"):
        load_lsfm(p)
    scipy.io.savemat(p, {"mean": truth.mean.reshape(-1), "components": truth.basis.T,
                         "eigenvalues": truth.variances, "trilist": truth.faces + 12})
    with pytest.raises(FileFormatError, match="vertex indices"):
        load_lsfm(p)


def test_truncated_mat(tmp_path, truth):
    p = tmp_path / "t.mat"
    scipy.io.savemat(p, {"mean": truth.mean.reshape(-1), "components": truth.basis.T,
                         "eigenvalues": truth.variances, "trilist": truth.faces})
    data = p.read_bytes()
    for cut in (10, 200, len(data) // 2, len(data) - 5):
        p.write_bytes(data[:cut])
        with pytest.raises(HeadreconError) as ei:
            load_lsfm(p)
        assert str(p) in str(ei.value)


def test_mat5_parser_matches_scipy(tmp_path, rng):
    # The pure-Python level-5 reader against scipy's, on compressed and plain files.
    from headrecon.io._mat import read_mat

    doc = {"a": rng.normal(size=(3, 4)), "v": rng.normal(size=5), "i": np.arange(6, dtype=np.int32)
           .reshape(2, 3), "s": {"x": rng.normal(size=(2, 2)), "name": "abc",
                                 "inner": {"k": np.uint8(7)}},
           "c": np.array([1.5, 2.5]).reshape(1, 2), "b": np.array([[True, False]])}
    for compress in (False, True):
        p = tmp_path / f"d{compress}.mat"
        scipy.io.savemat(p, doc, do_compression=compress)
        ours = read_mat(p)
        ref = scipy.io.loadmat(p, simplify_cells=True)
        np.testing.assert_array_equal(ours["a"], ref["a"])
        np.testing.assert_array_equal(ours["v"], ref["v"])
        np.testing.assert_array_equal(ours["i"], ref["i"])
        np.testing.assert_array_equal(ours["s"]["x"], ref["s"]["x"])
        assert ours["s"]["name"] == ref["s"]["name"] == "abc"
        assert int(np.asarray(ours["s"]["inner"]["k"]).reshape(-1)[0]) == 7
        np.testing.assert_array_equal(ours["b"], [True, False])


def test_mat_complex_and_v4_refused(tmp_path):
    p = tmp_path / "c.mat"
    scipy.io.savemat(p, {"mean": np.array([1 + 2j, 3])})
    with pytest.raises(FileFormatError, match="complex"):
        load_lsfm(p)
    scipy.io.savemat(p, {"mean": np.ones(3)}, format="4")
    with pytest.raises(FileFormatError, match="v4"):
        load_lsfm(p)


# ------------------------------------------------------------------------------ LYHM
def test_lyhm_mat_v5_one_based_faces(tmp_path, truth):
    p = tmp_path / "lyhm.mat"
    scipy.io.savemat(p, {"shp": {"mu": truth.mean.reshape(-1, 1), "eigVec": truth.basis,
                                 "eigVal": truth.variances.reshape(-1, 1)},
                         "faces": truth.faces + 1})
    _same(load_lyhm(p), truth)


def _write_mat73(path, variables: dict) -> None:
    """A MATLAB 7.3 file: HDF5 with a 512-byte user block, arrays stored transposed."""
    with h5py.File(path, "w", userblock_size=512) as f:
        def put(group, name, value):
            if isinstance(value, dict):
                g = group.create_group(name)
                g.attrs["MATLAB_class"] = np.bytes_("struct")
                for k, v in value.items():
                    put(g, k, v)
            else:
                a = np.atleast_2d(np.asarray(value, dtype=np.float64))
                group.create_dataset(name, data=a.T)
        for k, v in variables.items():
            put(f, k, v)
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, created by headrecon tests".ljust(116))


def test_lyhm_mat_v73_hdf5(tmp_path, truth):
    p = tmp_path / "lyhm73.mat"
    _write_mat73(p, {"shp": {"mu": truth.mean.reshape(-1, 1), "eigVec": truth.basis,
                             "eigVal": truth.variances.reshape(-1, 1)},
                     "tri": truth.faces + 1})
    _same(load_lyhm(p), truth)


def test_lyhm_zero_based_faces_refused(tmp_path, truth):
    p = tmp_path / "z.mat"
    scipy.io.savemat(p, {"shp": {"mu": truth.mean.reshape(-1), "eigVec": truth.basis,
                                 "eigVal": truth.variances}, "faces": truth.faces})
    with pytest.raises(FileFormatError, match="1-based"):
        load_lyhm(p)


# ------------------------------------------------------------------------------ statismo
def _write_statismo(path, truth, *, version=(0, 9), root="/", expression=None):
    with h5py.File(path, "w") as f:
        g = f.require_group(root)
        if version is not None:
            v = g.create_group("version")
            v["majorVersion"], v["minorVersion"] = version
        rep = g.create_group("representer")
        rep.attrs["name"] = "itkStandardMeshRepresenter"
        rep["points"] = truth.mean.T
        rep["cells"] = truth.faces.T.astype(np.int32)
        m = g.create_group("model")
        m["mean"] = truth.mean.reshape(-1)
        m["pcaBasis"] = truth.basis if version == (0, 9) else truth.scaled_basis
        m["pcaVariance"] = truth.variances
        m["noiseVariance"] = 0.5
        if expression is not None:
            e = f.create_group("expression/model")
            e["mean"] = expression.mean.reshape(-1)
            e["pcaBasis"] = expression.basis
            e["pcaVariance"] = expression.variances


@pytest.mark.parametrize("version", [(0, 9), (0, 8), None])
def test_statismo_basis_convention_by_version(tmp_path, truth, version):
    # 0.9 stores U, 0.8 (and unversioned files) store U diag(sqrt(lambda)).
    p = tmp_path / "m.h5"
    _write_statismo(p, truth, version=version)
    m = load_statismo(p)
    _same(m, truth, atol=1e-12)
    assert m.info.extra["noise_variance_mm2"] == 0.5


def test_statismo_bfm_layout_with_expressions(tmp_path, truth, rng):
    eb, _ = np.linalg.qr(rng.normal(size=(36, 2)))
    expr = PCAModel(rng.normal(size=(12, 3)) * 0.1, eb, np.array([4.0, 1.0]), truth.faces)
    p = tmp_path / "bfm.h5"
    _write_statismo(p, truth, root="shape", expression=expr)
    m = load_statismo(p)
    np.testing.assert_allclose(m.shape.mean, truth.mean + expr.mean)
    np.testing.assert_allclose(m.expressions.offsets[0].reshape(-1), eb[:, 0] * 2.0)
    # identity + expression instance = both means + both scaled bases
    c, w = np.array([1.0, 0, -1, 0.5]), np.array([0.3, -2.0])
    want = truth.instance(c) + expr.instance(w)
    np.testing.assert_allclose(m.instance(c, w), want, atol=1e-9)


@pytest.mark.parametrize("dtype, atol", [(np.float64, 0.0), (np.float32, 1e-4)])
def test_statismo_write_read_roundtrip(tmp_path, truth, dtype, atol):
    src = Model(shape=truth)
    p = save_statismo(src, tmp_path / "out.h5", dtype=dtype)
    back = load_statismo(p)
    # float32: |mean| ~ 100 mm -> ~1e-5 mm rounding; float64 exact.
    np.testing.assert_allclose(back.shape.mean, truth.mean, atol=atol, rtol=0)
    np.testing.assert_allclose(back.shape.basis, truth.basis, atol=max(atol, 0) or 0, rtol=1e-6)
    np.testing.assert_array_equal(back.faces, truth.faces)
    with h5py.File(p) as f:  # the statismo 0.9 layout, as scalismo reads it
        assert f["version/minorVersion"][()] == 9
        assert f["representer/points"].shape == (3, 12)
        assert f["representer/cells"].shape == (3, len(truth.faces))


def test_statismo_writer_is_atomic(tmp_path, truth, monkeypatch):
    target = tmp_path / "keep.h5"
    target.write_bytes(b"old")
    bad = PCAModel(truth.mean, truth.basis, truth.variances, truth.faces)
    monkeypatch.setattr(np, "int32", None)  # fails inside the h5py block
    with pytest.raises(TypeError):
        save_statismo(Model(shape=bad), target)
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.h5"]


def test_statismo_corrupt_and_wrong_shapes(tmp_path, truth):
    p = tmp_path / "c.h5"
    _write_statismo(p, truth)
    data = p.read_bytes()
    (tmp_path / "t.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(FileFormatError):
        load_statismo(tmp_path / "t.h5")
    with h5py.File(p, "r+") as f:
        del f["model/pcaVariance"]
        f["model/pcaVariance"] = np.ones(7)
    with pytest.raises(FileFormatError, match="pcaVariance"):
        load_statismo(p)
    (tmp_path / "x.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(FileFormatError, match="HDF5"):
        load_statismo(tmp_path / "x.h5")


# ------------------------------------------------------------------------------ FLAME
@pytest.fixture
def flame_arrays(rng):
    n = 10
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, 5)))
    std = np.array([0.02, 0.01, 0.005, 0.003, 0.001])  # metres
    shapedirs = (q * std).reshape(n, 3, 5)
    return {
        "v_template": rng.normal(size=(n, 3)) * 0.05,
        "f": np.array([[i, i + 1, i + 2] for i in range(n - 2)], np.uint32),
        "shapedirs": shapedirs,
        "posedirs": rng.normal(size=(n, 3, 36)),
        "J_regressor": scipy.sparse.csc_matrix(rng.uniform(size=(5, n)) * (rng.uniform(size=(
            5, n)) > 0.5)),
        "weights": rng.uniform(size=(n, 5)),
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], np.int64),
        "bs_style": "lbs",
    }


def _check_flame(m, arrs, n_shape):
    sd = arrs["shapedirs"] * 1000
    c = np.array([0.5, -1.0, 2.0][:n_shape])
    want = arrs["v_template"] * 1000 + np.einsum("vdk,k->vd", sd[:, :, :n_shape], c)
    np.testing.assert_allclose(m.shape.instance(c), want, atol=1e-9)
    w = np.array([1.0, -0.5])
    np.testing.assert_allclose(m.expressions.apply(m.shape.mean, w) - m.shape.mean,
                               np.einsum("vdk,k->vd", sd[:, :, n_shape:], w), atol=1e-9)


def test_flame_npz(tmp_path, flame_arrays):
    arrs = dict(flame_arrays)
    arrs["J_regressor"] = arrs["J_regressor"].toarray()
    del arrs["bs_style"]
    p = tmp_path / "flame.npz"
    np.savez(p, **arrs)
    m = load_flame(p, n_shape=3)
    assert m.shape.n_components == 3 and len(m.expression_names) == 2
    assert m.info.extra["orthonormalized"] is False
    _check_flame(m, arrs, 3)


class _FakeCh:
    """Pickles like a chumpy ``Ch``: class chumpy.ch.Ch with the array in ``x``."""


def test_flame_pkl_with_chumpy_and_sparse_needs_neither(tmp_path, flame_arrays, monkeypatch):
    mod = types.ModuleType("chumpy.ch")
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    mod.Ch = _FakeCh
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", mod)
    arrs = dict(flame_arrays)
    for key in ("v_template", "shapedirs"):
        ch = _FakeCh()
        ch.x = arrs[key]
        arrs[key] = ch
    p = tmp_path / "generic_model.pkl"
    for proto in (2, 4):
        p.write_bytes(pickle.dumps(arrs, protocol=proto))
        monkeypatch.delitem(sys.modules, "chumpy.ch")  # reading must not need chumpy
        m = load_flame(p, n_shape=3)
        monkeypatch.setitem(sys.modules, "chumpy.ch", mod)
        _check_flame(m, {**flame_arrays}, 3)
        assert "J_regressor" in m.info.extra["dropped"]


class _ChumpyLike:
    """Pickles like a chumpy ``Ch`` of a FLAME release: class ``chumpy.ch.Ch``, state a
    dict with the array in ``x`` beside chumpy's bookkeeping (sets, dicts, None)."""

    def __getstate__(self):
        return {"x": self.x, "_dirty_vars": {"x"}, "_depends_on_deps": {},
                "_itr": None, "_frozen": frozenset(), "label": None}


class _Py2Pickler(pickle.Pickler):
    """Arrays as Python 2 numpy pickled them: the raw data a ``str`` (latin-1), which is
    what a Python-2 ``BINSTRING`` becomes when read with ``encoding="latin1"``."""

    def reducer_override(self, obj):
        if type(obj) is np.ndarray and obj.dtype != object:
            fn, args, (ver, shape, dt, fortran, raw) = obj.__reduce__()
            return fn, (args[0], args[1], "b"), (ver, shape, dt, fortran, raw.decode("latin1"))
        return NotImplemented


def _py2_flame_pickle(arrs, monkeypatch) -> bytes:
    """Protocol 2 with Python-2 module names (``__builtin__``, ``copy_reg``,
    ``numpy.core.multiarray``, ``scipy.sparse.csc``), chumpy ``Ch`` for the arrays FLAME
    keeps as chumpy objects."""
    mod = types.ModuleType("chumpy.ch")
    _ChumpyLike.__module__, _ChumpyLike.__qualname__ = "chumpy.ch", "Ch"
    mod.Ch = _ChumpyLike
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", mod)
    obj = dict(arrs, bs_type="lrotmin")
    for key in ("v_template", "shapedirs", "weights"):
        ch = _ChumpyLike()
        ch.x = arrs[key]
        obj[key] = ch
    buf = io.BytesIO()
    _Py2Pickler(buf, protocol=2).dump(obj)
    data = buf.getvalue()
    for new, old in ((b"cnumpy.core.multiarray\n", b"cnumpy._core.multiarray\n"),
                     (b"cscipy.sparse.csc\ncsc_matrix\n", b"cscipy.sparse._csc\ncsc_matrix\n")):
        data = data.replace(old, new)
    monkeypatch.delitem(sys.modules, "chumpy.ch")  # reading must not need chumpy
    return data


def test_flame_pkl_shaped_like_a_release_with_chumpy_sets(tmp_path, flame_arrays, monkeypatch):
    data = _py2_flame_pickle(flame_arrays, monkeypatch)
    for name in (b"c__builtin__\nset\n", b"c__builtin__\nfrozenset\n", b"cchumpy.ch\nCh\n",
                 b"cnumpy.core.multiarray\n_reconstruct\n", b"cscipy.sparse.csc\n"):
        assert name in data, name
    assert b"builtins" not in data and b"numpy._core" not in data
    p = tmp_path / "generic_model.pkl"
    p.write_bytes(data)
    m = load_flame(p, n_shape=3)
    _check_flame(m, flame_arrays, 3)
    assert {"J_regressor", "weights", "posedirs"} <= set(m.info.extra["dropped"])
    from headrecon.io.flame import read_flame_arrays

    arrs = read_flame_arrays(p)
    np.testing.assert_array_equal(arrs["weights"], flame_arrays["weights"])
    np.testing.assert_array_equal(arrs["J_regressor"], flame_arrays["J_regressor"].toarray())


@pytest.mark.parametrize("module, name", [
    ("__builtin__", "eval"), ("builtins", "eval"), ("__builtin__", "exec"),
    ("__builtin__", "execfile"), ("__builtin__", "apply"), ("builtins", "getattr"),
    ("__builtin__", "setattr"), ("__builtin__", "__import__"), ("builtins", "open"),
    ("builtins", "breakpoint"), ("os", "system"), ("posix", "system"),
])
def test_flame_pkl_still_refuses_code_under_both_builtin_names(tmp_path, module, name):
    """``GLOBAL module name``, then ``REDUCE`` with one string argument (protocol 2)."""
    arg = b"1 + 1"
    data = (b"\x80\x02c" + f"{module}\n{name}\n".encode() + b"X" + len(arg).to_bytes(4, "little")
            + arg + b"\x85R.")
    p = tmp_path / "evil.pkl"
    p.write_bytes(data)
    with pytest.raises(FileFormatError, match=f"refusing global '{module}.{name}'"):
        load_flame(p)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_flame_pkl_refuses_code(tmp_path):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"v_template": _Evil()}))
    with pytest.raises(FileFormatError, match="refusing global"):
        load_flame(p)
    p.write_bytes(pickle.dumps({"x": np.zeros(3)})[:-7])
    with pytest.raises(FileFormatError, match="corrupt"):
        load_flame(p)


def test_flame_wrong_shapes(tmp_path, flame_arrays):
    arrs = {k: v for k, v in flame_arrays.items() if k in ("v_template", "f", "shapedirs")}
    arrs["shapedirs"] = arrs["shapedirs"][:5]
    p = tmp_path / "w.npz"
    np.savez(p, **arrs)
    with pytest.raises(FileFormatError, match="shapedirs"):
        load_flame(p)


def test_import_model_unknown_format():
    with pytest.raises(InvalidInputError, match="expected one of"):
        import_model("obj", "x")


def test_native_writer_is_atomic(tmp_path, truth, monkeypatch):
    from headrecon.io import load_model, save_model

    target = tmp_path / "m.npz"
    save_model(Model(shape=truth), target)
    before = target.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        save_model(Model(shape=truth.truncate(2)), target)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert load_model(target).shape.n_components == 4
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]
