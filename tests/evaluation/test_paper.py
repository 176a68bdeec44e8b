"""`headrecon evaluate paper`: the claims' verdicts follow from their numbers; the paper's
numbers are read from the data file; a --quick run end to end gives a complete report."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from headrecon.evaluation.paper import (
    CFHMS,
    EQUAL_AUC,
    METHODS,
    PaperConfig,
    check_condition,
    evaluate_claims,
    lift_model,
    paper_results,
)


def test_paper_numbers_are_the_papers_tables():
    p = paper_results()
    assert p["table1"]["auc"] == {"cfhm-ref": 0.751, "cfhm-reg": 0.693, "cfhm-gp": 0.681,
                                  "head": 0.605}
    assert p["table1"]["failure_pct"]["head"] == 19.21
    assert p["table2"]["auc"] == {"cfhm-ref": 0.880, "cfhm-gp": 0.844, "cfhm-reg": 0.831,
                                  "head": 0.739}
    assert p["table2"]["failure_pct"]["cfhm-ref"] == 0.62
    assert p["data"]["lyhm_subjects"] == 1212
    # the paper's own tables satisfy the claims they are quoted for
    for key in ("table1", "table2"):
        auc = p[key]["auc"]
        assert all(auc[m] > auc["head"] for m in CFHMS)
        assert max(auc, key=auc.get) == "cfhm-ref"
        assert abs(auc["cfhm-reg"] - auc["cfhm-gp"]) <= EQUAL_AUC


@pytest.mark.parametrize("cond, expected", [
    ({"left": 1.0, "op": "<", "right": 2.0}, True),
    ({"left": 2.0, "op": "<", "right": 2.0}, False),
    ({"left": 2.0, "op": ">=", "right": 2.0}, True),
    ({"left": 0.80, "op": "|-|<=", "right": 0.81, "tol": 0.02}, True),
    ({"left": 0.80, "op": "|-|<=", "right": 0.83, "tol": 0.02}, False),
    ({"left": float("nan"), "op": "<", "right": 1.0}, False),
])
def test_check_condition(cond, expected):
    assert check_condition(cond) is expected


def _fake_results(head_gen: float, ref_auc: float) -> dict:
    """A regime result with known numbers (no model built)."""
    def rows(c, g, s):
        return {"components": 50, "rows": [
            {"k": k, "compactness": c, "generalization_mm": g, "specificity_mm": s,
             "generalization_face_mm": g, "generalization_cranium_mm": g}
            for k in (10, 20, 40)]}

    table = {"head": rows(0.90, head_gen, 3.0), "cfhm-reg": rows(0.97, 0.5, 3.2),
             "cfhm-gp": rows(0.96, 0.45, 3.1), "cfhm-ref": rows(0.93, 0.4, 2.9)}
    auc = {"head": 0.70, "cfhm-reg": 0.75, "cfhm-gp": 0.76, "cfhm-ref": ref_auc}
    tables = {k: {"rows": {m: {"auc": a} for m, a in auc.items()}} for k in ("table1", "table2")}
    bes = [{"group": "group0", "ks": [1, 2], "bespoke": {"whole_mm": [1.0, 0.9]},
            "global cfhm-ref": {"whole_mm": [0.8, 1.0]}}]
    return {"fig5": {"table": table}, "fig5b": bes, "tables": tables,
            "face_only": {"head": {"auc": 0.6}, "cfhm-ref": {"auc": 0.65}}}


def test_claims_decided_by_their_rules():
    paper = paper_results()
    cfg = PaperConfig()
    claims = {c["id"]: c for c in evaluate_claims(_fake_results(1.0, 0.80), paper, cfg)}
    assert set(claims) == set(paper["claims"])
    assert claims["generalization_cfhm_over_head"]["verdict"] == "holds"
    assert claims["compactness_cfhm_over_head"]["verdict"] == "holds"
    assert claims["compactness_reg_gp_over_ref"]["verdict"] == "holds"
    assert claims["table1_ref_best"]["verdict"] == "holds"
    assert claims["table2_reg_gp_equal"]["verdict"] == "holds"   # |0.75 - 0.76| <= 0.02
    assert claims["specificity_ref_best"]["verdict"] == "holds"
    # head 3.0 < reg/gp at k = 10 (< 20) but also at k = 20, 40: only-below-20 fails
    assert claims["specificity_head_better_only_below_20"]["verdict"] == "does not hold here"
    assert claims["bespoke_global_ref_better"]["verdict"] == "does not hold here"  # 1 of 2
    assert claims["face_only_cfhm_over_head"]["verdict"] == "holds"
    # the same claims flip when the numbers do
    flipped = {c["id"]: c for c in evaluate_claims(_fake_results(0.3, 0.70), paper, cfg)}
    assert flipped["generalization_cfhm_over_head"]["verdict"] == "does not hold here"
    assert flipped["table1_ref_best"]["verdict"] == "does not hold here"
    # numbers missing -> not measured, never a verdict
    empty = {c["id"]: c for c in evaluate_claims({}, paper, cfg)}
    assert {c["verdict"] for c in empty.values()} == {"not measured"}


def test_lift_model_keeps_the_gaussian_on_the_source_vertices():
    """Carried onto a template whose vertices are the source's own (identity map), the
    lifted model has the same covariance; on a denser template its samples interpolate
    the source's (tolerance: float64 round-off of a thin SVD)."""
    from headrecon.combine import BarycentricMap
    from headrecon.synthetic import toy_model

    m = toy_model()
    lifted = lift_model(m, BarycentricMap.identity(m.n_vertices), m)
    a, b = m.shape.scaled_basis, lifted.shape.scaled_basis
    np.testing.assert_allclose(a @ a.T, b @ b.T, atol=1e-8 * np.abs(a @ a.T).max())
    np.testing.assert_allclose(lifted.shape.mean, m.shape.mean)


