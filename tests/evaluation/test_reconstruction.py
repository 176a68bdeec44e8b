"""The head-reconstruction protocol (paper Tables 1-2) against constructed ground truth."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from headrecon.evaluation.reconstruction import (
    HeadTestSet,
    TestView,
    evaluate_reconstruction,
    head_errors,
    synthetic_head_test_set,
    view_yaws,
)
from headrecon.mesh import Mesh
from headrecon.reconstruct import (
    RegressorConfig,
    cached_regressor,
    fit_regressor,
    load_regressor,
    save_regressor,
)
from headrecon.registration import SimilarityTransform
from headrecon.synthetic import DefaultConfig, default_models

SMALL = DefaultConfig(n_head=80, n_face=40, n_test=4, head_components=30, face_components=20,
                      seed=5)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return default_models(tmp_path_factory.mktemp("eval-rec"), config=SMALL)


@pytest.fixture(scope="module")
def tests_set(synth, tmp_path_factory):
    return synthetic_head_test_set(3, synth_cache(synth), config=SMALL)


def synth_cache(synth):
    # default_models caches by config under the directory it was given; reuse the fixture's
    return None


@pytest.fixture(scope="module")
def regressor(synth):
    return fit_regressor(synth.head_model, RegressorConfig(n_heads=1000),
                         torch.Generator().manual_seed(0))


def _rotation(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_same_surface_under_a_similarity_scores_zero(synth):
    head = synth.test_head_mesh(0, "head")
    lm = synth.head_model.landmarks
    tf = SimilarityTransform(_rotation(25.0), np.array([10.0, -40.0, 5.0]), 1.15)
    recon = Mesh(tf.apply(head.vertices), head.faces)
    e = head_errors(recon, lm, head, lm)
    assert e.mm.max() < 1e-6
    assert e.scale == pytest.approx(1 / 1.15, rel=1e-6)
    eye = np.linalg.norm(np.subtract(*lm.subset(("ibug37", "ibug46")).positions(head.vertices)))
    assert e.eye_distance_mm == pytest.approx(eye)


def test_a_known_bump_is_measured_where_it_is(synth):
    """Push the cranium out by 3 mm along the normals: with landmark alignment only (face
    and ears unchanged) the cranium errors are ~3 mm and the face's ~0."""
    model = synth.head_model
    head = synth.test_head_mesh(0, "head")
    cranium = model.region("cranium")
    v = head.vertices.copy()
    v[cranium] += 3.0 * head.vertex_normals[cranium]
    recon = Mesh(v, head.faces)
    e = head_errors(recon, model.landmarks, head, model.landmarks, icp_iterations=0)
    inner = np.setdiff1d(cranium, np.unique(head.faces[np.isin(head.faces, np.setdiff1d(
        np.arange(head.n_vertices), cranium)).any(1)]))
    assert np.median(e.mm[inner]) == pytest.approx(3.0, abs=0.15)
    # The face barely moves (a few ear landmarks sit on displaced vertices).
    assert np.median(e.mm[model.region("face_inner")]) < 0.1
    np.testing.assert_allclose(e.normalised, e.mm / e.eye_distance_mm)
    # ICP may only reduce the pooled error (it minimises it over similarities).
    e_icp = head_errors(recon, model.landmarks, head, model.landmarks)
    assert e_icp.mm.mean() <= e.mm.mean() + 1e-9


