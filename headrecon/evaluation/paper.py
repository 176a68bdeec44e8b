"""The paper's experiments, end to end, with a verdict per claim (``headrecon evaluate paper``).

Ploumpis et al., CVPR 2019: Fig. 5 (compactness, generalization, specificity of CFHM-reg,
CFHM-GP, CFHM-ref and LYHM; bespoke models, Fig. 5b), Tables 1–2 (head reconstruction
from fitted and from ground-truth faces; CED curves of Fig. 8) and the head regressed from
the face alone (Fig. 9). Two regimes:

* ``synthetic``: :mod:`headrecon.synthetic.paper` — the paper's data regime drawn from the
  synthetic population (few head subjects with head-scan faces, 8x as many face subjects
  with full detail, held-out full-detail test heads), combined on and scored on the dense
  combined template;
* ``real``: ICT-FaceKit's skin (the head model) + the Surrey Face Model (the face model),
  models given by the caller (loading is I/O, a leaf this layer never imports); held-out
  *hybrid* heads — random ICT crania with random SFM faces merged on by the paper's
  stage 2 — that lie in no model's span; the combined template is ICT's skin.

Each regime returns a JSON-friendly dict: the tables (each number beside the paper's where
the paper gives one) and the claims, each with the numbers it was decided on, the rule and
the verdict (:data:`CLAIM_RULES`). :func:`write_report` turns the results into
``report.md`` with the PNG plots. The paper's numbers come from
``headrecon/data/paper_results.toml`` only.

Where the paper's CFHM-reg runs NICP (stage 1 face registration, stage 3 template
registration), this runs :class:`headrecon.combine.RegConfig`'s defaults
(``registration="transfer"``, ``stage3="auto"``: exact for scans in the face model's
topology, as every scan here is); an NICP stage 1/3 plugs in through the ``reg_config``
argument of :func:`run_synthetic` / :func:`run_real`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import HeadreconError, InvalidInputError
from ..model import Model
from ..pca import PCAModel, orthonormal_factor

__all__ = [
    "PaperConfig",
    "paper_results",
    "lift_model",
    "run_synthetic",
    "run_real",
    "hybrid_heads",
    "evaluate_claims",
    "check_condition",
    "write_report",
    "METHODS",
    "REGIMES",
]

log = logging.getLogger(__name__)

METHODS = ("head", "cfhm-reg", "cfhm-gp", "cfhm-ref")
CFHMS = METHODS[1:]
REGIMES = ("synthetic", "real")
REGIONS = ("face", "cranium")
EQUAL_AUC = 0.02
"""|ΔAUC| at or below which two methods "perform equally" (the paper calls 0.012 and 0.013
equal, Tables 1–2)."""

Progress = Callable[[str], None] | None


def paper_results() -> dict:
    """The paper's numbers and claims (``headrecon/data/paper_results.toml``)."""
    text = resources.files("headrecon").joinpath("data/paper_results.toml").read_text()
    return tomllib.loads(text)


