"""Skin albedos for synthetic renders.

A small palette of sRGB skin colours (display values in [0, 1], the colour space the
renderer takes, see :mod:`headrecon.render.renderer`) spanning light to dark skin, one per
Fitzpatrick type, from typical swatches. They are plausible appearance variation for test
renders, not a colorimetric model.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rng import standard_normal, uniform

__all__ = ["SKIN_TONES", "sample_skin_tone", "skin_colors", "face_feature_colors"]

# name -> sRGB colour in [0, 1]
SKIN_TONES: dict[str, tuple[float, float, float]] = {
    "type1": (0.93, 0.80, 0.72),
    "type2": (0.87, 0.71, 0.60),
    "type3": (0.78, 0.60, 0.48),
    "type4": (0.66, 0.48, 0.35),
    "type5": (0.50, 0.34, 0.24),
    "type6": (0.33, 0.22, 0.16),
}


def sample_skin_tone(generator: torch.Generator | None, *, jitter: float = 0.03) -> np.ndarray:
    """A random albedo (3,): a palette entry, blended with its neighbour and jittered.

    Args:
        generator: torch.Generator (seeded for repeatable renders).
        jitter: standard deviation of the per-channel perturbation.
    """
    tones = np.array(list(SKIN_TONES.values()))
    u = uniform((2,), generator)
    pos = u[0] * (len(tones) - 1)
    i = int(np.floor(pos))
    j = min(i + 1, len(tones) - 1)
    w = pos - i
    rgb = (1 - w) * tones[i] + w * tones[j]
    rgb = rgb * (1.0 + jitter * standard_normal((3,), generator))
    return np.clip(rgb, 0.0, 1.0)


def skin_colors(
    n_vertices: int,
    tone: np.ndarray,
    generator: torch.Generator | None = None,
    *,
    variation: float = 0.0,
) -> np.ndarray:
    """Per-vertex colours (V, 3): ``tone`` everywhere, optionally with per-vertex noise of
    relative standard deviation ``variation`` (blotchiness)."""
    tone = np.asarray(tone, dtype=np.float64).reshape(1, 3)
    c = np.repeat(tone, n_vertices, axis=0)
    if variation > 0:
        c = c * (1.0 + variation * standard_normal((n_vertices, 1), generator))
    return np.clip(c, 0.0, 1.0)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _polygon_weight(xy: np.ndarray, poly: np.ndarray, soft_mm: float) -> np.ndarray:
    """1 inside the polygon, falling to 0 over ``soft_mm`` outside it (signed distance)."""
    import cv2

    c = poly.astype(np.float32).reshape(-1, 1, 2)
    d = np.array([cv2.pointPolygonTest(c, (float(x), float(y)), True) for x, y in xy])
    return _smoothstep(1.0 + d / soft_mm)


def _polyline_distance(xy: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to a polyline (N, 2)."""
    best = np.full(len(xy), np.inf)
    for a, b in zip(line[:-1], line[1:], strict=True):
        ab = b - a
        t = np.clip(((xy - a) @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
        best = np.minimum(best, np.linalg.norm(xy - (a + t[:, None] * ab), axis=1))
    return best


def face_feature_colors(vertices: np.ndarray, landmarks, colors: np.ndarray, *,
                        brow_rgb=(0.22, 0.16, 0.11), iris_rgb=(0.28, 0.20, 0.14),
                        sclera_rgb=(0.86, 0.85, 0.82), lip_tint=(0.92, 0.62, 0.62)
                        ) -> np.ndarray:
    """Paint eyebrows, eyes (sclera and iris) and lips onto per-vertex ``colors`` from the
    iBUG-68 landmarks of a head in the model frame (+y up, +z out of the face), so that
    renders of an untextured head look like a face to a face detector.

    The features are drawn in the frontal (x, y) projection on the front of the head
    (vertices in front of the landmarks' mean depth minus 30 mm): brows as 4 mm-wide
    strokes along iBUG 18–22 / 23–27, the eye openings (iBUG 37–42 / 43–48) as sclera with
    an iris disc of 0.3× the eye width, the outer lip contour (iBUG 49–60) tinted.
    """
    from ..landmarks import IBUG68

    lm = landmarks.subset(IBUG68).positions(vertices)
    v = np.asarray(vertices, np.float64)
    out = np.array(colors, dtype=np.float64, copy=True)
    front = v[:, 2] > lm[:, 2].mean() - 30.0
    idx = np.nonzero(front)[0]
    xy = v[idx, :2]

    def blend(w: np.ndarray, rgb) -> None:
        c = np.asarray(rgb, np.float64)
        out[idx] = (1 - w[:, None]) * out[idx] + w[:, None] * c

    for a, b in ((17, 22), (22, 27)):  # brows, 0-based iBUG 18-22 and 23-27
        d = _polyline_distance(xy, lm[a:b, :2])
        blend(0.85 * _smoothstep((3.0 - d) / 2.0), brow_rgb)
    for a, b in ((36, 42), (42, 48)):  # eyes
        poly = lm[a:b, :2]
        w = _polygon_weight(xy, poly, 0.8)
        blend(w, sclera_rgb)
        centre = poly.mean(0)
        r = 0.3 * np.linalg.norm(poly[3] - poly[0])
        d = np.linalg.norm(xy - centre, axis=1)
        blend(w * _smoothstep((r - d) / 1.0), iris_rgb)
    w = _polygon_weight(xy, lm[48:60, :2], 1.0)
    tint = out[idx] * np.asarray(lip_tint)
    out[idx] = (1 - w[:, None]) * out[idx] + w[:, None] * tint
    return np.clip(out, 0.0, 1.0)