def test_ground_truth_face_beats_the_mean_head(synth, tests_set, regressor):
    model = synth.head_model
    views = [TestView(i, 0.0, None, None) for i in range(len(tests_set))]
    (sc,) = evaluate_reconstruction([("head", model)], tests_set, views, modes=("gt_face",),
                                    regressors={"head": regressor})
    assert sc.n_views == 3 and sc.n_failed == 0
    assert set(sc.regions) == {"face", "cranium", "ears", "neck"}
    mean_head = model.mesh(model.shape.mean)
    base = np.mean([head_errors(mean_head, model.landmarks, t, tests_set.landmarks).mm.mean()
                    for t in tests_set.meshes])
    assert sc.mm["all"]["mean"] < 0.7 * base
    assert 0.5 < sc.curve.auc_simpson <= 1.0
    assert sc.vertex_mean_mm.shape == (tests_set.meshes[0].n_vertices,)
    # Exact inputs: the noise-free conditional, and the record says so.
    assert sc.methods() == "gaussian" and sc.summary()["method"] == "gaussian"
    assert {v["method"] for v in sc.per_view} == {"gaussian"}
    # every view scores the same vertices: the pooled exact AUC is the mean of the views',
    # and its standard error is that of the three heads' AUCs
    per = np.array([v["auc_fine"] for v in sc.per_view])
    assert sc.curve.auc_fine == pytest.approx(per.mean(), abs=1e-12)
    assert sc.auc_se == pytest.approx(per.std(ddof=1) / np.sqrt(3), abs=1e-12)
    assert sc.summary()["auc_se"] == sc.auc_se > 0


def test_method_noisy_needs_a_calibration(synth, tests_set, regressor):
    from headrecon.errors import InvalidInputError

    views = [TestView(0, 0.0, None, None)]
    assert regressor.noise is None
    with pytest.raises(InvalidInputError, match="observation-noise calibration.*'head'"):
        evaluate_reconstruction([("head", synth.head_model)], tests_set, views,
                                modes=("gt_face",), regressors={"head": regressor},
                                method="noisy")
    with pytest.raises(InvalidInputError, match="method: expected one of"):
        evaluate_reconstruction([("head", synth.head_model)], tests_set, views,
                                modes=("gt_face",), regressors={"head": regressor},
                                method="bogus")


def test_a_photo_without_a_face_counts_as_failed(synth, tests_set, regressor, landmark_cache):
    model = synth.head_model
    blank = np.full((240, 240, 3), 200, np.uint8)
    views = [TestView(0, 0.0, blank, None)]
    # this small synthetic build has no refined dense map: its NICP map, asked for
    (sc,) = evaluate_reconstruction([("head", model)], tests_set, views, modes=("fitted",),
                                    regressors={"head": regressor}, cache=landmark_cache,
                                    allow_initial_map=True)
    assert sc.n_failed == 1
    assert sc.curve.failure_rate == 1.0 and sc.curve.auc_simpson == 0.0
    assert "expected a face" in sc.per_view[0]["error"]


def test_view_yaws_cycle_or_cover_every_angle():
    assert view_yaws(3, (-20.0, 20.0), False) == [(0, -20.0), (1, 20.0), (2, -20.0)]
    assert len(view_yaws(3, (-20.0, 0.0, 20.0), True)) == 9


def test_regressor_round_trip_and_checks(synth, regressor, tmp_path):
    model = synth.head_model
    path = tmp_path / "reg.npz"

    save_regressor(regressor, path, model_digest=model.digest())
    back = load_regressor(path, model)
    v = synth.test_head_mesh(1, "head").vertices
    f = regressor.features_of(v)
    m = len(regressor.face_ids)
    for method in ("lstsq", "ridge", "gaussian"):
        a = regressor.predict(f[:m], f[m:], method=method).vertices
        b = back.predict(f[:m], f[m:], method=method).vertices
        np.testing.assert_array_equal(a, b)
    from headrecon.errors import InvalidInputError

    other = default_models(tmp_path / "other", config=DefaultConfig(
        n_head=60, n_face=40, n_test=2, head_components=20, face_components=10, seed=9))
    with pytest.raises(InvalidInputError, match="another model"):
        load_regressor(path, other.head_model)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InvalidInputError, match="not a headrecon regressor"):
        load_regressor(tmp_path / "bad.npz", model)


def test_cached_regressor_is_reused(synth, tmp_path):
    cfg = RegressorConfig(n_heads=500, seed=3)
    a = cached_regressor(synth.head_model, cfg, tmp_path)
    files = list((tmp_path / "artifacts" / "regressor").glob("*.npz"))
    assert len(files) == 1
    assert a.artifacts[0]["path"] == str(files[0]) and a.artifacts[0]["kind"] == "regressor"
    assert a.artifacts[0]["source_id"] == synth.head_model.info.source_id
    mtime = files[0].stat().st_mtime_ns
    b = cached_regressor(synth.head_model, cfg, tmp_path)
    assert files[0].stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(a.gaussian.regression.weight, b.gaussian.regression.weight)


