"""The measured observation noise of a kind of face mesh, for ``headrecon complete``.

A face mesh made by another tool from one image (MediaPipe's 468-point mesh, a fit of a
face model such as the Surrey model or eos to the image's landmarks) is not the face: it
is off the truth by millimetres, mostly systematically (MediaPipe's depth is a network's
guess; a real-face PCA model fitted to 68 points cannot take every face). Taken as a
surface with 2 mm of noise, such an input drags the posterior head away from the truth
(measured: ``benchmarks/complete.py``, worse than the mean head). This module measures
what that kind of input is worth, per vertex of the head model, on renders of calibration
heads whose geometry is known (:func:`headrecon.reconstruct.calibrate.calibration_heads`:
new individuals of the synthetic population, in no model's training set and not the
evaluation's held-out heads):

1. each calibration head is rendered (the caller's renderer, as the noise calibration of
   ``reconstruct`` is given one), the input is made from the image (``make_input``: the
   detector's face mesh, a fit of another model), and completed as ``headrecon complete``
   would (the pose, :func:`~.complete.complete_head`);
2. the pose is refined onto the *true* head (ICP over the model's ``config.region``,
   rigid, or similarity for inputs in unknown units), and each region vertex of the true
   head gets its signed distance to the input along the true normal (none where the
   closest point is on the input's open boundary or farther than :data:`MAX_DISTANCE_MM`);
3. per vertex: the mean of those distances (``bias_mm``, the input's systematic offset)
   and their standard deviation (``sd_mm``); vertices the input reaches in fewer than
   :data:`MIN_OBSERVED_SHARE` of the views are not observations of this kind of input.

The completion (:func:`~.complete.complete_head` with ``noise=``) then takes each observed
vertex's input point less its bias, with noise ``sqrt(sd² + noise_mm²)`` along the normal
(``noise_mm`` the correspondence's own, measured on exact inputs), and keeps the input
only where this kind of input is within ``keep_mm`` of the truth (root mean square of
the distance over the views).

The result is the artifact kind :data:`COMPLETE_NOISE_KIND` (:mod:`headrecon.artifacts`),
keyed by the head model's declared source id and what makes the views and the inputs
(:func:`calibrate_input_noise`'s ``settings``). A calibration of fits of the Surrey model
is derived from the Surrey model: it lives in the user's cache, never in the package.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..model import Model

__all__ = ["COMPLETE_NOISE_KIND", "DEFAULT_CALIBRATION_VIEWS", "InputNoise",
           "calibrate_input_noise", "input_residuals", "load_input_noise",
           "mediapipe_input", "image_fit_input", "save_input_noise"]

log = logging.getLogger(__name__)

#: The artifact kind (:mod:`headrecon.artifacts`).
COMPLETE_NOISE_KIND = "complete-noise"
#: Calibration views by default. Measured on the shared 2-core machine: 40 frontal views
#: take 9 s for MediaPipe meshes, 28 s for Surrey fits; the bias's standard error is then
#: about sd / 6 (0.5 mm at the median sd).
DEFAULT_CALIBRATION_VIEWS = 40
#: A vertex whose closest input point is farther than this from the truth (mm) is not
#: observed in that view.
MAX_DISTANCE_MM = 15.0
#: Vertices observed in fewer than this share of the views are left out.
MIN_OBSERVED_SHARE = 0.5
#: Calibration heads' seed (:func:`~.calibrate.calibration_heads`).
DEFAULT_SEED = 7001
_ICP_ROUNDS = 5
#: Version of the measurement (keys the artifact: a changed method measures again).
METHOD_VERSION = 1

#: ``make_input(image) -> (vertices, faces, landmarks, surface_points, config)`` or
#: ``None`` when nothing was found on the image.
MakeInput = Callable[[np.ndarray], tuple | None]


@dataclass(frozen=True, eq=False)
class InputNoise:
    """The measured noise of one kind of input, per vertex of the head model.

    Attributes:
        bias_mm: (V,) mean signed distance of the input to the true head along its normal
            (0 where not observed).
        sd_mm: (V,) standard deviation of that distance about its mean; ``nan`` where this
            kind of input is not an observation.
        rms_mm: (V,) root mean square of the distance (bias and spread); ``nan`` likewise.
        observed_share: (V,) share of the calibration views that observed the vertex.
        kind: what the input is (``"mediapipe"``, ``"image-fit:<model>"``).
        source: how it was measured (views, seed, yaws).
        n_views: calibration views that gave an input.
    """

    bias_mm: np.ndarray
    sd_mm: np.ndarray
    rms_mm: np.ndarray
    observed_share: np.ndarray
    kind: str
    source: str
    n_views: int

    @property
    def n_vertices(self) -> int:
        return len(self.sd_mm)

    def observed(self) -> np.ndarray:
        """(V,) bool: vertices this kind of input observes."""
        return np.isfinite(self.sd_mm)

    def sigma_mm(self, noise_mm: float) -> np.ndarray:
        """(V,) noise along the normal: the measured spread and the correspondence's own
        ``noise_mm`` (``nan`` where not observed)."""
        return np.sqrt(self.sd_mm**2 + float(noise_mm) ** 2)

    @classmethod
    def from_residuals(cls, residuals: np.ndarray, *, kind: str, source: str) -> InputNoise:
        """From (N, V) signed distances (``nan``: not observed in that view)."""
        d = np.asarray(residuals, float)
        if d.ndim != 2 or len(d) < 2:
            raise InvalidInputError(f"residuals: expected (N >= 2, V), got {d.shape}")
        share = np.isfinite(d).mean(0)
        ok = share >= MIN_OBSERVED_SHARE
        bias = np.zeros(d.shape[1])
        sd = np.full(d.shape[1], np.nan)
        rms = np.full(d.shape[1], np.nan)
        x = d[:, ok]
        bias[ok] = np.nanmean(x, 0)
        sd[ok] = np.nanstd(x, 0)
        rms[ok] = np.sqrt(np.nanmean(x**2, 0))
        return cls(bias, sd, rms, share, kind, source, len(d))


def save_input_noise(noise: InputNoise, path) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, bias_mm=noise.bias_mm, sd_mm=noise.sd_mm, rms_mm=noise.rms_mm,
                 observed_share=noise.observed_share, kind=noise.kind, source=noise.source,
                 n_views=noise.n_views)


def load_input_noise(path) -> InputNoise:
    with np.load(path) as z:
        return InputNoise(z["bias_mm"], z["sd_mm"], z["rms_mm"], z["observed_share"],
                          str(z["kind"]), str(z["source"]), int(z["n_views"]))


def input_residuals(model: Model, inp: tuple, truth: np.ndarray, region: str = "face"
                    ) -> np.ndarray:
    """(V,) signed distance of the input to the true head along the true normal at each
    vertex of ``region`` (``nan`` elsewhere and where not observed): the input
    (``make_input``'s tuple) completed for its pose, which is then refined onto ``truth``
    (V, 3; model frame, mm) by ICP (a similarity when its config's units are
    ``"similarity"``)."""
    from ..mesh import vertex_normals
    from ..registration import OpenBoundary, SurfaceIndex, procrustes
    from .complete import complete_head

    v, f, lm, sp, cfg = inp
    res = complete_head(model, v, f, lm, surface_points=sp, config=cfg)
    vm = np.asarray(v, float) * res.mm_per_unit
    f = np.asarray(f)
    ids = model.region(region)
    t = np.asarray(truth, float)[ids]
    boundary = OpenBoundary.of(f, len(vm))
    pose = res.model_from_input
    similarity = res.units == "unknown"
    for it in range(_ICP_ROUNDS + 1):
        cp = SurfaceIndex(pose.apply(vm), f).query(t)
        ok = ~boundary.contains(cp, tol=1e-9) & (cp.distances <= MAX_DISTANCE_MM)
        if ok.sum() < 10:
            raise InvalidInputError(f"calibration input: only {int(ok.sum())} vertices "
                                    f"within {MAX_DISTANCE_MM} mm of the true head")
        if it == _ICP_ROUNDS:
            break
        src = np.einsum("pk,pkd->pd", cp.barycentric[ok], vm[f[cp.face_ids[ok]]])
        pose = procrustes(src, t[ok], scale=similarity)
    n = vertex_normals(np.asarray(truth, float), model.faces)[ids]
    out = np.full(model.n_vertices, np.nan)
    out[ids[ok]] = np.einsum("pd,pd->p", cp.points[ok] - t[ok], n[ok])
    return out


def mediapipe_input(model: Model, cache=None) -> tuple[MakeInput, dict]:
    """``(make_input, settings)`` for the detector's MediaPipe face mesh of an image,
    paired through ``model``'s dense map, in unknown units (``headrecon complete``'s
    handling of such a mesh)."""
    from ..fitting.dense import dense_map_for
    from ..landmarks2d import landmarks as detect
    from ..landmarks2d.maps import canonical_face_mesh
    from .complete import CompleteConfig, mediapipe_landmarks

    dmap = dense_map_for(model, cache_dir=cache)
    tri = canonical_face_mesh().faces
    cfg = CompleteConfig(units="similarity")

    def make(image):
        found = detect(image, cache=cache)
        if not found:
            return None
        lm, sp = mediapipe_landmarks(found[0].points, dmap)
        return found[0].points, tri, lm, sp, cfg

    from .noise import observation_key

    return make, {"input": "mediapipe", "detector": observation_key(),
                  "config": cfg.to_dict()}


def image_fit_input(topology: Model, cache=None) -> tuple[MakeInput, dict]:
    """``(make_input, settings)`` for a fit of ``topology`` (e.g. the Surrey model) to an
    image's iBUG-68 landmarks (:func:`headrecon.fitting.image.fit_image`): a face mesh in
    that model's topology, as eos makes one, in mm."""
    from ..fitting.image import fit_image
    from ..provenance import source_id_of
    from .complete import CompleteConfig, topology_landmarks

    cfg = CompleteConfig()

    def make(image):
        try:
            fit = fit_image(image, topology, landmarks="ibug68", cache=cache)
        except InvalidInputError as e:  # no face found
            log.info("calibration view: no fit (%s)", e)
            return None
        v = fit.result.vertices[0]
        return v, topology.faces, topology_landmarks(v, topology.faces, topology), None, cfg

    return make, {"input": "image-fit", "topology": source_id_of(topology),
                  "landmarks": "ibug68", "config": cfg.to_dict()}


