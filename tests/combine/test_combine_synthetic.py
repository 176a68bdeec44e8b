"""The three combination methods on a small synthetic default with exact ground truth.

The synthetic population gives every individual's true head on any template, so the
tests check what the paper's methods are for: the combined model reproduces a face scan
in the face region and predicts the rest of the head better than the head model's mean.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from headrecon.combine import (
    RefConfig,
    RegConfig,
    cfhm_gp,
    cfhm_ref,
    cfhm_reg,
    prepare,
    scans_from_meshes,
)
from headrecon.synthetic import DefaultConfig, default_models

SMALL = DefaultConfig(n_head=60, n_face=80, n_test=6, head_components=40, face_components=50,
                      seed=3)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return default_models(tmp_path_factory.mktemp("combine-synth"), config=SMALL)


@pytest.fixture(scope="module")
def setup(synth):
    return prepare(synth.head_model, synth.face_model)


@pytest.fixture(scope="module")
def truth_scans(synth):
    """Held-out individuals: their faces as scans, and their true heads (head template)."""
    n = 3
    faces = np.stack([synth.test_head_mesh(i, "face").vertices for i in range(n)])
    heads = np.stack([synth.test_head_mesh(i, "head").vertices for i in range(n)])
    return scans_from_meshes(synth.face_model, faces), heads


def test_setup_covers_the_face_and_weights_rise_from_the_nose(setup, synth):
    head = synth.head_model
    covered = setup.template_face_mask
    face_ids = head.region("face_inner")
    # The face model reaches the inner face but not the cranium or the ears.
    assert covered[face_ids].mean() > 0.9
    assert covered[head.region("cranium")].mean() < 0.05
    assert covered[head.region("ears")].mean() < 0.05
    tip = head.landmarks.subset(["ibug31"]).vertex_ids()[0]
    assert setup.rho[tip] < 0.05
    assert np.all(setup.rho[~covered] == 1.0)
    # The registered face mean lies on the head mean (NICP residual), mm.
    assert np.median(np.abs(setup.head_from_face.scale - 1.0)) < 0.05


def test_gp_model_is_valid_and_carries_expressions(setup, synth):
    res = cfhm_gp(synth.head_model, synth.face_model, setup=setup)
    m = res.model
    assert m.n_vertices == synth.head_model.n_vertices
    assert m.shape.orthonormality_error() < 1e-8
    assert (m.shape.variances >= 0).all()
    assert m.expression_names == synth.head_model.expression_names
    assert "face_model" in m.regions
    # It lives on the synthetic head template of this build: evaluation finds its test heads.
    assert m.info.extra["synthetic_template"] == "head"
    assert m.info.extra["synthetic_config"] == synth.head_model.info.extra["synthetic_config"]
    # Outside the face the blended covariance is the head's: same per-vertex variance.
    out = np.nonzero(~setup.template_face_mask)[0]
    rows = (3 * out[:, None] + np.arange(3)).ravel()
    var_gp = (m.shape.scaled_basis[rows] ** 2).sum(1)
    var_h = (synth.head_model.shape.scaled_basis[rows] ** 2).sum(1)
    np.testing.assert_allclose(var_gp, var_h, rtol=1e-6, atol=1e-9)


def _cranium_error(head, pred, truth):
    ids = head.region("cranium")
    return float(np.linalg.norm(pred[:, ids] - truth[:, ids], axis=-1).mean())


def test_reg_stage1_predicts_the_cranium_from_the_face(setup, synth, truth_scans):
    from headrecon.combine.reg import fit_head_from_face

    scans, heads = truth_scans
    st = fit_head_from_face(setup, RegConfig(n_random_heads=200), torch.Generator().manual_seed(0))
    head = synth.head_model
    p_f = np.stack([setup.face.shape.coefficients(s.mesh.vertices) for s in scans])
    pred = head.shape.instance(st.used(p_f))
    mean = np.broadcast_to(head.shape.mean, heads.shape)
    err, base = _cranium_error(head, pred, heads), _cranium_error(head, mean, heads)
    print(f"cranium error from the face: {err:.2f} mm (mean head {base:.2f} mm)")
    assert err < 0.8 * base  # face and cranium are correlated in the population


def test_reg_stage1_default_map_does_not_amplify_scan_detail(setup, synth, truth_scans):
    # Held-out people's faces carry detail the head model's face lacks. The noise-free
    # stage-1 pairs make least squares amplify it (heads far outside the prior, ears
    # pulled into the head); the default floored-Gaussian map predicts heads of prior-like
    # size and the ears and cranium closer to the truth.
    from headrecon.combine.reg import fit_head_from_face

    scans, heads = truth_scans
    st = fit_head_from_face(setup, RegConfig(n_random_heads=200), torch.Generator().manual_seed(0))
    assert st.used is st.gaussian
    head = synth.head_model
    p_f = np.stack([setup.face.shape.coefficients(s.mesh.vertices) for s in scans])
    k = head.shape.n_components
    norms = {n: np.linalg.norm(m(p_f), axis=1).mean() for n, m in
             (("lstsq", st.lstsq), ("gaussian", st.gaussian))}
    ears = head.region("ears")

    def err(m, ids):
        return float(np.linalg.norm(head.shape.instance(m(p_f))[:, ids] - heads[:, ids],
                                    axis=-1).mean())

    errs = {n: (err(m, ears), err(m, head.region("cranium"))) for n, m in
            (("lstsq", st.lstsq), ("gaussian", st.gaussian))}
    print(f"|p_h| {norms} (prior ~{np.sqrt(k):.1f}); ears / cranium mm {errs}")
    assert norms["gaussian"] < 1.5 * np.sqrt(k) < norms["lstsq"]
    assert errs["gaussian"][0] < errs["lstsq"][0]
    assert errs["gaussian"][1] < errs["lstsq"][1]


def test_reg_end_to_end(setup, synth, truth_scans):
    scans, heads = truth_scans
    res = cfhm_reg(synth.head_model, synth.face_model, setup=setup, scans=scans,
                   config=RegConfig(n_random_heads=200), generator=torch.Generator().manual_seed(1))
    recon = res.reconstructions
    head = synth.head_model
    assert recon.shape == (3, head.n_vertices, 3)
    face = head.region("face_inner")
    err_face = np.linalg.norm(recon[:, face] - heads[:, face], axis=-1).mean()
    mean_face = np.linalg.norm(head.shape.mean[face] - heads[:, face], axis=-1).mean()
    print(f"reg face error {err_face:.2f} mm vs mean {mean_face:.2f} mm")
    assert err_face < 0.5 * mean_face  # the scan's face replaced the head's
    assert res.model.shape.n_components == 2


def test_ref_reproduces_the_scan_and_predicts_the_head(setup, synth, truth_scans):
    scans, heads = truth_scans
    res = cfhm_ref(synth.head_model, synth.face_model, setup=setup, scans=scans,
                   config=RefConfig(passes=1, icp_iterations=4))
    recon = res.reconstructions
    head = synth.head_model
    face = head.region("face_inner")
    err_face = np.linalg.norm(recon[:, face] - heads[:, face], axis=-1).mean()
    mean = np.broadcast_to(head.shape.mean, heads.shape)
    err_cr, base_cr = _cranium_error(head, recon, heads), _cranium_error(head, mean, heads)
    print(f"ref face {err_face:.2f} mm; cranium {err_cr:.2f} mm vs mean {base_cr:.2f} mm")
    assert err_face < 1.0
    assert err_cr < base_cr


def test_stage3_transfer_fades_into_the_head_without_a_step(setup):
    """A face displaced 20 mm everywhere: with the fade, no template edge between a
    covered and an uncovered vertex stretches by more than the fade's slope allows; without
    it the rim shows the full step."""
    from headrecon.combine.reg import transfer_fade, transfer_to_template

    head_v = setup.head.shape.mean
    face_v = setup.face.shape.mean + np.array([0.0, 0.0, 20.0])
    fade = transfer_fade(setup, 25.0)
    hard = transfer_to_template(setup, head_v, face_v)
    soft = transfer_to_template(setup, head_v, face_v, fade)
    base = setup.template_to_head.apply(head_v)
    covered = setup.template_to_face.valid
    f = setup.template.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    cross = edges[covered[edges[:, 0]] != covered[edges[:, 1]]]
    assert len(cross) > 0

    def step(v):
        d = v - base
        return np.linalg.norm(d[cross[:, 0]] - d[cross[:, 1]], axis=1).max()

    assert step(hard) > 15.0
    # the fade rises 20 mm over 25 mm: across an edge of length L the step is <= 0.8 L
    tpl = setup.template_on_head
    longest = np.linalg.norm(tpl[cross[:, 0]] - tpl[cross[:, 1]], axis=1).max()
    assert step(soft) <= 20.0 * longest / 25.0 + 0.5
    assert step(soft) < 0.6 * step(hard)
    # Deep inside the face (fade 1) the face is kept exactly.
    inner = fade >= 1.0
    assert inner.any()
    np.testing.assert_allclose(soft[inner], hard[inner])


def test_face_expressions_fade_into_the_head_without_a_step(setup, synth):
    """A face model whose one blendshape moves every face vertex 6 mm forward, combined
    with a head model without expressions: on the combined head the offset must fade to 0
    at the face region's rim (as the identity does in stage 3, 25 mm), so across any
    template edge between a covered and an uncovered vertex it changes by at most the
    fade's slope times the edge length, not by the whole 6 mm."""
    from dataclasses import replace

    from headrecon.blendshapes import Blendshapes

    shift = np.array([0.0, 0.0, 6.0])
    offsets = np.broadcast_to(shift, (1, setup.face.n_vertices, 3)).copy()
    face = setup.face.replace(expressions=Blendshapes(("forward",), offsets))
    setup_e = replace(setup, face=face)
    head = synth.head_model.replace(expressions=None)
    m = cfhm_gp(head, face, setup=setup_e).model
    assert m.info.extra["combine"]["expressions_from"] == face.info.name
    off = m.expressions.offsets[0]
    covered = setup.template_to_face.valid
    f = setup.template.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    cross = edges[covered[edges[:, 0]] != covered[edges[:, 1]]]
    assert len(cross) > 0
    jump = np.linalg.norm(off[cross[:, 0]] - off[cross[:, 1]], axis=1)
    tpl = setup.template_on_head
    length = np.linalg.norm(tpl[cross[:, 0]] - tpl[cross[:, 1]], axis=1)
    print(f"max jump across the rim {jump.max():.3f} mm (step: 6 mm)")
    # 6 mm over 25 mm: an edge of length L across the rim changes by <= 0.24 L (+ round-off)
    assert np.all(jump <= 6.0 * length / 25.0 + 1e-9)
    assert jump.max() < 3.0
    # Outside the face nothing moves; deep inside the face the expression is kept whole.
    np.testing.assert_allclose(off[~covered], 0.0)
    from headrecon.combine.reg import transfer_fade

    inner = transfer_fade(setup, 25.0) >= 1.0
    assert inner.any()
    np.testing.assert_allclose(off[inner], np.broadcast_to(shift, off[inner].shape), atol=1e-9)


