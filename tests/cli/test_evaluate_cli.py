"""``headrecon evaluate intrinsic`` on a tiny synthetic default (about 15 s)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.evaluate import parse_components
from headrecon.cli.main import main
from headrecon.errors import InvalidInputError, TopologyError
from headrecon.evaluation import synthetic_template_of
from headrecon.io import save_model, write_mesh
from headrecon.model import ModelInfo
from headrecon.pca import fit_pca
from headrecon.synthetic import DefaultConfig, default_models

TINY = DefaultConfig(n_head=12, n_face=12, n_test=4, head_components=8, face_components=8,
                     seed=5)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cache = tmp_path_factory.mktemp("eval-cache")
    d = default_models(cache, config=TINY)
    root = tmp_path_factory.mktemp("eval-models")
    save_model(d.head_model, root / "head.npz")
    save_model(d.face_model, root / "face.npz")
    return d, cache, root


def _run(capsys, *argv) -> tuple[int, dict | None, str]:
    rc = main(list(map(str, argv)))
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if rc == 0 and cap.out.strip().startswith("{") else None), \
        cap.err


def test_parse_components():
    assert parse_components("5:20:5") == [5, 10, 15, 20]  # stop included
    assert parse_components("3,1,3") == [1, 3]
    with pytest.raises(InvalidInputError, match="START:STOP"):
        parse_components("5:x")


def test_synthetic_test_heads_of_the_models_own_build(tiny, tmp_path, capsys):
    d, cache, root = tiny
    out = tmp_path / "out"
    rc, res, err = _run(capsys, "evaluate", "intrinsic", root / "head.npz", root / "face.npz",
                        "--test", "synthetic", "-o", out, "--components", "2:10:2",
                        "--samples", "40", "--regions", "face_inner", "--cache-dir", cache,
                        "--json")
    assert rc == 0, err
    on_disk = json.loads((out / "intrinsic.json").read_text())
    assert on_disk == res
    head, face = res["models"]
    assert head["n_test"] == face["n_test"] == TINY.n_test
    # 8 components: k = 10 is reported as not evaluated, not padded.
    assert head["ks_not_evaluated"] == [10] and head["curves"]["ks"] == [2, 4, 6, 8]
    # Independent generalization: project the tiny build's held-out heads (not the big
    # default's) on the head template by hand.
    m = d.head_model.shape
    x = np.stack([d.test_head_mesh(i, "head").vertices for i in range(TINY.n_test)])
    for k, g in zip(head["curves"]["ks"], head["curves"]["generalization_mm"], strict=True):
        c = (x - m.mean).reshape(len(x), -1) @ m.basis[:, :k]
        rec = (c @ m.basis[:, :k].T).reshape(x.shape) + m.mean
        assert g == pytest.approx(np.linalg.norm(rec - x, axis=-1).mean(), rel=1e-9)
    ratio = np.cumsum(m.variances) / m.variances.sum()
    np.testing.assert_allclose(head["curves"]["compactness"], ratio[[1, 3, 5, 7]], rtol=1e-12)
    # More components never represent held-out shapes worse (nested projections).
    assert np.all(np.diff(head["curves"]["generalization_mm"]) <= 1e-12)
    assert np.all(np.asarray(face["curves"]["specificity_mm"]) > 0)
    assert set(head["curves"]["generalization_regions_mm"]) == {"face_inner"}
    assert head["table"][0]["k"] == 20 and head["table"][0]["missing"]
    assert (out / "intrinsic.png").stat().st_size > 10_000
    cfg = json.loads((out / "evaluate-intrinsic.config.json").read_text())
    assert cfg["config"]["components_resolved"] == [2, 4, 6, 8, 10]


def test_mesh_directory_and_an_untagged_model(tiny, tmp_path, capsys):
    """A model built from the test meshes themselves represents them exactly with all its
    components (generalization 0 up to round-off), whether read from disk or not."""
    d, cache, _ = tiny
    x = d.test_head_vertices("head")
    meshes = tmp_path / "meshes"
    for i, v in enumerate(x):
        write_mesh(d.head_model.mesh(v), meshes / f"h{i}.ply")
    own = d.head_model.replace(shape=fit_pca(x, d.head_model.faces), info=ModelInfo(name="own"))
    save_model(own, tmp_path / "own.npz")
    out = tmp_path / "out"
    rc, res, err = _run(capsys, "evaluate", "intrinsic", tmp_path / "own.npz", "--test", meshes,
                        "-o", out, "--components", "1:3", "--samples", "20", "--json")
    assert rc == 0, err
    g = res["models"][0]["curves"]["generalization_mm"]
    assert g[-1] < 1e-4  # PLY stores float32: ~1e-5 mm of round-off at 100 mm
    assert g[0] > 0.1
    # No synthetic tag: matched by vertex count and faces, taken from the default build.
    assert synthetic_template_of(own) == ("head", None)
    bad = own.replace(shape=fit_pca(x, d.head_model.faces[::-1].copy()))
    with pytest.raises(TopologyError, match="other faces"):
        synthetic_template_of(bad)


def test_wrong_topology_and_missing_region_are_errors(tiny, tmp_path, capsys):
    d, cache, root = tiny
    meshes = tmp_path / "meshes"
    write_mesh(d.face_model.template, meshes / "f.ply")
    rc, _, err = _run(capsys, "evaluate", "intrinsic", root / "head.npz", "--test", meshes,
                      "-o", tmp_path / "o", "--samples", "5")
    assert rc == 2 and f"{d.head_model.n_vertices} vertices" in err and "13618" in err
    rc, _, err = _run(capsys, "evaluate", "intrinsic", root / "head.npz", "--test",
                      "synthetic", "-o", tmp_path / "o", "--regions", "nose",
                      "--cache-dir", cache)
    assert rc == 2 and "'nose'" in err


def test_reconstruction_fit_settings_are_checked_before_any_work(tmp_path, capsys):
    """`evaluate reconstruction --set` with an unknown field, and `reconstruct --set` with
    a bad value, stop with exit code 2 naming it, before a model is loaded or a view
    rendered (no output folder is made)."""
    out = tmp_path / "o"
    rc, _, err = _run(capsys, "evaluate", "reconstruction", "--models", "synthetic-head",
                      "--photometric", "--set", "no_such_field=1", "-o", out)
    assert rc == 2 and "no_such_field" in err and not out.exists()
    rc, _, err = _run(capsys, "reconstruct", "photo.jpg", "-o", out, "--set",
                      "iterations=many")
    assert rc == 2 and "iterations" in err and not out.exists()
