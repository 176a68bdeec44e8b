"""The generative population: latent vectors, labels, and identity geometry.

An individual is a latent vector ``z`` (``N_LATENT`` = 37 dims, see :data:`LATENT_NAMES`)
plus labels (``group`` in {0, 1, 2}, ``sex`` in {0 female, 1 male}, ``age`` in years).
Conditional on the labels, ``z ~ N(mu(labels), I)``; ``mu`` is 0 for most dimensions, so the
latent marginal stays close to ``N(0, I)``. ``z`` maps linearly to shape parameters
(:data:`LOADINGS`), and these move the canonical surface (:mod:`.shape`) by fixed fields:

``p(d) = S · ( p̄(d) + Σ_k [a_k⁺ A_k⁺(d) + a_k⁻ A_k⁻(d)] + Σ_j b_j B_j(d) n̄(d) + Σ_m w_m W_m(d) )``

* ``A_k^±`` amplitude fields: the change of the face height field (moved along z) or of the
  skull radius (moved along the ray) for amplitude ``±1``; one field per sign, so the
  response is piecewise linear (bigger and smaller noses differ in shape, not only size);
* ``B_j`` fine facial detail (12 fields of 3.5–7 mm Gaussian bumps on the face) along the
  canonical normal ``n̄``; the head model sees them low-passed (``detail='smooth'``);
* ``W_m`` smooth warps (face width/height, jaw width, nose width/length, mouth width, eye
  spacing/size, midface depth, forehead slope, cranium breadth, asymmetry, ear size/height);
* ``S = diag(exp(s_x), exp(s_y), exp(s_z))`` global size and proportions about the origin.

Shared factors (``size``, ``cephalic``, ``vertical``, ``breadth``, ``robust``, ``depth``)
load on both cranium and face parameters, which is what correlates face and cranium.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from .._validate import as_array
from ..blendshapes import Blendshapes
from ..errors import InvalidInputError, ShapeMismatchError
from ..mesh import Mesh
from ..rng import standard_normal
from . import shape as S
from .templates import Template, _solve_frontal, get_template

__all__ = [
    "LATENT_NAMES",
    "N_LATENT",
    "LOADINGS",
    "EXPRESSION_NAMES",
    "Labels",
    "Individuals",
    "SyntheticPopulation",
    "default_population",
    "sample_individuals",
    "head_mesh",
]

SHARED = ("size", "cephalic", "vertical", "breadth", "robust", "depth")
FACE = ("nose_width", "nose_projection", "nose_bridge", "lip_upper", "lip_lower",
        "mouth_width", "eye_spacing", "eye_size", "chin", "cheeks")
DETAIL = tuple(f"detail_{j:02d}" for j in range(12))
CRANIUM = ("occiput", "vertex", "forehead", "parietal", "asymmetry")
EAR = ("ear_size", "ear_protrusion", "ear_height")
NECK = ("neck",)
LATENT_NAMES: tuple[str, ...] = SHARED + FACE + DETAIL + CRANIUM + EAR + NECK
N_LATENT = len(LATENT_NAMES)

WARPS = ("face_width", "face_height", "jaw_width", "nose_width", "nose_length", "mouth_width",
         "eye_spacing", "eye_size", "midface", "forehead_slope", "parietal", "asymmetry",
         "ear_size", "ear_height")
GLOBAL = ("log_sx", "log_sy", "log_sz")
AMPLITUDES = S.FACE_AMPLITUDES + S.SKULL_AMPLITUDES

# parameter -> {latent: loading}. Units: amplitudes in steps (shape.FACE/SKULL_AMPLITUDES),
# warps in fractions (scalings) or mm (shifts), global in log-scale.
LOADINGS: Mapping[str, Mapping[str, float]] = {
    # global size and proportions (cranium and face together)
    "log_sx": {"size": 0.032, "cephalic": 0.028, "breadth": 0.012},
    "log_sy": {"size": 0.032, "vertical": 0.026},
    "log_sz": {"size": 0.032, "cephalic": -0.024, "depth": 0.010},
    # face warps
    "face_width": {"breadth": 0.022, "cephalic": 0.010},
    "face_height": {"vertical": 0.030, "cephalic": -0.012, "robust": 0.010},
    "jaw_width": {"breadth": 0.040, "robust": 0.020},
    "nose_width": {"nose_width": 0.065, "cephalic": 0.025, "size": 0.015},
    "nose_length": {"vertical": 0.045, "robust": 0.025, "nose_projection": 0.020},
    "mouth_width": {"mouth_width": 0.055, "breadth": 0.015},
    "eye_spacing": {"eye_spacing": 1.0, "breadth": 0.5},
    "eye_size": {"eye_size": 0.035},
    "midface": {"depth": 2.5},
    "forehead_slope": {"depth": -2.0, "forehead": 2.0},
    # cranium-only and ear warps
    "parietal": {"parietal": 0.028},
    "asymmetry": {"asymmetry": 2.5},
    "ear_size": {"ear_size": 0.065, "size": 0.02},
    "ear_height": {"ear_height": 2.5, "vertical": 1.0},
    # face amplitudes
    "brow_ridge": {"robust": 0.8, "depth": 0.3},
    "nose_projection": {"nose_projection": 0.8, "robust": 0.4},
    "nose_bridge": {"nose_bridge": 0.9, "robust": 0.3},
    "nose_tip": {"nose_width": 0.5, "size": 0.3},
    "alar_flare": {"nose_width": 0.6, "cephalic": 0.3},
    "upper_lip": {"lip_upper": 1.0},
    "lower_lip": {"lip_lower": 0.8, "lip_upper": 0.4},
    "chin": {"chin": 0.9, "robust": 0.4},
    "cheekbones": {"breadth": 0.6, "cheeks": 0.4, "robust": 0.3},
    "cheeks": {"cheeks": 0.9},
    "eye_depth": {"robust": 0.6, "depth": -0.4},
    # skull amplitudes
    "occiput": {"occiput": 0.9, "cephalic": -0.4, "robust": 0.3},
    "vertex": {"vertex": 0.9, "vertical": 0.3},
    "forehead": {"forehead": 0.9, "robust": -0.3},
    "jaw_angle": {"breadth": 0.6, "robust": 0.5},
    "neck": {"neck": 0.8, "size": 0.5, "robust": 0.3},
    "ear_protrusion": {"ear_protrusion": 1.0},
}
DETAIL_MM = 0.8  # mm of fine detail per unit latent

# label effects on the latent mean
GROUP_MEANS: Mapping[str, tuple[float, float, float]] = {
    "cephalic": (-0.6, 0.1, 0.6),
    "nose_width": (-0.5, 0.6, -0.1),
    "nose_bridge": (0.5, -0.6, 0.1),
    "lip_upper": (-0.3, 0.6, -0.3),
    "vertical": (0.3, -0.1, -0.2),
    "depth": (0.3, -0.2, -0.1),
}
SEX_EFFECT = {"size": 0.6, "robust": 0.7, "neck": 0.7, "lip_upper": -0.2, "cheeks": -0.3}
AGE_EFFECT = {"ear_size": 0.5, "nose_projection": 0.3, "lip_upper": -0.4, "lip_lower": -0.3,
              "cheeks": 0.2}  # per 15 years from 45

EXPRESSION_NAMES: tuple[str, ...] = ("jaw_open", "smile_left", "smile_right", "brow_raise",
                                     "blink_left", "blink_right", "pucker")


@dataclass(frozen=True, eq=False)
class Labels:
    """Per-individual labels.

    Attributes:
        group: (N,) int64 in {0, 1, 2} (shifts the means of a few face/cranium factors).
        sex: (N,) float64, 0 female / 1 male.
        age: (N,) float64 years in [18, 80].
    """

    group: np.ndarray
    sex: np.ndarray
    age: np.ndarray

    def __len__(self) -> int:
        return len(self.group)

    def take(self, idx: np.ndarray) -> Labels:
        return Labels(self.group[idx], self.sex[idx], self.age[idx])


@dataclass(frozen=True, eq=False)
class Individuals:
    """Sampled individuals.

    Attributes:
        latents: (N, N_LATENT) structured latent vectors.
        labels: their labels.
        seeds: (N,) int64 seeds of each individual's idiosyncratic residual (random bumps
            at random places: an infinite-dimensional part no finite PCA spans, as with
            real scans).
    """

    latents: np.ndarray
    labels: Labels
    seeds: np.ndarray

    def __len__(self) -> int:
        return len(self.latents)

    def take(self, idx: object) -> Individuals:
        idx = np.asarray(idx)
        return Individuals(self.latents[idx], self.labels.take(idx), self.seeds[idx])


def label_mean(labels: Labels) -> np.ndarray:
    """(N, N_LATENT) latent mean for given labels."""
    mu = np.zeros((len(labels), N_LATENT))
    col = {n: i for i, n in enumerate(LATENT_NAMES)}
    for name, means in GROUP_MEANS.items():
        mu[:, col[name]] += np.asarray(means)[labels.group]
    for name, eff in SEX_EFFECT.items():
        mu[:, col[name]] += eff * (labels.sex - 0.5) * 2.0 * 0.5
    for name, eff in AGE_EFFECT.items():
        mu[:, col[name]] += eff * (labels.age - 45.0) / 15.0
    return mu


def sample_individuals(n: int, generator: torch.Generator | None = None) -> Individuals:
    """Draw ``n`` individuals: labels, then ``z ~ N(mu(labels), I)``.

    Args:
        n: how many.
        generator: a seeded ``torch.Generator`` (the global RNG when ``None``).
    """
    if int(n) != n or n < 0:
        raise InvalidInputError(f"n: expected a non-negative integer, got {n!r}")
    n = int(n)
    group = torch.randint(0, 3, (n,), generator=generator).numpy().astype(np.int64)
    sex = (torch.rand((n,), generator=generator, dtype=torch.float64) < 0.5).numpy().astype(
        np.float64)
    age = 18.0 + 62.0 * torch.rand((n,), generator=generator, dtype=torch.float64).numpy()
    labels = Labels(group, sex, age)
    z = label_mean(labels) + standard_normal((n, N_LATENT), generator)
    seeds = torch.randint(0, 2**62, (n,), generator=generator, dtype=torch.int64).numpy()
    return Individuals(z, labels, seeds)


def parameters(latents: np.ndarray) -> dict[str, np.ndarray]:
    """Shape parameters ``{name: (N,)}`` for latents (N, N_LATENT)."""
    col = {n: i for i, n in enumerate(LATENT_NAMES)}
    out = {}
    for name, load in LOADINGS.items():
        out[name] = sum(w * latents[:, col[k]] for k, w in load.items())
    for name in DETAIL:
        out[name] = DETAIL_MM * latents[:, col[name]]
    return out


# ----------------------------------------------------------------------------- fields


@functools.lru_cache(maxsize=1)
def _detail_bumps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed random bumps of the 12 detail fields: centres (12, 14, 3), widths, weights.

    Drawn once from a ``torch.Generator`` seeded with a constant, so they are part of the
    population's definition, not of any sample.
    """
    g = torch.Generator().manual_seed(20190616)
    n_f, n_b = len(DETAIL), 14
    r = np.sqrt(torch.rand((n_f, n_b), generator=g, dtype=torch.float64).numpy())
    a = 2 * np.pi * torch.rand((n_f, n_b), generator=g, dtype=torch.float64).numpy()
    x = 52.0 * r * np.cos(a)
    y = -8.0 + 70.0 * r * np.sin(a)
    z = S.face_height(x, y)
    centers = np.stack([x, y, z], -1)
    widths = 3.5 + 3.5 * torch.rand((n_f, n_b), generator=g, dtype=torch.float64).numpy()
    weights = torch.randn((n_f, n_b), generator=g, dtype=torch.float64).numpy() / np.sqrt(n_b) * 2.0
    return centers, widths, weights