@dataclass(frozen=True, kw_only=True)
class PaperConfig:
    """Settings of the experiments (the synthetic regime's numbers are in ``regime``).

    Attributes:
        regime: :class:`headrecon.synthetic.paper.PaperRegimeConfig`.
        ks: component counts of the Fig. 5 curves (those above a model's count are left
            out of its curves).
        table_ks: k values of the Fig. 5 tables and claims.
        n_samples: specificity samples per k (paper: 5,000).
        n_random_heads: CFHM-reg stage-1 head samples.
        n_recon_heads: reconstruction test heads (paper: 30), Table 2 and face-only: 10,
            since scoring one head (similarity ICP and closest points on the dense
            template) costs 4-8 s per model on a shared 2-core machine.
        n_fitted_heads: of these, the first ones rendered and fitted for Table 1.
        yaws: render yaws, degrees (paper: -20 to 20); head i at ``yaws[i mod n]``.
        image_size: render size, px.
        regressor_heads: heads synthesised per model for the face+ear regressor (paper:
            10,000).
        modes: ``fitted`` (Table 1) and/or ``gt_face`` (Table 2).
        face_only_noise_mm2: observation noise of the face-only regression (GP
            regression on the inner-face vertices, Eq. 17–18), mm².
        bespoke_ks: k values of the bespoke comparison (Fig. 5b).
        real_n_scans: SFM samples as the real regime's face scans (16: CFHM-ref costs
            ~25 s a scan and pass on ICT's skin on a shared 2-core machine).
        real_n_test: hybrid held-out heads of the real regime.
    """

    regime: object = None
    ks: tuple[int, ...] = (1, 2, 3, 5, 10, 15, 20, 30, 40, 60, 80)
    table_ks: tuple[int, ...] = (10, 20, 40)
    n_samples: int = 1000
    n_random_heads: int = 500
    n_recon_heads: int = 10
    n_fitted_heads: int = 10
    yaws: tuple[float, ...] = (-20.0, -10.0, 0.0, 10.0, 20.0)
    image_size: int = 640
    regressor_heads: int = 10_000
    modes: tuple[str, ...] = ("fitted", "gt_face")
    face_only_noise_mm2: float = 1.0
    bespoke_ks: tuple[int, ...] = (1, 2, 5, 10, 15, 20)
    real_n_scans: int = 16
    real_n_test: int = 30

    def __post_init__(self) -> None:
        from ..synthetic.paper import PaperRegimeConfig

        if self.regime is None:
            object.__setattr__(self, "regime", PaperRegimeConfig())
        if not isinstance(self.regime, PaperRegimeConfig):
            raise InvalidInputError(
                f"regime: expected a PaperRegimeConfig, got {type(self.regime).__name__}")
        for name in ("n_samples", "n_random_heads", "n_recon_heads", "n_fitted_heads",
                     "regressor_heads",
                     "real_n_scans", "real_n_test"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise InvalidInputError(f"{name}: expected an integer >= 1, got {v!r}")
        if self.n_recon_heads > self.regime.n_test:
            raise InvalidInputError(
                f"n_recon_heads: expected at most regime.n_test ({self.regime.n_test}), "
                f"got {self.n_recon_heads}")
        bad = [m for m in self.modes if m not in ("fitted", "gt_face")]
        if bad or not self.modes:
            raise InvalidInputError(f"modes: expected some of fitted, gt_face, got {self.modes}")
        if not self.table_ks or not self.ks:
            raise InvalidInputError("ks, table_ks: expected at least one value each")

    @classmethod
    def quick(cls) -> PaperConfig:
        """A tiny regime for a smoke run (same code paths, ~2 min on 2 cores): 10 head and
        80 face subjects, 8 test heads, 9 scans, 2 reconstruction views."""
        from ..synthetic.paper import PaperRegimeConfig

        return cls(regime=PaperRegimeConfig(n_head=10, n_face=80, n_test=8, n_scans=9,
                                             head_components=9, face_components=20),
                   ks=(1, 2, 3, 5, 8), table_ks=(2, 5), n_samples=50, n_random_heads=60,
                   n_recon_heads=3, n_fitted_heads=2, yaws=(0.0, 20.0),
                   regressor_heads=500,
                   bespoke_ks=(1, 2), real_n_scans=6, real_n_test=2)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["regime"] = asdict(self.regime)
        return d


# ----------------------------------------------------------------------------- models


def lift_model(model: Model, bmap, template: Model, expressions=None, name: str = "head"
               ) -> Model:
    """``model`` carried onto ``template`` by barycentric interpolation (each template
    vertex at its position on ``model``'s mean): the same Gaussian, densely sampled.

    ``U √Λ`` interpolated (``A U √Λ``, Sec. 3.2's barycentric scheme) and re-orthonormalised
    by a thin SVD, so the result is a PCA model on the template with the same number of
    modes. Used to score the head model on the dense combined template.

    Args:
        model: the source model (V_src vertices).
        bmap: :class:`headrecon.combine.BarycentricMap`, template vertex -> ``model``'s
            template (``CombinationSetup.template_to_head``).
        template: the target template (landmarks, regions, faces).
    """
    from ..combine.gp import interpolate_basis

    if len(bmap) != template.n_vertices:
        raise InvalidInputError(f"bmap: expected {template.n_vertices} rows, got {len(bmap)}")
    mean = bmap.apply(model.shape.mean)
    u, s = orthonormal_factor(interpolate_basis(model.shape, bmap))
    shape = PCAModel(mean, u, s**2, template.faces)
    from ..provenance import recipe_source_id, source_id_of

    lifted = recipe_source_id("lift", "1", {"name": name},
                              [source_id_of(model), source_id_of(template)])
    info = model.info.__class__(**{**model.info.to_dict(), "name": name, "source_id": lifted,
                                   "provenance": f"{model.info.provenance} — carried onto "
                                   f"the {template.n_vertices}-vertex combined template by "
                                   "barycentric interpolation",
                                   "extra": {**model.info.extra, **{
                                       k: template.info.extra[k] for k in
                                       ("synthetic_template", "synthetic_config",
                                        "build_version") if k in template.info.extra}}})
    return Model(shape=shape, expressions=expressions, landmarks=template.landmarks,
                 regions=dict(template.regions), info=info)


def _build_task(method: str, ctx: dict):
    """One of CFHM-reg / CFHM-ref (a runner task; ``ctx`` holds the setup and scans)."""
    import torch

    from ..combine import RegConfig, cfhm_ref, cfhm_reg

    head, face, setup, scans = ctx["head"], ctx["face"], ctx["setup"], ctx["scans"]
    t = time.perf_counter()
    if method == "cfhm-reg":
        rc = ctx["reg_config"] or RegConfig(n_random_heads=ctx["n_random_heads"])
        res = cfhm_reg(head, face, setup=setup, scans=scans, config=rc,
                       generator=torch.Generator().manual_seed(2))
    else:
        res = cfhm_ref(head, face, setup=setup, scans=scans, gp_model=ctx["gp_model"])
    return res, time.perf_counter() - t


def _combine_all(head: Model, face: Model, setup, scans, cfg: PaperConfig, reg_config,
                 runner, say) -> tuple[dict, dict]:
    """CFHM-GP here, then CFHM-reg and CFHM-ref as two runner tasks (in parallel with
    ``--workers 2``: their per-scan NICP/ICP loops are the slowest part of the build)."""
    from ..combine import cfhm_gp
    from ..runner import map_tasks

    results, seconds = {}, {}
    t = time.perf_counter()
    results["cfhm-gp"] = cfhm_gp(head, face, setup=setup)
    seconds["cfhm-gp"] = time.perf_counter() - t
    say(f"CFHM-GP: {seconds['cfhm-gp']:.0f} s")
    shared = {"head": head, "face": face, "setup": setup, "scans": list(scans),
              "gp_model": results["cfhm-gp"].model, "reg_config": reg_config,
              "n_random_heads": cfg.n_random_heads}
    names = ["cfhm-ref", "cfhm-reg"]  # the longer one first
    for k, outcome in map_tasks(_build_task, names, runner=runner, shared=shared):
        if outcome.status != "ok":
            raise HeadreconError(f"{names[k]}: build failed: {outcome.error}")
        results[names[k]], seconds[names[k]] = outcome.value
        say(f"{names[k]}: {seconds[names[k]]:.0f} s")
    return results, seconds


# ----------------------------------------------------------------------------- Fig. 5


def _intrinsic(models: dict[str, Model], test: np.ndarray, cfg: PaperConfig,
               regions: dict[str, np.ndarray], say) -> tuple[list, dict]:
    import torch

    from .intrinsic import evaluate_intrinsic

    curves, table = [], {}
    for name, m in models.items():
        ks = [k for k in cfg.ks if k <= m.shape.n_components]
        c = evaluate_intrinsic(m.shape, test, ks, name=name, regions=regions,
                               n_samples=cfg.n_samples,
                               generator=torch.Generator().manual_seed(0))
        curves.append(c)
        table[name] = {"components": m.shape.n_components,
                       "rows": [c.at(k) for k in cfg.table_ks if k in ks]}
        say(f"intrinsic {name}: done")
    return curves, table


def _bespoke(ref_result, labels: list[str], test: np.ndarray, test_labels: list[str],
             head: Model, cfg: PaperConfig, face_ids: np.ndarray) -> list[dict]:
    """Fig. 5b: a CFHM-ref per group against the global CFHM-ref and a random subset of
    the same size (the control: sample size is not mistaken for specialisation)."""
    from ..combine import bespoke_model, bespoke_models
    from .intrinsic import generalization

    rng = np.random.default_rng(0)
    rows = []
    for g, bm in bespoke_models(ref_result, labels).items():
        sel = np.array([x == g for x in test_labels])
        if not sel.any():
            continue
        tg = test[sel]
        n_sub = bm.info.extra["bespoke"]["n_scans"]
        ctrl = bespoke_model(ref_result, rng.choice(len(labels), n_sub, replace=False),
                             label=f"random{n_sub}")
        kk = [k for k in cfg.bespoke_ks if k <= bm.shape.n_components]
        if not kk:
            continue
        row = {"group": g, "n_scans": int(n_sub), "n_test": int(sel.sum()), "ks": kk}
        for name, m in (("bespoke", bm), ("global cfhm-ref", ref_result.model),
                        ("random subset", ctrl), ("head", head)):
            k_ok = [k for k in kk if k <= m.shape.n_components]
            gen, _ = generalization(m.shape, tg, k_ok)
            fgen, _ = generalization(m.shape, tg, k_ok, vertex_ids=face_ids)
            pad = [float("nan")] * (len(kk) - len(k_ok))
            row[name] = {"whole_mm": gen.tolist() + pad, "face_mm": fgen.tolist() + pad}
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- Tables 1-2


def _face_only(models: dict[str, Model], tests, regs: dict, cfg: PaperConfig) -> dict:
    """The head from the inner face alone (Fig. 9): GP regression of each model on the
    ground-truth inner-face vertices (``PCAModel.posterior_coefficients``, Eq. 17–18, noise
    ``face_only_noise_mm2``), scored like Table 2."""
    from .metrics import ced_curve
    from .reconstruction import failed_errors, head_errors

    out = {}
    for name, m in models.items():
        ids = regs[name].face_ids
        norms, mms = [], []
        for i in range(len(tests)):
            truth = tests.meshes[i]
            try:
                gv = tests.on_model(m, i)
                c = m.shape.posterior_coefficients(ids, gv[ids], cfg.face_only_noise_mm2)
                e = head_errors(m.mesh(m.shape.instance(c)), m.landmarks, truth,
                                tests.landmarks, vertices=tests.error_vertices)
            except HeadreconError as err:
                log.warning("%s face-only %s: %s", name, tests.names[i], err)
                e = failed_errors(truth, tests.landmarks, tests.error_vertices)
            norms.append(e.normalised)
            mms.append(e.mm)
        curve = ced_curve(np.concatenate(norms))
        mm = np.concatenate(mms)
        fin = mm[np.isfinite(mm)]
        out[name] = {"auc": curve.auc_simpson, "auc_fine": curve.auc_fine,
                     "failure_rate": curve.failure_rate,
                     "mean_mm": float(fin.mean()) if fin.size else float("inf"),
                     "_curve": curve}
    return out


def _reconstruction(models: dict[str, Model], tests, cfg: PaperConfig, render_views,
                    runner, say, ear_config=None) -> tuple[list, dict, dict]:
    """Tables 1–2 and the face-only experiment: ``gt_face`` on every test head (head i
    at ``yaws[i mod n]``), ``fitted`` on the first ``n_fitted_heads`` of them."""
    from ..reconstruct import RegressorConfig, fit_regressor
    from .reconstruction import TestView, evaluate_reconstruction

    t = time.perf_counter()
    # The fits read the landmark networks and dense maps from the default cache (where
    # ``headrecon landmarks setup`` put them), whatever cache the regime is built in.
    regs = {n: fit_regressor(m, RegressorConfig(n_heads=cfg.regressor_heads))
            for n, m in models.items()}
    say(f"regressors: {time.perf_counter() - t:.0f} s")
    scores = []
    if "fitted" in cfg.modes:
        if render_views is None:
            raise InvalidInputError("mode fitted: needs render_views (rendering is done by "
                                    "the caller: headrecon.render.render_test_views)")
        n_fit = min(cfg.n_fitted_heads, len(tests))
        sub = replace(tests, meshes=tests.meshes[:n_fit],
                                  names=tests.names[:n_fit])
        views = render_views(sub, cfg.yaws, cfg.image_size)
        t = time.perf_counter()
        scores += evaluate_reconstruction(list(models.items()), sub, views,
                                          modes=("fitted",), regressors=regs,
                                          method="gaussian", runner=runner,
                                          ear_config=ear_config,
                                          # built models have no refined dense map: the
                                          # paper's fits go through the NICP map
                                          allow_initial_map=True)
        say(f"fitted ({len(views)} views x {len(models)} models): "
            f"{time.perf_counter() - t:.0f} s")
    if "gt_face" in cfg.modes:
        views = [TestView(i, float(cfg.yaws[i % len(cfg.yaws)]), None, None)
                 for i in range(len(tests))]
        scores += evaluate_reconstruction(list(models.items()), tests, views,
                                          modes=("gt_face",), regressors=regs,
                                          method="gaussian")
    t = time.perf_counter()
    face_only = _face_only(models, tests, regs, cfg)
    say(f"ground-truth and face-only faces: {time.perf_counter() - t:.0f} s")
    return scores, face_only, regs


def _score_rows(scores, paper: dict) -> dict:
    tables = {}
    for key, mode in (("table1", "fitted"), ("table2", "gt_face")):
        rows = {}
        for sc in scores:
            if sc.mode != mode:
                continue
            s = sc.summary()
            rows[sc.model] = {
                "auc": s["auc"], "auc_fine": s["auc_fine"],
                "failure_pct": 100.0 * s["failure_rate"],
                "mean_mm": s["mm"]["all"]["mean"],
                "region_mean_mm": {r: v["mean"] for r, v in s["mm"].items() if r != "all"},
                "n_views": s["n_views"], "n_failed": s["n_failed"],
                "paper_auc": paper[key]["auc"].get(sc.model),
                "paper_failure_pct": paper[key]["failure_pct"].get(sc.model),
            }
        if rows:
            tables[key] = {"mode": mode, "ref": paper[key]["ref"], "rows": rows}
    return tables


# ----------------------------------------------------------------------------- claims


def check_condition(c: dict) -> bool:
    """One condition ``{"left": x, "op": op, "right": y[, "tol": t]}``: ``<``, ``>``,
    ``<=``, ``>=``, or ``"|-|<="`` (|x - y| <= tol). NaN or missing numbers fail."""
    x, y, op = c.get("left"), c.get("right"), c["op"]
    if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
        return False
    if op == "<":
        return x < y
    if op == ">":
        return x > y
    if op == "<=":
        return x <= y
    if op == ">=":
        return x >= y
    if op == "|-|<=":
        return abs(x - y) <= c["tol"]
    raise InvalidInputError(f"condition op: expected <, >, <=, >= or |-|<=, got {op!r}")


class _Clock:
    """Wall seconds of a regime's named stages (``seconds``), each said as it ends when
    given a label: ``with clock("prepare", "prepare"): ...``."""

    def __init__(self, say: Callable[[str], None]):
        self.seconds: dict[str, float] = {}
        self._say = say
        self._t0 = time.perf_counter()

    def elapsed(self) -> float:
        """Wall seconds since the clock was made."""
        return time.perf_counter() - self._t0

    @contextlib.contextmanager
    def __call__(self, key: str, label: str | None = None):
        t = time.perf_counter()
        yield
        self.seconds[key] = time.perf_counter() - t
        if label:
            self._say(f"{label}: {self.seconds[key]:.0f} s")


def _start(config: PaperConfig | None, runner, progress: Progress):
    """(config, say, clock) of a regime's run; a Ray runner asked for and missing stops it
    here, before the long build."""
    if runner is not None:
        from ..runner import require_ray

        require_ray(runner)
    say = _say(progress)
    return config or PaperConfig(), say, _Clock(say)


def _models_and_fig5(models: dict[str, Model], n_test: int, cfg: PaperConfig, regions,
                     table: dict, curves) -> dict:
    """The ``models`` (sizes) and ``fig5`` (the intrinsic evaluation) entries of a regime's
    results."""
    return {
        "models": {n: {"vertices": m.n_vertices, "components": m.shape.n_components}
                   for n, m in models.items()},
        "fig5": {"n_test": int(n_test), "n_samples": cfg.n_samples, "regions": list(regions),
                 "table": table, "curves": [c.to_dict() for c in curves]},
    }


def _cond(what: str, left, op: str, right, **kw) -> dict:
    return {"what": what, "left": None if left is None else float(left), "op": op,
            "right": None if right is None else float(right), **kw}


def _row(table: dict, model: str, k: int) -> dict | None:
    for r in table.get(model, {}).get("rows", []):
        if r["k"] == k:
            return r
    return None


def _common_ks(table: dict, names: Sequence[str], ks: Sequence[int]) -> list[int]:
    return [k for k in ks if all(_row(table, n, k) is not None for n in names)]


def evaluate_claims(results: dict, paper: dict, cfg: PaperConfig) -> list[dict]:
    """Each claim of ``paper["claims"]`` decided on this regime's numbers.

    A claim *holds* when every one of its conditions holds (:func:`check_condition`); each
    condition names the two numbers compared. A claim whose numbers were not measured
    (a mode not run, a model with too few components) is ``"not measured"``.
    """
    intr = results.get("fig5", {}).get("table", {})
    claims = []

    def add(cid: str, conds: list[dict], rule: str) -> None:
        if not conds or any(c["left"] is None or c["right"] is None for c in conds):
            verdict = "not measured"
        else:
            verdict = "holds" if all(check_condition(c) for c in conds) else \
                "does not hold here"
        claims.append({"id": cid, "claim": paper["claims"][cid], "rule": rule,
                       "conditions": conds, "verdict": verdict})

    def val(name, k, key):
        r = _row(intr, name, k)
        return None if r is None else r.get(key)

    ks_all = _common_ks(intr, METHODS, cfg.table_ks)
    # C(k) = 1 by definition once k reaches a model's number of components: not a
    # measurement, so compactness is compared only below every compared model's count
    ks_c = [k for k in ks_all if all(k < intr[m].get("components", math.inf)
                                     for m in METHODS)]
    add("compactness_cfhm_over_head",
        [_cond(f"C({k}) {m} > head", val(m, k, "compactness"), ">",
               val("head", k, "compactness")) for k in ks_c for m in CFHMS],
        "every CFHM's compactness above the head model's at every table k below every "
        "model's number of components")
    add("compactness_reg_gp_over_ref",
        [_cond(f"C({k}) {m} > cfhm-ref", val(m, k, "compactness"), ">",
               val("cfhm-ref", k, "compactness")) for k in ks_c
         for m in ("cfhm-reg", "cfhm-gp")],
        "CFHM-reg and CFHM-GP more compact than CFHM-ref at every table k below every "
        "model's number of components")
    add("generalization_cfhm_over_head",
        [_cond(f"G({k}) {m} < head", val(m, k, "generalization_mm"), "<",
               val("head", k, "generalization_mm")) for k in ks_all for m in CFHMS],
        "every CFHM's generalization error below the head model's at every table k")
    lo, hi = paper["fig5"]["generalization_ref_best_ks"]
    ks_mid = [k for k in ks_all if lo <= k <= hi]
    add("generalization_ref_best_20_60",
        [_cond(f"G({k}) cfhm-ref < {m}", val("cfhm-ref", k, "generalization_mm"), "<",
               val(m, k, "generalization_mm")) for k in ks_mid
         for m in ("head", "cfhm-reg", "cfhm-gp")],
        f"CFHM-ref's generalization error lowest at every table k in [{lo}, {hi}]")
    bes = results.get("fig5b", [])
    pairs = [(r["group"], k, r["global cfhm-ref"]["whole_mm"][i], r["bespoke"]["whole_mm"][i])
             for r in bes for i, k in enumerate(r["ks"])]
    if pairs:
        wins = sum(1 for _, _, g, b in pairs if g < b)
        add("bespoke_global_ref_better",
            [_cond("share of (group, k) where global CFHM-ref < bespoke", wins / len(pairs),
                   ">", 0.5, detail=f"{wins} of {len(pairs)}")],
            "'mostly': the global CFHM-ref generalizes better than the bespoke model in "
            "more than half of the (group, k) pairs")
    else:
        add("bespoke_global_ref_better", [], "no bespoke models in this regime")
    add("specificity_ref_best",
        [_cond(f"S({k}) cfhm-ref < {m}", val("cfhm-ref", k, "specificity_mm"), "<",
               val(m, k, "specificity_mm")) for k in ks_all
         for m in ("head", "cfhm-reg", "cfhm-gp")],
        "CFHM-ref's specificity error lowest at every table k")
    k0 = paper["fig5"]["specificity_head_better_below_k"]
    conds = []
    for k in ks_all:
        for m in ("cfhm-reg", "cfhm-gp"):
            op = "<" if k < k0 else ">="
            conds.append(_cond(f"S({k}) head {op} {m}", val("head", k, "specificity_mm"), op,
                               val(m, k, "specificity_mm")))
    add("specificity_head_better_only_below_20", conds,
        f"head model's specificity error below CFHM-reg's and CFHM-GP's for k < {k0}, "
        f"not below for k >= {k0} (table ks)")
    tabs = results.get("tables", {})
    for key in ("table1", "table2"):
        rows = tabs.get(key, {}).get("rows", {})

        def auc(m, rows=rows):
            return rows.get(m, {}).get("auc")

        add(f"{key}_cfhm_over_head",
            [_cond(f"AUC {m} > head", auc(m), ">", auc("head")) for m in CFHMS],
            "every CFHM's AUC above the head model's")
        add(f"{key}_ref_best",
            [_cond(f"AUC cfhm-ref > {m}", auc("cfhm-ref"), ">", auc(m))
             for m in ("head", "cfhm-reg", "cfhm-gp")],
            "CFHM-ref's AUC the highest")
        add(f"{key}_reg_gp_equal",
            [_cond("AUC cfhm-reg vs cfhm-gp", auc("cfhm-reg"), "|-|<=", auc("cfhm-gp"),
                   tol=EQUAL_AUC)],
            f"|AUC(CFHM-reg) - AUC(CFHM-GP)| <= {EQUAL_AUC}")
    fo = results.get("face_only", {})
    add("face_only_cfhm_over_head",
        [_cond("face-only AUC cfhm-ref > head", fo.get("cfhm-ref", {}).get("auc"), ">",
               fo.get("head", {}).get("auc"))],
        "CFHM-ref's AUC from the inner face alone above the head model's")
    return claims


# ----------------------------------------------------------------------------- regimes


def _say(progress: Progress) -> Callable[[str], None]:
    def say(msg: str) -> None:
        log.info(msg)
        if progress is not None:
            progress(msg)
    return say


def _plots(out: Path, prefix: str, curves, bespoke, scores, face_only, title: str) -> dict:
    from .plots import plot_ced_panels, plot_intrinsic, pyplot, save_figure

    files = {}
    p = out / f"{prefix}_fig5a_intrinsic.png"
    plot_intrinsic(curves, p, title=f"{title}: Fig. 5a")
    files["fig5a"] = p.name
    if bespoke:
        plt = pyplot()
        fig, axes = plt.subplots(1, len(bespoke), figsize=(4.2 * len(bespoke), 3.6),
                                 squeeze=False)
        for ax, row in zip(axes[0], bespoke, strict=True):
            for name in ("bespoke", "random subset", "global cfhm-ref", "head"):
                ax.plot(row["ks"], row[name]["whole_mm"], marker="o", ms=3, label=name)
            ax.set(title=f"{row['group']} ({row['n_scans']} scans, {row['n_test']} test)",
                   xlabel="number of components", ylabel="generalization (mm)")
            ax.grid(alpha=0.3)
        axes[0][0].legend(fontsize=8)
        fig.suptitle(f"{title}: Fig. 5b (bespoke CFHM-ref)")
        fig.tight_layout()
        p = out / f"{prefix}_fig5b_bespoke.png"
        save_figure(fig, p)
        plt.close(fig)
        files["fig5b"] = p.name
    titles = {"fitted": "(a) fitted face (Table 1)", "gt_face": "(b) ground-truth face "
              "(Table 2)"}
    panels = {}
    for sc in scores:
        panels.setdefault(titles[sc.mode], {})[sc.model] = sc.curve
    if face_only:
        panels["(c) inner face only (Fig. 9)"] = {n: v["_curve"] for n, v in face_only.items()}
    if panels:
        p = out / f"{prefix}_fig8_ced.png"
        plot_ced_panels(panels, p, title=f"{title}: Fig. 8")
        files["fig8"] = p.name
    return files


def run_synthetic(out: str | Path, config: PaperConfig | None = None, *, cache_dir=None,
                  render_views=None, runner=None, ear_config=None, reg_config=None,
                  progress: Progress = None) -> dict:
    """The experiments on the synthetic paper-like regime; plots are written into ``out``.

    Args:
        render_views: ``render_views(tests, yaws, size) -> [TestView]`` (e.g. a wrapper
            of :func:`headrecon.render.render_test_views`); needed for mode ``fitted``.
        runner: :class:`headrecon.runner.RunnerConfig` for the fitted views.
        ear_config: :class:`headrecon.ears.EarConfig` of the lifted ears.
        reg_config: CFHM-reg settings (default ``RegConfig(n_random_heads=...)``).
    """
    from ..combine import SetupConfig, prepare, scans_from_meshes, transfer_blendshapes
    from ..registration import NICPConfig
    from ..synthetic.paper import paper_regime
    from .reconstruction import synthetic_head_test_set

    cfg, say, clock = _start(config, runner, progress)
    out = Path(out)
    paper = paper_results()
    seconds = clock.seconds
    with clock("regime", "regime built"):
        reg_ime = paper_regime(cfg.regime, cache_dir)
    head, face = reg_ime.head_model, reg_ime.face_model
    with clock("prepare", "prepare"):
        # S_t is the head population's mean sampled densely, i.e. already on the head
        # mean surface: one stiff NICP step settles it onto the faceted head mesh.
        setup = prepare(head, face, template=reg_ime.template, config=SetupConfig(
            template_nicp=NICPConfig(stiffness=(50.0,), landmark_weights=(10.0,),
                                     max_iterations=3)))
    faces_v = np.stack([setup.head_from_face.apply(v) for v in reg_ime.scan_faces()])
    labels = reg_ime.scan_labels()
    scans = scans_from_meshes(setup.face, faces_v, labels=labels)
    results, secs = _combine_all(head, face, setup, scans, cfg, reg_config, runner,
                                 say)
    seconds.update(secs)
    tpl = setup.template
    head_on_t = lift_model(head, setup.template_to_head, tpl,
                           transfer_blendshapes(head.expressions, setup.template_to_head),
                           name="head")
    models = {"head": head_on_t, **{n: results[n].model for n in CFHMS}}
    test = reg_ime.test_heads()
    regions = {r: tpl.region(r) for r in REGIONS}
    with clock("fig5a"):
        curves, table = _intrinsic(models, test, cfg, regions, say)
    with clock("fig5b"):
        test_labels = [f"group{int(g)}" for g in reg_ime.test_groups()]
        bespoke = _bespoke(results["cfhm-ref"], labels, test, test_labels, head_on_t, cfg,
                           tpl.region("face"))
    tests = synthetic_head_test_set(cfg.n_recon_heads, cache_dir,
                                    config=cfg.regime.build_config())
    with clock("tables"):
        scores, face_only, _ = _reconstruction(models, tests, cfg, render_views, runner,
                                               say, ear_config)
    res = {
        "regime": "synthetic",
        "description": cfg.regime.describe(),
        "combined_template": {"vertices": tpl.n_vertices,
                              "face_model_covers": int(setup.template_face_mask.sum())},
        **_models_and_fig5(models, len(test), cfg, REGIONS, table, curves),
        "fig5b": bespoke,
        "tables": _score_rows(scores, paper),
        "reconstruction": {"n_heads": len(tests), "yaws_deg": list(cfg.yaws),
                           "test_heads": tests.source},
        "face_only": {n: {k: v for k, v in d.items() if k != "_curve"}
                      for n, d in face_only.items()},
        "reports": {n: r.report for n, r in results.items()},
    }
    res["plots"] = _plots(out, "synthetic", curves, bespoke, scores, face_only,
                          "synthetic paper regime")
    res["claims"] = evaluate_claims(res, paper, cfg)
    seconds["total"] = clock.elapsed()
    res["seconds"] = seconds
    return res


def hybrid_heads(setup, n: int, head_seed: int = 201, face_seed: int = 202,
                 blend_mm: float = 25.0) -> np.ndarray:
    """(n, V, 3) held-out heads in no model's span: random heads of ``setup.head`` (seed
    ``head_seed``) whose face is a random face-model face (seed ``face_seed``) merged on
    by the paper's stage 2 (:func:`headrecon.combine.reg.merge_scan`) and carried onto the
    template, its displacement faded out over ``blend_mm`` before the uncovered vertices
    (as ``benchmarks/hybrid_test_heads.py``)."""
    import torch
    from scipy.spatial import cKDTree

    from ..combine import RegConfig, scans_from_face_model
    from ..combine.reg import merge_scan, transfer_to_template

    head = setup.head
    hv_all = head.shape.sample(n, torch.Generator().manual_seed(head_seed))
    scans = scans_from_face_model(setup.face, n, torch.Generator().manual_seed(face_seed))
    covered = np.asarray(setup.template_to_face.valid, bool)
    dist, _ = cKDTree(head.shape.mean[~covered]).query(head.shape.mean)
    fade = np.clip(dist / blend_mm, 0.0, 1.0)[:, None]
    out = np.empty_like(hv_all)
    cfg = RegConfig()
    for i, (hv, scan) in enumerate(zip(hv_all, scans, strict=True)):
        _, merged = merge_scan(setup, scan, hv, cfg)
        out[i] = hv + fade * (transfer_to_template(setup, hv, merged) - hv)
    return out


def run_real(out: str | Path, head: Model, face: Model, config: PaperConfig | None = None,
             *, render_views=None, runner=None, ear_config=None, reg_config=None,
             progress: Progress = None) -> dict:
    """The experiments on real models: ``head`` (ICT-FaceKit skin, with ear landmarks and
    expressions) and ``face`` (the Surrey Face Model), held-out hybrid heads
    (:func:`hybrid_heads`). No bespoke models: the SFM samples carry no labels."""
    import torch

    from ..combine import prepare, scans_from_face_model
    from .reconstruction import EVAL_REGIONS, HeadTestSet

    cfg, say, clock = _start(config, runner, progress)
    out = Path(out)
    paper = paper_results()
    seconds = clock.seconds
    with clock("prepare", "real prepare"):
        setup = prepare(head, face)
    scans = scans_from_face_model(setup.face, cfg.real_n_scans,
                                  torch.Generator().manual_seed(1))
    results, secs = _combine_all(head, face, setup, scans, cfg, reg_config, runner,
                                 say)
    seconds.update(secs)
    models = {"head": head, **{n: results[n].model for n in CFHMS}}
    with clock("hybrid_heads", "hybrid heads"):
        hyb = hybrid_heads(setup, cfg.real_n_test)
    regions = {r: head.region(r) for r in REGIONS if r in head.regions}
    with clock("fig5a"):
        curves, table = _intrinsic(models, hyb, cfg, regions, say)
    from ..mesh import Mesh

    n_rec = min(cfg.n_recon_heads, len(hyb))
    meshes = tuple(Mesh(v, head.faces) for v in hyb[:n_rec])
    nv = head.n_vertices

    def on_model(m: Model, i: int) -> np.ndarray:
        if m.n_vertices != nv:
            raise InvalidInputError(f"model {m.info.name!r}: expected {nv} vertices (the "
                                    f"hybrid heads' template), got {m.n_vertices}")
        return meshes[i].vertices

    tests = HeadTestSet(meshes=meshes, landmarks=head.landmarks,
                        regions={r: head.region(r) for r in EVAL_REGIONS if r in head.regions},
                        names=tuple(f"hybrid{i:03d}" for i in range(n_rec)),
                        source=f"{n_rec} hybrid heads (ICT cranium seed 201, SFM face seed "
                        "202, stage-2 merge)", on_model=on_model)
    with clock("tables"):
        scores, face_only, _ = _reconstruction(models, tests, cfg, render_views, runner,
                                               say, ear_config)
    res = {
        "regime": "real",
        "description": {
            "head": {"model": head.info.name, "vertices": head.n_vertices,
                     "components": head.shape.n_components, "paper": "LYHM (1,212 subjects)"},
            "face": {"model": face.info.name, "vertices": face.n_vertices,
                     "components": face.shape.n_components, "paper": "LSFM (9,663 subjects)"},
            "scans": {"subjects": cfg.real_n_scans, "note": "SFM samples (seed 1)",
                      "paper": "MeIn3D (~10,000)"},
            "test": {"subjects": cfg.real_n_test, "note": "hybrid heads (ICT seed 201 + "
                     "SFM seed 202)", "paper": "300 LYHM head scans"},
            "combined_template": {"template": "ICT skin", "vertices": head.n_vertices},
        },
        "combined_template": {"vertices": head.n_vertices,
                              "face_model_covers": int(setup.template_face_mask.sum())},
        **_models_and_fig5(models, len(hyb), cfg, regions, table, curves),
        "fig5b": [],
        "tables": _score_rows(scores, paper),
        "reconstruction": {"n_heads": n_rec, "yaws_deg": list(cfg.yaws),
                           "test_heads": tests.source},
        "face_only": {n: {k: v for k, v in d.items() if k != "_curve"}
                      for n, d in face_only.items()},
        "reports": {n: r.report for n, r in results.items()},
    }
    res["plots"] = _plots(out, "real", curves, [], scores, face_only,
                          "ICT-FaceKit + Surrey")
    res["claims"] = evaluate_claims(res, paper, cfg)
    seconds["total"] = clock.elapsed()
    res["seconds"] = seconds
    return res


# ----------------------------------------------------------------------------- report


def _f(x, fmt: str = ".3f") -> str:
    if x is None:
        return "—"
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return format(x, fmt)


def _condition_text(x: dict) -> str:
    """One condition as a reader writes it: ``a < b``, or ``a ≈ b (within tol)`` for the
    equality rule (its op ``|-|<=`` is the machine form)."""
    if x["op"] == "|-|<=":
        text = f"{x['what']}: {_f(x['left'])} ≈ {_f(x['right'])} (within {x['tol']})"
    else:
        text = (f"{x['what']}: {_f(x['left'])} {x['op']} {_f(x['right'])}"
                + (f" (tol {x['tol']})" if "tol" in x else ""))
    return text + (f" [{x['detail']}]" if "detail" in x else "")


def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|")


def _regime_md(res: dict, paper: dict) -> list[str]:
    lines = []
    name = {"synthetic": "Synthetic paper-like regime", "real": "Real models: ICT-FaceKit "
            "skin + Surrey Face Model"}[res["regime"]]
    lines += [f"## {name}", ""]
    d = res["description"]
    lines += ["| role | here | paper |", "|---|---|---|"]
    for role in ("head", "face", "scans", "test", "combined_template"):
        e = d.get(role)
        if e is None:
            continue
        here = ", ".join(f"{k} {v}" for k, v in e.items() if k != "paper")
        lines.append(f"| {role} | {here} | {e.get('paper', '—')} |")
    if "scale" in d:
        lines.append(f"\nCounts: {d['scale']} (2-core machine); seed {d['seed']}.")
    lines.append(f"\nThe face model covers {res['combined_template']['face_model_covers']} "
                 f"of the combined template's {res['combined_template']['vertices']} vertices.")
    lines += ["", "Models: " + ", ".join(f"{n} ({m['vertices']} vertices, {m['components']} "
                                        "components)" for n, m in res["models"].items()), ""]
    f5 = res["fig5"]
    lines += [f"### Fig. 5a: intrinsic measures ({f5['n_test']} held-out heads, "
              f"{f5['n_samples']} specificity samples; paper: 300 heads, 5,000 samples)", "",
              "The paper gives Fig. 5 as curves only (no numbers; its one figure: CFHM-reg "
              f"and CFHM-GP specificity plateau ≈ {paper['fig5']['specificity_reg_gp_plateau_mm']}"
              " mm beyond 20 components).", ""]
    regs = f5["regions"]
    lines.append("| model | k | compactness | gen. mm | " + " | ".join(
        f"gen. {r} mm" for r in regs) + " | spec. mm |")
    lines.append("|---|---|---|---|" + "---|" * len(regs) + "---|")
    for m, e in f5["table"].items():
        for r in e["rows"]:
            lines.append(f"| {m} | {r['k']} | {_f(r['compactness'])} | "
                         f"{_f(r['generalization_mm'])} | " + " | ".join(
                             _f(r.get(f'generalization_{g}_mm')) for g in regs)
                         + f" | {_f(r['specificity_mm'])} |")
    if res["plots"].get("fig5a"):
        lines += ["", f"![Fig. 5a]({res['plots']['fig5a']})", ""]
    if res["fig5b"]:
        lines += ["### Fig. 5b: bespoke CFHM-ref per group (generalization, whole head, mm)",
                  "", "| group | scans | test heads | k | bespoke | random subset (control) | "
                  "global CFHM-ref | head |", "|---|---|---|---|---|---|---|---|"]
        for row in res["fig5b"]:
            for i, k in enumerate(row["ks"]):
                lines.append(f"| {row['group']} | {row['n_scans']} | {row['n_test']} | {k} | "
                             + " | ".join(_f(row[n]["whole_mm"][i]) for n in (
                                 "bespoke", "random subset", "global cfhm-ref", "head"))
                             + " |")
        if res["plots"].get("fig5b"):
            lines += ["", f"![Fig. 5b]({res['plots']['fig5b']})", ""]
    else:
        lines += ["### Fig. 5b: bespoke models", "", "Not run in this regime (the face scans "
                  "carry no demographic labels).", ""]
    rec = res["reconstruction"]
    for key, title in (("table1", "Table 1: from fitted faces"),
                       ("table2", "Table 2: from ground-truth faces")):
        t = res["tables"].get(key)
        if t is None:
            lines += [f"### {title}", "", "Not run (mode left out).", ""]
            continue
        n_views = max(r["n_views"] for r in t["rows"].values())
        # the ground-truth face is read off the head itself: no image, so no yaw
        what = (f"{n_views} views of as many test heads, head i at yaw "
                f"{rec['yaws_deg']}[i mod {len(rec['yaws_deg'])}]°" if key == "table1" else
                f"{n_views} test heads, each one's ground-truth inner face and ear "
                "landmarks on each model's template; no image")
        lines += [f"### {title} ({what})", "",
                  "| model | AUC | paper AUC | failure % | paper failure % | mean mm | "
                  "face mm | cranium mm | ears mm | neck mm | failed views |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for m, r in t["rows"].items():
            rm = r["region_mean_mm"]
            lines.append(f"| {m} | {_f(r['auc'])} | {_f(r['paper_auc'])} | "
                         f"{_f(r['failure_pct'], '.2f')} | {_f(r['paper_failure_pct'], '.2f')} | "
                         f"{_f(r['mean_mm'], '.2f')} | " + " | ".join(
                             _f(rm.get(g), ".2f") for g in ("face", "cranium", "ears", "neck"))
                         + f" | {r['n_failed']}/{r['n_views']} |")
        lines.append("")
    fo = res["face_only"]
    if fo:
        lines += ["### Head from the inner face only (Fig. 9; the paper shows it without "
                  "numbers)", "", "| model | AUC | failure % | mean mm |", "|---|---|---|---|"]
        for m, r in fo.items():
            lines.append(f"| {m} | {_f(r['auc'])} | {_f(100 * r['failure_rate'], '.2f')} | "
                         f"{_f(r['mean_mm'], '.2f')} |")
        lines.append("")
    if res["plots"].get("fig8"):
        lines += [f"![Fig. 8]({res['plots']['fig8']})", ""]
    lines += ["### Verdicts", "", "| claim (paper) | rule | numbers here | verdict |",
              "|---|---|---|---|"]
    for c in res["claims"]:
        nums = "; ".join(_condition_text(x) for x in c["conditions"])
        lines.append(f"| {_cell(c['claim'])} | {_cell(c['rule'])} | {_cell(nums or '—')} | "
                     f"**{c['verdict']}** |")
    held = sum(c["verdict"] == "holds" for c in res["claims"])
    lines += ["", f"{held} of {len(res['claims'])} claims hold in this regime.", "",
              "Time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in res["seconds"].items()), ""]
    return lines


def write_report(out: str | Path, results: Sequence[dict], *, header: dict | None = None
                 ) -> Path:
    """``out/report.md`` from the regimes' results (plots already in ``out``)."""
    from ..atomic import atomic_write_text

    paper = paper_results()
    lines = ["# The paper's experiments, reproduced (`headrecon evaluate paper`)", "",
             f"Ploumpis et al., {paper['source']['venue']}, \"{paper['source']['title']}\". "
             "The paper's numbers are from `headrecon/data/paper_results.toml` (Tables 1–2; "
             "Fig. 5 is stated in the text only). Each claim is decided by the rule beside "
             "it on the numbers beside it; nothing is tuned to the outcome.", ""]
    for k, v in (header or {}).items():
        lines.append(f"- {k}: {v}")
    lines.append("")
    for res in results:
        lines += _regime_md(res, paper)
    path = Path(out) / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path

