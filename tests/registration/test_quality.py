"""Registration of raw scans onto a model's template, and failure detection."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from headrecon.errors import InvalidInputError
from headrecon.registration.quality import (
    RULE_SENSE,
    QualityRules,
    QualityStatistics,
    ScanRegistrationConfig,
    assess,
    calibrate_rules,
    landmark_agreement,
    register_scan,
    scan_stiffness_weights,
)
from headrecon.synthetic import get_template, head_mesh, sample_individuals, toy_model
from headrecon.synthetic.scans import ScanConfig, make_broken_scan, make_scan

# a coarse scan of the 865-vertex toy template keeps each registration under seconds
SCAN = ScanConfig(pixel_mm=4.0, noise_mm=0.2, shoulders_probability=0.0, cap_probability=0.0)


def _stats(**over) -> QualityStatistics:
    base = dict(residual_mm=0.1, residual_p90_mm=0.2, landmark_error_mm=1.0,
                alignment_rms_mm=3.0, scale=1.0, coverage=0.7, face_coverage=0.95,
                unexplained=0.0, stretch_p95=0.1, model_residual_mm=1.0, model_norm=1.0)
    base.update(over)
    return QualityStatistics(**base)


def test_assess_names_every_failed_rule():
    rules = QualityRules(residual_mm=0.5, face_coverage=0.8, unexplained=0.05)
    assert assess(_stats(), rules).status == "ok"
    d = assess(_stats(residual_mm=0.9, face_coverage=0.5), rules)
    assert d.status == "failed" and len(d.reasons) == 2
    assert any("residual_mm 0.9 > 0.5" in r for r in d.reasons)
    assert any("face_coverage 0.5 < 0.8" in r for r in d.reasons)
    assert assess(_stats(residual_mm=float("nan")), rules).status == "failed"


def test_calibrated_rules_pass_every_good_registration():
    rng = np.random.default_rng(0)
    good = [_stats(residual_mm=0.1 + 0.05 * rng.random(), face_coverage=0.9 + 0.05 * rng.random(),
                   unexplained=0.0) for _ in range(6)]
    rules = calibrate_rules(good, margin=0.25)
    assert all(assess(g, rules).status == "ok" for g in good)
    worst = max(g.residual_mm for g in good)
    # the worst-good bound alone (level None, the rule before) and as the lower limit
    plain = calibrate_rules(good, margin=0.25, level=None)
    assert plain.residual_mm == pytest.approx(worst * 1.25 + 0.05)
    assert plain.face_coverage == pytest.approx(min(g.face_coverage for g in good) * 0.75
                                                - 0.02)
    assert rules.residual_mm >= plain.residual_mm
    assert rules.face_coverage <= plain.face_coverage
    assert rules.unexplained > 0  # a statistic that is 0 on good scans still gets room
    assert plain.unexplained == pytest.approx(0.005)
    with pytest.raises(InvalidInputError, match="level"):
        calibrate_rules(good, level=1.0)
    assert set(RULE_SENSE) <= set(rules.to_dict())
    assert QualityRules.from_dict(rules.to_dict()) == rules
    with pytest.raises(InvalidInputError, match="at least 3"):
        calibrate_rules(good[:2])
    with pytest.raises(InvalidInputError, match="unknown"):
        QualityRules.from_dict({"residual": 1.0})


# known distributions of good statistics: log-normal (median, sigma of the log) for the
# "max" statistics, logit-normal (median, sigma of the logit) for the coverages
_GOOD = {"residual_mm": (0.17, 0.3), "residual_p90_mm": (0.35, 0.3),
         "landmark_error_mm": (2.5, 0.4), "alignment_rms_mm": (6.0, 0.2),
         "unexplained": (0.002, 0.8), "stretch_p95": (0.2, 0.15),
         "model_residual_mm": (0.9, 0.25), "model_norm": (1.8, 0.3),
         "coverage": (0.55, 0.3), "face_coverage": (0.85, 0.4)}


def _draw_good(rng, n: int) -> dict[str, np.ndarray]:
    out = {}
    for k, (med, sig) in _GOOD.items():
        z = rng.standard_normal(n) * sig
        if RULE_SENSE[k] == "max":
            out[k] = med * np.exp(z)
        else:
            out[k] = 1.0 / (1.0 + np.exp(-(np.log(med / (1 - med)) + z)))
    return out


def _rejected(rules: QualityRules, cols: dict[str, np.ndarray]) -> float:
    bad = np.zeros(len(cols["residual_mm"]), bool)
    for k, sense in RULE_SENSE.items():
        thr = getattr(rules, k)
        bad |= cols[k] > thr if sense == "max" else cols[k] < thr
    return float(bad.mean())


def test_calibrated_thresholds_generalise_to_new_good_registrations():
    # calibrate on 8 good registrations, count how many fresh good ones (same
    # distributions) are rejected, averaged over many calibration sets: the prediction
    # bound keeps that under 1 - level; the worst of 8 plus 25 % (level None, the rule
    # before) rejected about 11 % of new good scans
    rng = np.random.default_rng(0)
    rates = {0.95: [], 0.99: [], None: []}
    for _ in range(100):
        c = _draw_good(rng, 8)
        good = [{k: float(v[i]) for k, v in c.items()} for i in range(8)]
        fresh = _draw_good(rng, 2000)
        for level in rates:
            rules = calibrate_rules(good, level=level)
            assert all(assess(g, rules).status == "ok" for g in good)
            rates[level].append(_rejected(rules, fresh))
    print({k: np.mean(v) for k, v in rates.items()})
    assert np.mean(rates[0.95]) < 0.05, np.mean(rates[0.95])
    assert np.mean(rates[0.99]) < 0.0125, np.mean(rates[0.99])
    assert np.mean(rates[None]) > 0.08, np.mean(rates[None])  # the old rule fails this test
    # more calibration scans: tighter thresholds at the same false-rejection level
    c16 = _draw_good(np.random.default_rng(1), 64)
    wide = calibrate_rules([{k: float(v[i]) for k, v in c16.items()} for i in range(4)])
    tight = calibrate_rules([{k: float(v[i]) for k, v in c16.items()} for i in range(64)])
    assert tight.residual_mm < wide.residual_mm


@pytest.fixture(scope="module")
def toy():
    model = toy_model(n_individuals=40, n_components=12, seed=0)
    t = get_template("toy")
    people = sample_individuals(5, torch.Generator().manual_seed(123))  # not the model's 40
    heads = [head_mesh(people.latents[i], t, detail="smooth") for i in range(5)]
    return model, heads


def _lm(scan, sigma, seed):
    noise = np.random.default_rng(seed).normal(0, sigma, scan.truth.landmarks.shape)
    return dict(zip(scan.truth.landmark_names, scan.truth.landmarks + noise, strict=True))


def test_register_scan_recovers_the_true_correspondence(toy):
    model, heads = toy
    g = torch.Generator().manual_seed(0)
    scan = make_scan(heads[0].vertices, heads[0].faces, landmarks=model.landmarks, config=SCAN,
                     generator=g)
    reg = register_scan(model, scan.vertices, scan.faces, _lm(scan, 0.5, 0))
    tr = scan.truth
    err = np.linalg.norm(reg.vertices - tr.vertices, axis=1) / tr.scale
    # tolerance: the toy model's own generalization to a new head is ~1-2 mm and the
    # landmarks carry 0.5 mm noise per axis; the landmark-aligned mean is ~5x worse
    mean_err = np.linalg.norm(
        np.asarray(reg.nicp.alignment.apply(model.shape.mean)) - tr.vertices, axis=1)
    assert err[tr.observed].mean() < 3.0, err[tr.observed].mean()
    assert err[tr.observed].mean() < 0.6 * (mean_err[tr.observed].mean() / tr.scale + 1e-9) \
        or err[tr.observed].mean() < 2.0
    assert reg.statistics.face_coverage > 0.8


def test_broken_scans_fail_good_ones_pass(toy):
    model, heads = toy
    cfg = ScanRegistrationConfig()
    stats = []
    g = torch.Generator().manual_seed(1)
    for i in range(4):  # calibration scans: other heads than the ones tested below
        s = make_scan(heads[i + 1].vertices, heads[0].faces, landmarks=model.landmarks,
                      config=SCAN, generator=g)
        stats.append(register_scan(model, s.vertices, s.faces, _lm(s, 0.5, i),
                                   config=cfg).statistics)
    # 4 calibration scans are too few for the prediction bound (6.5 standard deviations
    # on the log scale: residual threshold 2.5 mm here, and the misaligned view's 0.70 mm
    # passes); this test is about what the statistics separate: the worst-good bound
    rules = calibrate_rules(stats, level=None)
    assert calibrate_rules(stats).residual_mm > rules.residual_mm
    good = make_scan(heads[0].vertices, heads[0].faces, landmarks=model.landmarks, config=SCAN,
                     generator=g)
    assert assess(register_scan(model, good.vertices, good.faces, _lm(good, 0.5, 9),
                                config=cfg).statistics, rules).status == "ok"
    # a good scan with some gross automatic landmarks: 7 jaw contour and 7 ear points 16 mm
    # off (below the 20 mm outlier cut, so they stay), as on raw scans (p90 ~11 mm); a
    # mean over all landmarks rejected it (3.91 mm against a calibrated 3.59 mm)
    lm = _lm(good, 0.5, 10)
    rng = np.random.default_rng(3)
    for n in ("ibug01", "ibug03", "ibug05", "ibug09", "ibug13", "ibug15", "ibug17",
              "ear_left_02", "ear_left_05", "ear_left_12", "ear_left_18", "ear_right_03",
              "ear_right_07", "ear_right_15"):
        u = rng.normal(size=3)
        lm[n] = np.asarray(lm[n]) + 16.0 * good.truth.scale * u / np.linalg.norm(u)
    d = assess(register_scan(model, good.vertices, good.faces, lm, config=cfg).statistics,
               rules)
    assert d.status == "ok", d.reasons
    for kind in ("half", "fused", "wrong_object", "misaligned_view"):
        b = make_broken_scan(kind, heads[0].vertices, heads[0].faces,
                             landmarks=model.landmarks, other=heads[1].vertices, config=SCAN,
                             generator=g)
        d = assess(register_scan(model, b.vertices, b.faces, _lm(b, 0.5, 7),
                                 config=cfg).statistics, rules)
        assert d.status == "failed" and d.reasons, kind
        print(kind, d.reasons)


def test_landmark_agreement_is_the_inner_face_median():
    names = ([f"ibug{i:02d}" for i in range(1, 69)]
             + [f"ear_{s}_{i:02d}" for s in ("left", "right") for i in range(1, 21)])
    inner = np.array([18 <= int(n[4:]) <= 68 if n.startswith("ibug") else False for n in names])
    good = np.where(inner, 2.0, 11.0)  # poor jaw contour and ears, as automatic landmarks
    good[np.nonzero(inner)[0][:5]] = 40.0  # and a few gross inner-face points
    assert good.mean() > 6.0  # the mean over all landmarks would reject it
    assert landmark_agreement(good, names) == pytest.approx(2.0)
    misaligned = np.where(inner, 8.0, 11.0)  # the face itself is off
    assert landmark_agreement(misaligned, names) == pytest.approx(8.0)
    # a convention without iBUG names (or too few inner points): the median over all
    assert landmark_agreement(np.array([1.0, 2.0, 30.0]), ["a", "b", "c"]) == 2.0
    assert landmark_agreement(np.array([1.0, 30.0, 2.0]), ["ibug20", "b", "c"]) == 2.0
    assert np.isnan(landmark_agreement(np.array([]), []))
    with pytest.raises(InvalidInputError, match="one per name"):
        landmark_agreement(np.ones(3), ["a"])


def test_stiffness_weights_and_bad_input(toy):
    model, heads = toy
    w = scan_stiffness_weights(model, "face")
    nose = model.landmarks.positions(model.shape.mean)[model.landmarks.names.index("ibug31")]
    d = np.linalg.norm(model.shape.mean - nose, axis=1)
    assert w[np.argmin(d)] > 0.95 and w[np.argmax(d)] == pytest.approx(0.1)
    assert scan_stiffness_weights(model, "uniform") is None
    with pytest.raises(InvalidInputError, match="stiffness"):
        ScanRegistrationConfig(stiffness="soft")
    with pytest.raises(InvalidInputError, match="at least 5 landmarks"):
        register_scan(model, heads[0].vertices, heads[0].faces, {"ibug31": [0, 0, 0]})
    cfg = dataclasses.replace(ScanRegistrationConfig(), stiffness=np.ones(3))
    with pytest.raises(Exception, match="expected"):
        register_scan(model, heads[0].vertices, heads[0].faces,
                      dict(zip(model.landmarks.names,
                               model.landmarks.positions(heads[0].vertices), strict=True)),
                      config=cfg)


def test_a_landmark_on_the_wrong_surface_is_dropped(toy):
    """One landmark 150 mm off (an automatic ear point back-projected onto a shoulder):
    the trimmed similarity names it an outlier, the rest register as well as without it.
    Tolerance 3 mm: as in test_register_scan_recovers_the_true_correspondence."""
    model, heads = toy
    scan = make_scan(heads[0].vertices, heads[0].faces, landmarks=model.landmarks, config=SCAN,
                     generator=torch.Generator().manual_seed(0))
    lm = _lm(scan, 0.5, 0)
    name = next(iter(lm))
    lm[name] = np.asarray(lm[name]) + np.array([150.0, 0.0, 0.0])
    reg = register_scan(model, scan.vertices, scan.faces, lm)
    assert name not in reg.landmark_names and len(reg.landmark_names) == len(lm) - 1
    tr = scan.truth
    err = np.linalg.norm(reg.vertices - tr.vertices, axis=1) / tr.scale
    assert err[tr.observed].mean() < 3.0
    with pytest.raises(InvalidInputError, match="landmark_outlier_mm"):
        ScanRegistrationConfig(landmark_outlier_mm=0.0)
    with pytest.raises(InvalidInputError, match="model_landmark_weight"):
        ScanRegistrationConfig(model_landmark_weight=(1.0, 0.0))


def _long_neck_registration():
    """The toy model's mean with its neck 2.2 times as long below the chin (neck end 122
    mm below the chin along the neck axis, as ICT-FaceKit's 142 mm; the toy's own is 58
    mm), as a registration: the statistics' unexplained cut, not a registration, is tested."""
    from headrecon.registration.quality import _neck_direction

    model = toy_model(n_individuals=40, n_components=12, seed=0)
    mean = model.shape.mean
    c = mean.mean(0)
    ax = _neck_direction(model, mean)
    p = (mean - c) @ ax
    names = list(model.landmarks.names)
    chin = float((model.landmarks.positions(mean)[names.index("ibug09")] - c) @ ax)
    v = mean + 1.2 * np.maximum(p - (chin + 5.0), 0)[:, None] * ax
    return model, v