SMOOTH_MM = 7.0  # the head model's low-pass of the facial detail (Gaussian sigma, mm)


# The idiosyncratic residual: every individual weighs N_RESIDUAL fixed bumps with its own
# standard-normal coefficients (drawn from its seed). Far more dimensions than any
# training set here, so no finite PCA spans it, as with real scans.
RESIDUAL_FINE = (2400, 3.0, 7.0, 0.11)  # bumps, sigma range (mm), weight (mm): the face
RESIDUAL_COARSE = (400, 8.0, 20.0, 0.30)  # the same over the whole head
N_RESIDUAL = RESIDUAL_FINE[0] + RESIDUAL_COARSE[0]


@functools.lru_cache(maxsize=1)
def _residual_bumps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fixed residual bumps: centres (R, 3), sigmas (R,), weights (R,) (constant seed)."""
    g = torch.Generator().manual_seed(16061979)

    def u(n: int) -> np.ndarray:
        return torch.rand((n,), generator=g, dtype=torch.float64).numpy()

    nf, s0, s1, af = RESIDUAL_FINE
    r, a = np.sqrt(u(nf)), 2 * np.pi * u(nf)
    x, y = 58.0 * r * np.cos(a), -8.0 + 75.0 * r * np.sin(a)
    fine = np.stack([x, y, S.face_height(x, y)], -1)
    nc, c0, c1, ac = RESIDUAL_COARSE
    d = torch.randn((nc, 3), generator=g, dtype=torch.float64).numpy()
    d[:, 1] = np.abs(d[:, 1]) - 0.3  # mostly above the neck
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    coarse = S.skull_radius(d)[:, None] * d
    sig = np.concatenate([s0 + (s1 - s0) * u(nf), c0 + (c1 - c0) * u(nc)])
    w = np.concatenate([np.full(nf, af), np.full(nc, ac)])
    return np.concatenate([fine, coarse]), sig, w


def _residual_basis(surf: S.CanonicalSurface, smooth: bool) -> torch.Tensor:
    """Sparse (V, R) residual basis: bump values at the canonical points (entries below
    1e-5 of a bump's peak dropped), ears excluded (they keep their designed relief)."""
    c, sig, w = _residual_bumps()
    s2 = sig**2 + (SMOOTH_MM**2 if smooth else 0.0)
    wt = w * sig**2 / s2  # mass-preserving low-pass
    p = torch.from_numpy(surf.points)
    ear = np.zeros(len(surf.points))
    for side in (0, 1):
        ear = np.maximum(ear, S.smoothstep(1.4, 1.0, S.ear_rho(*surf.ear_uv[side].T)))
    keep = torch.from_numpy(1.0 - ear)
    rows, cols, vals = [], [], []
    for j0 in range(0, len(c), 256):
        ct = torch.from_numpy(c[j0:j0 + 256])
        d2 = (p * p).sum(1)[:, None] + (ct * ct).sum(1)[None, :] - 2.0 * p @ ct.T
        k = torch.exp(-d2.clamp_min(0.0) / (2.0 * torch.from_numpy(s2[j0:j0 + 256])[None, :]))
        nz = torch.nonzero(k > 1e-5, as_tuple=True)
        rows.append(nz[0])
        cols.append(nz[1] + j0)
        vals.append(k[nz] * torch.from_numpy(wt[j0:j0 + 256])[nz[1]] * keep[nz[0]])
    idx = torch.stack([torch.cat(rows), torch.cat(cols)])
    # COO, coalesced (sums duplicates; there are none): CSR is still beta in torch
    return torch.sparse_coo_tensor(idx, torch.cat(vals), (len(p), len(c)),
                                   check_invariants=True).coalesce()


def residual_coefficients(seeds: np.ndarray) -> np.ndarray:
    """(N, N_RESIDUAL) standard-normal residual coefficients of individuals by seed."""
    out = np.empty((len(seeds), N_RESIDUAL))
    for i, seed in enumerate(seeds):
        g = torch.Generator().manual_seed(int(seed))
        out[i] = torch.randn((N_RESIDUAL,), generator=g, dtype=torch.float64).numpy()
    return out


def _face_mask(p: np.ndarray) -> np.ndarray:
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    phi = np.abs(np.arctan2(x, z))
    return (S.smoothstep(np.deg2rad(75.0), np.deg2rad(55.0), phi) * S.smoothstep(100.0, 75.0, y)
            * S.smoothstep(-95.0, -75.0, y))


def _detail_fields(surf: S.CanonicalSurface, smooth: bool) -> np.ndarray:
    """(12, V) fine detail (unit amplitude) at the canonical points."""
    centers, widths, weights = _detail_bumps()
    p = surf.points
    mask = _face_mask(p) * surf.face_weight
    out = np.zeros((len(DETAIL), len(p)))
    for j in range(len(DETAIL)):
        for c, s, w in zip(centers[j], widths[j], weights[j], strict=True):
            s2 = s * s + (SMOOTH_MM**2 if smooth else 0.0)
            amp = w * (s * s / s2)  # mass-preserving low-pass of a 2-D Gaussian bump
            out[j] += amp * np.exp(-np.sum((p - c) ** 2, axis=-1) / (2 * s2))
    return out * mask


def _warp_fields(surf: S.CanonicalSurface) -> np.ndarray:
    """(M, V, 3) warp displacement fields per unit parameter (see WARPS)."""
    p = surf.points
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ax = np.abs(x)
    zero = np.zeros_like(x)
    fm = _face_mask(p)
    front = S.smoothstep(-10.0, 40.0, z)
    ears = np.zeros_like(x)
    ear_shift = np.zeros((len(x), 3))
    for side in (0, 1):
        rho = S.ear_rho(*surf.ear_uv[side].T)
        m = S.smoothstep(1.6, 1.05, rho)
        ears = ears + m
        ear_shift += m[:, None] * (p - S.EAR_CENTERS[side])
    eye_sp = np.zeros_like(x)
    eye_sz = np.zeros((len(x), 3))
    for side in (0, 1):
        c = S.EYE_CENTERS[side]
        g = np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / 15.0**2) * S.smoothstep(40.0, 60.0, z)
        eye_sz[:, 0] += g * (x - c[0])
        eye_sz[:, 1] += g * (y - c[1])
        eye_sp += np.tanh(x / 5.0) * np.exp(-((ax - 31.0) / 16.0) ** 2 - ((y - 27.0) / 13.0) ** 2) \
            * S.smoothstep(30.0, 55.0, z)
    nose = np.exp(-((x / 22.0) ** 2)) * S.smoothstep(70.0, 85.0, z)
    below_neck = S.smoothstep(-150.0, -95.0, y)
    fields = {
        "face_width": np.stack([x * fm, zero, zero], -1),
        "face_height": np.stack([zero, (y - 38.0) * S.smoothstep(40.0, 20.0, y) * front
                                 * below_neck, zero], -1),
        "jaw_width": np.stack([x * np.exp(-(((y + 50.0) / 22.0) ** 2))
                               * S.smoothstep(-30.0, 20.0, z), zero, zero], -1),
        "nose_width": np.stack([x * nose * np.exp(-((y / 22.0) ** 2)), zero, zero], -1),
        "nose_length": np.stack([zero, (y - 36.0) * nose * S.smoothstep(40.0, 30.0, y)
                                 * S.smoothstep(-24.0, -12.0, y), zero], -1),
        "mouth_width": np.stack([x * np.exp(-(((y + 31.0) / 11.0) ** 2) - (x / 34.0) ** 4)
                                 * S.smoothstep(60.0, 80.0, z), zero, zero], -1),
        "eye_spacing": np.stack([eye_sp, zero, zero], -1),
        "eye_size": eye_sz,
        "midface": np.stack([zero, zero, fm * np.exp(-((y / 45.0) ** 2))], -1),
        "forehead_slope": np.stack([zero, zero, (y - 40.0) / 50.0 * S.smoothstep(30.0, 50.0, y)
                                    * front * np.exp(-((x / 60.0) ** 2))], -1),
        "parietal": np.stack([x * (1.0 - fm) * (1.0 - np.minimum(ears, 1.0))
                              * S.smoothstep(-30.0, 10.0, y), zero, zero], -1),
        "asymmetry": np.stack([zero, zero, x / 75.0 * S.smoothstep(-20.0, -70.0, z)
                               * S.smoothstep(-40.0, 0.0, y)], -1),
        "ear_size": ear_shift,
        "ear_height": np.stack([zero, ears, zero], -1),
    }
    return np.stack([fields[n] for n in WARPS])


