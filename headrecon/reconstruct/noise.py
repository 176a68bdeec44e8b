"""Observation noise of the face+ear regressor, measured on renders, and the calibration
of its per-vertex uncertainty.

The regressor (:mod:`.regressor`) is fitted on noise-free pairs, but at reconstruction time
its input — the fitted face and the ear landmarks — comes from a single photo. With ``y``
the observed face+ear coefficients ``p_fe`` (the regressor's input space), ``p_h*`` the
true head's coefficients and ``f(p) = p_fe`` of head ``p``'s face and ears, the noise is
``ε = y − f(p_h*)``; DESIGN.md ("Regression with observation noise") conditions on
``y = f(p_h) + ε``, ``ε ~ N(b, R)``:

    p_h | y ~ N(μ_h + Σ_hy (Σ_yy + R)⁻¹ (y − b − μ_y),  Σ_hh − Σ_hy (Σ_yy + R)⁻¹ Σ_yh).

Three observations are calibrated: ``"lifted"`` (fitted face, ears lifted from the photo),
``"fitted"`` (fitted face, the fitted model's ears) and ``"lifted+fitted"`` (both, as two
observations of the same ``p_fe`` with a joint ``2k × 2k`` noise, so their correlation —
the shared face — is modelled).

Measured here (:func:`observe_views`, :func:`fit_noise`) on rendered heads whose truth is
known on the model's template: ``b`` the mean and ``R`` the covariance of ``ε`` over the
views, shrunk towards its diagonal (Schäfer & Strimmer 2005, target D: ``k`` is 41 for the
synthetic default, against 240 views) after views with a gross error (median + 3 MAD of
``|ε|``) are dropped. The predicted per-vertex variance adds the model's own residual
(the truth minus its projection on the head model, per vertex, mean over the views: what
no coefficient can explain) and is scaled by one factor per observation and region
(face, cranium, ears, neck) fitted on leave-one-out predictions of the calibration views
(the noise and the residual both without the scored view), so that the 1σ coverage (3D
Mahalanobis distance under each vertex's 3x3 covariance, χ²₃ quantile) matches 68.3 %,
and a second factor per region on top of it for the 2σ level, so that the 2σ coverage
matches 95.4 % (:func:`_level_scale`; ``tail_scale``). The errors have heavier tails than
a Gaussian's: with one factor for both levels (a fit weighted by each level's binomial
variance, until 2026-12-24) CFHM-reg's photometric fits covered the held-out ears 73.5 % at
1σ on 240 views, 5.2 points over, with 2σ on target (docs/reconstruction.md). So the
written ``std_mm`` and 1σ ball are the 1σ-calibrated ones and the 2σ ball is wider than a
Gaussian's by ``√tail_scale``. The calibration views' own coverage under those scales is
kept (``loo_coverage``). A
view's error is shared by the vertices of a region (per view, a region is mostly all
inside or all outside its 2σ), so the coverage is a binomial over views, not vertices: the
shipped calibration uses 240 views, since with 60 the 2σ scale of a region rested on its
3 tail views (docs/reconstruction.md).
Besides the std (the root of the trace), the radii of the 1σ and 2σ balls of each
vertex's calibrated 3x3 covariance (:func:`ball_radii`) give the distance reading: an
isotropic reading of the std under-covers at 2σ because the errors are anisotropic.
Which observation is the default with lifted ears is chosen by the same leave-one-out
head error.

Rendering is a leaf the core never imports: the views come from the caller's renderer
(:mod:`.calibrate` takes :func:`headrecon.render.render_head_images` from ``headrecon
models calibrate``, which builds and stores the calibration; ``benchmarks/
regression_noise.py`` also checks it on held-out views).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import HeadreconError, InvalidInputError, MissingArtifactError
from ..landmarks2d.landmarker import (
    LANDMARKER_MODELS,
    SINGLE_PASS_KEY,
    default_points_key,
    points_key_of,
)
from ..model import Model, ShapeProbe, probe_rows
from .observe import EAR_REFIT_SIGMA, fit_face_and_ears
from .regressor import RegressorConfig, load_npz_with_meta

__all__ = [
    "OBSERVATIONS",
    "ObservationNoise",
    "Observations",
    "observe_views",
    "fit_noise",
    "shrunk_covariance",
    "coverage",
    "ViewErrors",
    "view_errors",
    "chi2_3_quantile",
    "ball_radii",
    "NOISE_KIND",
    "noise_settings",
    "find_noise",
    "calibrate_command",
    "missing_noise_error",
    "store_noise",
    "features_probe",
    "save_noise",
    "load_noise",
    "save_observations",
    "load_observations",
]

log = logging.getLogger(__name__)

OBSERVATIONS = ("lifted", "fitted", "lifted+fitted")
#: Gaussian 1σ and 2σ probabilities (erf(k / √2)).
SIGMA_LEVELS = (math.erf(1 / math.sqrt(2)), math.erf(2 / math.sqrt(2)))
_FORMAT = "headrecon-regression-noise/1"
#: Tolerance of :func:`features_probe` entries (unit basis vectors of a few thousand
#: entries: ~1e-2 each; a flipped or rotated component moves them by that much).
FEATURES_PROBE_ATOL = 1e-5
_FEATURES_PROBE_POINTS = 24


def features_probe(regressor) -> np.ndarray:
    """(R, k) the regressor's face+ear basis (its input coordinates ``p_fe``) at the rows
    of :data:`_FEATURES_PROBE_POINTS` points spread over the face+ear points."""
    _, rows = probe_rows(regressor.face_ear.n_vertices, _FEATURES_PROBE_POINTS)
    return np.asarray(regressor.face_ear.basis[rows], dtype=np.float64)


# ----------------------------------------------------------------------------- the model


@dataclass(frozen=True, eq=False)
class ObservationNoise:
    """The measured noise of the regressor's inputs for one model and regressor config.

    Attributes:
        model_digest, regressor_key: what it was measured for (``Model.digest()``,
            ``RegressorConfig.key()``).
        n_features: ``k``, the regressor's face+ear components.
        bias: observation -> (k·m,) mean noise ``b`` (m = 1 or 2 stacked observations).
        cov: observation -> (k·m, k·m) noise covariance ``R``.
        residual_var: (V,) the head model's per-vertex residual variance (trace of the
            3x3 covariance), mm².
        variance_scale: observation -> (V,) factor on the predicted per-vertex variance
            (one value per region), fitted at the 1σ level.
        default: the observation used when lifted ears are given with the model's ears.
        n_views: calibration views used.
        source: what the views were (for reports).
        loo_mean_mm: observation -> leave-one-out mean per-vertex head error on the
            calibration views, mm (how ``default`` was chosen).
        loo_coverage: observation -> region (and ``"all"``) -> [1σ, 2σ] Mahalanobis
            coverage of the calibration views' leave-one-out errors under the fitted
            scales (the calibration set's own coverage, for reports).
        detector: :attr:`headrecon.landmarks2d.LandmarkerConfig.points_key` of the
            detections the views were fitted to (files that predate the key read as
            ``"mesh"``, MediaPipe's single pass): :func:`find_noise` uses a calibration
            only for the detector it was measured with.
        probe: the head model's :class:`~headrecon.model.ShapeProbe` (with modes), which
            :func:`find_noise` compares when no file has the model's digest (the same
            model built on another CPU); ``None`` in older files.
        features_probe: (R, k) rows of the regressor's face+ear basis
            (:func:`features_probe`): ``b`` and ``R`` are in those coordinates, so
            :meth:`check` refuses a regressor whose components differ (in sign, say);
            ``None`` in older files.
        tail_scale: observation -> (V,) further factor on the variance at the 2σ level
            (one value per region; the 2σ ball's radius grows by its root). Absent in
            files written before 2026-12-24, whose one ``variance_scale`` served both
            levels: read as 1.
    """

    model_digest: str
    regressor_key: str
    n_features: int
    bias: dict
    cov: dict
    residual_var: np.ndarray
    variance_scale: dict
    default: str
    n_views: int
    source: str = ""
    loo_mean_mm: dict = field(default_factory=dict)
    loo_coverage: dict = field(default_factory=dict)
    detector: str = ""
    probe: ShapeProbe | None = None
    features_probe: np.ndarray | None = None
    tail_scale: dict = field(default_factory=dict)

    def of(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(b, R)`` of observation ``name``."""
        if name not in self.cov:
            raise InvalidInputError(f"observation: expected one of {sorted(self.cov)}, "
                                    f"got {name!r}")
        return self.bias[name], self.cov[name]

    def total_std(self, name: str, posterior_std: np.ndarray) -> np.ndarray:
        """(V,) calibrated per-vertex std, mm, from the posterior's (V,) std."""
        return np.sqrt(self.variance_scale[name] * (posterior_std**2 + self.residual_var))

    def total_covariance(self, name: str, posterior_cov: np.ndarray) -> np.ndarray:
        """(V, 3, 3) calibrated per-vertex covariance, mm², from the posterior's
        (V, 3, 3): plus the residual (isotropic), times the region's variance scale."""
        return self.variance_scale[name][:, None, None] * (posterior_cov + self._iso())

    def _iso(self) -> np.ndarray:
        """(V, 3, 3) the residual as an isotropic covariance."""
        return (self.residual_var[:, None, None] / 3 + 1e-9) * np.eye(3)

    def tail(self, name: str) -> np.ndarray:
        """(V,) the 2σ level's factor on top of ``variance_scale`` (ones when the file
        has none)."""
        t = self.tail_scale.get(name)
        return np.ones_like(self.residual_var) if t is None else t

    def level_scales(self, name: str) -> np.ndarray:
        """(V, 2) the variance factors of the 1σ and 2σ levels."""
        s = self.variance_scale[name]
        return np.stack([s, s * self.tail(name)], axis=1)

    def total_radii(self, name: str, posterior_cov: np.ndarray) -> np.ndarray:
        """(V, 2) radii, mm, of the calibrated 1σ and 2σ balls from the posterior's
        (V, 3, 3) covariance (plus the residual, :meth:`level_radii`)."""
        return self.level_radii(name, posterior_cov + self._iso())

    def level_radii(self, name: str, cov: np.ndarray) -> np.ndarray:
        """(V, 2) radii, mm, of the 1σ and 2σ balls of the unscaled (V, 3, 3) ``cov``
        (posterior plus residual): :func:`ball_radii` of the 1σ-scaled covariance, the
        2σ radius times ``√tail``."""
        r = ball_radii(self.variance_scale[name][:, None, None] * cov)
        r[:, 1] *= np.sqrt(self.tail(name))
        return r

    def check(self, regressor) -> None:
        """Raise :class:`InvalidInputError` unless this noise fits ``regressor``."""
        k, v = regressor.face_ear.n_components, regressor.head.n_vertices
        if self.n_features != k or len(self.residual_var) != v or any(
                np.shape(s) != (v,) for s in (*self.variance_scale.values(),
                                              *self.tail_scale.values())):
            raise InvalidInputError(
                f"observation noise: expected {k} features and {v} vertices for this "
                f"regressor, got {self.n_features} and {len(self.residual_var)}")
        if self.features_probe is not None:
            mine = features_probe(regressor)
            if (mine.shape != self.features_probe.shape
                    or np.abs(mine - self.features_probe).max() > FEATURES_PROBE_ATOL):
                raise InvalidInputError(
                    "observation noise: measured in another face+ear basis than this "
                    "regressor's (components differ by up to "
                    f"{np.abs(mine - self.features_probe).max():.3g}; refit the calibration)")


# ----------------------------------------------------------------------------- measuring


@dataclass(frozen=True, eq=False)
class Observations:
    """The regressor's inputs observed on rendered views with known heads.

    Attributes:
        y_lifted: (n, k) ``p_fe`` of the fitted face with the lifted ears (NaN rows where
            no ear was lifted or the fit failed).
        y_fitted: (n, k) ``p_fe`` of the fitted face with the fitted model's ears (NaN
            rows where the fit failed).
        p_true: (n, K) the true heads' coefficients (projection on the head model).
        truth: (n, V, 3) the true heads on the model's template, mm.
        names: (n,) view names.
    """

    y_lifted: np.ndarray
    y_fitted: np.ndarray
    p_true: np.ndarray
    truth: np.ndarray
    names: tuple

    def __len__(self) -> int:
        return len(self.p_true)

    def y(self, name: str) -> np.ndarray:
        """(n, k·m) the observation ``name`` (rows with any NaN unusable)."""
        parts = {"lifted": self.y_lifted, "fitted": self.y_fitted}
        return np.concatenate([parts[s] for s in name.split("+")], axis=1)

    def take(self, idx) -> Observations:
        idx = np.asarray(idx)
        return Observations(self.y_lifted[idx], self.y_fitted[idx], self.p_true[idx],
                            self.truth[idx], tuple(np.asarray(self.names)[idx]))


def observe_views(
    model: Model,
    regressor,
    views: Sequence,
    truths: np.ndarray,
    *,
    fit_config=None,
    landmarker_config=None,
    refit_sigma: float | None = EAR_REFIT_SIGMA,
    cache: str | os.PathLike[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Observations:
    """Fit every view as :func:`headrecon.reconstruct.reconstruct` does (detect, dense
    fit, find the ears, fit again with them, lift the ears:
    :func:`headrecon.reconstruct.observe.fit_face_and_ears`) and record the regressor's
    inputs from both ear sources.

    Args:
        views: :class:`~headrecon.evaluation.reconstruction.TestView` values (``head``
            indexes ``truths``).
        truths: (N_heads, V, 3) the true heads on ``model``'s template, mm.
        landmarker_config: the face mesh of the detections
            (:class:`headrecon.landmarks2d.LandmarkerConfig`; default the default
            landmarker); its ``points_key`` is the calibration's ``detector``.
        refit_sigma: noise of the second fit with the detected ear points (default
            :data:`headrecon.reconstruct.observe.EAR_REFIT_SIGMA`, what ``reconstruct``
            uses; None or 0: no second fit, as in
            :func:`~headrecon.reconstruct.observe.fit_face_and_ears`).
    """
    truths = np.asarray(truths, dtype=np.float64)
    if truths.ndim != 3 or truths.shape[1:] != (model.n_vertices, 3):
        raise InvalidInputError(f"truths: expected (N, {model.n_vertices}, 3), "
                                f"got {truths.shape}")
    k = regressor.face_ear.n_components
    n = len(views)
    y_l, y_f = np.full((n, k), np.nan), np.full((n, k), np.nan)
    truth = truths[[v.head for v in views]]
    p_true = model.shape.coefficients(truth.reshape(n, -1, 3))
    names = []
    for i, v in enumerate(views):
        name = f"head{v.head}@{v.yaw_deg:+.0f}"
        names.append(name)
        try:
            got = fit_face_and_ears(v.image, model, fit_config=fit_config,
                                    landmarker_config=landmarker_config, cache=cache,
                                    name=name, refit_sigma=refit_sigma)
            res = got.fit.result
            neutral = model.shape.instance(np.asarray(res.parameters(0)["identity"]))
            face = neutral[regressor.face_ids]
            y_f[i] = regressor.features(face, regressor.ears.positions(neutral))
            if got.lifted is not None:
                lifted = got.lifted
                by_name = {nm: p for side in range(2) for nm, p in
                           zip(lifted.names[side], lifted.points[side], strict=True)}
                y_l[i] = regressor.features(
                    face, np.stack([by_name[nm] for nm in regressor.ears.names]))
        except MissingArtifactError:
            raise  # not this view's failure: every view would fail the same way
        except HeadreconError as e:
            log.warning("%s: %s", name, e)
        if progress is not None:
            progress(i + 1, n)
    return Observations(y_l, y_f, np.asarray(p_true), truth, tuple(names))


def shrunk_covariance(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Covariance of the rows of ``x`` (n, d), off-diagonal shrunk towards zero with the
    Schäfer–Strimmer (2005) optimal intensity for target D (the diagonal). Returns the
    covariance and the intensity λ ∈ [0, 1]."""
    n = len(x)
    if n < 3:
        raise InvalidInputError(f"x: expected at least 3 samples, got {n}")
    xc = x - x.mean(0)
    s = xc.T @ xc / (n - 1)
    w = xc[:, :, None] * xc[:, None, :]  # (n, d, d)
    var_s = n / (n - 1) ** 3 * ((w - w.mean(0)) ** 2).sum(0)
    off = ~np.eye(x.shape[1], dtype=bool)
    denom = float((s[off] ** 2).sum())
    lam = 1.0 if denom == 0 else float(np.clip(var_s[off].sum() / denom, 0.0, 1.0))
    out = s.copy()
    out[off] *= 1.0 - lam
    return out, lam


def _feature_truth(regressor, p_true: np.ndarray) -> np.ndarray:
    """(n, k) ``f(p_h*)``: the face+ear coefficients of the model heads ``p_true``."""
    x = regressor.features_of(regressor.head.instance(p_true))
    return regressor.face_ear.coefficients(x.reshape(len(p_true), -1, 3))


def _usable(obs: Observations, name: str) -> np.ndarray:
    return np.isfinite(obs.y(name)).all(axis=1)


def _robust_rows(e: np.ndarray) -> np.ndarray:
    """Rows whose error norm is within median + 3 MAD (gross fit failures dropped)."""
    r = np.linalg.norm(e, axis=1)
    med = np.median(r)
    mad = 1.4826 * np.median(np.abs(r - med))
    return r <= med + 3 * max(mad, 1e-12)


def _estimate(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = _robust_rows(e)
    e = e[keep]
    cov, _ = shrunk_covariance(e)
    return e.mean(0), cov


def chi2_3_quantile(p: float) -> float:
    """The ``p`` quantile of χ² with 3 degrees of freedom (bisection on its CDF
    ``erf(√(x/2)) − √(2x/π) e^(−x/2)``)."""
    if not 0 < p < 1:
        raise InvalidInputError(f"p: expected in (0, 1), got {p}")

    def cdf(x: float) -> float:
        return math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)

    lo, hi = 0.0, 100.0
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


def ball_radii(cov: np.ndarray, levels: Sequence[float] = SIGMA_LEVELS, *,
               n_draws: int = 4096, seed: int = 0, chunk: int = 2048) -> np.ndarray:
    """(V, L) radius, mm, of the ball around each vertex that holds ``levels`` (default
    the 1σ and 2σ probabilities, 68.3 / 95.4 %) of a 3D Gaussian error with covariance
    ``cov`` (V, 3, 3), mm².

    The 3D distance of such an error is a weighted sum of χ²₁ (weights the covariance's
    eigenvalues): for an anisotropic covariance its quantiles are not those of the
    isotropic ``std²/3 · χ²₃`` that a single ``std_mm`` suggests (mostly one direction
    per vertex: the 2σ ball is wider, the 1σ narrower). Quantiles of ``n_draws`` fixed
    standard-normal draws (``seed``), the same for every vertex, so the radii are smooth
    over the mesh and reproducible."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.ndim != 3 or cov.shape[1:] != (3, 3):
        raise InvalidInputError(f"cov: expected (V, 3, 3), got {cov.shape}")
    z2 = np.random.default_rng(seed).standard_normal((n_draws, 3)) ** 2  # (D, 3)
    lam = np.clip(np.linalg.eigvalsh((cov + cov.transpose(0, 2, 1)) / 2), 0, None)
    out = np.empty((len(cov), len(levels)))
    for a in range(0, len(cov), chunk):
        r2 = lam[a:a + chunk] @ z2.T  # (c, D)
        out[a:a + chunk] = np.sqrt(np.quantile(r2, list(levels), axis=1).T)
    return out


def _predict(regressor, obs: Observations, name: str, bias, cov, rows) -> tuple:
    """Conditional means (n_rows, V, 3) and the posterior covariance (K, K) of views
    ``rows`` under noise ``(bias, cov)``."""
    y = obs.y(name)[rows] - bias
    m = len(name.split("+"))
    parts = dict(zip(name.split("+"), np.split(y, m, axis=1), strict=True))
    p_h, post = regressor.condition(parts, cov)
    return regressor.head.instance(p_h), post


def _errors(regressor, obs: Observations, name: str, bias, cov, rows,
            residual_var: np.ndarray) -> dict:
    """Per view in ``rows`` and vertex: the 3D error (mm), its square over the per-axis
    variance of the unscaled isotropic std (``iso``), and its squared Mahalanobis
    distance under the unscaled 3x3 covariance (``mahal``); posterior std (V,) and the
    unscaled 3x3 covariance with the residual (``cov``, (V, 3, 3))."""
    pred, post = _predict(regressor, obs, name, bias, cov, rows)
    err = pred - obs.truth[rows]
    b = regressor._half_basis(post)
    sd = np.sqrt((b**2).sum(axis=(1, 2)))
    cv = (np.einsum("vck,vdk->vcd", b, b)
          + (residual_var[:, None, None] / 3 + 1e-9) * np.eye(3))
    mahal = np.einsum("nvc,vcd,nvd->nv", err, np.linalg.inv(cv), err)
    iso = (err**2).sum(-1) / ((sd**2 + residual_var) / 3)
    return {"dist": np.linalg.norm(err, axis=-1), "iso": iso, "mahal": mahal, "std": sd,
            "cov": cv}


def fit_noise(
    regressor,
    obs: Observations,
    *,
    model_digest: str,
    regressor_key: str,
    regions: dict | None = None,
    source: str = "",
    detector: str | None = None,
    probe: ShapeProbe | None = None,
) -> ObservationNoise:
    """Estimate ``(b, R)`` of each observation, the residual variance, the variance scales
    and the default observation from calibration views (see the module docstring).

    Args:
        regions: name -> vertex ids; each gets its own variance scale (the rest of the
            vertices the one fitted on all of them).
        detector: the ``points_key`` of the views' detections (default: the default
            landmarker's, which :func:`observe_views` fits to).
        probe: the head model's ``ShapeProbe.of(model, modes=True)``, recorded so that
            :func:`find_noise` finds the calibration for the same model built elsewhere."""
    f_true = _feature_truth(regressor, obs.p_true)
    res2 = ((obs.truth - regressor.head.instance(obs.p_true)) ** 2).sum(-1)  # (n, V)
    residual_var = res2.mean(0)
    q = [chi2_3_quantile(p) for p in SIGMA_LEVELS]
    bias, covs, scales, tails, loo, loo_cov = {}, {}, {}, {}, {}, {}
    for name in OBSERVATIONS:
        ok = np.flatnonzero(_usable(obs, name))
        if len(ok) < 5:
            raise InvalidInputError(f"calibration views: expected at least 5 usable for "
                                    f"{name!r}, got {len(ok)}")
        m = len(name.split("+"))
        e = obs.y(name)[ok] - np.tile(f_true[ok], m)
        bias[name], covs[name] = _estimate(e)
        ratio, dist = _loo_ratios(regressor, obs, name, e, ok, res2)
        level = np.empty((regressor.head.n_vertices, len(q)))
        for ids in (np.arange(regressor.head.n_vertices), *(regions or {}).values()):
            ids = np.asarray(ids)
            level[ids] = [_level_scale(ratio[:, ids], qq, p)
                          for qq, p in zip(q, SIGMA_LEVELS, strict=True)]
        scales[name], tails[name] = level[:, 0], level[:, 1] / level[:, 0]
        loo[name] = float(np.mean(dist))
        loo_cov[name] = _loo_coverage(ratio, level, q, regions or {})
        log.info("noise %s: %d views, LOO head error %.2f mm, variance scale %.2f-%.2f "
                 "(2σ: x%.2f-%.2f)", name, len(ok), loo[name], scales[name].min(),
                 scales[name].max(), tails[name].min(), tails[name].max())
    default = min(OBSERVATIONS, key=lambda nm: loo[nm])
    return ObservationNoise(model_digest, regressor_key, regressor.face_ear.n_components,
                            bias, covs, residual_var, scales, default, len(obs), source, loo,
                            loo_cov, default_points_key() if detector is None else detector,
                            probe, features_probe(regressor), tails)


def _loo_ratios(regressor, obs: Observations, name: str, e: np.ndarray, ok: np.ndarray,
                res2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out on the usable calibration views ``ok`` (``e`` their noise): per view
    and vertex, the squared Mahalanobis distance under the unscaled covariance and the 3D
    error (mm), each with the noise and the residual variance fitted without that view —
    the scale and the default must not see the view they score."""
    n_all = len(res2)
    total = res2.sum(0)
    ratio, dist = [], []
    for j in range(len(ok)):
        b, c = _estimate(np.delete(e, j, axis=0))
        rv = (total - res2[ok[j]]) / max(n_all - 1, 1)
        r = _errors(regressor, obs, name, b, c, ok[j:j + 1], rv)
        ratio.append(r["mahal"][0])
        dist.append(r["dist"][0])
    return np.stack(ratio), np.stack(dist)


def _loo_coverage(ratio: np.ndarray, level: np.ndarray, q: list, regions: dict) -> dict:
    """Region -> [1σ, 2σ] Mahalanobis coverage of the leave-one-out ``ratio`` (views, V)
    under the fitted scales ``level`` (V, 2) of the two levels: the calibration views' own
    coverage (the noise left out, the scales not)."""
    inside = ratio[..., None] <= np.asarray(q)[None, None] * level[None]
    return {r: [float(v) for v in inside[:, np.asarray(ids)].mean(axis=(0, 1))]
            for r, ids in {"all": np.arange(ratio.shape[1]), **regions}.items()}


def _level_scale(ratio: np.ndarray, qq: float, p: float) -> float:
    """The factor ``g`` on the variance whose coverage of the squared normalised errors
    ``ratio`` at quantile ``qq`` (``ratio <= qq g``) is closest to ``p``, on a log grid
    of 600 values in [0.05, 50]. One per level: with heavier tails than a Gaussian's no
    single factor meets both 1σ and 2σ (the module docstring)."""
    grid = np.exp(np.linspace(np.log(0.05), np.log(50), 600))
    r = np.sort(ratio.reshape(-1))
    c = np.searchsorted(r, qq * grid, side="right") / len(r)
    return float(grid[int(np.argmin(np.abs(c - p)))])


class ViewErrors(NamedTuple):
    """Per-view, per-vertex errors of a calibrated regressor's predictions (model frame,
    mm; n = usable views, V = template vertices), from :func:`view_errors`."""

    #: (n,) indices into the observations of the views with finite features.
    rows: np.ndarray
    #: (n, V) 3D distance of the predicted vertex from the true one, mm.
    dist: np.ndarray
    #: (n, V) squared error over the per-axis variance of the unscaled isotropic std.
    iso: np.ndarray
    #: (n, V) squared Mahalanobis distance under the unscaled 3x3 covariance ``cov``.
    mahal: np.ndarray
    #: (V,) posterior std of each vertex (root of the trace), mm.
    std: np.ndarray
    #: (V, 3, 3) unscaled posterior covariance plus the isotropic residual, mm².
    cov: np.ndarray


def view_errors(regressor, obs: Observations, name: str) -> ViewErrors:
    """The errors :func:`coverage` scores, per view and vertex: the regressor's noisy
    prediction (with its attached calibration's bias and covariance of observation
    ``name``) on every view of ``obs`` with finite features, against the true heads.

    Raises:
        InvalidInputError: the regressor has no observation-noise calibration.
    """
    noise = regressor.noise
    if noise is None:
        raise InvalidInputError("regressor: expected an observation-noise calibration")
    rows = np.flatnonzero(_usable(obs, name))
    bias, cov = noise.of(name)
    return ViewErrors(rows=rows, **_errors(regressor, obs, name, bias, cov, rows,
                                           noise.residual_var))


def coverage(regressor, obs: Observations, name: str, regions: dict) -> dict:
    """Share of true vertices within the predicted 1σ and 2σ on views ``obs`` with
    the attached noise, per region (ids into the model's template) and ``"all"``.

    Three measures, all 3D in correspondence on the model's template (model frame, no
    alignment): ``"iso"`` — ``|e|² ≤ q_k σ²/3`` with ``σ`` the written ``std_mm`` (the
    root of the trace) and ``q_k`` the χ²₃ quantile of 68.3 % / 95.4 % (reading the std
    as isotropic); ``"mahal"`` — ``eᵀ Σ_v⁻¹ e ≤ q_k`` with the full 3x3 posterior
    covariance plus the isotropic residual, scaled; ``"ball"`` — ``|e| ≤ r_k`` with
    ``r_k`` the written radius (:func:`ball_radii` of the same covariance, the
    distance-only reading). Also the mean per-vertex error (mm) and the mean ``std_mm``.
    """
    noise = regressor.noise
    e = view_errors(regressor, obs, name)
    r, rows = e._asdict(), e.rows
    s = noise.level_scales(name)  # (V, 2)
    q = [chi2_3_quantile(p) for p in SIGMA_LEVELS]
    std = noise.total_std(name, r["std"])
    radii = noise.level_radii(name, r["cov"])
    inside = r["dist"][..., None] <= radii[None]  # (n, V, 2)
    out = {"n_views": len(rows)}
    for reg_name, ids in {"all": np.arange(regressor.head.n_vertices), **regions}.items():
        ids = np.asarray(ids)
        out[reg_name] = {
            "iso_1sigma": float(np.mean(r["iso"][:, ids] <= q[0] * s[ids, 0])),
            "iso_2sigma": float(np.mean(r["iso"][:, ids] <= q[1] * s[ids, 1])),
            "mahal_1sigma": float(np.mean(r["mahal"][:, ids] <= q[0] * s[ids, 0])),
            "mahal_2sigma": float(np.mean(r["mahal"][:, ids] <= q[1] * s[ids, 1])),
            "ball_1sigma": float(np.mean(inside[:, ids, 0])),
            "ball_2sigma": float(np.mean(inside[:, ids, 1])),
            "mean_mm": float(r["dist"][:, ids].mean()),
            "std_mm": float(std[ids].mean()),
        }
    return out


# ----------------------------------------------------------------------------- storage


def observation_key(landmarker_config=None, fit_config=None) -> str:
    """What a calibration's fits were: the detections'
    :attr:`~headrecon.landmarks2d.LandmarkerConfig.points_key` (``landmarker_config``;
    None: the default landmarker), then, when ``fit_config`` (a
    :class:`headrecon.fitting.FitConfig`) differs from ``FitConfig()``, ``+fit-`` and its
    :meth:`~headrecon.fitting.FitConfig.key`. A fit with other settings has other errors
    (the photometric stage's faces are closer), so its calibration is its own; the default
    fit's key is the points key alone, the name calibrations had before fits had
    settings."""
    key = points_key_of(landmarker_config)
    k = "" if fit_config is None else fit_config.key()
    return f"{key}+fit-{k}" if k else key


#: The artifact kind of an observation-noise calibration (:mod:`headrecon.artifacts`).
NOISE_KIND = "noise"


def noise_settings(regressor_config=None, detector: str | None = None) -> dict:
    """The settings that key a calibration: the regressor config it was measured for
    (:class:`~headrecon.reconstruct.RegressorConfig`, default ``RegressorConfig()``) and
    the fits' :func:`observation_key` (default: the default landmarker's)."""
    cfg = RegressorConfig() if regressor_config is None else regressor_config
    return {"regressor": asdict(cfg), "detector": default_points_key() if detector is None
            else detector}


def find_noise(model, regressor_config=None, cache=None, *, detector: str | None = None,
               store=None):
    """The calibration of ``model`` for ``regressor_config`` measured on the fits of
    ``detector`` (:func:`noise_settings`), as ``(ObservationNoise, Artifact)``, or
    ``None`` when the artifact store has none (the cache's, then the shipped one:
    ``headrecon/data/artifacts/noise/``). Looks only.

    The store is keyed by the model's declared source id
    (:func:`headrecon.provenance.source_id_of`); the file's recorded shape probe is a check:

    Raises:
        ArtifactError: the calibration's shape probe or detector does not match (a source
            id reused for another model), naming the file and the model.
    """
    from ..artifacts import ArtifactError, default_store
    from ..provenance import source_id_of

    store = default_store(cache) if store is None else store
    settings = noise_settings(regressor_config, detector)
    art = store.get(NOISE_KIND, source_id_of(model), settings)
    if art is None:
        return None
    noise = load_noise(art.path)
    if noise.detector != settings["detector"]:
        raise ArtifactError(f"{art.path}: noise calibration of {model.info.name!r} measured "
                            f"on fits {noise.detector!r}, its key says "
                            f"{settings['detector']!r}")
    if noise.probe is not None and not ShapeProbe.of(model, modes=True).matches(noise.probe):
        raise ArtifactError(f"{art.path}: noise calibration keyed by {model.info.name!r}'s "
                            f"source id {source_id_of(model)} was measured on a model with "
                            "another shape (shape probe differs)")
    return noise, art


def calibrate_command(model, regressor_config=None, detector: str | None = None) -> str:
    """The ``headrecon models calibrate`` command that makes the calibration of ``model``
    for ``regressor_config`` on the fits of ``detector`` (:func:`observation_key`)."""
    cmd = f"headrecon models calibrate {model.info.name}"
    key = default_points_key() if detector is None else detector
    mesh = key.split("+")[0]
    if mesh in LANDMARKER_MODELS and mesh != default_points_key().split("+")[0]:
        cmd += f" --landmarker {mesh}"
    seed = 0 if regressor_config is None else regressor_config.seed
    if seed:
        cmd += f" --seed {seed}"
    if "+fit-" in key:
        cmd += " --photometric/--set as here"
    return cmd


def missing_noise_error(model, regressor_config=None, detector: str | None = None):
    """The :class:`~headrecon.errors.MissingArtifactError` of a reconstruction whose
    regressor has no calibration: it names the command that makes one and the opt-in."""
    cmd = calibrate_command(model, regressor_config, detector)
    return MissingArtifactError(
        f"model {model.info.name!r}: expected an observation-noise calibration of its "
        f"regressor measured on fits {detector or default_points_key()!r}, found none in "
        f"the artifact store; without one the per-vertex uncertainty is the noise-free "
        f"conditional's, which under-states the error (on ICT-FaceKit 0.12 mm against a "
        f"5 mm error). Build it with `{cmd}` (docs/reconstruction.md, \"Calibrating your "
        f"model\"), or reconstruct without it explicitly (`--uncalibrated`; Python: "
        f"uncalibrated=True): the uncertainty is then written as std_mm_uncalibrated.npy "
        f"and parameters.json says \"uncertainty\": \"uncalibrated\"",
        kind=NOISE_KIND, command=cmd)


def store_noise(noise: ObservationNoise, model, regressor_config=None, cache=None, *,
                store=None):
    """Write ``noise`` (measured for ``model`` and ``regressor_config``, on the fits of
    ``noise.detector``) to the artifact store; returns the :class:`~headrecon.artifacts.
    Artifact`."""
    from ..artifacts import default_store
    from ..provenance import source_id_of

    store = default_store(cache) if store is None else store
    if noise.probe is None:
        noise = replace(noise, probe=ShapeProbe.of(model, modes=True))
    return store.put(NOISE_KIND, source_id_of(model),
                     noise_settings(regressor_config, noise.detector),
                     lambda tmp: save_noise(noise, tmp))


def save_noise(noise: ObservationNoise, path) -> Path:
    """Write ``noise`` to ``path`` (.npz, atomic, no pickles)."""
    import json

    from ..atomic import atomic_path

    meta = {"format": _FORMAT, "model_digest": noise.model_digest,
            "regressor_key": noise.regressor_key, "n_features": noise.n_features,
            "default": noise.default,
            "n_views": noise.n_views, "source": noise.source, "loo_mean_mm": noise.loo_mean_mm,
            "loo_coverage": noise.loo_coverage, "detector": noise.detector,
            "observations": list(noise.cov)}
    arrays = {"residual_var": noise.residual_var.astype(np.float32),
              "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
    if noise.probe is not None:
        arrays |= noise.probe.to_arrays()
    if noise.features_probe is not None:
        arrays["features_probe"] = noise.features_probe
    for i, name in enumerate(noise.cov):
        arrays[f"bias{i}"] = noise.bias[name]
        arrays[f"cov{i}"] = noise.cov[name]
        arrays[f"scale{i}"] = np.asarray(noise.variance_scale[name], np.float32)
        if name in noise.tail_scale:
            arrays[f"tail{i}"] = np.asarray(noise.tail_scale[name], np.float32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    return path


def load_noise(path) -> ObservationNoise:
    """Read a file written by :func:`save_noise`."""
    a, meta = load_npz_with_meta(path, "regression-noise", _FORMAT)
    try:
        names = meta["observations"]
        return ObservationNoise(
            meta["model_digest"], meta["regressor_key"], int(meta["n_features"]),
            {n: a[f"bias{i}"] for i, n in enumerate(names)},
            {n: a[f"cov{i}"] for i, n in enumerate(names)},
            a["residual_var"].astype(np.float64),
            {n: a[f"scale{i}"].astype(np.float64) for i, n in enumerate(names)},
            meta["default"], int(meta["n_views"]), meta.get("source", ""),
            dict(meta.get("loo_mean_mm", {})), dict(meta.get("loo_coverage", {})),
            meta.get("detector", SINGLE_PASS_KEY), ShapeProbe.from_arrays(a),
            a.get("features_probe"),
            {n: a[f"tail{i}"].astype(np.float64) for i, n in enumerate(names)
             if f"tail{i}" in a})
    except KeyError as e:
        raise InvalidInputError(f"{path}: expected a regression-noise entry {e}, got none"
                                ) from None


def save_observations(obs: Observations, path) -> Path:
    """Write observations (.npz, atomic) so the analysis can be rerun without fitting."""
    from ..atomic import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, y_lifted=obs.y_lifted, y_fitted=obs.y_fitted,
                                p_true=obs.p_true, truth=obs.truth.astype(np.float32),
                                names=np.array(obs.names))
    return path


def load_observations(path) -> Observations:
    """Read a file written by :func:`save_observations`."""
    with np.load(path, allow_pickle=False) as z:
        return Observations(z["y_lifted"], z["y_fitted"], z["p_true"],
                            z["truth"].astype(np.float64), tuple(z["names"].tolist()))
