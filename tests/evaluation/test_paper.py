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


def test_condition_text_reads_as_arithmetic():
    from headrecon.evaluation.paper import _condition_text

    eq = {"what": "AUC reg vs gp", "left": 0.776, "op": "|-|<=", "right": 0.765, "tol": 0.02}
    assert _condition_text(eq) == "AUC reg vs gp: 0.776 ≈ 0.765 (within 0.02)"
    lt = {"what": "S(20)", "left": 2.5, "op": "<", "right": 3.0}
    assert _condition_text(lt) == "S(20): 2.500 < 3.000"
    assert "|" not in _condition_text(eq)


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


def _fake_regime() -> dict:
    """A whole regime result as ``run_synthetic`` returns it, with a distinct number in
    every cell (no model built)."""
    res = _fake_results(1.0, 0.80)
    res["fig5"].update(n_test=40, n_samples=1000, regions=["face", "cranium"])
    for j, e in enumerate(res["fig5"]["table"].values()):
        for i, r in enumerate(e["rows"]):
            r["compactness"] += 0.001 * (j + 3 * i)
            r["specificity_mm"] += 0.01 * (j + 3 * i)
            r["generalization_face_mm"] = 0.3 + 0.011 * (j + 3 * i)
    for t, tab in enumerate(res["tables"].values()):
        for j, r in enumerate(tab["rows"].values()):
            r.update(auc=r["auc"] + 0.01 * t, paper_auc=0.6 + 0.01 * j,
                     failure_pct=1.5 + j + 10 * t, paper_failure_pct=2.25 + j,
                     mean_mm=1.25 + 0.5 * j + t,
                     region_mean_mm={"face": 0.5 + j, "cranium": 1.5 + j, "ears": 2.5 + j,
                                     "neck": 3.5 + j},
                     n_views=10, n_failed=j)
    res["fig5b"][0].update(n_scans=8, n_test=13,
                           **{"random subset": {"whole_mm": [1.2, 1.1]},
                              "head": {"whole_mm": [1.4, 1.3]}})
    res["face_only"] = {m: {"auc": 0.5 + 0.01 * j, "failure_rate": 0.01 * j,
                            "mean_mm": 2.0 + j} for j, m in enumerate(METHODS)}
    res.update(regime="synthetic",
               description={"head": {"subjects": 150, "paper": 1212}},
               combined_template={"vertices": 26001, "face_model_covers": 8296},
               models={m: {"vertices": 26001, "components": 23} for m in METHODS},
               reconstruction={"n_heads": 10, "yaws_deg": [-20.0, 0.0, 20.0]},
               plots={}, seconds={"total": 1.0})
    res["claims"] = evaluate_claims(res, paper_results(), PaperConfig())
    return res


def _md_rows(report: str, heading: str) -> dict[str, list[str]]:
    """The rows of the first table after ``heading``: first cell -> the other cells."""
    part = report.split(heading, 1)[1].split("\n###", 1)[0]
    rows = {}
    for line in part.splitlines():
        if line.startswith("| ") and not line.startswith("| model"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows.setdefault(cells[0], []).append(cells[1:])
    return rows


def test_report_tables_are_the_results_numbers(tmp_path):
    """Every cell of the report's Fig. 5a, Table 1-2 and face-only tables is the number of
    the result it is written from (the same dict goes to paper.json); Table 2's heading
    names no yaw (its ground-truth faces come from no image)."""
    from headrecon.evaluation.paper import write_report

    res = _fake_regime()
    report = write_report(tmp_path, [res]).read_text()
    fig5a = _md_rows(report, "### Fig. 5a")
    for m, e in res["fig5"]["table"].items():
        for cells, r in zip(fig5a[m], e["rows"], strict=True):
            assert [float(c) for c in cells] == pytest.approx(
                [r["k"], r["compactness"], r["generalization_mm"],
                 r["generalization_face_mm"], r["generalization_cranium_mm"],
                 r["specificity_mm"]], abs=6e-4)
    for key, heading in (("table1", "### Table 1"), ("table2", "### Table 2")):
        md = _md_rows(report, heading)
        for m, r in res["tables"][key]["rows"].items():
            (cells,) = md[m]
            rm = r["region_mean_mm"]
            assert [float(c) for c in cells[:-1]] == pytest.approx(
                [r["auc"], r["paper_auc"], r["failure_pct"], r["paper_failure_pct"],
                 r["mean_mm"], rm["face"], rm["cranium"], rm["ears"], rm["neck"]], abs=6e-3)
            assert cells[-1] == f"{r['n_failed']}/{r['n_views']}"
    t2 = report.split("### Table 2", 1)[1].splitlines()[0]
    assert "yaw" not in t2 and "no image" in t2
    assert "yaw [-20.0, 0.0, 20.0]" in report.split("### Table 1", 1)[1].splitlines()[0]
    fo = _md_rows(report, "### Head from the inner face only")
    for m, r in res["face_only"].items():
        assert [float(c) for c in fo[m][0]] == pytest.approx(
            [r["auc"], 100 * r["failure_rate"], r["mean_mm"]], abs=6e-3)


def test_peak_memory_is_never_below_the_driver_alone():
    """The process tree holds the driver: a once-a-second sample that missed the driver's
    peak (measured 1,500 MB sampled against 1,584 MB getrusage in a --quick run) must not
    be reported as the tree's peak."""
    from headrecon.cli.evaluate_paper import _peak_memory

    peak, text = _peak_memory(1500.0, 1583.8)
    assert peak == pytest.approx(1583.8)
    assert text.startswith("1584 MB resident")
    assert _peak_memory(2900.0, 1583.8)[0] == pytest.approx(2900.0)


def test_compactness_is_not_compared_where_it_is_one_by_definition():
    """A model's C(k) is 1 once k reaches its number of components (a --quick run's
    5-mode CFHM-reg and CFHM-ref gave C(5) = 1.000 against the head model's 0.788): such
    a k decides no compactness claim; the other claims still use it."""
    res = _fake_results(1.0, 0.80)
    table = res["fig5"]["table"]
    for m in ("cfhm-reg", "cfhm-ref"):
        table[m]["components"] = 20
        for r in table[m]["rows"]:
            if r["k"] >= 20:
                r["compactness"] = 1.0
    # were k = 20 or 40 compared, CFHM-GP's 0.96 against the head's 0.99 would fail it
    table["head"]["rows"][1]["compactness"] = table["head"]["rows"][2]["compactness"] = 0.99
    claims = {c["id"]: c for c in evaluate_claims(res, paper_results(), PaperConfig())}
    for cid in ("compactness_cfhm_over_head", "compactness_reg_gp_over_ref"):
        conds = claims[cid]["conditions"]
        assert conds and all(c["what"].startswith("C(10)") for c in conds)
    # at k = 10 the head model is below every CFHM (0.90): holds on the measured k only
    assert claims["compactness_cfhm_over_head"]["verdict"] == "holds"
    assert any(c["what"].startswith("G(20)")
               for c in claims["generalization_cfhm_over_head"]["conditions"])
    # every model at its full count: nothing left to compare
    for e in table.values():
        e["components"] = 10
    claims = {c["id"]: c for c in evaluate_claims(res, paper_results(), PaperConfig())}
    assert claims["compactness_cfhm_over_head"]["verdict"] == "not measured"
