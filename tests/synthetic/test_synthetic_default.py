"""The embedded default: deterministic cached builds, roles of the models, held-out heads."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from conftest import SMALL

from headrecon import Model
from headrecon.errors import InvalidInputError
from headrecon.synthetic import DefaultConfig, default_models, get_template, toy_model
from headrecon.synthetic.default import _cache_path


def _arrays(r):
    return [r.head_model.shape.mean, r.head_model.shape.basis, r.head_model.shape.variances,
            r.face_model.shape.mean, r.face_model.shape.basis, r.face_model.shape.variances,
            r.expressions.offsets, r.test_heads.latents]


def test_two_builds_are_identical(small_default, tmp_path):
    again = default_models(tmp_path, config=SMALL, rebuild=True)
    assert again.build_seconds > 0
    for a, b in zip(_arrays(small_default), _arrays(again), strict=True):
        assert np.array_equal(a, b)


def test_the_build_does_not_depend_on_the_thread_settings(small_default, tmp_path):
    """Built under 2 torch threads and 2 BLAS threads, the default is bit-identical to the
    fixture's (built under whatever the test run set), so its digest — which keys the
    shipped noise calibration and dense maps — is the same everywhere."""
    import torch
    from threadpoolctl import threadpool_limits

    n = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with threadpool_limits(limits=2):
            again = default_models(tmp_path, config=SMALL, rebuild=True)
        assert torch.get_num_threads() == 2  # restored after the build
    finally:
        torch.set_num_threads(n)
    assert again.head_model.digest() == small_default.head_model.digest()
    for a, b in zip(_arrays(small_default), _arrays(again), strict=True):
        assert np.array_equal(a, b)


def test_warm_load_reads_the_cache(small_default, small_cache):
    path = _cache_path(small_cache, SMALL)
    assert path.is_file() and path.parent.name == "v1" and path.parent.parent.name == "synthetic"
    warm = default_models(small_cache, config=SMALL)
    assert warm.build_seconds == 0.0
    for a, b in zip(_arrays(small_default), _arrays(warm), strict=True):
        assert np.array_equal(a, b)
    assert warm.head_model.landmarks.names == small_default.head_model.landmarks.names


def test_a_corrupt_cache_entry_is_rebuilt(tmp_path, caplog):
    cfg = DefaultConfig(n_head=8, n_face=8, n_test=2, head_components=5, face_components=5)
    first = default_models(tmp_path, config=cfg)
    path = _cache_path(tmp_path, cfg)
    path.write_bytes(b"not an npz")
    with caplog.at_level(logging.WARNING):
        again = default_models(tmp_path, config=cfg)
    assert "rebuilding" in caplog.text
    assert np.array_equal(first.head_model.shape.basis, again.head_model.shape.basis)


def test_models_carry_their_roles(small_default):
    h, f = small_default.head_model, small_default.face_model
    assert isinstance(h, Model) and isinstance(f, Model)
    assert h.info.name == "synthetic-head" and f.info.name == "synthetic-face"
    assert h.info.licence == f.info.licence == "MIT (headrecon synthetic)"
    assert "ynthetic" in h.info.provenance and "LYHM" in h.info.provenance
    assert "LSFM" in f.info.provenance
    assert h.n_vertices == get_template("head").n_vertices
    assert f.n_vertices == get_template("face").n_vertices
    assert h.expression_names == small_default.expressions.names
    assert {"face", "cranium", "ears", "neck", "face_inner"} <= set(h.regions)
    assert set(f.regions) == {"face", "face_inner"}
    assert h.shape.orthonormality_error() < 1e-8 and f.shape.orthonormality_error() < 1e-8
    # the same face expressions are available on the face template
    fe = small_default.face_expressions()
    assert fe.n_vertices == f.n_vertices and fe.names == h.expression_names


def test_held_out_heads_are_not_training_heads(small_default):
    r = small_default
    test = r.test_heads.latents
    for train in (r.head_individuals.latents, r.face_individuals.latents):
        d = np.sqrt(((test[:, None, :] - train[None, :, :]) ** 2).sum(-1))
        assert d.min() > 1.0  # distinct draws of a 37-dim normal are ~8 apart
    idx = set(r.test_heads.stream_index.tolist())
    assert len(idx) == SMALL.n_test and min(idx) == SMALL.n_head + SMALL.n_face


def test_test_heads_have_geometry_on_every_template(small_default):
    for name in ("test", "head", "face"):
        m = small_default.test_head_mesh(0, name)
        assert m.n_vertices == get_template(name).n_vertices
    with pytest.raises(InvalidInputError, match="i: expected"):
        small_default.test_head_mesh(SMALL.n_test)
    opened = small_default.test_head_mesh(1, "head", {"jaw_open": 1.0})
    assert not np.allclose(opened.vertices, small_default.test_head_mesh(1, "head").vertices)


def test_the_face_model_holds_detail_the_head_model_lacks(small_default):
    """Held-out faces projected on each model: the dense face model explains the face
    better than the coarse head model (whose faces were low-passed), measured on the
    inner face of each model's own template."""
    r = small_default
    err = {}
    for key, model, tname in (("head", r.head_model, "head"), ("face", r.face_model, "face")):
        inner = model.region("face_inner")
        res = []
        for i in range(len(r.test_heads)):
            v = r.test_head_mesh(i, tname).vertices
            fit = model.shape.project(v)
            res.append(np.sqrt(((fit - v)[inner] ** 2).sum(-1)).mean())
        err[key] = float(np.mean(res))
    assert err["face"] < 0.8 * err["head"], err


def test_toy_model_is_small_and_complete():
    m = toy_model()
    assert m.n_vertices < 1000 and m.shape.n_components == 12
    assert len(m.expression_names) == 7 and "ibug31" in m.landmarks
    a, b = toy_model(), toy_model()
    assert np.array_equal(a.shape.basis, b.shape.basis)


def test_the_synthetic_package_is_core_layer_only():
    """Importing it pulls in neither leaves (io, render, cli) nor optional heavy libraries."""
    import subprocess
    import sys

    code = ("import sys, headrecon.synthetic; bad = [m for m in sys.modules if m.split('.')[0] "
            "in ('cv2', 'pyrender', 'trimesh', 'scipy', 'h5py', 'onnxruntime') or "
            "m.startswith(('headrecon.render', 'headrecon.cli'))]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def _build_default(cache: str) -> None:
    from headrecon.synthetic.default import DefaultConfig, default_models

    default_models(cache, config=DefaultConfig(n_head=8, n_face=8, n_test=2,
                                               head_components=5, face_components=5))


def test_two_processes_building_the_default_build_it_once(tmp_path, monkeypatch):
    """The build takes a lock; the process that waited reads the other's file."""
    import multiprocessing as mp
    import os
    import time

    from headrecon.synthetic import default as mod

    log_path = tmp_path / "builds.log"
    real = mod._build

    def counted(config):
        with open(log_path, "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(0.5)
        return real(config)

    monkeypatch.setattr(mod, "_build", counted)  # inherited by the forked processes
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_build_default, args=(str(tmp_path / "c"),)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(300)
    assert [p.exitcode for p in procs] == [0, 0]
    assert len(log_path.read_text().split()) == 1
    files = sorted(p.name for p in (tmp_path / "c" / "synthetic" / "v1").iterdir())
    assert len(files) == 2 and files[1].endswith(".npz.lock"), files