def _amplitude_fields(surf: S.CanonicalSurface) -> tuple[np.ndarray, np.ndarray]:
    """(K, V, 3) displacement of amplitude +1 and of amplitude -1 (AMPLITUDES order)."""
    xy = surf.face_xy
    wf = surf.face_weight
    f0 = S.face_height(xy[:, 0], xy[:, 1])
    r0 = S.skull_radius(surf.d)
    plus, minus = [], []
    for name in S.FACE_AMPLITUDES:
        for sign, out in ((1.0, plus), (-1.0, minus)):
            df = (S.face_height(xy[:, 0], xy[:, 1], {name: sign}) - f0) * wf
            out.append(np.stack([np.zeros_like(df), np.zeros_like(df), df], -1))
    for name in S.SKULL_AMPLITUDES:
        for sign, out in ((1.0, plus), (-1.0, minus)):
            if name == "ear_protrusion":
                relief = sum(S.ear_relief(*surf.ear_uv[side].T) for side in (0, 1))
                dr = sign * 0.2 * relief
            else:
                dr = (S.skull_radius(surf.d, {name: sign}) - r0) * (1.0 - wf)
            out.append(dr[:, None] * surf.d)
    return np.stack(plus), np.stack(minus)


@dataclass(frozen=True, eq=False)
class _Fields:
    """Everything needed to evaluate identities on one set of directions."""

    mean: np.ndarray  # (V, 3) canonical points
    basis_full: np.ndarray  # (C, V*3) displacement per coefficient, full detail
    basis_smooth: np.ndarray  # (C, V*3) the same with low-passed detail
    surface: S.CanonicalSurface
    _residual: dict = field(default_factory=dict)  # detail -> sparse (V, N_RESIDUAL), lazy

    def residual(self, detail: str) -> torch.Tensor:
        if detail not in self._residual:
            self._residual[detail] = _residual_basis(self.surface, smooth=detail == "smooth")
        return self._residual[detail]


