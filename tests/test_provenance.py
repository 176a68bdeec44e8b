"""Declared source ids: the same on any thread count, kept by the native format, derived
for models made from others."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from headrecon.artifacts import artifact_key
from headrecon.io import load_model, load_sfm, save_eos, save_model
from headrecon.provenance import files_source_id, recipe_source_id, source_id_of
from headrecon.synthetic import toy_model

REPO = Path(__file__).resolve().parents[1]

_SCRIPT = r"""
import json, sys
from headrecon.artifacts import artifact_key
from headrecon.io import load_sfm
from headrecon.synthetic.default import DefaultConfig, default_models
d = default_models(sys.argv[1], config=DefaultConfig(n_head=8, n_face=8, n_test=2,
                                                     head_components=5, face_components=5))
sfm = load_sfm(sys.argv[2])
ids = {"head": d.head_model.info.source_id, "face": d.face_model.info.source_id,
       "imported": sfm.info.source_id}
keys = {k: artifact_key("dense-map", v, {"detector": "mesh"}) for k, v in ids.items()}
print(json.dumps({"ids": ids, "keys": keys}))
"""


def test_source_ids_and_keys_are_the_same_on_1_and_2_threads(tmp_path):
    """The synthetic default built, and a model imported, in processes with 1 and 2 BLAS
    threads declare the same source ids, so their artifacts have the same keys."""
    eos = save_eos(toy_model(), tmp_path / "toy.bin")
    out = []
    for n in (1, 2):
        env = {**os.environ, "OMP_NUM_THREADS": str(n), "MKL_NUM_THREADS": str(n),
               "OPENBLAS_NUM_THREADS": str(n), "PYTHONPATH": str(REPO)}
        r = subprocess.run([sys.executable, "-c", _SCRIPT, str(tmp_path / f"cache{n}"),
                            str(eos)], env=env, capture_output=True, text=True, timeout=600,
                           check=True)
        out.append(json.loads(r.stdout.strip().splitlines()[-1]))
    assert out[0] == out[1]
    ids = out[0]["ids"]
    assert ids["head"].startswith("synthetic-default@synthetic-v1.0:")
    assert ids["imported"].startswith("sfm@1:") and len(set(ids.values())) == 3


def test_an_imported_id_is_the_files_and_not_their_place(tmp_path):
    eos = save_eos(toy_model(), tmp_path / "a" / "toy.bin")
    moved = tmp_path / "b" / "toy.bin"
    moved.parent.mkdir()
    moved.write_bytes(eos.read_bytes())
    assert load_sfm(eos).info.source_id == load_sfm(moved).info.source_id
    assert load_sfm(moved).info.source_id == files_source_id("sfm", "1", [moved])
    moved.write_bytes(eos.read_bytes() + b"\0")  # other bytes, another model
    assert files_source_id("sfm", "1", [moved]) != files_source_id("sfm", "1", [eos])


def test_the_native_format_keeps_the_source_id(tmp_path):
    m = toy_model()
    assert m.info.source_id.startswith("synthetic-toy@")
    again = load_model(save_model(m, tmp_path / "m.npz"))
    assert again.info.source_id == m.info.source_id


def test_an_older_native_file_gets_its_files_id_with_one_warning(tmp_path, caplog):
    path = save_model(toy_model(), tmp_path / "old.npz")
    # rewrite metadata.json without source_id, as files written before it
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(bytes(arrays["metadata.json"]).decode())
    del meta["info"]["source_id"]
    arrays["metadata.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    assert zipfile.is_zipfile(path)
    with caplog.at_level(logging.WARNING, logger="headrecon.io.native"):
        a = load_model(path)
        b = load_model(path)
    assert a.info.source_id == b.info.source_id == files_source_id("native-file", "1", [path])
    assert caplog.text.count("declares no source id") == 1


def test_derived_models_declare_their_recipe():
    m = toy_model()
    part = m.marginal(np.arange(100))
    assert part.info.source_id.startswith("marginal@1:")
    assert part.info.source_id != m.info.source_id
    assert m.marginal(np.arange(100)).info.source_id == part.info.source_id
    assert m.marginal(np.arange(101)).info.source_id != part.info.source_id
    assert recipe_source_id("r", "1", {"a": 1}, ["x"]) != recipe_source_id("r", "1", {"a": 1},
                                                                           ["y"])


def test_an_undeclared_model_is_keyed_by_its_digest_with_a_warning(caplog):
    m = toy_model()
    bare = m.replace(info=m.info.__class__(name="bare"))
    with caplog.at_level(logging.WARNING, logger="headrecon.provenance"):
        sid = source_id_of(bare)
    assert sid == f"undeclared@1:{bare.digest()}" and "declares no source id" in caplog.text
    assert artifact_key("x", sid) != artifact_key("x", m.info.source_id)