def test_cli_evaluate_reconstruction_takes_negative_yaws_either_way():
    from headrecon.cli.main import build_parser

    base = ["evaluate", "reconstruction", "--models", "m", "-o", "out"]
    for form in (["--yaws", "-20", "-10", "0", "20"], ["--yaws=-20,-10,0,20"],
                 ["--yaws", "-20", "-10", "0,20"]):
        args = build_parser().parse_args(base + form)
        assert ",".join(args.yaws).split(",") == ["-20", "-10", "0", "20"], form
    assert build_parser().parse_args(base).yaws == ["-20,-10,0,10,20"]
    assert build_parser().parse_args(base).method is None
    assert build_parser().parse_args(base + ["--method", "noisy"]).method == "noisy"


@pytest.mark.render
def test_cli_evaluate_reconstruction(tmp_path, landmark_cache):
    out = tmp_path / "eval"
    r = subprocess.run(
        [sys.executable, "-m", "headrecon", "evaluate", "reconstruction", "--models",
         "synthetic-head", "--n-heads", "2", "--yaws=-20,20", "-o", str(out), "--json",
         "--cache-dir", str(landmark_cache)],
        capture_output=True, text=True, timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)
    assert res["n_views"] == 2 and [v["yaw_deg"] for v in res["scores"][0]["per_view"]] == [
        -20.0, 20.0]
    modes = {s["mode"]: s for s in res["scores"]}
    assert set(modes) == {"fitted", "gt_face"}
    for s in modes.values():
        assert 0.0 <= s["auc"] <= 1.0 and 0.0 <= s["failure_rate"] <= 1.0
    # The fitted views use the shipped calibration's noisy regression and record it; the
    # ground-truth face the noise-free conditional.
    assert modes["fitted"]["method"].startswith("noisy (")
    assert {v["method"] for v in modes["fitted"]["per_view"]} == {"noisy"}
    assert modes["gt_face"]["method"] == "gaussian"
    assert res["method"] == {"synthetic-head fitted": modes["fitted"]["method"],
                             "synthetic-head gt_face": "gaussian"}
    assert res["method_option"] == "default"
    # The ground-truth face is a better regressor input than a fit from a photo.
    assert modes["gt_face"]["mm"]["all"]["mean"] < modes["fitted"]["mm"]["all"]["mean"]
    for f in ("reconstruction.json", "ced.png", "ced_regions.png", "error_maps.png"):
        assert (out / f).stat().st_size > 0
    assert json.loads((out / "reconstruction.json").read_text())["n_heads"] == 2