def _make_fields(surf: S.CanonicalSurface) -> _Fields:
    plus, minus = _amplitude_fields(surf)
    warps = _warp_fields(surf)
    n = surf.normals
    cols_common = [plus, minus]
    detail_full = _detail_fields(surf, smooth=False)[:, :, None] * n[None]
    detail_smooth = _detail_fields(surf, smooth=True)[:, :, None] * n[None]
    v = len(surf.points)

    def stack(detail: np.ndarray) -> np.ndarray:
        return np.concatenate(cols_common + [detail, warps]).reshape(-1, v * 3)

    return _Fields(surf.points, stack(detail_full), stack(detail_smooth), surf)


def _coefficients(latents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, C) field coefficients and (N, 3) global log-scales."""
    prm = parameters(latents)
    a = np.stack([prm[k] for k in AMPLITUDES], -1)
    c = np.concatenate([np.maximum(a, 0.0), np.maximum(-a, 0.0),
                        np.stack([prm[k] for k in DETAIL], -1),
                        np.stack([prm[k] for k in WARPS], -1)], axis=-1)
    s = np.stack([prm[k] for k in GLOBAL], -1)
    return c, s


# ----------------------------------------------------------------------------- expressions


def _anchor_directions() -> tuple[tuple[str, ...], np.ndarray]:
    yl0 = float(S.mouth_line(np.array([0.0]))[0])
    yl26 = float(S.mouth_line(np.array([26.0]))[0])
    names = ("stomion", "corner_right", "corner_left", "tmj_right", "tmj_left")
    d = _solve_frontal(np.array([[0.0, yl0], [-26.0, yl26], [26.0, yl26]]))
    tmj = np.array([[-70.0, 10.0, 6.0], [70.0, 10.0, 6.0]])
    tmj /= np.linalg.norm(tmj, axis=1, keepdims=True)
    eyes = S.EYE_CENTERS + np.array([0.0, 0.0, S.EYE_RADIUS])
    eyes /= np.linalg.norm(eyes, axis=1, keepdims=True)
    return names + ("cornea_right", "cornea_left"), np.concatenate([d, tmj, eyes])


def _rot_x(angle: np.ndarray, p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Rotate points p (V, 3) about the x-parallel axis through c by per-point angles."""
    q = p - c
    ca, sa = np.cos(angle), np.sin(angle)
    y = q[:, 1] * ca - q[:, 2] * sa
    z = q[:, 1] * sa + q[:, 2] * ca
    return np.stack([q[:, 0], y, z], -1) + c


