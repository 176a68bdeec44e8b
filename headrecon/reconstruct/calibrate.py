"""The regressor's observation-noise calibration, made in the package and resumable.

DESIGN.md ("Regression with observation noise") conditions the head on the observed
face+ear latents with their noise ``R`` measured on renders. This module measures it:
``n_views`` calibration heads are drawn (:func:`calibration_heads`: for the synthetic
default, new individuals of its population, with their idiosyncratic residual, in no
model's training set; for another model, its own random samples), each rendered once
(yaw cycling through ``yaws``), fitted and its ears lifted exactly as ``headrecon
reconstruct`` does (:func:`headrecon.reconstruct.noise.observe_views`), and the noise
fitted on all views (:func:`headrecon.reconstruct.noise.fit_noise`). The result is the
artifact kind ``noise`` (:mod:`headrecon.artifacts`), keyed like every calibration by the
model's declared source id, the regressor config and the fits' key
(:func:`headrecon.reconstruct.noise.noise_settings`), which is where ``reconstruct``
looks for it.

Resumable: each view's observations are written, atomically, to a work folder keyed by
everything that makes the views (the noise key plus views, seed, yaws, image size and the
ear-refit noise: :func:`work_folder`) as soon as that view is done; a run that is killed
and started again reads the views already there and renders and fits only the missing
ones. Each view is rendered on its own, from a seed of its own (``seed`` and its index),
so a resumed run's views are the same images an uninterrupted run renders, and the
calibration equals an uninterrupted run's. The work folder is removed once the artifact
is written.

Rendering is a leaf the core never imports: the caller passes ``render_views``
(:class:`RenderViews`; ``headrecon models calibrate`` and ``benchmarks/regression_noise.py``
pass :func:`headrecon.render.render_head_images`).

Measured on the shared 2-core machine (docs/reconstruction.md, "Calibrating your
model"): :data:`DEFAULT_VIEWS`.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from ..errors import InvalidInputError
from ..model import Model, ShapeProbe
from .noise import (
    NOISE_KIND,
    ObservationNoise,
    Observations,
    fit_noise,
    load_noise,
    load_observations,
    noise_settings,
    observation_key,
    observe_views,
    save_noise,
    save_observations,
)
from .observe import EAR_REFIT_SIGMA
from .regressor import RegressorConfig, cached_regressor

__all__ = ["DEFAULT_VIEWS", "NoiseCalibration", "NoiseCalibrationConfig", "RenderViews",
           "calibrate_noise", "calibration_heads", "work_folder"]

log = logging.getLogger(__name__)

#: Calibration views of ``headrecon models calibrate`` by default: the shipped calibrations'
#: 240 (with fewer, a region's 2σ scale rests on a handful of tail views:
#: docs/reconstruction.md). Measured on the synthetic default on the shared 2-core machine
#: (load 4-6): 0.5-3.7 s a view (render, detection, two dense fits, ear detection and
#: lifting), 302 s for the 240 views with the regressor's fit and the noise's, within the
#: 15-minute budget of a model's preparation beside its dense map (43 s).
DEFAULT_VIEWS = 240
#: The regions each with its own variance scale (the evaluation's regions).
CALIBRATION_REGIONS = ("face", "cranium", "ears", "neck")
#: Kind of the per-view checkpoints' work folder in the artifact store's root.
WORK_KIND = "noise-work"
_STAGE = "calibration views"


class RenderViews(Protocol):
    """Renders ``meshes`` (one view each, yaw ``yaws[i % len(yaws)]``), skin and light
    drawn from ``seed``; ``landmarks`` are the meshes' template landmarks (the painted
    brows, eyes and lips). Returns one (size, size, 3) uint8 RGB image per mesh."""

    def __call__(self, meshes: Sequence, landmarks, yaws: Sequence[float], *, size: int,
                 seed: int) -> Sequence[np.ndarray]: ...


@dataclass(frozen=True, kw_only=True)
class NoiseCalibrationConfig:
    """What a calibration is measured on.

    Attributes:
        n_views: calibration views (one per head); :data:`DEFAULT_VIEWS`.
        seed: seed of the heads and of each view's skin and lighting.
        yaws: yaw of view ``i`` is ``yaws[i % len(yaws)]``, degrees.
        size: image size, pixels (square).
        regressor: the regressor config the noise is measured for (it keys the artifact).
        landmarker_config: the face mesh of the fits
            (:class:`headrecon.landmarks2d.LandmarkerConfig`; None: the default).
        fit_config: the fits' :class:`headrecon.fitting.FitConfig` (None: the default;
            another one has its own calibration, :func:`~.noise.observation_key`).
        ear_refit_sigma: the second fit with the detected ear points (face sizes; 0 or
            None: off). Not part of the artifact's key (as before): a calibration holds
            for the value it was measured at.
    """

    n_views: int = DEFAULT_VIEWS
    seed: int = 15001
    yaws: tuple[float, ...] = (-20.0, -10.0, 0.0, 10.0, 20.0)
    size: int = 640
    regressor: RegressorConfig = field(default_factory=RegressorConfig)
    landmarker_config: object = None
    fit_config: object = None
    ear_refit_sigma: float | None = EAR_REFIT_SIGMA

    def __post_init__(self) -> None:
        if not isinstance(self.n_views, int) or self.n_views < 5:
            raise InvalidInputError(f"n_views: expected an int >= 5 (fit_noise needs 5 "
                                    f"usable views), got {self.n_views!r}")
        if not self.yaws:
            raise InvalidInputError("yaws: expected at least one yaw, got none")
        if self.size < 64:
            raise InvalidInputError(f"size: expected >= 64 pixels, got {self.size}")
        if self.ear_refit_sigma is not None and not self.ear_refit_sigma >= 0:
            raise InvalidInputError(f"ear_refit_sigma: expected >= 0, got "
                                    f"{self.ear_refit_sigma}")
        object.__setattr__(self, "yaws", tuple(float(y) for y in self.yaws))

    @property
    def detector(self) -> str:
        """The fits' :func:`~.noise.observation_key` (keys the artifact)."""
        return observation_key(self.landmarker_config, self.fit_config)

    def work_settings(self) -> dict:
        """What the per-view checkpoints are keyed by: the artifact's settings and
        everything that makes the views."""
        return {"noise": noise_settings(self.regressor, self.detector),
                "views": self.n_views, "seed": self.seed, "yaws": list(self.yaws),
                "size": self.size, "ear_refit_sigma": self.ear_refit_sigma}


