"""The face+ear → head regressor of the paper's Sec. 5.

"We begin by building a PCA model of the inner face along with 50 landmarks on each ear
... We utilize the 10,000 head meshes produced by our proposed methods. After building the
face-ear PCA model, we project each one of the face-ear examples to get the associated
shape parameters p_e/f. Similarly, we project the full head mesh of the same identity to
the full head PCA model ... p_h ... we construct a regression matrix which works as a
mapping from the latent space of the ear/face shape to the full head representation."

Here: N heads ``p_h ~ N(0, I)`` from a head model; their inner-face vertices and ear
landmarks form the face+ear vectors; a PCA of those gives ``p_fe``; three maps from
``p_fe`` to ``p_h`` are fitted — the paper's least squares, ridge with the strength chosen
by cross-validation, and the conditional Gaussian, whose covariance is the uncertainty of
the head given the face and ears (largest at the back of the cranium), exposed per vertex.

The training pairs are noise-free, but a face fitted to a photo and lifted ears are not:
with an :class:`~headrecon.reconstruct.noise.ObservationNoise` measured on renders
(:mod:`headrecon.reconstruct.noise`), method ``"noisy"`` conditions on the observation
with that noise (DESIGN.md, "Regression with observation noise"), which shrinks unreliable
directions towards the prior and adds the input noise to the predicted covariance.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np

from .._validate import as_array
from ..errors import InvalidInputError
from ..landmarks import LandmarkSet
from ..model import Model, ShapeProbe
from ..pca import PCAModel
from ..regression import (
    ConditionalGaussian,
    LinearMap,
    condition_gaussian,
    fit_least_squares,
    fit_ridge,
    fit_ridge_cv,
)
from ..rng import make_generator, standard_normal

__all__ = [
    "RegressorConfig",
    "HeadRegressor",
    "HeadPrediction",
    "fit_regressor",
    "save_regressor",
    "load_regressor",
    "cached_regressor",
]

log = logging.getLogger(__name__)

Method = Literal["lstsq", "ridge", "gaussian", "noisy"]
METHODS = ("lstsq", "ridge", "gaussian", "noisy")


@dataclass(frozen=True, kw_only=True)
class RegressorConfig:
    """Settings of :func:`fit_regressor`.

    Attributes:
        n_heads: heads synthesised from the head model (the paper: 10,000).
        face_region: region of the inner face on the head template.
        ear_prefix: landmarks whose name starts with this are the ear points.
        face_ear_variance: share of the face+ear variance the PCA keeps.
        holdout: share of the heads kept aside to report the regression error.
        seed: seed of the synthesised heads when no generator is given (so a regressor
            is a function of the model and this config, and can be cached).
    """

    n_heads: int = 10_000
    face_region: str = "face_inner"
    ear_prefix: str = "ear_"
    face_ear_variance: float = 0.9999
    holdout: float = 0.1
    seed: int = 0

    def key(self) -> str:
        """A short stable digest of the settings (part of the cache key)."""
        import hashlib
        import json

        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


@dataclass(frozen=True, eq=False)
class HeadPrediction:
    """A predicted head.

    Attributes:
        vertices: (V, 3) mm, in the frame of the face+ear input.
        coefficients: (K,) head-model coefficients.
        std_mm: (V,) per-vertex standard deviation (the root of the trace of each
            vertex's 3x3 covariance, i.e. the RMS 3D error), mm: of the noise-free
            conditional Gaussian for methods other than ``"noisy"``; for ``"noisy"`` of the
            conditional with the measured input noise plus the model's residual, scaled as
            calibrated (:class:`~headrecon.reconstruct.noise.ObservationNoise`).
        method: the map used.
        observation: for ``"noisy"``, the observation conditioned on (``"lifted"``,
            ``"fitted"`` or ``"lifted+fitted"``); else ``""``.
        covariance: (K, K) posterior covariance of ``coefficients`` (``"gaussian"`` and
            ``"noisy"``), else ``None``.
        radius_mm: for ``"noisy"``, (V, 2) the radius of the ball around each vertex
            that holds the true vertex with probability 68.3 % (1σ) and 95.4 % (2σ)
            under the calibrated 3x3 covariance of each level
            (:meth:`~headrecon.reconstruct.noise.ObservationNoise.total_radii`), mm; else
            ``None``.
    """

    vertices: np.ndarray
    coefficients: np.ndarray
    std_mm: np.ndarray
    method: str
    observation: str = ""
    covariance: np.ndarray | None = None
    radius_mm: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class HeadRegressor:
    """Face+ear features → head, for one head model.

    Attributes:
        head: the head model's identity PCA.
        face_ids: (M,) inner-face vertex ids on the head template.
        ears: the ear landmarks (E points) on the head template.
        face_ear: PCA of the (M + E) face+ear points.
        lstsq, ridge: maps ``p_fe -> p_h``.
        gaussian: the conditional Gaussian of ``p_h`` given ``p_fe``.
        std_mm: (V,) per-vertex conditional standard deviation (the same for every input).
        holdout_vertex_mm: mean per-vertex head error on held-out synthesised heads, per map.
        joint: the sample moments of ``(p_h, p_fe)`` the conditional Gaussian is built
            from: ``mean_h`` (K,), ``mean_y`` (k,), ``hh`` (K, K), ``hy`` (K, k),
            ``yy`` (k, k).
        noise: the measured observation noise (method ``"noisy"``), or ``None``.
        artifacts: the stored artifacts it came from (``Artifact.to_dict()``: kind, key,
            path...; :func:`cached_regressor`), for the results to list.
    """

    head: PCAModel
    face_ids: np.ndarray
    ears: LandmarkSet
    face_ear: PCAModel
    lstsq: LinearMap
    ridge: LinearMap
    gaussian: ConditionalGaussian
    std_mm: np.ndarray
    holdout_vertex_mm: dict
    joint: dict = field(default_factory=dict)
    noise: object | None = None
    artifacts: tuple = ()
    # Per observation the calibrated per-vertex std (the posterior covariance does not
    # depend on the input) and the scaled head basis; a fresh dict for every copy
    # (``with_noise``).
    _std_memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def default_method(self) -> str:
        """``"noisy"`` when an observation-noise calibration is attached, else
        ``"gaussian"``."""
        return "noisy" if self.noise is not None else "gaussian"

    def with_noise(self, noise) -> HeadRegressor:
        """This regressor with ``noise`` (an
        :class:`~headrecon.reconstruct.noise.ObservationNoise` for its features, or
        ``None``) attached."""
        if noise is not None:
            noise.check(self)
        return replace(self, noise=noise)

    def features(self, face_vertices: object, ear_points: object) -> np.ndarray:
        """The face+ear coefficients ``p_fe`` (k,) of an inner face (M, 3) and ear points
        (E, 3), mm (the regressor's input space)."""
        f = as_array(face_vertices, "face_vertices", shape=(len(self.face_ids), 3))
        e = as_array(ear_points, "ear_points", shape=(len(self.ears), 3))
        return self.face_ear.coefficients(np.concatenate([f, e]))

    def vertex_covariance(self, coefficient_cov: np.ndarray) -> np.ndarray:
        """(V, 3, 3) per-vertex covariance, mm², of heads whose coefficients have
        covariance ``coefficient_cov`` (K, K)."""
        b = self._half_basis(coefficient_cov)
        return np.einsum("vck,vdk->vcd", b, b)

    def vertex_std(self, coefficient_cov: np.ndarray) -> np.ndarray:
        """(V,) root of the trace of :meth:`vertex_covariance`, mm."""
        b = self._half_basis(coefficient_cov)
        return np.sqrt((b**2).sum(axis=(1, 2)))

    def _half_basis(self, cov: np.ndarray) -> np.ndarray:
        """(V, 3, K) ``B_v`` with ``B_v B_vᵀ`` the vertex covariance of ``cov``."""
        ev, w = np.linalg.eigh((cov + cov.T) / 2)
        half = w * np.sqrt(np.clip(ev, 0, None))
        sb = self._std_memo.get("scaled_basis")
        if sb is None:
            sb = self._std_memo["scaled_basis"] = self.head.scaled_basis
        return (sb @ half).reshape(self.head.n_vertices, 3, -1)

    def condition(self, observations: dict, noise_cov: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """``p_h`` given one or more observations of ``p_fe``: ``observations`` maps a
        name to a (k,) or (n, k) feature vector (all of the same true ``p_fe``), stacked
        in the given order; ``noise_cov`` ((k·m, k·m) for m observations) their joint
        noise (``None``: noise-free). Returns the conditional mean (K,) or (n, K) and
        covariance (K, K)."""
        j = self.joint
        if not j:
            raise InvalidInputError("regressor: expected the joint moments of (p_h, p_fe) "
                                    "(refit it; this one predates them)")
        m = len(observations)
        y = np.concatenate([np.asarray(v, dtype=np.float64) for v in observations.values()],
                           axis=-1)
        return condition_gaussian(
            j["mean_h"], np.tile(j["mean_y"], m), j["hh"], np.tile(j["hy"], (1, m)),
            np.tile(j["yy"], (m, m)), y, noise_cov)

    def n_points(self) -> int:
        return len(self.face_ids) + len(self.ears)

    def features_of(self, head_vertices: np.ndarray) -> np.ndarray:
        """The face+ear points (..., M + E, 3) of heads on the head template (..., V, 3)."""
        v = np.asarray(head_vertices)
        return np.concatenate([v[..., self.face_ids, :], self.ears.positions(v)], axis=-2)

    def predict(
        self,
        face_vertices: object,
        ear_points: object,
        *,
        method: Method | None = None,
        align: bool = False,
        ears: str = "lifted",
        model_ear_points: object | None = None,
    ) -> HeadPrediction:
        """The head for an inner face and ear points.

        Args:
            face_vertices: (M, 3) the inner face on the head template's ``face_ids``, mm.
            ear_points: (E, 3) the ear landmarks in ``ears`` order, mm.
            method: ``"lstsq"``, ``"ridge"``, ``"gaussian"`` (noise-free conditional
                mean) or ``"noisy"`` (conditional with the measured observation noise;
                needs :attr:`noise`); default :attr:`default_method`.
            ears: what ``ear_points`` are, for ``"noisy"``: ``"lifted"`` from the photo or
                ``"fitted"`` (the fitted model's own ear landmarks).
            model_ear_points: (E, 3) the fitted model's ear landmarks besides lifted ones
                (``"noisy"`` then uses the observation the calibration chose as its
                default, e.g. both ear sources as two noisy observations).
            align: rigidly align the input to the face+ear mean first and map the head
                back. Off by default: the synthesised training heads are not aligned, and
                a rigid fit of a face+ear shape to the mean also absorbs shape (a longer
                head moves the ears), which costs accuracy (0.29 -> 4.1 mm on a head of
                the model in a test). Inputs should be in the head model's frame.
        """
        method = method or self.default_method
        f = as_array(face_vertices, "face_vertices", shape=(len(self.face_ids), 3))
        e = as_array(ear_points, "ear_points", shape=(len(self.ears), 3))
        if method == "noisy":
            if align:
                raise InvalidInputError("align: expected False with method 'noisy' (the "
                                        "noise is measured in the model frame)")
            return self._predict_noisy(f, e, ears, model_ear_points)
        x = np.concatenate([f, e])
        tf = None
        if align:
            from ..registration import procrustes

            tf = procrustes(x, self.face_ear.mean, scale=False)
            x = tf.apply(x)
        p_fe = self.face_ear.coefficients(x)
        if method == "lstsq":
            p_h = self.lstsq(p_fe)
        elif method == "ridge":
            p_h = self.ridge(p_fe)
        elif method == "gaussian":
            p_h = self.gaussian(p_fe)
        else:
            raise InvalidInputError(f"method: expected one of {METHODS}, got {method!r}")
        v = self.head.instance(p_h)
        if tf is not None:
            v = tf.inverse().apply(v)
        cov = self.gaussian.cov_y if method == "gaussian" else None
        return HeadPrediction(v, p_h, self.std_mm, method, "", cov)

    def _predict_noisy(self, f: np.ndarray, e: np.ndarray, ears: str,
                       model_ear_points: object | None) -> HeadPrediction:
        noise = self.noise
        if noise is None:
            raise InvalidInputError(
                "method 'noisy': expected a regressor with an observation-noise calibration "
                "(build one with `headrecon models calibrate MODEL`), got none")
        if ears not in ("lifted", "fitted"):
            raise InvalidInputError(f"ears: expected 'lifted' or 'fitted', got {ears!r}")
        model_e = None
        if model_ear_points is not None:
            model_e = as_array(model_ear_points, "model_ear_points", shape=(len(self.ears), 3))
        if ears == "fitted":
            obs = {"fitted": self.face_ear.coefficients(np.concatenate([f, e]))}
        else:
            combo = noise.default if model_e is not None else "lifted"
            obs = {}
            for src in combo.split("+"):
                pts = e if src == "lifted" else model_e
                obs[src] = self.face_ear.coefficients(np.concatenate([f, pts]))
        name = "+".join(obs)
        bias, cov = noise.of(name)
        y = np.concatenate(list(obs.values())) - bias
        p_h, post = self.condition(dict(zip(obs, np.split(y, len(obs)), strict=True)), cov)
        memo = self._std_memo.get(name)
        if memo is None:
            memo = self._std_memo[name] = (
                noise.total_std(name, self.vertex_std(post)),
                noise.total_radii(name, self.vertex_covariance(post)))
        std, radius = memo
        return HeadPrediction(self.head.instance(p_h), p_h, std.copy(), "noisy", name, post,
                              radius.copy())


def fit_regressor(
    head_model: Model, config: RegressorConfig | None = None, generator=None
) -> HeadRegressor:
    """Synthesise heads, build the face+ear PCA and fit the three maps.

    Without ``generator`` the heads come from ``config.seed``, so the result is
    reproducible (and :func:`cached_regressor` can keep it)."""
    cfg = config or RegressorConfig()
    if generator is None:
        generator = make_generator(cfg.seed)
    head = head_model.shape
    face_ids = head_model.region(cfg.face_region)
    ears = head_model.landmarks.select(cfg.ear_prefix)
    if len(ears) == 0:
        log.warning("head model %r has no ear landmarks: regressing from the face alone",
                    head_model.info.name)
    n = cfg.n_heads
    if n < 2 * head.n_components:
        raise InvalidInputError(
            f"n_heads: expected at least {2 * head.n_components} for {head.n_components} "
            f"head components, got {n}"
        )
    p_h = standard_normal((n, head.n_components), generator)
    # The face+ear points are linear in p_h: x = m_fe + A_fe p_h, with A_fe the face and
    # ear rows of the scaled head basis. Their PCA and coefficients follow from A_fe and
    # the K x K statistics of p_h, without forming the (N, M + E, 3) samples (1.6 GB for
    # 10,000 ICT heads) or decomposing an N x 3(M + E) matrix.
    a = head.scaled_basis.reshape(head.n_vertices, 3, -1)
    ear_a = np.einsum("lc,lcdk->ldk", ears.weights, a[ears.triangles])
    a_fe = np.concatenate([a[face_ids], ear_a]).reshape(-1, head.n_components)  # (D, K)
    m_fe = np.concatenate([head.mean[face_ids], ears.positions(head.mean)])
    face_ear, p_fe = _linear_sample_pca(m_fe, a_fe, p_h, cfg.face_ear_variance)
    n_val = max(1, int(round(cfg.holdout * n)))
    tr, va = slice(n_val, None), slice(0, n_val)
    maps = {
        "lstsq": fit_least_squares(p_fe[tr], p_h[tr], intercept=True),
        "ridge": fit_ridge_cv(p_fe[tr], p_h[tr], generator=generator, intercept=True),
        "gaussian": ConditionalGaussian.fit(p_fe[tr], p_h[tr]),
    }
    holdout = {}
    sb = head.scaled_basis
    for name, m in maps.items():
        dp = m(p_fe[va]) - p_h[va]
        dv = (dp @ sb.T).reshape(len(dp), head.n_vertices, 3)
        holdout[name] = float(np.linalg.norm(dv, axis=-1).mean())
    # Refit on everything (keeping the CV-chosen ridge strength).
    lstsq = fit_least_squares(p_fe, p_h, intercept=True)
    r = fit_ridge(p_fe, p_h, maps["ridge"].ridge, intercept=True)
    ridge = LinearMap(r.weight, r.bias, maps["ridge"].ridge, maps["ridge"].cv_errors,
                      maps["ridge"].alphas)
    gaussian = ConditionalGaussian.fit(p_fe, p_h)
    joint = _joint_moments(p_h, p_fe)
    # Per-vertex std of A Sigma A^T: rows of A Sigma^1/2, summed per vertex.
    ev, w = np.linalg.eigh(gaussian.cov_y)
    half = w * np.sqrt(np.clip(ev, 0, None))
    b = (sb @ half).reshape(head.n_vertices, 3, -1)
    std = np.sqrt((b**2).sum(axis=(1, 2)))
    log.info("regressor: face+ear %d points, %d components; held-out error %s",
             len(m_fe), face_ear.n_components, holdout)
    return HeadRegressor(head, face_ids, ears, face_ear, lstsq, ridge, gaussian, std, holdout,
                         joint)


def _joint_moments(p_h: np.ndarray, p_fe: np.ndarray) -> dict:
    """Sample means and covariances (``n − 1``) of ``(p_h, p_fe)``, as
    :meth:`ConditionalGaussian.fit` forms them."""
    n = len(p_h)
    mh, my = p_h.mean(0), p_fe.mean(0)
    hc, yc = p_h - mh, p_fe - my
    return {"mean_h": mh, "mean_y": my, "hh": hc.T @ hc / (n - 1), "hy": hc.T @ yc / (n - 1),
            "yy": yc.T @ yc / (n - 1)}


def _linear_sample_pca(mean: np.ndarray, a: np.ndarray, p: np.ndarray, variance_ratio: float
                       ) -> tuple[PCAModel, np.ndarray]:
    """PCA (as :func:`headrecon.pca.fit_pca` would build it) of the samples
    ``x_n = mean + a p_n`` ((P, 3) mean, (3P, K) ``a``, (N, K) ``p``) and the samples'
    coefficients (N, k), through K x K eigenproblems only.

    With ``Pc = p - p̄ = U_p S_p W^T`` (eigh of ``Pc^T Pc``) the centred data is
    ``Pc a^T = U_p B`` with ``B = S_p W^T a^T`` (r x 3P); ``B B^T = Q Λ Q^T`` gives the
    data's singular values ``√Λ`` and right singular vectors ``Λ^-1/2 Q^T B``.
    """
    n = len(p)
    pbar = p.mean(0)
    pc = p - pbar
    ev, w = np.linalg.eigh(pc.T @ pc)
    keep = ev > ev.max(initial=0.0) * 1e-12
    sp, w = np.sqrt(ev[keep]), w[:, keep]
    b = (sp[:, None] * w.T) @ a.T  # (r, 3P)
    lam, q = np.linalg.eigh(b @ b.T)
    order = np.argsort(lam)[::-1]
    lam, q = np.clip(lam[order], 0.0, None), q[:, order]
    rank = int((lam > lam.max(initial=0.0) * 1e-14).sum())
    lam, q = lam[:rank], q[:, :rank]
    vt = (q.T @ b) / np.sqrt(lam)[:, None]  # (rank, 3P), orthonormal rows
    var = lam / (n - 1)
    ratio = np.cumsum(var) / var.sum()
    k = int(np.searchsorted(ratio, variance_ratio - 1e-12) + 1)
    vt, var = vt[:k], var[:k]
    model = PCAModel((mean.reshape(-1) + a @ pbar).reshape(-1, 3), vt.T, var,
                     np.zeros((0, 3), np.int64))
    # coefficients = diag(var)^-1/2 U^T (x - mean_pca) = Pc (a^T U) / sqrt(var)
    coef = (pc @ (a.T @ vt.T)) / np.sqrt(var)
    return model, coef


# ----------------------------------------------------------------------------- persistence

# /2: the joint moments of (p_h, p_fe), for the conditional with observation noise.
_FORMAT = "headrecon-regressor/2"
_JOINT = ("mean_h", "mean_y", "hh", "hy", "yy")


def save_regressor(reg: HeadRegressor, path, *, model_digest: str = "",
                   probe: ShapeProbe | None = None) -> None:
    """Write everything but the head PCA (which belongs to the model) to ``path`` (.npz,
    atomic, no pickles); ``probe``: the model's ``ShapeProbe.of(model, modes=True)``,
    checked by :func:`load_regressor`."""
    import json

    from ..atomic import atomic_path

    meta = {
        "format": _FORMAT,
        "model_digest": model_digest,
        "ear_names": list(reg.ears.names),
        "ridge_alpha": reg.ridge.ridge,
        "holdout_vertex_mm": reg.holdout_vertex_mm,
    }
    arrays = {
        "face_ids": reg.face_ids,
        "ear_triangles": reg.ears.triangles,
        "ear_weights": reg.ears.weights,
        "fe_mean": reg.face_ear.mean,
        "fe_basis": reg.face_ear.basis,
        "fe_variances": reg.face_ear.variances,
        "lstsq_weight": reg.lstsq.weight,
        "lstsq_bias": reg.lstsq.bias,
        "ridge_weight": reg.ridge.weight,
        "ridge_bias": reg.ridge.bias,
        "ridge_cv_errors": reg.ridge.cv_errors if reg.ridge.cv_errors is not None
        else np.zeros(0),
        "ridge_alphas": reg.ridge.alphas if reg.ridge.alphas is not None else np.zeros(0),
        "gauss_weight": reg.gaussian.regression.weight,
        "gauss_bias": reg.gaussian.regression.bias,
        "gauss_cov": reg.gaussian.cov_y,
        "std_mm": reg.std_mm,
        **{f"joint_{k}": reg.joint[k] for k in _JOINT},
        "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    }
    if probe is not None:
        arrays |= probe.to_arrays()
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def load_npz_with_meta(path, what: str, fmt: str) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays of an ``.npz`` file and its JSON ``meta`` entry (uint8 bytes), whose
    ``format`` must be ``fmt``; ``what`` names the kind of file in the errors.

    Raises:
        InvalidInputError: not such a file, or of another format.
    """
    import json
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        meta = json.loads(bytes(a.pop("meta")).decode())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError) as e:
        raise InvalidInputError(f"{path}: not a headrecon {what} file ({e})") from None
    if meta.get("format") != fmt:
        raise InvalidInputError(f"{path}: expected format {fmt}, got {meta.get('format')!r}")
    return a, meta


def load_regressor(path, model: Model, *, check: bool = True) -> HeadRegressor:
    """Read a regressor written by :func:`save_regressor` for ``model``.

    Raises:
        InvalidInputError: the file is not a regressor, or (``check``) it was built for
            another model.
    """
    a, meta = load_npz_with_meta(path, "regressor", _FORMAT)
    probe = ShapeProbe.from_arrays(a)
    a.pop("probe", None)
    a.pop("probe_structure", None)
    if check and probe is not None:
        if not probe.matches(ShapeProbe.of(model, modes=True)):
            raise InvalidInputError(f"{path}: built for a model of another shape than "
                                    f"{model.info.name!r} (its shape probe differs)")
    elif check and meta["model_digest"] and meta["model_digest"] != model.digest():
        raise InvalidInputError(
            f"{path}: built for another model than {model.info.name!r} (digest "
            f"{meta['model_digest']} != {model.digest()})"
        )
    ears = LandmarkSet(tuple(meta["ear_names"]), a["ear_triangles"], a["ear_weights"])
    face_ear = PCAModel(a["fe_mean"], a["fe_basis"], a["fe_variances"],
                        np.zeros((0, 3), np.int64))
    cv = a["ridge_cv_errors"] if a["ridge_cv_errors"].size else None
    alphas = a["ridge_alphas"] if a["ridge_alphas"].size else None
    gaussian = ConditionalGaussian(LinearMap(a["gauss_weight"], a["gauss_bias"]), a["gauss_cov"])
    return HeadRegressor(
        model.shape, a["face_ids"], ears, face_ear,
        LinearMap(a["lstsq_weight"], a["lstsq_bias"]),
        LinearMap(a["ridge_weight"], a["ridge_bias"], float(meta["ridge_alpha"]), cv, alphas),
        gaussian, a["std_mm"], dict(meta["holdout_vertex_mm"]),
        {k: a[f"joint_{k}"] for k in _JOINT},
    )


#: The artifact kind of a fitted regressor (:mod:`headrecon.artifacts`).
REGRESSOR_KIND = "regressor"


def regressor_settings(config: RegressorConfig | None = None) -> dict:
    """The settings that key a regressor artifact: its config and the file format."""
    return {"config": asdict(config or RegressorConfig()), "format": _FORMAT}


def cached_regressor(model: Model, config: RegressorConfig | None = None, cache=None, *,
                     detector: str | None = None, store=None) -> HeadRegressor:
    """The regressor of ``model`` from the artifact store (:mod:`headrecon.artifacts`,
    keyed by the model's declared source id and :func:`regressor_settings`), fitted and
    stored on first use (once, when processes build it together), with its
    observation-noise calibration attached when the store has one for this model and
    config measured on the fits of ``detector`` (:func:`headrecon.reconstruct.noise.
    find_noise`; default the default landmarker's). ``HeadRegressor.artifacts`` lists
    both artifacts.

    Raises:
        ArtifactError: a stored artifact belongs to a model of another shape (its shape
            probe differs), named with the model.
    """
    from ..artifacts import ArtifactError, default_store
    from ..provenance import source_id_of
    from .noise import find_noise

    cfg = config or RegressorConfig()
    store = default_store(cache) if store is None else store
    sid = source_id_of(model)

    def build(tmp):
        log.info("fitting the regressor of %r (%s)", model.info.name, sid)
        save_regressor(fit_regressor(model, cfg), tmp, model_digest=model.digest(),
                       probe=ShapeProbe.of(model, modes=True))

    art = store.build_once(REGRESSOR_KIND, sid, regressor_settings(cfg), build)
    try:
        reg = load_regressor(art.path, model)
    except InvalidInputError as e:
        raise ArtifactError(f"regressor artifact {art.path} for {model.info.name!r} "
                            f"({sid}): {e}") from None
    used = [art.to_dict()]
    found = find_noise(model, cfg, cache, detector=detector, store=store)
    if found is None:
        from ..landmarks2d.landmarker import default_points_key

        # a fit other than the default one (another face mesh, other fit settings) is
        # worth a warning: its user chose it and would expect its calibration
        (log.info if detector in (None, default_points_key()) else log.warning)(
            "no observation-noise calibration for %r (%s) measured on fits %r: "
            "regressing with the noise-free conditional Gaussian, uncalibrated "
            "(`headrecon models calibrate` builds one)", model.info.name, sid,
            detector or default_points_key())
    else:
        noise, noise_art = found
        try:
            reg = reg.with_noise(noise)
            used.append(noise_art.to_dict())
        except InvalidInputError as e:
            log.warning("%s; using the noise-free conditional", e)
    return replace(reg, artifacts=tuple(used))
