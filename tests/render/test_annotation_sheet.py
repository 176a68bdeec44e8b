"""``annotation_sheet``: the picture ``models prepare`` writes for a person to check."""

from __future__ import annotations

import numpy as np


def test_sheet_shows_regions_and_landmarks_in_every_view():
    from headrecon.render import annotation_sheet
    from headrecon.synthetic import default_models

    model = default_models().head_model
    sheet = annotation_sheet(model, yaws=(0.0, 90.0), size=128)
    assert sheet.dtype == np.uint8 and sheet.shape[2] == 3
    assert sheet.shape[1] > 2 * 128   # two tiles side by side
    red = (sheet[..., 0] > 180) & (sheet[..., 1] < 60) & (sheet[..., 2] < 60)   # iBUG dots
    blue = (sheet[..., 2] > 180) & (sheet[..., 0] < 80) & (sheet[..., 1] < 100)  # ear dots
    assert red.sum() > 50 and blue.sum() > 5