class NoiseCalibration(NamedTuple):
    """What :func:`calibrate_noise` made.

    Attributes:
        noise: the calibration.
        artifact: its :class:`~headrecon.artifacts.Artifact` (``noise`` kind).
        computed: views rendered and fitted by this call.
        reused: views read back from an earlier, interrupted call's checkpoints.
        existing: the store already had this calibration (nothing was computed).
        seconds: wall time of the call.
    """

    noise: ObservationNoise
    artifact: object
    computed: int
    reused: int
    existing: bool
    seconds: float


class _View(NamedTuple):  # what observe_views reads of a view
    head: int
    yaw_deg: float
    image: np.ndarray


def calibration_heads(model: Model, n: int, seed: int, cache=None, heads_from=None):
    """The calibration heads: ``(render(i) -> Mesh, landmarks, truth(i) -> (V, 3))``.

    With ``heads_from`` (a model on ``model``'s template: for a combined model, the head
    model it was built from, so that the noise includes what the combined model's span
    cannot express), ``n`` random samples of that model.

    For a model on a synthetic template (``info.extra["synthetic_template"]``), ``n`` new
    individuals of the synthetic population (latents from ``seed``; rendered on the
    ``"test"`` template with their idiosyncratic residual, truth on the model's
    template); else ``n`` random samples of ``model`` (coefficients N(0, 1) from
    ``seed``), rendered and true on its own template. Meshes are made on demand."""
    from ..rng import make_generator

    if heads_from is not None:
        if heads_from.n_vertices != model.n_vertices:
            raise InvalidInputError(f"heads_from {heads_from.info.name!r}: expected "
                                    f"{model.n_vertices} vertices (the model's template), "
                                    f"got {heads_from.n_vertices}")
        return _samples(heads_from, n, seed)
    name = model.info.extra.get("synthetic_template")
    if name is not None:
        from ..synthetic import default_models, get_template, sample_individuals

        if get_template(name).n_vertices == model.n_vertices:
            pop = default_models(cache).population
            ind = sample_individuals(n, make_generator(seed))

            def render(i: int):
                return pop.mesh(ind.latents[i], "test", seed=int(ind.seeds[i]))

            def truth(i: int) -> np.ndarray:
                return pop.mesh(ind.latents[i], name, seed=int(ind.seeds[i])).vertices

            return render, get_template("test").landmarks, truth
    return _samples(model, n, seed)


