"""The paper's data regime on the synthetic population (``headrecon evaluate paper``).

Ploumpis et al. (CVPR 2019) combine LYHM — 1,212 subjects, 3dMD *head* scans whose faces
carry modest detail — with LSFM — 9,663 subjects (about 8x as many), detailed *face*
scans — and score the combinations against 300 held-out head scans (Sec. 2 and 4). The
embedded default (:mod:`.default`) differs in the ways that decide the comparison: its head
model has 300 subjects against the face model's 500, and its evaluation runs on the coarse
head template, where the face model's detail cannot show.

This regime mirrors the paper's data instead, from the one population of
:mod:`.population` (correlated face and cranium):

* a **head population** like LYHM's: ``n_head`` subjects on the coarse ``head`` template,
  faces at head-scan quality — the fine facial detail and the idiosyncratic residual
  low-passed by a 7 mm Gaussian (``detail="smooth"``) — so the head model captures less
  facial variation, and from far fewer subjects;
* a **face population** like LSFM's: ``n_face = ratio * n_head`` *other* subjects on the
  dense ``face`` template with full detail;
* a **face-scan set** (MeIn3D's role: the scans LSFM was built from): the first
  ``n_scans`` subjects of the face population, their exact faces on the face template;
* **held-out test heads**: ``n_test`` further subjects in neither training set, full
  detail;
* the **combined template** ``S_t``: the ``test`` template (26,001 vertices, 8,499 of them
  on the face: 7.4x the head template's 1,141), on which the combined models are built
  and every model is scored — the head model too, carried onto it through its barycentric
  position on the head template.

All counts are the paper's divided by :data:`SCALE` (8) so the whole experiment fits a
2-core machine; :class:`PaperRegimeConfig` states them and nothing else is tuned.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InvalidInputError
from ..mesh import Mesh
from ..model import Model, ModelInfo
from ..pca import PCAModel
from ..provenance import recipe_source_id
from .default import BUILD_VERSION, LICENCE, DefaultConfig, SyntheticDefault, default_models
from .population import Individuals
from .templates import get_template

__all__ = ["SCALE", "PAPER_DATA", "PaperRegimeConfig", "PaperRegime", "paper_regime"]

SCALE = 8
"""The paper's subject counts are divided by this (2-core machine)."""

PAPER_DATA = {"lyhm_subjects": 1212, "lsfm_subjects": 9663, "mein3d_scans": 10000,
              "intrinsic_test_heads": 300, "reconstruction_test_heads": 30}
"""The paper's dataset sizes (Sec. 2, 3.1, 4, 5; also in ``data/paper_results.toml``)."""

COMBINED_TEMPLATE = "test"


