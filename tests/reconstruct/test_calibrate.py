"""The package's noise calibration: checkpoints per view, resumption, the stored artifact.

The fits are replaced by a stand-in (each view's observation is the true face+ear
coefficients plus noise seeded by the view's image), so these tests check the bookkeeping
in seconds; ``tests/cli/test_calibrate_cli.py`` runs the real fits and a real SIGKILL."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.artifacts import ArtifactStore
from headrecon.reconstruct import RegressorConfig, cached_regressor
from headrecon.reconstruct import calibrate as C
from headrecon.reconstruct.noise import Observations, _feature_truth, find_noise

N = 8


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from headrecon.io import resolve_model

    model = resolve_model("synthetic-head")
    store = ArtifactStore(tmp_path_factory.mktemp("reg") / "artifacts", read_only=())
    reg = cached_regressor(model, RegressorConfig(), store=store).with_noise(None)
    return model, reg


def _render(meshes, landmarks, yaws, *, size, seed):
    """One flat image per mesh whose value is its seed (what the stand-in fit reads)."""
    return [np.full((4, 4, 3), seed % 251, np.uint8) for _ in meshes]


def _observe(model, regressor, views, truths, **_kw):
    (v,) = views
    rng = np.random.default_rng([int(v.image[0, 0, 0]), int(v.yaw_deg) + 90])
    p_true = model.shape.coefficients(truths.reshape(1, -1, 3))
    f = _feature_truth(regressor, p_true)
    y = f + rng.normal(0, 0.05, f.shape)
    return Observations(y + rng.normal(0, 0.02, f.shape), y, np.asarray(p_true), truths,
                        ("x",))


class _Killed(Exception):
    pass


def test_an_interrupted_calibration_resumes_with_only_the_missing_views(setup, tmp_path,
                                                                        monkeypatch):
    """Stopped after 3 views (an exception from the progress callback, as a kill would),
    the calibration leaves 3 checkpoints and no artifact; the next call reads them,
    computes the other 5 and stores what an uninterrupted run stores (the same numbers:
    each view has its own render seed)."""
    model, reg = setup
    monkeypatch.setattr(C, "observe_views", _observe)
    cfg = C.NoiseCalibrationConfig(n_views=N)

    whole = C.calibrate_noise(model, reg, config=cfg, render_views=_render,
                              store=ArtifactStore(tmp_path / "a", read_only=()))
    assert (whole.computed, whole.reused, whole.existing) == (N, 0, False)

    store = ArtifactStore(tmp_path / "b", read_only=())
    seen = []

    def stop_after_three(stage, done, total):
        seen.append((stage, done, total))
        if done == 3:
            raise _Killed

    with pytest.raises(_Killed):
        C.calibrate_noise(model, reg, config=cfg, render_views=_render, store=store,
                          progress=stop_after_three)
    folder = C.work_folder(model, cfg, store)
    assert sorted(p.name for p in folder.glob("view-*.npz")) == [
        f"view-{i:05d}.npz" for i in range(3)]
    assert find_noise(model, cfg.regressor, store=store) is None
    assert seen[0] == ("calibration views", 0, N)

    calls = []
    got = C.calibrate_noise(model, reg, config=cfg, render_views=_render, store=store,
                            progress=lambda *a: calls.append(a))
    assert (got.computed, got.reused, got.existing) == (N - 3, 3, False)
    assert calls[0] == ("calibration views", 3, N) and calls[-1][1] == N
    assert not folder.exists()  # the checkpoints go once the artifact is written
    for name in whole.noise.cov:
        np.testing.assert_array_equal(got.noise.cov[name], whole.noise.cov[name])
        np.testing.assert_array_equal(got.noise.bias[name], whole.noise.bias[name])
    assert got.artifact.key == whole.artifact.key
    # reconstruct finds it: same key as every calibration of this model and regressor
    noise, art = find_noise(model, cfg.regressor, store=store)
    assert art.key == got.artifact.key and noise.n_views == N
    # and asking again computes nothing
    again = C.calibrate_noise(model, reg, config=cfg, render_views=_render, store=store)
    assert again.existing and again.computed == 0


def test_the_checkpoints_are_keyed_by_what_makes_the_views(setup, tmp_path):
    """Another view count, seed or image size has its own work folder: a resumed run never
    mixes views of another calibration."""
    model, _ = setup
    store = ArtifactStore(tmp_path, read_only=())
    base = C.NoiseCalibrationConfig(n_views=N)
    folders = {C.work_folder(model, c, store) for c in (
        base, C.NoiseCalibrationConfig(n_views=N + 1), C.NoiseCalibrationConfig(
            n_views=N, seed=1), C.NoiseCalibrationConfig(n_views=N, size=320))}
    assert len(folders) == 4


def test_a_calibration_needs_at_least_five_views():
    from headrecon.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="n_views: expected an int >= 5"):
        C.NoiseCalibrationConfig(n_views=4)