def calibrate_input_noise(
    model: Model,
    make_input: MakeInput,
    settings: Mapping,
    *,
    render_views: Callable,
    n_views: int = DEFAULT_CALIBRATION_VIEWS,
    seed: int = DEFAULT_SEED,
    yaws: Sequence[float] = (0.0,),
    size: int = 640,
    region: str = "face",
    store=None,
    cache=None,
) -> InputNoise:
    """The measured noise of the inputs ``make_input`` makes (module docstring), from the
    store when it has this calibration, else measured on ``n_views`` renders and stored.

    Args:
        model: the head model the inputs will be completed with.
        make_input, settings: from :func:`mediapipe_input` or :func:`image_fit_input`
            (``settings`` says what the inputs are and keys the artifact).
        render_views: ``render_views(meshes, landmarks, yaws, size=, seed=)`` -> images
            (:func:`headrecon.render.render_head_images`).
        n_views, seed, yaws, size: the calibration views (yaw cycling through ``yaws``).
        region: the model region measured (``CompleteConfig.region``).
    """
    from ..artifacts import default_store
    from ..provenance import source_id_of
    from .calibrate import calibration_heads

    if not (isinstance(n_views, int) and n_views >= 10):
        raise InvalidInputError(f"n_views: expected an integer >= 10, got {n_views!r}")
    store = default_store(cache) if store is None else store
    key = {"method": METHOD_VERSION, "inputs": dict(settings), "n_views": n_views, "seed": seed,
           "yaws": [float(y) for y in yaws], "size": size, "region": region,
           "max_distance_mm": MAX_DISTANCE_MM, "min_observed_share": MIN_OBSERVED_SHARE}
    sid = source_id_of(model)
    kind = str(settings.get("input", "input"))
    made: list[InputNoise] = []

    def build(tmp) -> None:
        t0 = time.perf_counter()
        render, landmarks, truth = calibration_heads(model, n_views, seed, cache)
        rows = []
        for i in range(n_views):
            yaw = float(yaws[i % len(yaws)])
            image = render_views([render(i)], landmarks, [yaw], size=size,
                                 seed=int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
                                 )[0]
            inp = make_input(np.asarray(image))
            if inp is None:
                log.info("calibration view %d: no input made", i)
                continue
            rows.append(input_residuals(model, inp, truth(i), region))
        if len(rows) < max(10, n_views // 2):
            raise InvalidInputError(f"complete calibration ({kind}): only {len(rows)} of "
                                    f"{n_views} views gave an input")
        noise = InputNoise.from_residuals(
            np.stack(rows), kind=kind,
            source=f"{len(rows)} of {n_views} renders of calibration heads (seed {seed}, "
                   f"yaws {list(yaws)}, {size} px)")
        save_input_noise(noise, tmp)
        made.append(noise)
        log.info("complete calibration (%s): %d views in %.1f s", kind, len(rows),
                 time.perf_counter() - t0)

    art = store.build_once(COMPLETE_NOISE_KIND, sid, key, build)
    noise = made[0] if made else load_input_noise(art.path)
    if noise.n_vertices != model.n_vertices:
        raise InvalidInputError(f"complete calibration {art.path}: {noise.n_vertices} "
                                f"vertices, the model has {model.n_vertices}")
    return noise
