"""Rendered ear-training crops (headrecon.render.ear_crops): the true ear points lie inside
their crops, and a seed fixes every crop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from headrecon.ears.crop import CROP_SIZE
from headrecon.ears.train import EarCropSet, RenderConfig
from headrecon.errors import DependencyError

from ..conftest import unavailable
from ..ears._standin import standin_model

pytestmark = pytest.mark.render


def _crops(seed: int) -> EarCropSet:
    from headrecon.render.ear_crops import render_ear_crops

    try:
        return render_ear_crops(standin_model(), 2, torch.Generator().manual_seed(seed),
                                RenderConfig(image_size=160, views_per_head=2))
    except DependencyError as exc:
        unavailable(f"no offscreen OpenGL: {exc}")


def test_ear_crops_show_the_ear_at_its_points():
    data = _crops(0)
    assert len(data) == 4 and data.crops.shape == (4, CROP_SIZE, CROP_SIZE)
    assert data.crops.dtype == np.uint8 and data.points.shape == (4, 20, 2)
    assert set(data.sides) <= {"left", "right"}
    # the jitter moves the crop by at most 15 % and scales it by 0.8-1.3 around the
    # points' box, so every point stays inside the crop
    assert np.isfinite(data.points).all()
    assert (data.points > 0).all() and (data.points < CROP_SIZE - 1).all()
    # every view draws its own pose, light and background
    assert len({c.tobytes() for c in data.crops}) == len(data)


def test_ear_crops_are_fixed_by_the_seed():
    a, b = _crops(3), _crops(3)
    np.testing.assert_array_equal(a.crops, b.crops)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.sides == b.sides