def _samples(model: Model, n: int, seed: int):
    """``n`` random heads of ``model`` (coefficients N(0, 1) from ``seed``), rendered and
    true on its own template."""
    from ..rng import make_generator, standard_normal

    p = np.asarray(standard_normal((n, model.shape.n_components), make_generator(seed)))

    def own(i: int):
        return model.mesh(model.shape.instance(p[i]))

    return own, model.landmarks, lambda i: own(i).vertices


def work_folder(model: Model, config: NoiseCalibrationConfig, store, heads_from=None) -> Path:
    """The folder of the per-view checkpoints of this calibration in ``store``'s root."""
    from ..provenance import source_id_of

    settings = config.work_settings()
    if heads_from is not None:
        settings["heads_from"] = source_id_of(heads_from)
    return store.path(WORK_KIND, source_id_of(model), settings, suffix="")


def _view_seed(seed: int, i: int) -> int:
    """View ``i``'s own render seed (independent of which views are rendered)."""
    return int(np.random.SeedSequence([seed, i]).generate_state(1)[0])


def _view_path(folder: Path, i: int) -> Path:
    return folder / f"view-{i:05d}.npz"


def calibrate_noise(
    model: Model,
    regressor=None,
    *,
    config: NoiseCalibrationConfig | None = None,
    render_views: RenderViews,
    store=None,
    cache: str | os.PathLike[str] | None = None,
    heads_from: Model | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> NoiseCalibration:
    """Measure the observation noise of ``model``'s regressor on renders and store it.

    Args:
        model: a head model with ear landmarks (``reconstruct``'s checks).
        regressor: the regressor of ``model`` fitted with ``config.regressor`` (default:
            :func:`~.regressor.cached_regressor`); any noise it carries is ignored.
        config: views, seeds and fits (:class:`NoiseCalibrationConfig`).
        render_views: the renderer (:class:`RenderViews`).
        store: the :class:`~headrecon.artifacts.ArtifactStore` (default: ``cache``'s).
        heads_from: draw the heads from this model (same template) instead
            (:func:`calibration_heads`).
        progress: ``progress(stage, done, total)`` after each view (and once first with
            the views read back).

    Returns:
        :class:`NoiseCalibration`; when the store already has the calibration of this
        key, it is returned with ``existing=True`` and nothing is computed.
    """
    from ..artifacts import default_store
    from ..provenance import source_id_of
    from .pipeline import check_reconstruct_model

    cfg = NoiseCalibrationConfig() if config is None else config
    check_reconstruct_model(model, regressor, cfg.regressor)
    from ..fitting.dense import dense_map_for_landmarker

    # the fits are reconstruct's, through the refined dense map: without one, stop here
    dense_map_for_landmarker(model, cfg.landmarker_config, cache_dir=cache)
    store = default_store(cache) if store is None else store
    sid = source_id_of(model)
    settings = noise_settings(cfg.regressor, cfg.detector)
    t_start = time.perf_counter()
    got = store.get(NOISE_KIND, sid, settings)
    if got is not None:
        log.info("%r already has a noise calibration for these fits: %s", model.info.name,
                 got.path)
        return NoiseCalibration(load_noise(got.path), got, 0, 0, True,
                                time.perf_counter() - t_start)
    if regressor is None:
        regressor = cached_regressor(model, cfg.regressor, cache, store=store)
    regressor = regressor.with_noise(None)
    counts = {"computed": 0, "reused": 0}
    made: list[ObservationNoise] = []
    folder = work_folder(model, cfg, store, heads_from)
    heads = "" if heads_from is None else f" of {heads_from.info.name} samples"

    def build(tmp: Path) -> None:
        obs = _observe_all(model, regressor, cfg, render_views, folder, cache, progress,
                           counts, heads_from)
        regions = {r: model.region(r) for r in CALIBRATION_REGIONS if r in model.regions}
        noise = fit_noise(regressor, obs, model_digest=model.digest(),
                          regressor_key=cfg.regressor.key(), regions=regions,
                          probe=ShapeProbe.of(model, modes=True), detector=cfg.detector,
                          source=f"{len(obs)} renders{heads} (headrecon models calibrate: seed "
                          f"{cfg.seed}, yaws {list(cfg.yaws)}, {cfg.size} px)")
        save_noise(noise, tmp)
        made.append(noise)

    art = store.build_once(NOISE_KIND, sid, settings, build)
    if made:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    noise = made[0] if made else load_noise(art.path)
    return NoiseCalibration(noise, art, counts["computed"], counts["reused"], not made,
                            time.perf_counter() - t_start)


def _observe_all(model, regressor, cfg: NoiseCalibrationConfig, render_views, folder: Path,
                 cache, progress, counts, heads_from) -> Observations:
    """Every view's observations: those checkpointed in ``folder``, then the missing ones,
    each written there as soon as it is done."""
    folder.mkdir(parents=True, exist_ok=True)
    n = cfg.n_views
    have = {i for i in range(n) if _view_path(folder, i).is_file()}
    counts["reused"] = len(have)
    if have:
        log.info("resuming: %d of %d calibration views already in %s; computing %d",
                 len(have), n, folder, n - len(have))
    else:
        log.info("calibrating %r on %d views (checkpoints in %s)", model.info.name, n, folder)
    if progress is not None:
        progress(_STAGE, len(have), n)
    render, landmarks, truth = calibration_heads(model, n, cfg.seed, cache, heads_from)
    done = len(have)
    for i in range(n):
        if i in have:
            continue
        yaw = cfg.yaws[i % len(cfg.yaws)]
        image = render_views([render(i)], landmarks, [yaw], size=cfg.size,
                             seed=_view_seed(cfg.seed, i))[0]
        obs = observe_views(model, regressor, [_View(0, yaw, np.asarray(image))],
                            truth(i)[None], fit_config=cfg.fit_config,
                            landmarker_config=cfg.landmarker_config,
                            refit_sigma=cfg.ear_refit_sigma, cache=cache)
        save_observations(replace(obs, names=(f"view{i:05d}@{yaw:+.0f}",)),
                          _view_path(folder, i))
        counts["computed"] += 1
        done += 1
        log.debug("calibration view %d of %d written", i + 1, n)
        if progress is not None:
            progress(_STAGE, done, n)
    parts = [load_observations(_view_path(folder, i)) for i in range(n)]
    return Observations(*(np.concatenate([getattr(o, f) for o in parts])
                          for f in ("y_lifted", "y_fitted", "p_true", "truth")),
                        tuple(nm for o in parts for nm in o.names))