def expression_offsets(surf: S.CanonicalSurface, neutral: np.ndarray,
                       anchors: Mapping[str, np.ndarray], scale: np.ndarray) -> np.ndarray:
    """(E, V, 3) expression offsets (EXPRESSION_NAMES order, weight 1) for one identity.

    Args:
        surf: canonical surface at the vertices (masks come from its fixed coordinates).
        neutral: (V, 3) the identity's neutral vertices, mm.
        anchors: the identity's anchor points (stomion, mouth corners, jaw joints, corneas).
        scale: (3,) the identity's global scale (displacement sizes follow it).
    """
    p = neutral
    cp = surf.points
    x, y, z = cp[:, 0], cp[:, 1], cp[:, 2]
    ax = np.abs(x)
    yl = S.mouth_line(x)
    k = float(np.mean(scale))
    out = {}
    # --- jaw_open: the lower face turns 16 deg about the jaw joints' axis
    hinge = 0.5 * (anchors["tmj_right"] + anchors["tmj_left"])
    lips = S.smoothstep(30.0, 22.0, ax)
    m = lips * S.smoothstep(yl + 0.6, yl - 0.6, y) + (1 - lips) * S.smoothstep(yl + 10, yl - 16, y)
    m = m * S.smoothstep(-45.0, 10.0, z) * S.smoothstep(-150.0, -100.0, y)
    rot = _rot_x(np.deg2rad(16.0) * m, p, hinge) - p
    cavity = lips * np.exp(-(((y - yl) / 1.0) ** 2)) * S.smoothstep(60.0, 80.0, z)
    rot[:, 2] -= 9.0 * k * cavity
    out["jaw_open"] = rot
    # --- smiles: mouth corner up, out and back; cheek raised
    for side, label in ((1, "left"), (0, "right")):
        s = 1.0 if side == 1 else -1.0
        c = np.array([s * 26.0, float(S.mouth_line(np.array([26.0]))[0])])
        g = np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / (2 * 12.0**2))
        g = g * S.smoothstep(40.0, 70.0, z)
        cheek = np.exp(-(((x - s * 40.0) / 15.0) ** 2) - ((y + 5.0) / 14.0) ** 2) * S.smoothstep(
            40.0, 70.0, z)
        d = g[:, None] * np.array([s * 5.0, 4.0, -3.0]) + cheek[:, None] * np.array([0.0, 2.5, 1.5])
        out[f"smile_{label}"] = k * d
    # --- brow_raise: brows and the skin between lid and brow move up
    lid_top = 33.0
    above = np.where(y > 44.0, np.exp(-(((y - 44.0) / 24.0) ** 2)), 1.0)
    m = S.smoothstep(lid_top, 44.0, y) * above
    m = m * S.smoothstep(62.0, 45.0, ax) * S.smoothstep(40.0, 70.0, z)
    out["brow_raise"] = k * m[:, None] * np.array([0.0, 7.0, 0.8])
    # --- blinks: the upper lid turns down about the eyeball centre onto the lower lid
    for side, label in ((1, "left"), (0, "right")):
        center = anchors[f"cornea_{label}"] - np.array([0.0, 0.0, S.EYE_RADIUS * scale[2]])
        t, y0, up, lo = S.eye_margins(side, x)
        ec = S.EYE_CENTERS[side]
        # angle (about the eyeball centre) between the upper and lower margin points of
        # the canonical lids at this abscissa: the upper lid turns by that much
        ang_u = np.arctan2(up + 0.3 - ec[1], S.face_height(x, up + 0.3) - ec[2])
        ang_l = np.arctan2(lo - 0.3 - ec[1], S.face_height(x, lo - 0.3) - ec[2])
        beta = np.maximum(ang_u - ang_l, 0.0)
        w = np.where(y >= up, S.smoothstep(up + 10.0, up + 0.5, y),
                     np.clip((y - lo) / np.maximum(up - lo, 1e-6), 0.0, 1.0))
        w = w * S.smoothstep(-0.15, 0.1, t) * S.smoothstep(1.15, 0.9, t)
        w = w * S.smoothstep(45.0, 62.0, z) * (np.abs(x - S.EYE_CENTERS[side][0]) < 20.0)
        out[f"blink_{label}"] = _rot_x(beta * w, p, center) - p
    # --- pucker: lips forward and together
    stom = anchors["stomion"]
    g = np.exp(-((x / 28.0) ** 2) - ((y - yl) / 14.0) ** 2) * S.smoothstep(60.0, 80.0, z)
    d = np.stack([-0.45 * (p[:, 0] - stom[0]), -0.1 * (p[:, 1] - stom[1]),
                  np.full(len(p), 6.0 * k)], -1)
    out["pucker"] = g[:, None] * d
    return np.stack([out[n] for n in EXPRESSION_NAMES])


