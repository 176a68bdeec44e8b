"""detect -> fit -> ears -> regress on the committed example image (a synthetic person)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from headrecon.fitting import FitConfig
from headrecon.reconstruct import RegressorConfig, fit_regressor, reconstruct
from headrecon.synthetic import DefaultConfig, default_models

EXAMPLE = Path(__file__).resolve().parents[2] / "assets" / "example_synthetic.png"


@pytest.mark.render
def test_reconstruct_example_image(tmp_path_factory, landmark_cache):
    d = default_models(tmp_path_factory.mktemp("rec-synth"),
                       config=DefaultConfig(n_head=80, n_face=40, n_test=2, head_components=30,
                                            face_components=20, seed=4))
    model = d.head_model
    reg = fit_regressor(model, RegressorConfig(n_heads=1000), torch.Generator().manual_seed(0))
    rec = reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache,
                      fit_config=FitConfig(iterations=20))
    assert rec.head.n_vertices == model.n_vertices
    assert np.isfinite(rec.head.vertices).all() and np.isfinite(rec.head_expression.vertices).all()
    # The example is rendered at yaw +20: the subject's right ear faces the camera.
    assert rec.ear_source == "lifted-right"
    assert set(rec.timings) >= {"detect", "fit", "ears", "regress"}
    assert (rec.std_mm >= 0).all()
    # The ablation: regress from the fitted model's own ears; the fit is the same, so the
    # heads differ only through the ear inputs.
    fe = reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache,
                     fit_config=FitConfig(iterations=20), ears="fitted")
    assert fe.ear_source == "model"
    np.testing.assert_allclose(fe.fitted.vertices, rec.fitted.vertices)
    assert not np.allclose(fe.head.vertices, rec.head.vertices)
    from headrecon.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="ears"):
        reconstruct(EXAMPLE, model, regressor=reg, cache=landmark_cache,
                    fit_config=FitConfig(iterations=1), ears="both")
