"""Head reconstruction against known heads: the protocol behind the paper's Tables 1–2.

Paper Sec. 5: "We evaluate ... by rendering 30 distinct head scans from our test set in
frontal and side poses varying from 20 to −20 degrees around the y-axis ... Then for each
method we exploit the bespoke regression matrix to predict the entire head shape."

Two inputs to the regressor are scored, as in Tables 1 and 2:

- ``"fitted"`` (a): the whole pipeline on the rendered image — detect, fit, ears, regress
  (:func:`headrecon.reconstruct.reconstruct`);
- ``"gt_face"`` (b): the ground-truth inner face and ear landmarks, on the model's
  template, straight into the regressor.

Errors follow ``DESIGN.md``: the reconstruction is similarity-aligned to the ground truth
(Umeyama on the landmarks both carry — iBUG-68 and the ear points — then a few trimmed
similarity-ICP steps of the ground-truth vertices against the reconstructed surface); per
ground-truth vertex the distance to the nearest point on the reconstructed surface, in mm
and divided by the ground truth's outer-eye-corner distance (iBUG 37–46, 1-based); pooled
over all vertices of all test heads into one CED on [0, 0.105] (:mod:`.metrics`), also per
region of the ground-truth template (face, cranium, ears, neck).

A head whose image yields no face (or whose fit fails) counts as failed: every one of its
vertices gets an infinite error, so it lowers the CED and raises the failure rate.

The views are rendered by :func:`headrecon.render.render_test_views` (rendering is a
leaf the core never imports); the pipeline is imported lazily; :func:`head_errors` is pure
geometry.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import HeadreconError, InvalidInputError
from ..landmarks import IBUG_OUTER_EYE_CORNERS, LandmarkSet
from ..mesh import Mesh
from ..model import Model
from ..reconstruct.observe import EAR_REFIT_SIGMA
from .metrics import DEFAULT_THRESHOLD, CEDCurve, ced_curve

__all__ = [
    "HeadTestSet",
    "TestView",
    "HeadErrors",
    "ReconstructionScores",
    "synthetic_head_test_set",
    "model_sample_test_set",
    "head_errors",
    "evaluate_reconstruction",
    "compare_runs",
    "MODES",
    "EVAL_REGIONS",
]

log = logging.getLogger(__name__)

MODES = ("fitted", "gt_face")
EVAL_REGIONS = ("face", "cranium", "ears", "neck")


@dataclass(frozen=True, eq=False)
class HeadTestSet:
    """Held-out heads with their ground truth.

    Attributes:
        meshes: the ground-truth heads (one template), mm, model frame.
        landmarks: that template's landmarks (iBUG-68, ear points).
        regions: that template's regions (vertex ids) reported separately.
        names: one name per head.
        source: how the heads were chosen (for reports).
        on_model: ``on_model(model, i)`` → (V_model, 3), head ``i`` on ``model``'s
            template (for scoring the ground-truth face, mode ``"gt_face"``); ``None``
            when it is not known.
        error_vertices: the ground-truth vertices scored (default: all).
    """

    __test__ = False

    meshes: tuple[Mesh, ...]
    landmarks: LandmarkSet
    regions: dict
    names: tuple[str, ...]
    source: str
    on_model: Callable[[Model, int], np.ndarray] | None = None
    error_vertices: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.meshes)


@dataclass(frozen=True, eq=False)
class TestView:
    """One rendered test head: the image and the camera it was rendered with."""

    __test__ = False

    head: int
    yaw_deg: float
    image: np.ndarray
    camera: object


@dataclass(frozen=True, eq=False)
class HeadErrors:
    """Errors of one reconstruction against its ground truth.

    Attributes:
        mm: (V_gt,) distance of each scored ground-truth vertex to the aligned
            reconstruction, mm (``inf`` for a failed reconstruction).
        normalised: ``mm`` divided by ``eye_distance_mm``.
        eye_distance_mm: the ground truth's outer-eye-corner distance.
        scale: the similarity's scale (reconstruction → ground truth).
    """

    mm: np.ndarray
    normalised: np.ndarray
    eye_distance_mm: float
    scale: float


def _eye_distance(vertices: np.ndarray, landmarks: LandmarkSet) -> float:
    missing = [n for n in IBUG_OUTER_EYE_CORNERS if n not in landmarks]
    if missing:
        raise InvalidInputError(f"ground truth: expected landmarks {IBUG_OUTER_EYE_CORNERS}, "
                                f"missing {missing}")
    p = landmarks.subset(IBUG_OUTER_EYE_CORNERS).positions(vertices)
    return float(np.linalg.norm(p[0] - p[1]))


def head_errors(
    recon: Mesh,
    recon_landmarks: LandmarkSet,
    truth: Mesh,
    truth_landmarks: LandmarkSet,
    *,
    vertices: np.ndarray | None = None,
    icp_iterations: int = 5,
    icp_points: int = 4000,
    trim: float = 0.9,
) -> HeadErrors:
    """Similarity-align ``recon`` to ``truth`` and measure per ground-truth vertex.

    Args:
        recon, truth: the two surfaces (any templates), mm.
        recon_landmarks, truth_landmarks: their landmarks; those with the same name
            (at least 4) drive the initial similarity.
        vertices: ids of the ground-truth vertices scored (default all).
        icp_iterations: trimmed similarity-ICP refinements after the landmark alignment
            (0: landmarks only).
        icp_points: ground-truth vertices (an even subsample) the ICP steps use.
        trim: share of the closest pairs each ICP step uses.
    """
    from ..registration import procrustes
    from ..registration.correspondence import SurfaceIndex

    shared = [n for n in truth_landmarks.names if n in recon_landmarks]
    if len(shared) < 4:
        raise InvalidInputError(
            f"recon/truth: expected at least 4 landmarks with the same name, got {len(shared)}"
        )
    src = recon_landmarks.subset(shared).positions(recon.vertices)
    dst = truth_landmarks.subset(shared).positions(truth.vertices)
    tf = procrustes(src, dst, scale=True)
    gt = truth.vertices if vertices is None else truth.vertices[vertices]
    rv = tf.apply(recon.vertices)
    # ICP on an even subsample of at most icp_points ground-truth vertices (the final
    # distances use all of them).
    sub = gt[:: max(1, len(gt) // icp_points)]
    for _ in range(icp_iterations):
        cp = SurfaceIndex(rv, recon.faces).query(sub)
        keep = cp.distances <= np.quantile(cp.distances, trim)
        step = procrustes(cp.points[keep], sub[keep], scale=True)
        rv = step.apply(rv)
        tf = step @ tf
    d = SurfaceIndex(rv, recon.faces).query(gt).distances
    eye = _eye_distance(truth.vertices, truth_landmarks)
    return HeadErrors(d, d / eye, eye, float(tf.scale))


def failed_errors(truth: Mesh, truth_landmarks: LandmarkSet,
                  vertices: np.ndarray | None = None) -> HeadErrors:
    """The errors of a head that could not be reconstructed (all infinite)."""
    n = truth.n_vertices if vertices is None else len(vertices)
    inf = np.full(n, np.inf)
    return HeadErrors(inf, inf, _eye_distance(truth.vertices, truth_landmarks), float("nan"))


# ----------------------------------------------------------------------------- test sets


def synthetic_head_test_set(n_heads: int = 30, cache=None, config=None) -> HeadTestSet:
    """The first ``n_heads`` held-out heads of the synthetic default (or of the build
    ``config``), exact geometry on the dense ``test`` template (26,001 vertices; no model
    was built from them)."""
    from ..synthetic import default_models, get_template
    from .testsets import synthetic_template_of

    d = default_models(cache, config=config) if config is not None else default_models(cache)
    if not 1 <= n_heads <= len(d.test_heads):
        raise InvalidInputError(
            f"n_heads: expected 1..{len(d.test_heads)} (the synthetic default's held-out "
            f"heads), got {n_heads}"
        )
    t = get_template("test")
    meshes = tuple(d.test_head_mesh(i, "test") for i in range(n_heads))

    def on_model(model: Model, i: int) -> np.ndarray:
        name, _ = synthetic_template_of(model)
        return d.test_head_mesh(i, name).vertices

    return HeadTestSet(
        meshes=meshes, landmarks=t.landmarks,
        regions={r: np.asarray(t.regions[r]) for r in EVAL_REGIONS if r in t.regions},
        names=tuple(f"test{int(i):05d}" for i in d.test_heads.stream_index[:n_heads]),
        source=f"synthetic default held-out heads 0..{n_heads - 1} (exact geometry, "
        f"{t.n_vertices}-vertex test template; in no model's training set)",
        on_model=on_model,
    )


def model_sample_test_set(model: Model, n_heads: int, seed: int, *,
                          score_region: str | None = None, source: str = "") -> HeadTestSet:
    """``n_heads`` random heads of ``model`` (coefficients N(0, 1) from ``seed``) as
    ground truth — for real models, whose training scans are not available. Only models on
    the same template can be scored against them in mode ``"gt_face"``."""
    from ..rng import make_generator, standard_normal

    p = standard_normal((n_heads, model.shape.n_components), make_generator(seed))
    meshes = tuple(model.mesh(model.shape.instance(c)) for c in p)
    n_v = model.n_vertices

    def on_model(m: Model, i: int) -> np.ndarray:
        if m.n_vertices != n_v:
            raise InvalidInputError(
                f"model {m.info.name!r}: {m.n_vertices} vertices, but these test heads are "
                f"on a {n_v}-vertex template; mode gt_face needs the same template"
            )
        return meshes[i].vertices

    ids = model.region(score_region) if score_region else None
    regions = {}
    for r in EVAL_REGIONS:
        if r in model.regions:
            rr = np.asarray(model.region(r))
            if ids is not None:
                # Region ids relative to the scored vertices.
                pos = np.full(n_v, -1)
                pos[ids] = np.arange(len(ids))
                rr = pos[rr]
                rr = rr[rr >= 0]
            regions[r] = rr
    return HeadTestSet(
        meshes=meshes, landmarks=model.landmarks, regions=regions,
        names=tuple(f"{model.info.name}-sample{i:03d}" for i in range(n_heads)),
        source=source or f"{n_heads} samples of {model.info.name!r} (seed {seed})",
        on_model=on_model, error_vertices=None if ids is None else np.asarray(ids),
    )


def view_yaws(n_heads: int, yaws: Sequence[float], all_yaws: bool) -> list[tuple[int, float]]:
    """(head, yaw) pairs: every yaw for every head, or one yaw per head in turn."""
    if not yaws:
        raise InvalidInputError("yaws: expected at least one angle")
    if all_yaws:
        return [(i, float(y)) for i in range(n_heads) for y in yaws]
    return [(i, float(yaws[i % len(yaws)])) for i in range(n_heads)]


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True, eq=False)
class ReconstructionScores:
    """Pooled errors of one model in one mode.

    Attributes:
        model, mode: what was scored.
        curve: the CED of all pooled normalised errors.
        regions: region -> CED of that region's normalised errors.
        mm: summary of the errors in mm: mean / median over finite errors, per region.
        n_views, n_failed: views scored and views that failed (no face, fit error).
        per_view: one dict per view (head, yaw, mean mm, ear source, regression method
            and observation, seconds, error).
        seconds: total time of the pipeline for these views.
        vertex_mean_mm: (V_scored,) mean error of each scored ground-truth vertex over the
            views that did not fail (the test heads share one template), mm.
        auc_se: standard error of ``curve.auc_fine`` over the test heads (each view scores
            the same vertices, so the pooled AUC is the mean of the views' — each view's
            ``auc_fine`` is in ``per_view`` — and the views of one head are averaged
            first: they share the head); NaN with fewer than two heads.
        artifacts: the stored artifacts the model's regressor came from
            (``HeadRegressor.artifacts``), listed in the evaluation JSON.
    """

    model: str
    mode: str
    curve: CEDCurve
    regions: dict
    mm: dict
    n_views: int
    n_failed: int
    per_view: list = field(default_factory=list)
    seconds: float = 0.0
    vertex_mean_mm: np.ndarray | None = None
    auc_se: float = float("nan")
    artifacts: tuple = ()

    def summary(self) -> dict:
        return {
            "model": self.model, "mode": self.mode,
            "auc": self.curve.auc_simpson, "auc_fine": self.curve.auc_fine,
            "auc_se": self.auc_se, "failure_rate": self.curve.failure_rate,
            "regions": {r: {"auc": c.auc_simpson, "auc_fine": c.auc_fine,
                            "failure_rate": c.failure_rate} for r, c in self.regions.items()},
            "mm": self.mm, "n_views": self.n_views, "n_failed": self.n_failed,
            "seconds": self.seconds, "method": self.methods(),
            "artifacts": [dict(a) for a in self.artifacts],
        }

    def methods(self) -> str:
        """The regression method(s) the views used, as recorded per view (``"noisy
        (lifted+fitted)"``; several joined by ``", "``; ``""`` when no view got that far)."""
        used = {f"{v['method']} ({v['observation']})" if v.get("observation") else v["method"]
                for v in self.per_view if v.get("method")}
        return ", ".join(sorted(used))


def _score(model_name: str, mode: str, errors: list[HeadErrors], tests: HeadTestSet,
           per_view: list, seconds: float, max_error: float) -> ReconstructionScores:
    norm = np.concatenate([e.normalised for e in errors])
    curve = ced_curve(norm, max_error)
    regions, mm = {}, {}

    def stats(values: np.ndarray) -> dict:
        fin = values[np.isfinite(values)]
        return {"mean": float(fin.mean()) if fin.size else float("nan"),
                "median": float(np.median(fin)) if fin.size else float("nan")}

    mm["all"] = stats(np.concatenate([e.mm for e in errors]))
    for r, ids in tests.regions.items():
        if len(ids) == 0:
            continue
        regions[r] = ced_curve(np.concatenate([e.normalised[ids] for e in errors]), max_error)
        mm[r] = stats(np.concatenate([e.mm[ids] for e in errors]))
    n_failed = sum(1 for v in per_view if v.get("error"))
    ok = [e.mm for e in errors if np.isfinite(e.mm).all()]
    vmean = np.mean(ok, axis=0) if ok else None
    return ReconstructionScores(model_name, mode, curve, regions, mm, len(errors), n_failed,
                                per_view, seconds, vmean, _auc_se(errors, per_view, max_error))


def _auc_se(errors: list[HeadErrors], per_view: list, max_error: float) -> float:
    """Standard error of the pooled exact AUC over the test heads; writes each view's AUC
    into its ``per_view`` row (``auc_fine``). Views of one head are averaged first."""
    by_head: dict = {}
    for e, row in zip(errors, per_view, strict=True):
        a = ced_curve(e.normalised, max_error).auc_fine
        row["auc_fine"] = a
        by_head.setdefault(row["head"], []).append(a)
    means = np.array([np.mean(v) for v in by_head.values()])
    if len(means) < 2:
        return float("nan")
    return float(means.std(ddof=1) / np.sqrt(len(means)))


def _fitted_view(item: tuple, ctx: dict) -> tuple[HeadErrors, dict]:
    """One view in mode ``"fitted"``: the whole pipeline, then the errors (a runner task;
    ``ctx`` holds the models, regressors and test heads, sent to each worker once)."""
    from ..reconstruct import reconstruct

    name, head_index, yaw, image = item
    model, reg = ctx["models"][name]
    tests: HeadTestSet = ctx["tests"]
    truth = tests.meshes[head_index]
    row = {"head": tests.names[head_index], "yaw_deg": yaw}
    t = time.perf_counter()
    try:
        rec = reconstruct(image, model, regressor=reg, fit_config=ctx["fit_config"],
                          cache=ctx["cache"], name=f"{row['head']}@{yaw:+.0f}",
                          ears=ctx["ears"], ear_config=ctx["ear_config"],
                          device=ctx["device"], method=ctx.get("method"),
                          landmarker_config=ctx.get("landmarker_config"),
                          ear_refit_sigma=ctx.get("ear_refit_sigma", EAR_REFIT_SIGMA),
                          # the heads are scored, not their σ: noise-free where no
                          # calibration is (the row's method says so)
                          uncalibrated=True,
                          allow_initial_map=ctx.get("allow_initial_map", False))
        row["ear_source"] = rec.ear_source
        row["dense_map"] = rec.dense_map
        row["method"], row["observation"] = rec.method, rec.observation
        e = head_errors(rec.head, model.landmarks, truth, tests.landmarks,
                        vertices=tests.error_vertices)
    except HeadreconError as err:
        log.warning("%s fitted %s: %s", name, row["head"], err)
        row["error"] = str(err)
        e = failed_errors(truth, tests.landmarks, tests.error_vertices)
    row["seconds"] = time.perf_counter() - t
    return e, row


def _fitted_views(models, tests: HeadTestSet, views, shared, runner, progress) -> dict:
    """Mode ``"fitted"`` of every model in one :func:`headrecon.runner.map_tasks` call (one
    Ray start for all models, not one per model): name -> (errors, per_view rows)."""
    from ..runner import map_tasks

    ids = tests.error_vertices
    items = [(name, v.head, float(v.yaw_deg), v.image) for name, _ in models for v in views]
    out = {name: ([None] * len(views), [None] * len(views)) for name, _ in models}
    tasks = map_tasks(_fitted_view, items, runner=runner, shared=shared)
    for done, (i, outcome) in enumerate(tasks, start=1):
        name, k = items[i][0], i % len(views)
        errors, per_view = out[name]
        if outcome.status == "ok":
            errors[k], per_view[k] = outcome.value
        else:
            v = views[k]
            log.warning("%s fitted %s: %s", name, tests.names[v.head], outcome.error)
            errors[k] = failed_errors(tests.meshes[v.head], tests.landmarks, ids)
            per_view[k] = {"head": tests.names[v.head], "yaw_deg": v.yaw_deg,
                           "error": outcome.error, "seconds": outcome.seconds}
        if progress is not None:
            progress("fitted views", done, len(items))
    return out


def evaluate_reconstruction(
    models: Sequence[tuple[str, Model]],
    tests: HeadTestSet,
    views: Sequence[TestView],
    *,
    modes: Sequence[str] = MODES,
    regressors: dict | None = None,
    method: str | None = None,
    ears: str = "lifted",
    ear_config=None,
    fit_config=None,
    landmarker_config=None,
    ear_refit_sigma: float | None = EAR_REFIT_SIGMA,
    cache=None,
    max_error: float = DEFAULT_THRESHOLD,
    progress: Callable[[str, int, int], None] | None = None,
    runner=None,
    device: str | None = None,
    allow_initial_map: bool = False,
) -> list[ReconstructionScores]:
    """Score every model on every view in every mode (see the module docstring).

    Args:
        models: (name, model) pairs; each needs iBUG-68 and ear landmarks and the
            regressor's face region.
        regressors: name -> :class:`~headrecon.reconstruct.HeadRegressor` (default: the
            cached regressor of each model).
        method: the regressor's map (``"lstsq"``, ``"ridge"``, ``"gaussian"`` or
            ``"noisy"``). Default: in mode ``"fitted"`` the pipeline's (each regressor's
            :attr:`~headrecon.reconstruct.HeadRegressor.default_method`: ``"noisy"`` with
            an observation-noise calibration, else ``"gaussian"``); in mode ``"gt_face"``
            ``"gaussian"`` (its inputs are exact: the measured noise of a fitted face does
            not apply). ``"noisy"`` in mode ``"gt_face"`` conditions on the exact input as
            if it were the fitted face with the fitted model's ears. The method used is
            recorded per view and in :meth:`ReconstructionScores.summary`.
        ears: ear landmarks of mode ``"fitted"``: ``"lifted"`` from the photo, or the
            fitted model's own (see :func:`headrecon.reconstruct.reconstruct`).
        ear_config: :class:`headrecon.ears.EarConfig` of the lifted ears (e.g. which ear
            network, ``network="synthetic"``); default ``EarConfig()``.
        fit_config, landmarker_config: the fit's :class:`headrecon.fitting.FitConfig` and
            face mesh network (:class:`headrecon.landmarks2d.LandmarkerConfig`); defaults
            as :func:`headrecon.reconstruct.reconstruct`.
        allow_initial_map: mode ``"fitted"`` of a model without a refined dense map fits
            through its unrefined NICP map (each view's row says ``dense_map``); without
            it such a model stops the evaluation before any view, naming ``headrecon
            models dense-map``. The evaluation scores the heads, not their σ: a model
            without a noise calibration is regressed noise-free, and each view's row says
            so (``method``).
        ear_refit_sigma: noise of the pipeline's second fit with the detected ear points
            (:func:`headrecon.reconstruct.reconstruct`'s; None or 0: off). The regressors'
            noise calibrations were measured at the default.
        runner: a :class:`headrecon.runner.RunnerConfig`: the views of mode ``"fitted"``
            of every model run as the tasks of one :func:`headrecon.runner.map_tasks`
            call (default: in this process, one after another); the models, regressors
            and test heads reach each worker once. The scores do not depend on it. A task
            that fails for any reason (a worker lost, say) counts as a failed view.
        device: torch device of the fits (default: the CPU).
    """
    from ..reconstruct import cached_regressor
    from ..reconstruct.regressor import METHODS

    bad = [m for m in modes if m not in MODES]
    if bad:
        raise InvalidInputError(f"modes: expected some of {MODES}, got {bad}")
    if method is not None and method not in METHODS:
        raise InvalidInputError(f"method: expected one of {METHODS}, got {method!r}")
    if "gt_face" in modes and tests.on_model is None:
        raise InvalidInputError("mode gt_face: these test heads are not known on the models' "
                                "templates")
    if runner is not None:  # Ray asked for and missing: stop before any regressor
        from ..runner import require_ray

        require_ray(runner)
    ids = tests.error_vertices
    from ..reconstruct.noise import observation_key

    key = observation_key(landmarker_config, fit_config)
    regs = {name: (regressors or {}).get(name)
            or cached_regressor(model, cache=cache, detector=key)
            for name, model in models}
    if method == "noisy":
        bare = [name for name, r in regs.items() if r.noise is None]
        if bare:
            raise InvalidInputError(
                f"method 'noisy': expected an observation-noise calibration for every model "
                f"(headrecon models calibrate MODEL), got none for {bare}")
    shared = None
    if "fitted" in modes:
        from ..fitting.dense import dense_map_for_landmarker

        for _name, model in models:  # a missing refined map stops before any view
            dense_map_for_landmarker(model, landmarker_config, cache_dir=cache,
                                     allow_initial_map=allow_initial_map)
    if "fitted" in modes:
        # on_model may close over big objects and is not needed by the fitted views
        shared = {"models": {n: (m, regs[n]) for n, m in models},
                  "tests": replace(tests, on_model=None),
                  "fit_config": fit_config, "cache": cache, "ears": ears,
                  "ear_config": ear_config, "device": device, "method": method,
                  "landmarker_config": landmarker_config,
                  "ear_refit_sigma": ear_refit_sigma,
                  "allow_initial_map": allow_initial_map}
    fitted = _fitted_views(models, tests, views, shared, runner, progress) \
        if "fitted" in modes else {}
    out = []
    for name, model in models:
        reg = regs[name]
        for mode in modes:
            errors: list = [None] * len(views)
            per_view: list = [None] * len(views)
            t0 = time.perf_counter()
            if mode == "fitted":
                errors, per_view = fitted[name]
            else:
                for k, v in enumerate(views):
                    truth = tests.meshes[v.head]
                    row = {"head": tests.names[v.head], "yaw_deg": v.yaw_deg}
                    t = time.perf_counter()
                    try:
                        gv = tests.on_model(model, v.head)
                        pred = reg.predict(gv[reg.face_ids], reg.ears.positions(gv),
                                           method=method or "gaussian", ears="fitted")
                        row["method"], row["observation"] = pred.method, pred.observation
                        e = head_errors(model.mesh(pred.vertices), model.landmarks, truth,
                                        tests.landmarks, vertices=ids)
                    except HeadreconError as err:
                        log.warning("%s %s %s: %s", name, mode, row["head"], err)
                        row["error"] = str(err)
                        e = failed_errors(truth, tests.landmarks, ids)
                    row["seconds"] = time.perf_counter() - t
                    errors[k], per_view[k] = e, row
                    if progress is not None:
                        progress(f"{name} {mode}", k + 1, len(views))
            for e, row in zip(errors, per_view, strict=True):
                fin = e.mm[np.isfinite(e.mm)]
                row["mean_mm"] = float(fin.mean()) if fin.size else float("inf")
            seconds = (sum(row.get("seconds") or 0.0 for row in per_view)
                       if mode == "fitted" else time.perf_counter() - t0)
            out.append(replace(
                _score(name, mode, errors, tests, per_view, seconds, max_error),
                artifacts=tuple(reg.artifacts)))
    return out


def compare_runs(a: dict, b: dict, *, model_a: str | None = None,
                 model_b: str | None = None) -> list[dict]:
    """Paired AUC differences of two ``evaluate reconstruction`` results on the same test
    views (``reconstruction.json`` as dicts).

    For every mode scored in both (and every model in both, or ``model_a`` of ``a`` against
    ``model_b`` of ``b``), over the views both scored (matched by head and yaw): the mean
    exact AUC of each and the difference B − A with its standard error over the test heads
    (a head's views averaged first, as :attr:`ReconstructionScores.auc_se`). Pairing by
    view removes what the two runs' errors share (the same heads being hard or easy).

    Raises:
        InvalidInputError: different test heads, no per-view AUC (results written before
            it was recorded), or nothing in common.
    """
    if a.get("test_heads") != b.get("test_heads"):
        raise InvalidInputError(f"runs scored different test heads: {a.get('test_heads')!r} "
                                f"and {b.get('test_heads')!r}")

    def table(run: dict, only: str | None, label: str) -> dict:
        out = {}
        for s in run.get("scores", []):
            if only is not None and s["model"] != only:
                continue
            rows = {}
            for v in s.get("per_view", []):
                if "auc_fine" not in v:
                    raise InvalidInputError(f"run {label}: {s['model']} {s['mode']} has no "
                                            "per-view AUC (written by an older headrecon); "
                                            "evaluate it again")
                rows[(v["head"], float(v["yaw_deg"]))] = float(v["auc_fine"])
            out[(s["model"] if only is None else "", s["mode"])] = (s["model"], rows)
        if only is not None and not out:
            raise InvalidInputError(f"run {label}: no model {only!r}")
        return out

    ta, tb = table(a, model_a, "A"), table(b, model_b, "B")
    res = []
    for key in [k for k in ta if k in tb]:
        (name_a, ra), (name_b, rb) = ta[key], tb[key]
        common = [v for v in ra if v in rb]
        if not common:
            continue
        heads: dict = {}
        for v in common:
            heads.setdefault(v[0], []).append(rb[v] - ra[v])
        d = np.array([np.mean(x) for x in heads.values()])
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        res.append({"model_a": name_a, "model_b": name_b, "mode": key[1],
                    "auc_a": float(np.mean([ra[v] for v in common])),
                    "auc_b": float(np.mean([rb[v] for v in common])),
                    "difference": float(d.mean()), "se": se,
                    "n_views": len(common), "n_heads": len(d)})
    if not res:
        raise InvalidInputError("runs have no model, mode and view in common")
    return res