def test_ref_second_pass_regresses_with_the_first_pass_sample_covariance(
    setup, synth, truth_scans
):
    """Sec. 3.3, last paragraph: the second pass repeats the GP regression with the sample
    covariance of the first pass's reconstructions. With no ICP updates the regression is
    the landmark posterior, which has a closed form: for first-pass reconstructions X
    (n, 3N) with mean m, centred Xc and their landmarks Lc = B Xc (B: the template's
    barycentric landmarks), K = Xc^T Xc / (n - 1) and
        x = m + K B^T (B K B^T + sigma^2 I)^-1 (y - B m).
    Outside the face region (fixed in the final NICP) the second pass must give exactly
    that, and differ from the first pass (which used GP_U)."""
    scans, _ = truth_scans
    head, face = synth.head_model, synth.face_model
    gp_model = cfhm_gp(head, face, setup=setup).model
    kw = dict(setup=setup, scans=scans, gp_model=gp_model)
    cfg = dict(icp_iterations=0, gp_components=20)
    first = cfhm_ref(head, face, config=RefConfig(passes=1, **cfg), **kw).reconstructions
    second = cfhm_ref(head, face, config=RefConfig(passes=2, **cfg), **kw)
    assert second.report["passes"] == 2 and len(second.report["seconds_per_pass"]) == 2
    n = len(scans)
    tpl = setup.template
    out = ~setup.template_face_mask
    names = [nm for nm in tpl.landmarks.names if nm in scans[0].landmark_names]
    lms = tpl.landmarks.subset(names)
    m = first.mean(0)
    xc = (first - m).reshape(n, -1)
    lc = lms.positions(first - m).reshape(n, -1)  # barycentric: linear in the vertices
    s2 = RefConfig().landmark_noise_mm2
    k_ll = lc.T @ lc / (n - 1) + s2 * np.eye(lc.shape[1])
    for i, scan in enumerate(scans):
        y = scan.landmark_positions(names).reshape(-1) - lms.positions(m).reshape(-1)
        want = (m.reshape(-1) + xc.T @ (lc @ np.linalg.solve(k_ll, y)) / (n - 1)).reshape(-1, 3)
        got = second.reconstructions[i]
        np.testing.assert_allclose(got[out], want[out], atol=1e-4)
        moved = np.linalg.norm(got[out] - first[i][out], axis=1).max()
        print(f"scan {i}: second pass moved the head outside the face by up to {moved:.2f} mm")
        assert moved > 0.1
    # The model is the PCA of the second-pass reconstructions.
    np.testing.assert_allclose(second.model.shape.mean, second.reconstructions.mean(0),
                               atol=1e-9)
    assert second.model.shape.n_components == n - 1