# ----------------------------------------------------------------------------- end to end

_WHAT = re.compile(r"^(?P<measure>[CGS])\((?P<k>\d+)\) (?P<a>[\w-]+) (?P<op>\S+) (?P<b>[\w-]+)$")
_AUC = re.compile(r"^AUC (?P<a>[\w-]+) (?P<op>\S+) (?P<b>[\w-]+)$")
_KEYS = {"C": "compactness", "G": "generalization_mm", "S": "specificity_mm"}


def _check_numbers(regime: dict) -> None:
    """Every condition's two numbers are the report's own table entries, and every
    verdict is what its conditions give."""
    table = regime["fig5"]["table"]
    for c in regime["claims"]:
        for cond in c["conditions"]:
            m = _WHAT.match(cond["what"])
            if m:
                k = int(m["k"])
                key = _KEYS[m["measure"]]
                row = {n: next(r for r in table[n]["rows"] if r["k"] == k)
                       for n in (m["a"], m["b"])}
                assert cond["left"] == pytest.approx(row[m["a"]][key])
                assert cond["right"] == pytest.approx(row[m["b"]][key])
                continue
            m = _AUC.match(cond["what"])
            if m:
                tab = "table1" if c["id"].startswith("table1") else "table2"
                rows = regime["tables"][tab]["rows"]
                assert cond["left"] == pytest.approx(rows[m["a"]]["auc"])
                assert cond["right"] == pytest.approx(rows[m["b"]]["auc"])
        if c["verdict"] != "not measured":
            expect = all(check_condition(x) for x in c["conditions"])
            assert c["verdict"] == ("holds" if expect else "does not hold here"), c["id"]


@pytest.mark.slow
def test_quick_run_end_to_end(tmp_path, monkeypatch):
    """``headrecon evaluate paper --quick --regime synthetic``: a complete report (every
    section, every model, the paper's numbers beside the measured ones, plots on disk)
    whose verdicts follow from its numbers. ~260 s of CPU (one core); 26 min of wall
    time on the 2-core machine shared with other jobs (load 10-13)."""
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    from headrecon.cli.main import main

    out = tmp_path / "paper"
    rc = main(["evaluate", "paper", "-o", str(out), "--quick", "--regime", "synthetic",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    doc = json.loads((out / "paper.json").read_text())
    (regime,) = doc["regimes"]
    assert regime["regime"] == "synthetic"
    assert set(regime["models"]) == set(METHODS)
    assert regime["models"]["head"]["vertices"] == regime["combined_template"]["vertices"]
    assert {c["id"] for c in regime["claims"]} == set(paper_results()["claims"])
    for key, paper_key in (("table1", "table1"), ("table2", "table2")):
        rows = regime["tables"][key]["rows"]
        assert set(rows) == set(METHODS)
        for m, r in rows.items():
            assert r["paper_auc"] == paper_results()[paper_key]["auc"][m]
            assert 0.0 <= r["auc"] <= 1.0
    assert regime["fig5b"], "bespoke models (Fig. 5b) missing"
    assert all(math.isfinite(v["auc"]) for v in regime["face_only"].values())
    _check_numbers(regime)
    report = (out / "report.md").read_text()
    for heading in ("Fig. 5a", "Fig. 5b", "Table 1", "Table 2", "inner face only",
                    "Verdicts", "wall time", "peak memory"):
        assert heading in report
    for name in regime["plots"].values():
        assert (out / name).is_file() and (out / name).stat().st_size > 1000
        assert f"]({name})" in report
    assert "0.751" in report and "0.880" in report  # the paper's numbers beside ours


def test_real_regime_without_data_is_a_clear_error(tmp_path, capsys):
    from headrecon.cli.main import main

    rc = main(["evaluate", "paper", "-o", str(tmp_path / "out"), "--regime", "real",
               "--data", str(tmp_path / "no-data")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--regime real" in err and "ict-facekit" in err
