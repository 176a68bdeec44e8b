"""The embedded default: head model, face model, expressions and held-out test heads.

Built deterministically from the synthetic population and cached under
``headrecon.cache.cache_dir()/synthetic/v1/``, keyed by a hash of the build version and
parameters. The roles follow the paper (Ploumpis et al., CVPR 2019, Sec. 3):

* ``head_model`` — LYHM's role: PCA of ``n_head`` individuals on the coarse ``head``
  template (whole head, ~5.8k vertices), faces seen with low-passed fine detail;
* ``face_model`` — LSFM's role: PCA of ``n_face`` *other* individuals on the dense
  ``face`` template (face only, ~12k vertices, another vertex layout);
* ``expressions`` — blendshapes on the head template (FaceWarehouse's role);
* ``test_heads`` — ``n_test`` further individuals (the held-out scans), with exact
  geometry on any template via :meth:`SyntheticDefault.test_head_mesh`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..blendshapes import Blendshapes
from ..cache import cache_dir as _cache_root
from ..errors import FileFormatError, InvalidInputError
from ..landmarks import LandmarkSet
from ..mesh import Mesh
from ..model import Model, ModelInfo
from ..pca import PCAModel, fit_pca  # noqa: F401  (fit_pca: same model as _pca)
from .population import (
    EXPRESSION_NAMES,
    LATENT_NAMES,
    Individuals,
    Labels,
    SyntheticPopulation,
    default_population,
    sample_individuals,
)
from .templates import Template, get_template

__all__ = ["DefaultConfig", "SyntheticDefault", "TestHeads", "default_models",
           "default_source_id", "toy_model", "BUILD_VERSION"]

log = logging.getLogger(__name__)

# Bump when anything that changes the built arrays changes (shape, population, templates).
BUILD_VERSION = "synthetic-v1.0"
LICENCE = "MIT (headrecon synthetic)"


@dataclass(frozen=True, kw_only=True)
class DefaultConfig:
    """Build parameters of the embedded default.

    Attributes:
        n_head, n_face, n_test: individuals for the head model, the face model and the
            held-out test set (disjoint draws from one seeded stream).
        head_components, face_components: at most this many PCA modes are kept (fewer
            when the samples' numerical rank is lower).
        seed: seed of the ``torch.Generator`` that draws the individuals.
    """

    n_head: int = 300
    n_face: int = 500
    n_test: int = 60
    head_components: int = 80
    face_components: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("n_head", "n_face"):
            if getattr(self, name) < 3:
                raise InvalidInputError(f"{name}: expected >= 3, got {getattr(self, name)}")
        if self.n_test < 0:
            raise InvalidInputError(f"n_test: expected >= 0, got {self.n_test}")
        if not 0 < self.head_components < self.n_head:
            raise InvalidInputError(
                f"head_components: expected 1..{self.n_head - 1}, got {self.head_components}")
        if not 0 < self.face_components < self.n_face:
            raise InvalidInputError(
                f"face_components: expected 1..{self.n_face - 1}, got {self.face_components}")

    def key(self) -> str:
        blob = json.dumps({"version": BUILD_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class TestHeads:
    """Held-out individuals (latents (N, 37), labels, residual seeds) and their index in
    the draw stream."""

    individuals: Individuals
    stream_index: np.ndarray

    def __len__(self) -> int:
        return len(self.individuals)

    @property
    def latents(self) -> np.ndarray:
        return self.individuals.latents

    @property
    def labels(self) -> Labels:
        return self.individuals.labels


@dataclass(frozen=True, eq=False)
class SyntheticDefault:
    """The embedded default models (see the module docstring).

    Attributes:
        head_model, face_model: the two PCA models (``Model`` values).
        expressions: blendshapes on the head template (``EXPRESSION_NAMES``).
        test_heads: the held-out individuals.
        head_individuals, face_individuals: who the two models were built from.
        config: the build parameters.
        build_seconds: time the build took (0 when loaded from the cache);
        load_seconds: time this call took.
    """

    head_model: Model
    face_model: Model
    expressions: Blendshapes
    test_heads: TestHeads
    head_individuals: Individuals
    face_individuals: Individuals
    config: DefaultConfig
    build_seconds: float = 0.0
    load_seconds: float = 0.0
    population: SyntheticPopulation = field(default_factory=default_population, repr=False)

    def template(self, name: str) -> Template:
        """A template by name (``head``, ``face``, ``test``)."""
        return get_template(name)

    def test_head_mesh(self, i: int, template: str = "test",
                       expression_weights: Mapping[str, float] | Sequence[float] | None = None
                       ) -> Mesh:
        """Exact geometry of held-out head ``i`` on ``template`` (``test``, ``head`` or
        ``face``), optionally with expressions, mm, model frame."""
        n = len(self.test_heads)
        if not 0 <= int(i) < n:
            raise InvalidInputError(f"i: expected 0..{n - 1}, got {i}")
        return self.population.mesh(self.test_heads.latents[int(i)], template,
                                    expression_weights,
                                    seed=int(self.test_heads.individuals.seeds[int(i)]))

    def test_head_vertices(self, template: str = "test") -> np.ndarray:
        """(N_test, V, 3) exact neutral geometry of all held-out heads on ``template``, mm
        (the same vertices as :meth:`test_head_mesh`, in one batch)."""
        return self.population.individuals(self.test_heads.individuals, template)

    def face_expressions(self) -> Blendshapes:
        """The expression blendshapes on the face template (for the canonical individual)."""
        return self.population.blendshapes("face")

    def expressions_on(self, template: str) -> Blendshapes:
        """The expression blendshapes on any template (canonical individual)."""
        return self.population.blendshapes(template)


# ----------------------------------------------------------------------------- build


def default_source_id(config: DefaultConfig, role: str) -> str:
    """The declared source id of the default's ``role`` model (``"head"``, ``"face"``):
    its recipe (the build config, the role) and :data:`BUILD_VERSION` — the same on any
    machine and thread count, although the float64 bytes of the PCA are not."""
    from ..provenance import recipe_source_id

    return recipe_source_id("synthetic-default", BUILD_VERSION,
                            {"config": asdict(config), "role": role})


def _model(shape: PCAModel, template: _TemplateData, expressions: Blendshapes | None, name: str,
           provenance: str, extra: dict, source_id: str) -> Model:
    return Model(shape=shape, expressions=expressions, landmarks=template.landmarks,
                 regions=dict(template.regions),
                 info=ModelInfo(name=name, source_format="synthetic", licence=LICENCE,
                                provenance=provenance, extra=extra, source_id=source_id))


_PROV_HEAD = ("Synthetic (headrecon.synthetic): PCA of {n} procedural heads on the coarse "
              "'head' template (whole head incl. ears and neck, facial detail low-passed); "
              "plays LYHM's role. No scan data.")
_PROV_FACE = ("Synthetic (headrecon.synthetic): PCA of {n} procedural faces on the dense "
              "'face' template (face only, a different vertex layout); plays LSFM's role. "
              "No scan data.")


def _pca(samples: np.ndarray, faces: np.ndarray, k: int) -> PCAModel:
    """PCA of (N, V, 3) samples through the N x N Gram matrix (N << 3V).

    Same model as :func:`headrecon.pca.fit_pca` (eigenvalues = sample variances, divided
    by N - 1) at a fraction of the cost for N << 3V: ``D D^T = W S^2 W^T`` gives the modes
    ``U = D^T W S^-1`` (orthonormal up to round-off). Modes below 1e-12 of the largest
    variance are dropped (numerical rank).
    """
    n = samples.shape[0]
    mean = samples.mean(0)
    d = (samples - mean).reshape(n, -1)
    lam, w = (t.numpy() for t in torch.linalg.eigh(torch.from_numpy(d @ d.T)))
    order = np.argsort(lam)[::-1]
    lam, w = lam[order], w[:, order]
    keep = int(min(k, np.sum(lam > lam[0] * 1e-12)))
    lam, w = lam[:keep], w[:, :keep]
    q = d.T @ (w / np.sqrt(lam))  # orthonormal up to round-off (~1e-12, tested)
    # fix each mode's sign so its largest-magnitude entry is positive (reproducible output)
    big = np.argmax(np.abs(q), axis=0)
    q = q * np.sign(q[big, np.arange(keep)])[None, :]
    return PCAModel(mean, q, lam / (n - 1), faces)


def _build(config: DefaultConfig) -> dict[str, np.ndarray]:
    pop = default_population()
    g = torch.Generator().manual_seed(config.seed)
    n_h, n_f, n_t = config.n_head, config.n_face, config.n_test
    ind = sample_individuals(n_h + n_f + n_t, g)
    head_t, face_t = get_template("head"), get_template("face")
    xh = pop.individuals(ind.take(np.arange(n_h)), head_t, detail="smooth")
    head = _pca(xh, head_t.faces, config.head_components)
    del xh
    xf = pop.individuals(ind.take(np.arange(n_h, n_h + n_f)), face_t, detail="full")
    face = _pca(xf, face_t.faces, config.face_components)
    del xf
    expr = pop.blendshapes(head_t)
    arrays = {**_template_arrays("head", head_t), **_template_arrays("face", face_t),
        "head/mean": head.mean, "head/basis": head.basis,
        "head/variances": head.variances,
        "face/mean": face.mean, "face/basis": face.basis,
        "face/variances": face.variances,
        "expressions": expr.offsets,
        "latents": ind.latents, "seeds": ind.seeds, "group": ind.labels.group,
        "sex": ind.labels.sex, "age": ind.labels.age,
    }
    return arrays


_REGION_NAMES = ("face", "face_inner", "cranium", "ears", "neck")


def _template_arrays(prefix: str, t: Template) -> dict[str, np.ndarray]:
    out = {f"{prefix}/faces": t.faces, f"{prefix}/lm_triangles": t.landmarks.triangles,
           f"{prefix}/lm_weights": t.landmarks.weights,
           f"{prefix}/lm_names": np.frombuffer("\n".join(t.landmarks.names).encode(), np.uint8)}
    for r in _REGION_NAMES:
        out[f"{prefix}/region/{r}"] = t.regions.get(r, np.zeros(0, np.int64))
    return out


@dataclass(frozen=True)
class _TemplateData:
    faces: np.ndarray
    landmarks: LandmarkSet
    regions: dict


def _template_data(prefix: str, arrays: Mapping[str, np.ndarray]) -> _TemplateData:
    names = tuple(bytes(arrays[f"{prefix}/lm_names"]).decode().split("\n"))
    lms = LandmarkSet(names, arrays[f"{prefix}/lm_triangles"], arrays[f"{prefix}/lm_weights"])
    regions = {r: arrays[f"{prefix}/region/{r}"] for r in _REGION_NAMES
               if arrays[f"{prefix}/region/{r}"].size}
    return _TemplateData(arrays[f"{prefix}/faces"], lms, regions)


def _assemble(config: DefaultConfig, arrays: Mapping[str, np.ndarray], build_s: float,
              load_s: float) -> SyntheticDefault:
    head_t, face_t = _template_data("head", arrays), _template_data("face", arrays)
    n_h, n_f = config.n_head, config.n_face

    def pca(prefix: str, faces: np.ndarray) -> PCAModel:
        return PCAModel(arrays[f"{prefix}/mean"], arrays[f"{prefix}/basis"],
                        arrays[f"{prefix}/variances"], faces)

    expr = Blendshapes(EXPRESSION_NAMES, arrays["expressions"])
    # ``synthetic_template`` and ``synthetic_config`` let evaluation find the held-out
    # heads of *this* build on the model's template (``headrecon evaluate intrinsic
    # --test synthetic``); the flat config keys are kept for older readers.
    extra = {"build_version": BUILD_VERSION, **asdict(config),
             "synthetic_config": asdict(config)}
    head = _model(pca("head", head_t.faces), head_t, expr, "synthetic-head",
                  _PROV_HEAD.format(n=n_h), {**extra, "synthetic_template": "head"},
                  default_source_id(config, "head"))
    face = _model(pca("face", face_t.faces), face_t, None, "synthetic-face",
                  _PROV_FACE.format(n=n_f), {**extra, "synthetic_template": "face"},
                  default_source_id(config, "face"))
    labels = Labels(np.asarray(arrays["group"], np.int64), np.asarray(arrays["sex"]),
                    np.asarray(arrays["age"]))
    ind = Individuals(np.asarray(arrays["latents"]), labels, np.asarray(arrays["seeds"], np.int64))
    idx = np.arange(len(ind))
    return SyntheticDefault(
        head_model=head, face_model=face, expressions=expr,
        test_heads=TestHeads(ind.take(idx[n_h + n_f:]), idx[n_h + n_f:]),
        head_individuals=ind.take(idx[:n_h]), face_individuals=ind.take(idx[n_h:n_h + n_f]),
        config=config, build_seconds=build_s, load_seconds=load_s,
    )


def _cache_path(root: Path, config: DefaultConfig) -> Path:
    return root / "synthetic" / "v1" / f"default-{config.key()}.npz"


def _save(path: Path, arrays: Mapping[str, np.ndarray], config: DefaultConfig) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"build_version": BUILD_VERSION, "config": asdict(config),
            "latent_names": list(LATENT_NAMES)}
    payload = dict(arrays)
    payload["metadata.json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
    os.close(fd)
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **payload)
        os.replace(tmp, path)  # atomic: readers see the old file or the whole new one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load(path: Path, config: DefaultConfig) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(bytes(npz["metadata.json"]).decode())
            if meta.get("build_version") != BUILD_VERSION or meta.get("config") != asdict(config):
                raise FileFormatError(path, "cache entry does not match this build")
            return {k: npz[k] for k in npz.files if k != "metadata.json"}
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise FileFormatError(path, f"unreadable cache entry ({exc})") from exc


@contextlib.contextmanager
def single_threaded():
    """Run the block with one BLAS / OpenMP / torch thread, whatever the environment says.

    Multi-threaded GEMMs sum in another order, so the default built on 2 threads differs
    from one built on 1 in the last bits — and with it :meth:`Model.digest`, which keys the
    shipped observation-noise calibration and dense maps (a build under CI's default
    threads then found neither). One thread makes the build, and its digest, the same
    everywhere (the build is GEMM- and eigh-bound and small: ~1 min either way)."""
    from threadpoolctl import threadpool_limits

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(n)


def default_models(cache_dir: str | os.PathLike[str] | None = None, *, rebuild: bool = False,
                   config: DefaultConfig | None = None) -> SyntheticDefault:
    """The embedded synthetic default (built on first use, then read from the cache).

    Args:
        cache_dir: cache root (default :func:`headrecon.cache.cache_dir`).
        rebuild: ignore and overwrite an existing cache entry.
        config: build parameters (default :class:`DefaultConfig()`).

    Returns:
        A frozen :class:`SyntheticDefault`. Two builds with the same config give
        identical arrays.
    """
    config = DefaultConfig() if config is None else config
    t0 = time.perf_counter()
    path = _cache_path(_cache_root(cache_dir), config)
    if path.is_file() and not rebuild:
        try:
            arrays = _load(path, config)
            return _assemble(config, arrays, 0.0, time.perf_counter() - t0)
        except (FileFormatError, KeyError, ValueError) as exc:
            # A cache entry from another build of the code (missing or mis-shaped arrays)
            # is rebuilt rather than trusted.
            log.warning("rebuilding the synthetic default (%s: %s)", type(exc).__name__, exc)
    with _build_lock(path):
        # another process may have built it while this one waited for the lock
        if path.is_file() and not rebuild:
            with contextlib.suppress(FileFormatError, KeyError, ValueError):
                arrays = _load(path, config)
                return _assemble(config, arrays, 0.0, time.perf_counter() - t0)
        log.info("building the synthetic default (%s)", config)
        with single_threaded():
            arrays = _build(config)
        build_s = time.perf_counter() - t0
        _save(path, arrays, config)
    log.info("built the synthetic default in %.1f s: %s", build_s, path)
    return _assemble(config, arrays, build_s, time.perf_counter() - t0)


@contextlib.contextmanager
def _build_lock(path: Path):
    """An exclusive ``flock`` on ``<path>.lock``: two processes that build the default at
    once build it once (the second waits, then reads the first one's file)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def toy_model(n_individuals: int = 40, n_components: int = 12, seed: int = 0) -> Model:
    """A tiny synthetic head model (865 vertices, expressions, landmarks, regions) for
    doctests and unit tests; built in memory, never cached.

    Example:
        >>> from headrecon.synthetic import toy_model
        >>> m = toy_model()
        >>> m.n_vertices, m.shape.n_components, len(m.expression_names)
        (865, 12, 7)
    """
    if not 0 < n_components < n_individuals:
        raise InvalidInputError(
            f"n_components: expected 1..{n_individuals - 1}, got {n_components}")
    pop = default_population()
    t = get_template("toy")
    ind = sample_individuals(n_individuals, torch.Generator().manual_seed(seed))
    shape = fit_pca(pop.individuals(ind, t, detail="smooth"), t.faces,
                    n_components=n_components)
    expr = pop.blendshapes(t)
    return Model(shape=shape, expressions=expr, landmarks=t.landmarks, regions=dict(t.regions),
                 info=ModelInfo(name="synthetic-toy", source_format="synthetic", licence=LICENCE,
                                provenance=f"Synthetic toy model: PCA of {n_individuals} "
                                           "procedural heads on a 865-vertex template.",
                                extra={"build_version": BUILD_VERSION, "seed": seed},
                                source_id=_toy_source_id(n_individuals, n_components, seed)))


def _toy_source_id(n_individuals: int, n_components: int, seed: int) -> str:
    from ..provenance import recipe_source_id

    return recipe_source_id("synthetic-toy", BUILD_VERSION, {
        "n_individuals": n_individuals, "n_components": n_components, "seed": seed})
