"""``evaluate_reconstruction`` with its fitted views on two Ray workers scores the same as
in-process (needs ray: skipped without it, failed under CI=true; tests/conftest.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from headrecon.evaluation.reconstruction import (
    TestView,
    evaluate_reconstruction,
    synthetic_head_test_set,
)
from headrecon.fitting import FitConfig
from headrecon.reconstruct import RegressorConfig, fit_regressor
from headrecon.render import render_test_views
from headrecon.runner import RunnerConfig
from headrecon.synthetic import DefaultConfig, default_models

pytestmark = pytest.mark.usefixtures("needs_ray")

SMALL = DefaultConfig(n_head=80, n_face=40, n_test=4, head_components=30, face_components=20,
                      seed=5)


@pytest.mark.render
def test_fitted_views_on_two_workers_score_as_in_process(tmp_path, landmark_cache):
    synth = default_models(tmp_path / "synth", config=SMALL)
    tests = synthetic_head_test_set(2, tmp_path / "synth", config=SMALL)
    reg = fit_regressor(synth.head_model, RegressorConfig(n_heads=1000),
                        torch.Generator().manual_seed(0))
    views = render_test_views(tests, (-10.0, 10.0), size=320)
    views.append(TestView(0, 0.0, np.full((200, 200, 3), 200, np.uint8), None))  # no face
    # a small population built here has no refined dense map: the initial one, asked for
    kw = dict(modes=("fitted",), regressors={"head": reg}, cache=landmark_cache,
              fit_config=FitConfig(iterations=10), allow_initial_map=True)
    (serial,) = evaluate_reconstruction([("head", synth.head_model)], tests, views, **kw)
    (par,) = evaluate_reconstruction([("head", synth.head_model)], tests, views,
                                     runner=RunnerConfig(workers=2), **kw)
    assert serial.n_failed == par.n_failed == 1
    assert "expected a face" in par.per_view[2]["error"]
    a = [v["mean_mm"] for v in serial.per_view[:2]]
    b = [v["mean_mm"] for v in par.per_view[:2]]
    np.testing.assert_allclose(b, a, atol=1e-6)
    assert abs(par.curve.auc_simpson - serial.curve.auc_simpson) < 1e-9