# ----------------------------------------------------------------------------- population


@dataclass(frozen=True, eq=False)
class SyntheticPopulation:
    """Evaluates individuals on templates.

    The population itself has no state besides caches of per-template fields; all
    randomness is in :func:`sample_individuals` (and the fixed detail bumps).
    """

    _cache: dict = field(default_factory=dict, repr=False)

    @staticmethod
    def sample(n: int, generator: torch.Generator | None = None) -> Individuals:
        return sample_individuals(n, generator)

    def _fields(self, template: Template | str) -> tuple[Template, _Fields]:
        t = get_template(template) if isinstance(template, str) else template
        key = (t.name, t.n_vertices, id(t))
        if key not in self._cache:
            self._cache[key] = (t, _make_fields(t.surface))
        return self._cache[key]

    @functools.cached_property
    def _anchors(self) -> tuple[tuple[str, ...], S.CanonicalSurface, _Fields]:
        names, d = _anchor_directions()
        surf = S.canonical_surface(d)
        return names, surf, _make_fields(surf)

    @staticmethod
    def _check(latents: object) -> np.ndarray:
        z = as_array(latents, "latents")
        if z.ndim == 1:
            z = z[None]
        if z.ndim != 2 or z.shape[1] != N_LATENT:
            raise ShapeMismatchError(
                f"latents: expected shape ({N_LATENT},) or (N, {N_LATENT}), got {z.shape}"
            )
        return z

    @staticmethod
    def _evaluate(f: _Fields, z: np.ndarray, detail: str) -> np.ndarray:
        if detail not in ("full", "smooth"):
            raise InvalidInputError(f"detail: expected 'full' or 'smooth', got {detail!r}")
        c, s = _coefficients(z)
        basis = f.basis_full if detail == "full" else f.basis_smooth
        flat = f.mean.reshape(-1) + c @ basis  # (N, 3V) = (N, C) @ (C, 3V)
        v = flat.reshape(len(z), -1, 3)
        return v * np.exp(s)[:, None, :]

    def neutral(self, latents: object, template: Template | str, *,
                seeds: object | None = None, detail: str = "full") -> np.ndarray:
        """Neutral vertices (N, V, 3) mm of the individuals on ``template``.

        Args:
            latents: (N, N_LATENT) or (N_LATENT,).
            template: a :class:`Template` or its name.
            seeds: (N,) residual seeds (:attr:`Individuals.seeds`); ``None``: no
                idiosyncratic residual (the structured part only).
            detail: ``'full'`` or ``'smooth'`` (fine facial detail and residual low-passed
                by a 7 mm Gaussian: how the head model sees faces).
        """
        z = self._check(latents)
        t, f = self._fields(template)
        v = self._evaluate(f, z, detail)
        if seeds is not None:
            sd = as_array(seeds, "seeds", shape=(len(z),), dtype=np.int64)
            _, s = _coefficients(z)
            basis = f.residual(detail)
            coef = torch.from_numpy(residual_coefficients(sd).T.copy())  # (R, N)
            h = (basis @ coef).numpy().T  # (N, V) = ((V, R) @ (R, N))^T
            v = v + h[:, :, None] * f.surface.normals[None] * np.exp(s)[:, None, :]
        return v

    def individuals(self, individuals: Individuals, template: Template | str, *,
                    detail: str = "full") -> np.ndarray:
        """Neutral vertices (N, V, 3) of sampled individuals (latents and residuals)."""
        return self.neutral(individuals.latents, template, seeds=individuals.seeds,
                            detail=detail)

    def anchors(self, latents: object) -> list[dict[str, np.ndarray]]:
        z = self._check(latents)
        names, _, f = self._anchors
        pts = self._evaluate(f, z, "full")
        return [dict(zip(names, p, strict=True)) for p in pts]

    def expression_offsets(self, latent: object, template: Template | str,
                           seed: int | None = None) -> np.ndarray:
        """(E, V, 3) expression offsets of one individual on ``template`` (weight 1)."""
        z = self._check(latent)
        if len(z) != 1:
            raise ShapeMismatchError(f"latent: expected one individual, got {len(z)}")
        t, _ = self._fields(template)
        neutral = self.neutral(z, t, seeds=None if seed is None else [seed])[0]
        _, s = _coefficients(z)
        return expression_offsets(t.surface, neutral, self.anchors(z)[0], np.exp(s[0]))

    def blendshapes(self, template: Template | str, latent: object | None = None) -> Blendshapes:
        """Expression blendshapes on ``template`` for one individual (default: the
        canonical individual ``z = 0``)."""
        z = np.zeros(N_LATENT) if latent is None else latent
        return Blendshapes(EXPRESSION_NAMES, self.expression_offsets(z, template))

    def mesh(self, latent: object, template: Template | str = "test",
             expression_weights: Mapping[str, float] | Sequence[float] | None = None,
             *, seed: int | None = None, detail: str = "full") -> Mesh:
        """One individual's mesh on ``template``, optionally with expressions.

        Args:
            latent: (N_LATENT,).
            template: template or name.
            expression_weights: ``{name: weight}`` or a sequence in
                :data:`EXPRESSION_NAMES` order; weights usually in [0, 1].
            seed: the individual's residual seed (``None``: structured part only).
        """
        z = self._check(latent)
        if len(z) != 1:
            raise ShapeMismatchError(f"latent: expected one individual, got {len(z)}")
        t, _ = self._fields(template)
        v = self.neutral(z, t, seeds=None if seed is None else [seed], detail=detail)[0]
        if expression_weights is not None:
            w = _expression_vector(expression_weights)
            if np.any(w != 0):
                v = v + np.einsum("e,evd->vd", w, self.expression_offsets(z[0], t, seed))
        return Mesh(v, t.faces)


def _expression_vector(weights: Mapping[str, float] | Sequence[float]) -> np.ndarray:
    if isinstance(weights, Mapping):
        unknown = set(weights) - set(EXPRESSION_NAMES)
        if unknown:
            raise InvalidInputError(
                f"expression_weights: unknown names {sorted(unknown)} "
                f"(have {', '.join(EXPRESSION_NAMES)})"
            )
        return np.array([float(weights.get(n, 0.0)) for n in EXPRESSION_NAMES])
    w = as_array(weights, "expression_weights", shape=(len(EXPRESSION_NAMES),))
    return w


@functools.lru_cache(maxsize=1)
def default_population() -> SyntheticPopulation:
    """The process-wide population (its per-template fields are cached)."""
    return SyntheticPopulation()


def head_mesh(latent: object, template: Template | str = "test",
              expression_weights: Mapping[str, float] | Sequence[float] | None = None,
              *, seed: int | None = None, detail: str = "full") -> Mesh:
    """One individual's head on a template (see :meth:`SyntheticPopulation.mesh`)."""
    return default_population().mesh(latent, template, expression_weights, seed=seed,
                                     detail=detail)
