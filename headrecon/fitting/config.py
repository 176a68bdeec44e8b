"""Configuration of the analysis-by-synthesis fitter."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace

from ..errors import InvalidInputError

__all__ = ["FitConfig", "FitPreset", "OVERRIDE_HELP", "PHOTO_OVERRIDES",
           "PIPELINE_PHOTOMETRIC_OVERRIDES", "PRESETS", "RENDER_OVERRIDES",
           "RIG_BOUNDS", "pipeline_fit_config"]

OVERRIDE_HELP = ("override a FitConfig field (repeatable): numbers as numbers, use_contour / "
                 "optimize_focal true/false (or 1/0), sliding_landmarks as groups split by "
                 "';' of names split by ':' (empty: none), photometric_hold as names split by "
                 "':', expression_bounds lo:hi, none or model (the model's own)")

#: Expression bounds of a model that declares none: blendshape-rig weights (0 neutral,
#: 1 full), as ICT-FaceKit's and the synthetic default's expressions are.
RIG_BOUNDS = (0.0, 1.0)

#: FitConfig fields of the ``photos`` preset (``headrecon fit --preset photos``: iBUG-68 of
#: the attention face mesh): chosen on the first half of the FRL London photos (Surrey Face
#: Model, held-out hand-placed points) and confirmed on the second, docs/fitting.md.
PHOTO_OVERRIDES = {"noise_passes": 1, "robust_scale": 2.0, "contour_sigma": 0.045,
                   "sliding_factor": 30.0}


#: FitConfig fields of the ``renders`` preset (the default of ``headrecon fit``): the
#: photometric stage after the landmark solve, which lowered the face error on both render
#: sets of both models and, a little, on the FRL London photos (docs/fitting.md), at about
#: 70 times the landmark fit's time.
RENDER_OVERRIDES = {"iterations": 200, "photometric_weight": 1000.0, "photometric_samples": 6000}

#: FitConfig fields of the reconstruction pipeline's photometric fit (``headrecon
#: reconstruct --photometric``): the ``renders`` stage with the image scale (focal length
#: and distance) held at the landmark solve's. On the FRL London photos the free stage
#: shrank the head's image scale and with it moved the ears and the outline; held, the ears
#: are as good as the landmark fit's, at the free stage's gain on the renders
#: (docs/reconstruction.md).
PIPELINE_PHOTOMETRIC_OVERRIDES = {**RENDER_OVERRIDES, "photometric_hold": ("focal", "distance")}

#: what :attr:`FitConfig.photometric_hold` may name.
PHOTOMETRIC_HOLDS = ("focal", "distance", "identity", "expression")

_BOOLEANS = {"1": True, "true": True, "yes": True, "on": True,
             "0": False, "false": False, "no": False, "off": False}


@dataclass(frozen=True)
class FitPreset:
    """A named fitting set-up (``headrecon fit --preset``): the landmark scheme
    (:func:`headrecon.fitting.fit_image`'s ``landmarks``), the face mesh network
    (:class:`headrecon.landmarks2d.LandmarkerConfig` ``model``) and FitConfig overrides."""

    landmarks: str
    landmarker: str
    overrides: Mapping[str, object]

    def override_items(self) -> list[str]:
        """The overrides as ``FIELD=VALUE`` strings (:meth:`FitConfig.with_overrides`)."""
        return [f"{k}={v}" for k, v in self.overrides.items()]


#: ``renders`` (the default): dense landmarks of the attention mesh through the dense maps
#: refined on its detections, then the photometric stage (:data:`RENDER_OVERRIDES`), the
#: best on the benchmark renders (and better than the plain mesh's dense fit on the FRL
#: photos); ``photos``: the best on the FRL London photos (docs/fitting.md).
PRESETS = {"renders": FitPreset("dense", "attention", RENDER_OVERRIDES),
           "photos": FitPreset("ibug68", "attention", PHOTO_OVERRIDES)}


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """How :func:`headrecon.fitting.fit` fits a model to images.

    Energy weights are those of a negative log-likelihood: every term is
    ``½ Σ ρ(residual / σ)`` with the Geman-McClure ``ρ`` (below) and the priors are
    ``½ |α|²`` (identity, standard normal), ``½ |w / σ_w|²`` (expressions) and
    ``½ (log f / f₀)² / σ_f²`` (focal length).

    Attributes:
        iterations: photometric refinement (Adam) steps after the landmark solve; 0 (the
            default: it measured no better, docs/fitting.md) skips the stage.
        lm_iterations: most Levenberg-Marquardt steps of the landmark solve (pose,
            focal, identity and expression together; :mod:`headrecon.fitting.solver`).
        lm_tolerance: the landmark solve stops for a fit once a kept step lowers its energy
            by less than this fraction.
        grazing_power: the landmark solve's σ of each fixed landmark grows as
            ``1 / max(cos γ, 0.1) ^ grazing_power`` towards the silhouette (γ: between its
            surface normal and the viewing ray at the current estimate); 0: off (the
            default: 1 looked better on the validation renders but was worse on the test
            renders, even from exact points, docs/fitting.md). Landmarks on a vertex (most
            models' iBUG points) have no normal and keep their σ.
        learning_rate: multiplier of the per-parameter step sizes (rotation 0.004 rad,
            translation 0.2 % of the distance, identity 0.04, expression 0.03, log focal
            0.004 per step at 1.0), decayed linearly to 10 % over the iterations.
        focal_px: initial focal length, pixels (default ``focal_factor · max(W, H)``).
        focal_factor: see ``focal_px`` (1.5: a horizontal field of view of 37°, a
            short telephoto as in portraits; also the renders' default).
        optimize_focal: refine the focal length (else keep it fixed).
        focal_prior_sigma: σ_f of log f about log f₀.
        landmark_sigma: σ of the landmark reprojection error, in units of the face size
            (√ of the area of the bounding box of the 2D landmarks).
        contour_sigma: σ of the dynamic jaw-contour landmarks (less precise), same units.
        sliding_landmarks: groups of landmark names, each placed along a curve in its
            order (default: the nose ridge, iBUG 28-31); their error along the curve
            (the tangent of the detected points) gets ``sliding_factor`` times the σ of
            their error across it, because detectors and annotators place these points
            by spacing, not by a feature (:func:`headrecon.fitting.linear.whitening`).
            Groups whose names the targets lack are skipped; ``()`` turns it off.
        sliding_factor: see ``sliding_landmarks`` (≥ 1; ``math.inf``: free to slide).
        dense_noise_scale: multiplier of the σ of targets that carry measured covariances
            (dense landmarks): the calibration measures each point's error alone, but
            neighbouring points' errors are correlated, so the 468 points carry less
            independent evidence than their count says.
        dense_mode_noise_scale: ``dense_noise_scale`` for targets that carry the
            detector's correlated error modes (:attr:`FitTarget.error_modes`): their
            covariance is then only the independent rest of the noise.
        noise_passes: after the landmark solve, this many times: multiply every
            landmark σ of each fit by the factor its own residuals estimate (the
            regularised least-squares residual variance, dof-corrected:
            :func:`headrecon.fitting.solver.residual_scale`) and solve again from there —
            the assumed σ then follows the image's actual landmark precision (the
            detector is more precise on photos than on renders); 0: the σ as configured.
        noise_scale_bounds: (lo, hi) bounds of that factor (cumulative over the passes).
        dense_covariance_floor: smallest σ of a measured covariance, face-size units.
        depth_sigma: σ of the detector's relative depth (MediaPipe's z) of each fixed
            landmark against the model's, face-size units (:mod:`.solver`); None: the depth
            is not used (the default: docs/fitting.md). Only targets that carry
            :attr:`FitTarget.depth` (dense targets) have it; it is part of the landmark
            solve only (``noise_passes`` do not rescale it, the photometric stage does
            not use it).
        depth_scale: the factor ``a`` between MediaPipe's z and the image scale of the
            model's depth (module docstring of :mod:`.solver`).
        robust_scale: Geman-McClure scale k in units of σ:
            ``ρ(x) = x² k² / (k² + x²)`` (≈ x² below k σ, saturating at k²).
        use_contour: match iBUG 1-8 / 10-17 to re-selected silhouette vertices (else to
            the model's fixed jaw landmarks where it has them).
        contour_reach_mm: length of the outermost contour lines (see
            :func:`headrecon.fitting.contour.contour_lines`).
        photometric_weight: effective number of independent observations the
            photometric term counts as (its mean over visible samples is multiplied by
            this); 0 disables it. Neighbouring pixels' errors are strongly correlated and
            the albedo is a crude model, so this is far below the sample count.
        photometric_sigma: σ of the linear-RGB colour residual.
        photometric_samples: vertices of ``photometric_region`` used (seeded choice).
        photometric_region: region the samples come from (all vertices if the model
            lacks it).
        albedo_smoothness: μ of the per-vertex albedo prior (see
            :func:`headrecon.fitting.shading.solve_albedo`).
        albedo_update: ``"every"``: the per-vertex albedo is re-solved from the current
            samples at every step (its prior then rewards geometry that samples colours
            near the mean albedo, i.e. moves vertices off the brows, lips and eyes);
            ``"first"``: solved once at the start of the refinement, from the landmark
            fit's geometry and lighting, and held, so the colour term keeps each vertex on
            the colour it first saw.
        expression_sigma: σ_w of the Gaussian prior on blendshape weights.
        expression_bounds: box for the expression weights (projected after every step),
            None (unbounded), or ``"model"`` (the default): the bounds the model declares
            (``info.extra["expression_bounds"]``, written by ``headrecon models prepare``:
            [-3, 3] for a PCA expression space, [0, 1] for a blendshape rig), else
            :data:`RIG_BOUNDS` — resolved by :meth:`for_model` when a fit starts.
        visibility_every: recompute visibility (z-buffer) every this many steps.
        visibility_tol_mm: depth tolerance of the z-buffer test (plus one cell's depth
            extent).
        photometric_hold: parameters the photometric stage holds at the landmark solve's
            values, any of ``"focal"``, ``"distance"`` (the translation's z, camera frame),
            ``"identity"`` and ``"expression"``: shading carries little evidence of the
            head's size against its distance, so ``("focal", "distance")`` leaves the image
            scale to the landmarks (benchmarks/results/history/reconstruction.md,
            "The photometric stage with the image scale held").
        seed: seeds the choice of photometric samples.
    """

    iterations: int = 0
    lm_iterations: int = 30
    lm_tolerance: float = 1e-3
    grazing_power: float = 0.0
    learning_rate: float = 1.0
    focal_px: float | None = None
    focal_factor: float = 1.5
    optimize_focal: bool = True
    focal_prior_sigma: float = 0.3
    landmark_sigma: float = 0.02
    contour_sigma: float = 0.03
    sliding_landmarks: tuple[tuple[str, ...], ...] = (("ibug28", "ibug29", "ibug30",
                                                        "ibug31"),)
    sliding_factor: float = 10.0
    dense_noise_scale: float = 2.0
    dense_mode_noise_scale: float = 1.0
    noise_passes: int = 0
    noise_scale_bounds: tuple[float, float] = (0.25, 4.0)
    dense_covariance_floor: float = 0.005
    depth_sigma: float | None = None
    depth_scale: float = 1.0
    robust_scale: float = 3.0
    use_contour: bool = True
    contour_reach_mm: float = 40.0
    photometric_weight: float = 50.0
    photometric_sigma: float = 0.05
    photometric_samples: int = 2000
    photometric_region: str | None = "face"
    albedo_smoothness: float = 2.0
    albedo_update: str = "every"
    expression_sigma: float = 0.5
    expression_bounds: tuple[float, float] | str | None = "model"
    visibility_every: int = 5
    visibility_tol_mm: float = 3.0
    photometric_hold: tuple[str, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        def pos(name: str, strict: bool = True) -> None:
            v = getattr(self, name)
            if not (v > 0 if strict else v >= 0):
                raise InvalidInputError(
                    f"FitConfig.{name}: expected {'> 0' if strict else '>= 0'}, got {v}")

        for n in ("landmark_sigma", "contour_sigma", "robust_scale", "photometric_sigma",
                  "focal_prior_sigma", "expression_sigma", "focal_factor", "contour_reach_mm",
                  "visibility_every", "learning_rate", "dense_noise_scale",
                  "dense_mode_noise_scale", "dense_covariance_floor", "lm_tolerance",
                  "depth_scale"):
            pos(n)
        if self.depth_sigma is not None:
            pos("depth_sigma")
        for n in ("iterations", "lm_iterations", "photometric_weight", "grazing_power",
                  "noise_passes",
                  "albedo_smoothness", "visibility_tol_mm", "photometric_samples"):
            pos(n, strict=False)
        if self.albedo_update not in ("every", "first"):
            raise InvalidInputError("FitConfig.albedo_update: expected 'every' or 'first', "
                                    f"got {self.albedo_update!r}")
        if not self.sliding_factor >= 1:
            raise InvalidInputError(
                f"FitConfig.sliding_factor: expected >= 1, got {self.sliding_factor}")
        for g in self.sliding_landmarks:
            if isinstance(g, str) or len(g) < 2:
                raise InvalidInputError(
                    "FitConfig.sliding_landmarks: expected groups of at least 2 names, "
                    f"got {g!r}")
        bad = [h for h in self.photometric_hold if h not in PHOTOMETRIC_HOLDS]
        if isinstance(self.photometric_hold, str) or bad:
            raise InvalidInputError(
                f"FitConfig.photometric_hold: expected names from {', '.join(PHOTOMETRIC_HOLDS)}"
                f", got {self.photometric_hold!r}")
        if self.focal_px is not None and not self.focal_px > 0:
            raise InvalidInputError(f"FitConfig.focal_px: expected > 0, got {self.focal_px}")
        if isinstance(self.expression_bounds, str):
            if self.expression_bounds != "model":
                raise InvalidInputError("FitConfig.expression_bounds: expected lo:hi, None "
                                        f"or 'model', got {self.expression_bounds!r}")
        elif self.expression_bounds is not None:
            lo, hi = self.expression_bounds
            if not lo < hi:
                raise InvalidInputError("FitConfig.expression_bounds: expected lo < hi, "
                                        f"got {self.expression_bounds}")
        lo_n, hi_n = self.noise_scale_bounds
        if not 0 < lo_n <= 1 <= hi_n:
            raise InvalidInputError("FitConfig.noise_scale_bounds: expected 0 < lo <= 1 <= "
                                    f"hi, got {self.noise_scale_bounds}")
        for n in ("iterations", "lm_iterations", "photometric_samples",
                  "visibility_every", "noise_passes"):
            if int(getattr(self, n)) != getattr(self, n):
                raise InvalidInputError(f"FitConfig.{n}: expected an integer, got "
                                        f"{getattr(self, n)!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    def for_model(self, model) -> FitConfig:
        """This config with ``expression_bounds="model"`` resolved for ``model`` (a
        :class:`~headrecon.model.Model`, or a layer with a ``.model``): the bounds its
        ``info.extra["expression_bounds"]`` declares, else :data:`RIG_BOUNDS`."""
        if self.expression_bounds != "model":
            return self
        info = getattr(getattr(model, "model", model), "info", None)
        declared = None if info is None else info.extra.get("expression_bounds")
        bounds = RIG_BOUNDS if declared is None else tuple(float(b) for b in declared)
        return replace(self, expression_bounds=bounds)

    def overrides(self) -> dict:
        """The fields that differ from ``FitConfig()``, name -> value."""
        base = asdict(FitConfig())
        return {k: v for k, v in asdict(self).items() if base[k] != v}

    def key(self) -> str:
        """``""`` for the default settings, else the first 8 hex digits of the SHA-256 of
        :meth:`overrides` (sorted JSON): what results measured on fits with these settings
        (noise calibrations, fit corrections) are stored under."""
        import hashlib
        import json

        diff = self.overrides()
        if not diff:
            return ""
        text = json.dumps(diff, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    def with_overrides(self, items: list[str] | tuple[str, ...]) -> FitConfig:
        """A copy with ``FIELD=VALUE`` strings applied, each typed like the field
        (:data:`OVERRIDE_HELP`; e.g. ``["noise_passes=2", "robust_scale=2"]``).

        Raises:
            InvalidInputError: not ``FIELD=VALUE``, an unknown field or a bad value.
        """
        names = {f.name for f in fields(self)}
        out: dict = {}
        for item in items:
            k, sep, v = item.partition("=")
            if not sep or k not in names:
                raise InvalidInputError(f"{item!r}: expected FIELD=VALUE with a FitConfig "
                                        f"field ({', '.join(sorted(names))})")
            cur = getattr(self, k)
            try:
                if k == "sliding_landmarks":
                    out[k] = tuple(tuple(g.split(":")) for g in v.split(";") if g)
                elif k == "photometric_hold":
                    out[k] = tuple(h for h in v.split(":") if h and h != "none")
                elif isinstance(cur, bool):
                    if v.lower() not in _BOOLEANS:
                        raise ValueError(v)
                    out[k] = _BOOLEANS[v.lower()]
                elif k in ("expression_bounds", "noise_scale_bounds"):
                    out[k] = (None if v in ("", "none") and k == "expression_bounds"
                              else "model" if v == "model" and k == "expression_bounds"
                              else tuple(float(x) for x in v.split(":")))
                elif k in ("focal_px", "photometric_region", "depth_sigma"):
                    out[k] = None if v in ("", "none") else (v if k == "photometric_region"
                                                             else float(v))
                elif isinstance(cur, str):
                    out[k] = v
                elif isinstance(cur, int):
                    if not float(v).is_integer():
                        raise ValueError(v)
                    out[k] = int(float(v))
                else:
                    out[k] = float(v)
            except ValueError:
                hint = " (expected true or false)" if isinstance(cur, bool) else ""
                raise InvalidInputError(f"{item!r}: not a valid value for FitConfig.{k} "
                                        f"(now {cur!r}){hint}") from None
        return replace(self, **out)


def pipeline_fit_config(*, photometric: bool = False,
                        overrides: list[str] | tuple[str, ...] = ()) -> FitConfig | None:
    """The reconstruction pipeline's face-fit config for ``headrecon reconstruct
    --photometric`` / ``--set FIELD=VALUE``: :data:`PIPELINE_PHOTOMETRIC_OVERRIDES` when
    ``photometric``, then ``overrides`` (:meth:`FitConfig.with_overrides`); None when
    neither is given (the pipeline's own default fit).

    Example::

        cfg = pipeline_fit_config(photometric=True, overrides=["noise_passes=1"])

    Raises:
        InvalidInputError: a bad override (see :meth:`FitConfig.with_overrides`).
    """
    items = list(overrides)
    if not (photometric or items):
        return None
    base = FitConfig(**PIPELINE_PHOTOMETRIC_OVERRIDES) if photometric else FitConfig()
    return base.with_overrides(items)