def test_cli_rejects_bad_modes(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "headrecon", "evaluate", "reconstruction", "--models",
         "synthetic-head", "--modes", "fitted,bogus", "-o", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "--modes" in r.stderr and "bogus" in r.stderr
    assert not (tmp_path / "x").exists()


def test_cli_rejects_a_negative_ear_refit_noise_before_any_work(tmp_path, capsys):
    from headrecon.cli.main import main

    assert main(["evaluate", "reconstruction", "--models", "synthetic-head",
                 "--ear-refit-sigma", "-1", "-o", str(tmp_path / "x")]) == 2
    assert "--ear-refit-sigma" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_test_set_type_is_not_collected():
    assert HeadTestSet.__test__ is False and TestView.__test__ is False


@pytest.mark.render
def test_cli_scores_a_directory_of_test_meshes(tmp_path, landmark_cache, capsys):
    from headrecon.cli.main import main
    from headrecon.io import write_mesh

    d = default_models(landmark_cache)
    heads = tmp_path / "heads"
    for i in range(2):
        write_mesh(d.test_head_mesh(i, "head"), heads / f"h{i}.obj")
    out = tmp_path / "eval"
    rc = main(["evaluate", "reconstruction", "--models", "synthetic-head", "--test-heads",
               str(heads), "--modes", "gt_face", "-o", str(out), "--json",
               "--cache-dir", str(landmark_cache)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    (s,) = res["scores"]
    assert res["n_heads"] == 2 and s["mode"] == "gt_face" and s["n_failed"] == 0
    # Exact heads of the synthetic population on the model's own template: the regressor
    # recovers them to about a millimetre.
    assert s["mm"]["all"]["mean"] < 2.0
    (tmp_path / "bad").mkdir()
    write_mesh(d.test_head_mesh(0, "face"), tmp_path / "bad" / "f.obj")
    rc = main(["evaluate", "reconstruction", "--models", "synthetic-head", "--test-heads",
               str(tmp_path / "bad"), "-o", str(tmp_path / "e2"),
               "--cache-dir", str(landmark_cache)])
    assert rc == 2
    assert "f.obj" in capsys.readouterr().err


def _run(test_heads: str, scores: dict) -> dict:
    """An `evaluate reconstruction` result with per-view AUCs: (model, mode) -> {(head,
    yaw): auc}."""
    return {"test_heads": test_heads, "scores": [
        {"model": m, "mode": mode, "per_view": [
            {"head": h, "yaw_deg": y, "auc_fine": a} for (h, y), a in views.items()]}
        for (m, mode), views in scores.items()]}


def test_compare_runs_pairs_views_and_gives_the_standard_error_over_heads():
    from headrecon.errors import InvalidInputError
    from headrecon.evaluation.reconstruction import compare_runs

    a = {("m", "fitted"): {("h1", -10.0): 0.70, ("h1", 10.0): 0.80, ("h2", 0.0): 0.60,
                           ("h3", 0.0): 0.90, ("h9", 0.0): 0.50}}
    b = {("m", "fitted"): {("h1", -10.0): 0.74, ("h1", 10.0): 0.80, ("h2", 0.0): 0.66,
                           ("h3", 0.0): 0.90}}
    (r,) = compare_runs(_run("T", a), _run("T", b))
    # per head: h1 (0.04 + 0) / 2 = 0.02, h2 0.06, h3 0; h9 is only in A
    d = np.array([0.02, 0.06, 0.0])
    assert r["n_views"] == 4 and r["n_heads"] == 3
    assert r["difference"] == pytest.approx(d.mean())
    assert r["se"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
    assert r["auc_a"] == pytest.approx(0.75) and r["auc_b"] == pytest.approx(0.775)
    # one model of a run against another model of the other
    two = _run("T", {("x", "fitted"): b[("m", "fitted")], ("m", "fitted"): a[("m", "fitted")]})
    (r2,) = compare_runs(_run("T", a), two, model_a="m", model_b="x")
    assert r2["model_b"] == "x" and r2["difference"] == pytest.approx(d.mean())
    with pytest.raises(InvalidInputError, match="different test heads"):
        compare_runs(_run("T", a), _run("U", b))
    with pytest.raises(InvalidInputError, match="nothing|no model, mode"):
        compare_runs(_run("T", a), _run("T", {("m", "gt_face"): b[("m", "fitted")]}))
    old = _run("T", b)
    del old["scores"][0]["per_view"][0]["auc_fine"]
    with pytest.raises(InvalidInputError, match="no per-view AUC"):
        compare_runs(_run("T", a), old)


def test_cli_evaluate_compare_reads_run_folders_and_refuses_other_files(tmp_path, capsys):
    import json

    from headrecon.cli.main import main

    views = {("h1", 0.0): 0.7, ("h2", 0.0): 0.8}
    for name, shift in (("a", 0.0), ("b", 0.01)):
        (tmp_path / name).mkdir()
        run = _run("T", {("m", "fitted"): {k: v + shift for k, v in views.items()}})
        (tmp_path / name / "reconstruction.json").write_text(json.dumps(run))
    assert main(["evaluate", "compare", str(tmp_path / "a"), str(tmp_path / "b"),
                 "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)["comparisons"]
    assert r["difference"] == pytest.approx(0.01) and r["se"] == pytest.approx(0.0, abs=1e-12)
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["evaluate", "compare", str(tmp_path / "a"), str(tmp_path / "bad.json")]) != 0
    assert "not JSON" in capsys.readouterr().err
    assert main(["evaluate", "compare", str(tmp_path / "a"), str(tmp_path / "none")]) != 0
    assert "no such file" in capsys.readouterr().err