@dataclass(frozen=True, kw_only=True)
class PaperRegimeConfig:
    """The paper-like regime's numbers.

    Attributes:
        n_head: head-model subjects (LYHM 1,212 / 8 ≈ 152 → 150).
        n_face: face-model subjects (LSFM 9,663 / 8 ≈ 1,208 → 1,200; 8x ``n_head``).
        n_test: held-out heads (the paper's 300 intrinsic test heads / 8 ≈ 38 → 40); the
            first ``min(30, n_test)`` are the reconstruction test heads (paper: 30).
        n_scans: face scans for CFHM-reg / CFHM-ref, the first subjects of the face
            population. MeIn3D's ~10,000 / 8 would be 1,250, but each scan costs 10-25 s
            of NICP/ICP per pass on the dense template on a shared 2-core machine, so
            24: the one count not scaled from the paper (CFHM-reg/-ref keep 23 modes).
        head_components, face_components: PCA modes kept (at most subjects - 1).
        seed: the population draw's seed (a different stream from the default's
            counts, so none of these people is one of the default's).
    """

    n_head: int = 150
    n_face: int = 1200
    n_test: int = 40
    n_scans: int = 24
    head_components: int = 80
    face_components: int = 100
    seed: int = 2019

    def __post_init__(self) -> None:
        for name in ("n_head", "n_face", "n_test", "n_scans"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 3:
                raise InvalidInputError(f"{name}: expected an integer >= 3, got {v!r}")
        if self.n_scans > self.n_face:
            raise InvalidInputError(
                f"n_scans: expected at most n_face ({self.n_face}), got {self.n_scans}")

    def build_config(self) -> DefaultConfig:
        """The :class:`DefaultConfig` of the underlying build (head/face/test draws)."""
        return DefaultConfig(n_head=self.n_head, n_face=self.n_face, n_test=self.n_test,
                             head_components=self.head_components,
                             face_components=self.face_components, seed=self.seed)

    def describe(self) -> dict:
        """The regime's numbers beside the paper's (for reports)."""
        head_t, face_t, comb = (get_template(n) for n in ("head", "face", COMBINED_TEMPLATE))
        return {
            "head": {"subjects": self.n_head, "paper": PAPER_DATA["lyhm_subjects"],
                     "template": "head", "vertices": head_t.n_vertices,
                     "face_vertices": len(head_t.regions["face"]),
                     "detail": "facial detail and residual low-passed (7 mm Gaussian)",
                     "components": self.head_components},
            "face": {"subjects": self.n_face, "paper": PAPER_DATA["lsfm_subjects"],
                     "template": "face", "vertices": face_t.n_vertices,
                     "face_vertices": len(face_t.regions["face"]), "detail": "full",
                     "components": self.face_components},
            "scans": {"subjects": self.n_scans, "paper": PAPER_DATA["mein3d_scans"],
                      "template": "face", "detail": "full",
                      "note": "the first n_scans subjects of the face population"},
            "test": {"subjects": self.n_test, "paper": PAPER_DATA["intrinsic_test_heads"],
                     "template": COMBINED_TEMPLATE, "vertices": comb.n_vertices,
                     "face_vertices": len(comb.regions["face"]), "detail": "full"},
            "combined_template": {"template": COMBINED_TEMPLATE, "vertices": comb.n_vertices,
                                  "face_vertices": len(comb.regions["face"])},
            "scale": f"paper counts / {SCALE}", "seed": self.seed,
        }


@dataclass(frozen=True, eq=False)
class PaperRegime:
    """The built regime.

    Attributes:
        config: its numbers.
        build: the underlying synthetic build (head model, face model, test heads).
        template: the combined template ``S_t`` as a zero-component model on the
            ``test`` template (mean = the head population's mean on it, landmarks,
            regions), tagged so evaluation finds the held-out heads on it.
        scan_individuals: the face-scan subjects (a subset of the face population).
    """

    config: PaperRegimeConfig
    build: SyntheticDefault
    template: Model
    scan_individuals: Individuals

    @property
    def head_model(self) -> Model:
        return self.build.head_model

    @property
    def face_model(self) -> Model:
        return self.build.face_model

    def scan_faces(self) -> np.ndarray:
        """(n_scans, V_face, 3) the scans' exact faces on the face template, full detail,
        mm, population frame (the face model's frame)."""
        return self.build.population.individuals(self.scan_individuals, "face")

    def scan_labels(self) -> list[str]:
        """The scans' population groups (``group0``..``group2``: the bespoke labels)."""
        return [f"group{int(g)}" for g in self.scan_individuals.labels.group]

    def test_heads(self, template: str = COMBINED_TEMPLATE) -> np.ndarray:
        """(n_test, V, 3) the held-out heads, full detail, on ``template``, mm."""
        return self.build.test_head_vertices(template)

    def test_groups(self) -> np.ndarray:
        return self.build.test_heads.labels.group

    def template_mesh(self) -> Mesh:
        return self.template.template


def paper_regime(config: PaperRegimeConfig | None = None, cache_dir=None) -> PaperRegime:
    """Build (or read from the cache) the paper-like regime (see the module docstring)."""
    cfg = config or PaperRegimeConfig()
    build_cfg = cfg.build_config()
    d = default_models(cache_dir, config=build_cfg)
    t = get_template(COMBINED_TEMPLATE)
    # S_t's reference shape: the head population's mean on the dense template, seen as the
    # head model sees it (low-passed detail) — the head mean, densely sampled.
    mean = d.population.individuals(d.head_individuals, t, detail="smooth").mean(0)
    shape = PCAModel(mean, np.zeros((3 * len(mean), 0)), np.zeros(0), t.faces)
    info = ModelInfo(
        name="synthetic-paper-template", source_format="synthetic", licence=LICENCE,
        provenance=f"Synthetic combined template S_t: the '{COMBINED_TEMPLATE}' template "
        "at the head population's mean (headrecon.synthetic.paper). No scan data.",
        extra={"synthetic_template": COMBINED_TEMPLATE, "synthetic_config": asdict(build_cfg),
               "build_version": BUILD_VERSION, "paper_regime": asdict(cfg)},
        source_id=recipe_source_id("synthetic-paper-template", BUILD_VERSION,
                                   {"paper_regime": asdict(cfg)}))
    template = Model(shape=shape, expressions=None, landmarks=t.landmarks,
                     regions=dict(t.regions), info=info)
    scans = d.face_individuals.take(np.arange(cfg.n_scans))
    return PaperRegime(cfg, d, template, scans)