def _unexplained(model, v, scan_points, **cfg):
    from headrecon.registration.nricp import NICPResult
    from headrecon.registration.procrustes import SimilarityTransform
    from headrecon.registration.quality import quality_statistics

    n = len(v)
    res = NICPResult(vertices=v, alignment=SimilarityTransform(np.eye(3), np.zeros(3)),
                     correspondence=None, valid=np.ones(n, bool), distances=np.zeros(n),
                     landmark_errors=np.zeros(len(model.landmarks.names)), n_iterations=0,
                     residual=0.0, solver="", seconds=0.0)
    config = ScanRegistrationConfig(scan_samples=10**6, **cfg)
    return quality_statistics(model, v, scan_points, np.zeros((0, 3), np.int64), res,
                              model.landmarks, model.landmarks.positions(v),
                              config).unexplained


def test_unexplained_ignores_shoulders_below_the_chin_and_counts_a_second_head():
    """On a long-necked registration, shoulder-like clutter 15-35 mm below the chin is not
    unexplained with the chin cut (it is with the old neck-end cut, 80 mm above a neck end
    122 mm below the chin); a second head beside the first is, with either."""
    from headrecon.registration.quality import _neck_direction

    model, v = _long_neck_registration()
    f = model.faces
    head = np.concatenate([v, v[f].mean(1)])  # the head's own surface: explained
    c = v.mean(0)
    ax = _neck_direction(model, v)
    names = list(model.landmarks.names)
    chin = float((model.landmarks.positions(v)[names.index("ibug09")] - c) @ ax)
    # shoulders: two sloping slabs either side of the neck, 15 (at the neck) to 35 mm
    # (outer end) below the chin, 60-160 mm from the neck axis, 120 mm deep
    rng = np.random.default_rng(0)
    side = np.cross(ax, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    depth = np.cross(side, ax)
    r = rng.uniform(60.0, 160.0, 3000)
    sh = (c + np.outer(rng.choice([-1.0, 1.0], 3000) * r, side)
          + np.outer(rng.uniform(-60.0, 60.0, 3000), depth)
          + np.outer(chin + 15.0 + 20.0 * (r - 60.0) / 100.0, ax))
    scan = np.concatenate([head, sh])
    new = _unexplained(model, v, scan)
    old = _unexplained(model, v, scan, chin_margin_mm=None)
    frac = len(sh) / len(scan)
    assert new < 0.01, new
    assert old > 0.5 * frac, (old, frac)  # the old rule counts them: the test can fail
    # a second head side by side (shifted by 0.6 of the head's width, as a fused scan)
    width = float(np.ptp(v @ side))
    second = head + 0.6 * width * side
    scan2 = np.concatenate([head, second, sh])
    above = ((second - c) @ ax < chin - 25.0).mean()
    assert above > 0.6, above  # most of it is above the cut level
    new2 = _unexplained(model, v, scan2)
    assert new2 > 0.2, new2
    assert new2 > 0.5 * _unexplained(model, v, np.concatenate([head, second]),
                                     chin_margin_mm=None)
    # the level, in the registration's frame and scale; without ibug09 the lowest iBUG-68
    # point stands in for the chin; without any, the neck-end rule
    from headrecon.registration.quality import unexplained_cut

    end = float(((v - c) @ ax).max())
    assert unexplained_cut(model, v, ax, 1.0) == pytest.approx(chin - 25.0)
    assert unexplained_cut(model, v, ax, 2.0) == pytest.approx(chin - 50.0)
    assert unexplained_cut(model, v, ax, 1.0, ScanRegistrationConfig(chin_margin_mm=None)) \
        == pytest.approx(end - 80.0)
    no_chin = dataclasses.replace(model, landmarks=model.landmarks.subset(
        [n for n in names if n != "ibug09"]))
    low = max(float((no_chin.landmarks.positions(v)[no_chin.landmarks.index(n)] - c) @ ax)
              for n in ("ibug08", "ibug10"))
    assert chin - 10.0 < low < chin  # the next jaw points, a few mm above the chin
    assert unexplained_cut(no_chin, v, ax, 1.0) == pytest.approx(low - 25.0)
    ears = dataclasses.replace(model, landmarks=model.landmarks.select("ear_"))
    assert len(ears.landmarks.names) and unexplained_cut(ears, v, ax, 1.0) \
        == pytest.approx(end - 80.0)
    with pytest.raises(InvalidInputError, match="chin_margin_mm"):
        ScanRegistrationConfig(chin_margin_mm=float("nan"))