def _subdivide(mesh):
    """Midpoint subdivision (each triangle into four): the same surface, another
    topology (a vertex per edge added, vertex order changed for the new ones)."""
    from headrecon import Mesh

    f = np.asarray(mesh.faces)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    v = np.vstack([mesh.vertices, mesh.vertices[uniq].mean(1)])
    ab, bc, ca = (len(mesh.vertices) + inv.reshape(3, -1)).reshape(3, -1)
    a, b, c = f.T
    faces = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                            np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)])
    return Mesh(v, faces)


def test_stage1_nicp_recovers_the_transferred_face(setup):
    """Stage 1 by NICP (the paper's) against transfer, which is exact here: every head
    sample shares the head template's correspondence, so the face registered onto the head
    mean and carried along by barycentric coordinates is where a perfect registration puts
    it. Three head samples, the default short schedule from the warm start on the head
    mean, one shared factor cache, data on a 3 mm subset of the face vertices."""
    from headrecon.combine.reg import register_faces, transfer_faces
    from headrecon.rng import standard_normal

    head, cfg = setup.head, RegConfig()
    p_h = standard_normal((3, head.shape.n_components), torch.Generator().manual_seed(5))
    heads = head.shape.instance(p_h)
    truth = transfer_faces(setup, heads)
    start = np.linalg.norm(setup.face_on_head - truth, axis=-1).mean()
    got = register_faces(setup, heads, cfg.stage1_nicp, data_spacing_mm=cfg.stage1_data_spacing_mm)
    err = np.linalg.norm(got - truth, axis=-1)
    print(f"stage 1 NICP vs transfer: mean {err.mean():.2f} mm, p95 "
          f"{np.percentile(err, 95):.2f} mm (start {start:.2f} mm)")
    # NICP lands on the head surface but slides along it where only landmarks and
    # stiffness fix the tangential position: measured 1.30 mm mean (p95 2.55 mm) from a
    # 6.4 mm start on four heads of the full synthetic default.
    assert err.mean() < 2.0
    assert err.mean() < 0.4 * start


def test_stage3_nicp_onto_another_topology_recovers_the_transfer(setup, truth_scans):
    """Stage 3 by the paper's NICP (centre-of-mass stiffness, ear landmarks) onto a
    merged mesh subdivided into another topology (4x the triangles, new vertices) lands
    where stage 3 by transfer puts the template (the barycentric placement on the same
    merged surface, without the fade)."""
    from headrecon.combine.reg import (
        merge_scan,
        register_template,
        template_landmark_targets,
        transfer_to_template,
    )

    scans, heads = truth_scans
    cfg = RegConfig()
    head_v = heads[0]
    merged, merged_face = merge_scan(setup, scans[0], head_v, cfg)
    remeshed = _subdivide(merged)
    assert remeshed.n_vertices > 2 * merged.n_vertices
    want = transfer_to_template(setup, head_v, merged_face)
    targets = template_landmark_targets(setup, head_v, merged_face)
    assert any(n.startswith("ear_") for n in targets)  # the ears are tied
    got = register_template(setup, remeshed, targets, cfg)
    err = np.linalg.norm(got - want, axis=-1)
    start = np.linalg.norm(setup.template_on_head - want, axis=-1).mean()
    print(f"stage 3 NICP vs transfer: mean {err.mean():.2f} mm, p95 "
          f"{np.percentile(err, 95):.2f} mm (start {start:.2f} mm)")
    # Measured 1.01 mm mean, 1.98 mm p95 from a 5.46 mm start: the rest is NICP sliding
    # along the surface where only stiffness fixes the tangential position.
    assert err.mean() < 1.5
    assert err.mean() < 0.3 * start
