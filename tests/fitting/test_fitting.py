"""Fitting: known answers from synthetic data, gradients, batching, bad inputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from headrecon.camera import Camera, matrix_to_axis_angle, project_points
from headrecon.errors import InvalidInputError, NonFiniteError, ShapeMismatchError
from headrecon.fitting import (
    FitConfig,
    FitParams,
    FitTarget,
    NoFaceError,
    fit,
    fit_image,
    fit_iter,
    kornia_camera,
    linear_landmark_fit,
    model_landmarks_2d,
)
from headrecon.fitting.fitter import _as_layer, landmark_data
from headrecon.fitting.problem import FitProblem
from headrecon.fitting.visibility import zbuffer_visibility
from headrecon.landmarks import IBUG68

from ._face import face_model

W, H = 320, 320
F = 500.0


@pytest.fixture(scope="module")
def model():
    return face_model(rows=36, cols=40, n_identity=8)


def _rot_err_deg(Ra, Rb):
    return float(np.degrees(np.linalg.norm(np.asarray(matrix_to_axis_angle(Ra @ Rb.T)))))


def _random_dense_map(model, n_points: int, sigma: float, rng):
    """A hand-made dense map: ``n_points`` random surface points of the test face (face-mesh
    points 0..n-1), isotropic covariance ``sigma`` face sizes."""
    from headrecon.fitting.dense import DenseMap

    tri = model.faces[rng.choice(len(model.faces), n_points, replace=False)]
    w = rng.dirichlet(np.ones(3), n_points)
    return DenseMap(point_ids=np.arange(n_points), triangles=tri, weights=w,
                    covariance=np.broadcast_to(np.eye(2) * sigma ** 2, (n_points, 2, 2)),
                    model_digest=model.digest(), n_dropped=468 - n_points, source="test")


def _truth(model, seed, yaw, expr=(0.4, 0.3, 0.0)):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(model.shape.n_components, generator=g, dtype=torch.float64).numpy()
    verts = model.instance(c, np.asarray(expr))
    cam = Camera.orbit(yaw, 5.0, 650.0, (0.0, 0.0, 30.0), F, W, H)
    return c, verts, cam


def test_landmark_init_recovers_known_pose_exactly_from_exact_projections(model):
    # mean shape, neutral: the exact fixed-vertex projections are reachable at θ = 0,
    # where the prior is also minimal, so PnP + the linear fit + LM must return the
    # pose to solver precision (1e-6 deg, 1e-5 mm: float64, noise-free).
    cam = Camera.orbit(17.0, -8.0, 640.0, (3.0, -5.0, 25.0), F, W, H)
    y = cam.project(model.landmarks.subset(IBUG68).positions(model.shape.mean))[0]
    cfg = FitConfig(iterations=0, use_contour=False, focal_px=F, optimize_focal=False,
                    photometric_weight=0.0)
    res = fit(model, FitTarget(y, size=(W, H)), config=cfg, dtype=torch.float64)
    assert _rot_err_deg(res.cameras[0].R, cam.R) < 1e-6
    np.testing.assert_allclose(res.cameras[0].t, cam.t, atol=1e-5)
    np.testing.assert_allclose(res.identity, 0.0, atol=1e-7)
    assert res.landmark_rmse_px()[0] < 1e-7


def test_landmark_init_recovers_pose_and_identity_with_small_noise_model(model):
    # a non-mean identity with expressions; σ small (exact landmarks), so the prior's bias
    # is tiny: pose within 0.1 deg and identity within 0.05 sd (measured ~0.01 / 0.005).
    c, verts, cam = _truth(model, 3, -12.0)
    y = model_landmarks_2d(model, verts, cam, IBUG68)
    cfg = FitConfig(iterations=0, focal_px=F, landmark_sigma=1e-3, contour_sigma=1e-3,
                    photometric_weight=0.0)
    res = fit(model, FitTarget(y, size=(W, H)), config=cfg, dtype=torch.float64)
    assert _rot_err_deg(res.cameras[0].R, cam.R) < 0.1
    np.testing.assert_allclose(res.identity[0], c, atol=0.05)
    np.testing.assert_allclose(res.expression[0], [0.4, 0.3, 0.0], atol=0.02)


def _linear_problem(model):
    """A known-pose linear landmark system: (truth θ, mean, basis, exact y, camera K/R/t,
    (prior precision 1e-10, unbounded box))."""
    layer = _as_layer(model, None, torch.float64)
    c, verts, cam = _truth(model, 5, 10.0, expr=(0.2, 0.5, 0.1))
    lm = model.landmarks.subset(IBUG68)
    p = layer.basis_t.shape[0]
    basis = torch.einsum("plkd,lk->ldp",
                         layer.basis_t.view(p, -1, 3)[:, torch.as_tensor(np.array(lm.triangles))],
                         torch.as_tensor(np.array(lm.weights)))
    mean = torch.as_tensor(lm.positions(model.shape.mean))
    y = torch.as_tensor(cam.project(lm.positions(verts))[0])
    f64 = dict(dtype=torch.float64)
    krt = (torch.as_tensor(cam.K), torch.as_tensor(cam.R), torch.as_tensor(cam.t))
    box = (torch.full((p,), 1e-10, **f64), torch.full((p,), -np.inf, **f64),
           torch.full((p,), np.inf, **f64))
    return np.r_[c, 0.2, 0.5, 0.1], mean, basis, y, krt, box


def test_linear_fit_recovers_coefficients_at_known_pose(model):
    # eos-style linear step at the true pose with a negligible prior: exact θ.
    truth, mean, basis, y, krt, box = _linear_problem(model)
    theta = linear_landmark_fit(mean, basis, y, *krt, torch.ones(68, dtype=torch.float64),
                                *box, passes=4)
    np.testing.assert_allclose(theta.numpy(), truth, atol=1e-6)


def test_sliding_whitening_frees_the_along_curve_error_only():
    from headrecon.fitting.terms import sliding_whitening

    # a vertical group (tangent ±y) and a diagonal pair, and one name the targets lack
    y = torch.tensor([[[0.0, 0.0], [0.0, 10.0], [0.0, 20.0], [5.0, 5.0], [8.0, 8.0],
                       [1.0, 1.0]]], dtype=torch.float64)
    names = ["a", "b", "c", "d", "e", "f"]
    W = sliding_whitening(y, names, [("a", "b", "c"), ("d", "e"), ("f", "zz")], 4.0)[0]
    for i in range(3):
        torch.testing.assert_close(W[i], torch.diag(torch.tensor([1.0, 0.25],
                                                                 dtype=torch.float64)))
    t = torch.tensor([1.0, 1.0], dtype=torch.float64) / 2 ** 0.5
    n = torch.tensor([1.0, -1.0], dtype=torch.float64) / 2 ** 0.5
    for i in (3, 4):
        torch.testing.assert_close(W[i] @ t, 0.25 * t)
        torch.testing.assert_close(W[i] @ n, n)
    torch.testing.assert_close(W[5], torch.eye(2, dtype=torch.float64))  # "zz" missing
    W_inf = sliding_whitening(y, names, [("a", "b", "c")], float("inf"))[0]
    torch.testing.assert_close(W_inf[1] @ torch.tensor([0.0, 1.0], dtype=torch.float64),
                               torch.zeros(2, dtype=torch.float64))


def test_linear_fit_ignores_along_curve_shifts_of_sliding_landmarks(model):
    # exact projections, then the nose-ridge points moved 6 px along the ridge's tangents:
    # with the along-ridge error free (W = n nᵀ) the linear fit returns the exact θ; with isotropic
    # noise the same shift moves it (so the check can fail).
    from headrecon.fitting.terms import sliding_whitening

    truth, mean, basis, y, krt, box = _linear_problem(model)
    ridge = ("ibug28", "ibug29", "ibug30", "ibug31")
    W = sliding_whitening(y[None], IBUG68, [ridge], float("inf"))[0]
    y_slid = y.clone()
    for n in ridge:  # along each point's own tangent: the null vector of its W
        i = IBUG68.index(n)
        evals, evecs = torch.linalg.eigh(W[i])
        assert abs(float(evals[0])) < 1e-12
        y_slid[i] += 6.0 * evecs[:, 0]
    theta = linear_landmark_fit(mean, basis, y_slid, *krt, W, *box, passes=4)
    iso = linear_landmark_fit(mean, basis, y_slid, *krt, torch.ones(68, dtype=torch.float64),
                              *box, passes=4)
    assert np.abs(iso.numpy() - truth).max() > 1e-2
    np.testing.assert_allclose(theta.numpy(), truth, atol=1e-5)


def test_box_qp_matches_scipy_bounded_least_squares():
    # min |A x - b|² with box bounds: H = AᵀA, g = Aᵀb; scipy's lsq_linear is an
    # independent solver (tolerance: its own convergence, 1e-6).
    from scipy.optimize import lsq_linear

    from headrecon.fitting.linear import box_qp

    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 12))
    b = rng.normal(size=40) * 3
    lo = np.r_[np.full(6, -np.inf), np.zeros(6)]
    hi = np.r_[np.full(6, np.inf), np.full(6, 0.3)]
    ref = lsq_linear(A, b, bounds=(lo, hi), tol=1e-12).x
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    got = box_qp(t(A.T @ A), t(A.T @ b), t(lo), t(hi)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_kornia_camera_projects_like_headrecon_and_passes_gradcheck():
    from torch.autograd import gradcheck

    from headrecon.camera import axis_angle_to_matrix

    g = torch.Generator().manual_seed(0)
    pts = (torch.randn(2, 5, 3, generator=g, dtype=torch.float64) * 50
           + torch.tensor([0.0, 0.0, 600.0], dtype=torch.float64))
    f = torch.tensor([500.0, 800.0], dtype=torch.float64, requires_grad=True)
    pp = torch.tensor([[160.0, 120.0], [200.0, 150.0]], dtype=torch.float64)
    r = torch.tensor([[0.1, -0.2, 0.05], [0.0, 0.3, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    t = torch.tensor([[1.0, -2.0, 5.0], [0.0, 0.0, 10.0]], dtype=torch.float64,
                     requires_grad=True)
    sizes = torch.tensor([[320.0, 240.0], [400.0, 300.0]], dtype=torch.float64)
    X = pts.clone().requires_grad_(True)

    def proj(f, r, t, X):
        return kornia_camera(f, pp, axis_angle_to_matrix(r), t, sizes).project(X)

    K = torch.zeros(2, 3, 3, dtype=torch.float64)
    K[:, 0, 0], K[:, 1, 1], K[:, :2, 2], K[:, 2, 2] = f.detach(), f.detach(), pp, 1.0
    ref = project_points(pts, K, axis_angle_to_matrix(r.detach()), t.detach()).pixels
    torch.testing.assert_close(proj(f, r, t, X), ref, rtol=0, atol=1e-9)
    assert gradcheck(proj, (f, r, t, X), eps=1e-6, atol=1e-5)


def _tiny_problem(cfg, depth=False):
    m = face_model(rows=14, cols=16, n_identity=3)
    c, verts, cam = _truth(m, 1, 8.0)
    y = model_landmarks_2d(m, verts, cam, IBUG68) + 0.5
    layer = _as_layer(m, None, torch.float64)
    z = np.linspace(-20.0, 20.0, len(IBUG68)) if depth else None
    targets = (FitTarget(y, size=(W, H), depth=z),)
    prob = FitProblem(layer, IBUG68, cfg)
    data = landmark_data(prob, targets, cfg, layer.n_identity, layer.n_expressions, "cpu",
                         torch.float64)
    return layer, prob, data


def test_photometric_stage_energy_gradients_match_finite_differences_on_a_tiny_model():
    # gradcheck (float64) of the refinement's landmark + contour + prior energy w.r.t.
    # every parameter, through the kornia camera.
    from torch.autograd import gradcheck

    from headrecon.fitting.init import initial_params
    from headrecon.fitting.photometric import Photometric

    cfg = FitConfig(photometric_weight=0.0, robust_scale=2.0)
    layer, prob, data = _tiny_problem(cfg)
    init = initial_params(prob.systems(torch.float64), data, layer.n_identity)
    ph = Photometric(prob, data, None, torch.tensor([False]),
                     torch.tensor([[W, H]], dtype=torch.float64), cfg)
    sh = torch.zeros(1, 9, 3, dtype=torch.float64)

    def energy(ident, expr, rot, trans, logf):
        p = FitParams(identity=ident, expression=expr, axis_angle=rot, translation=trans,
                      log_focal=logf)
        losses, _ = ph.energy(p, None, sh)
        return sum(losses.values())

    args = tuple(getattr(init, k).clone().requires_grad_(True) for k in
                 ("identity", "expression", "axis_angle", "translation", "log_focal"))
    assert gradcheck(energy, args, eps=1e-6, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("depth", [False, True], ids=["2d", "with-depth"])
def test_solver_normal_equations_give_the_exact_energy_gradient(depth):
    # -g of the LM system is the gradient of the (robust, contour-selected) energy with
    # respect to the increments (δθ, δr, δt, δ log f), compared with autograd through
    # E(θ + δθ, exp([δr]x) R, t + δt, f e^δ) at δ = 0 (float64; 1e-6 relative); with the
    # relative-depth term too.
    from headrecon.camera import axis_angle_to_matrix, matrix_to_axis_angle
    from headrecon.fitting.init import initial_params
    from headrecon.fitting.solver import LMConfig, landmark_energy, normal_equations

    cfg = FitConfig(robust_scale=2.0, depth_sigma=0.05 if depth else None)
    layer, prob, data = _tiny_problem(cfg, depth)
    assert (data.z_fixed is not None) == depth
    sys = prob.systems(torch.float64)
    p0 = initial_params(sys, data, layer.n_identity)
    p0 = p0.replace(identity=p0.identity + 0.3, expression=p0.expression + 0.2)
    lm = LMConfig(robust_scale=2.0, focal_sigma=0.3)
    _, g = normal_equations(sys, data, p0, lm)
    P = layer.n_identity + layer.n_expressions
    d = torch.zeros(1, P + 7, dtype=torch.float64, requires_grad=True)
    R0 = p0.rotation
    p = FitParams(identity=p0.identity + d[:, :layer.n_identity],
                  expression=p0.expression + d[:, layer.n_identity:P],
                  axis_angle=matrix_to_axis_angle(axis_angle_to_matrix(d[:, P:P + 3]) @ R0),
                  translation=p0.translation + d[:, P + 3:P + 6],
                  log_focal=p0.log_focal + d[:, -1])
    e = sum(landmark_energy(sys, data, p, 2.0, 0.3).values()).sum()
    (grad,) = torch.autograd.grad(e, d)
    torch.testing.assert_close(-g, grad, rtol=1e-6, atol=1e-8)


def test_exact_relative_depth_recovers_identity_that_noisy_2d_points_miss(model):
    # Noisy 2D landmarks (3 px) leave the identity to the prior; the exact relative depth
    # of the same points (MediaPipe's convention: px at the image scale, centred) adds
    # what the 2D lacks, so the identity error falls, over 4 heads (measured: 3.88 -> 0.52
    # sd, summed over heads).
    g = np.random.default_rng(3)
    cfg0 = FitConfig(use_contour=False, landmark_sigma=0.03, lm_iterations=60)
    cfgz = replace(cfg0, depth_sigma=0.002)
    err0 = errz = 0.0
    for seed in range(4):
        c, verts, cam = _truth(model, 10 + seed, 12.0 * (seed - 1.5))
        X = model.landmarks.subset(IBUG68).positions(verts)
        Xc = X @ np.asarray(cam.R).T + np.asarray(cam.t)
        z = F / Xc[:, 2].mean() * (Xc[:, 2] - Xc[:, 2].mean())
        y = cam.project(X)[0] + g.normal(0.0, 3.0, (len(IBUG68), 2))
        tg = FitTarget(y, size=(W, H), depth=z)
        k = model.shape.n_components
        for cfg in (cfg0, cfgz):
            res = fit(model, tg, config=cfg, dtype=torch.float64)
            e = float(np.linalg.norm(res.identity[0] - c[:k]))
            if cfg is cfg0:
                err0 += e
            else:
                errz += e
    assert errz < 0.6 * err0, (errz, err0)


def test_depth_is_refused_when_not_finite_or_on_some_targets_only(model):
    y = np.zeros((len(IBUG68), 2)) + np.arange(len(IBUG68))[:, None]
    with pytest.raises(NonFiniteError):
        FitTarget(y, size=(W, H), depth=np.full(len(IBUG68), np.nan))
    a = FitTarget(y, size=(W, H), depth=np.zeros(len(IBUG68)))
    b = FitTarget(y, size=(W, H))
    with pytest.raises(InvalidInputError, match="depths on every target"):
        fit(model, [a, b], config=FitConfig(depth_sigma=0.01))


def test_sliding_groups_reach_both_fixed_and_contour_landmarks(model):
    # a group spanning the dynamic jaw contour and the fixed chin: each target's matrix
    # is the one sliding_whitening gives for its name, wherever the fitter files it.
    from headrecon.fitting.terms import sliding_whitening

    c, verts, cam = _truth(model, 2, 5.0)
    y = model_landmarks_2d(model, verts, cam, IBUG68)
    jaw = tuple(IBUG68[:17])
    cfg = FitConfig(sliding_landmarks=(jaw,), sliding_factor=5.0)
    layer = _as_layer(model, None, torch.float64)
    tg = FitTarget(y, size=(W, H))
    prob = FitProblem(layer, IBUG68, cfg)
    data = landmark_data(prob, (tg,), cfg, layer.n_identity, layer.n_expressions, "cpu",
                         torch.float64)
    assert prob.contour_names and "ibug09" in prob.fixed_names
    ref = sliding_whitening(torch.as_tensor(y)[None], IBUG68, (jaw,), 5.0)[0]
    s = tg.face_size_px
    for names, Wm, sig in ((prob.fixed_names, data.W_fixed, cfg.landmark_sigma),
                           (prob.contour_names, data.W_contour, cfg.contour_sigma)):
        for j, n in enumerate(names):
            torch.testing.assert_close(Wm[0, j] * sig * s, ref[IBUG68.index(n)])
    assert not torch.allclose(data.W_contour[0, 0] * cfg.contour_sigma * s,
                              torch.eye(2, dtype=torch.float64))


def test_zbuffer_hides_points_behind_a_surface_and_back_faces():
    # a near plane (z = 500) covering the left half of the image in front of a far plane
    # (z = 600): far points behind it are hidden, others visible; a back-facing query is
    # never visible.
    u, v = torch.meshgrid(torch.arange(0, 100.0), torch.arange(0, 100.0), indexing="xy")
    far = torch.stack([u.ravel(), v.ravel()], -1)
    near = far[far[:, 0] < 50]
    occ = torch.cat([far, near])[None]
    depth = torch.cat([torch.full((len(far),), 600.0), torch.full((len(near),), 500.0)])[None]
    q = torch.tensor([[[20.0, 30.0], [80.0, 30.0], [20.0, 30.0], [80.0, 60.0]]])
    qd = torch.tensor([[600.0, 600.0, 500.0, 600.0]])
    facing = torch.tensor([[True, True, True, False]])
    vis = zbuffer_visibility(occ, depth, q, qd, facing, torch.tensor([[100.0, 100.0]]),
                             torch.tensor([3.0]), torch.tensor([2.0]))
    assert vis.tolist() == [[False, True, True, False]]


def test_fit_iter_yields_frozen_states_and_does_not_raise_the_energy(model):
    # States: the PnP start, the landmark solve (LM only accepts steps that lower the
    # energy, so it is below the start), then one per photometric (Adam) step, whose
    # decayed steps must not end more than 0.5 % above the LM solution.
    import dataclasses

    c, verts, cam = _truth(model, 2, 5.0)
    g = np.random.default_rng(0)
    y = model_landmarks_2d(model, verts, cam, IBUG68) + g.normal(0, 1.5, (68, 2))
    states = []
    it = fit_iter(model, FitTarget(y, size=(W, H)), config=FitConfig(iterations=40))
    while True:
        try:
            states.append(next(it))
        except StopIteration as stop:
            res = stop.value
            break
    lm = states[1].iteration
    assert [s.iteration for s in states] == [0, lm] + list(range(lm + 1, lm + 41))
    assert res.state is states[-1] and res.initial is states[0]
    assert states[1].total[0] < states[0].total[0]
    assert states[-1].total[0] <= 1.005 * states[1].total[0]
    assert res.history["total"].shape == (42, 1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        states[0].iteration = 3


def test_fit_on_a_render_recovers_pose_and_improves_on_the_mean(model):
    # pyrender image of a known head (identity, expression, yaw 15 deg, lit), landmarks
    # from the known mesh with 1.5 px noise, focal started 10 % off. Tolerances: pose
    # within 2 deg (measured ~1 deg on such renders), shape error below 60 % of the mean
    # shape's (measured ~35 %), expressions within 0.25 (blendshape weights trade off
    # against identity modes under landmark noise; measured max 0.16).
    from headrecon.errors import DependencyError
    from headrecon.render import Lighting, Renderer
    from headrecon.render.skin import skin_colors

    c, verts, cam = _truth(model, 7, 15.0)
    mesh = model.template.with_vertices(verts).with_colors(
        skin_colors(model.n_vertices, np.array([0.78, 0.6, 0.48])))
    try:
        with Renderer(W, H) as r:
            img = r.render(mesh, cam, lighting=Lighting()).color
    except DependencyError as exc:
        pytest.skip(f"no OpenGL: {exc}")
    g = np.random.default_rng(1)
    y = model_landmarks_2d(model, verts, cam, IBUG68) + g.normal(0, 1.5, (68, 2))
    res = fit(model, FitTarget(y, image=img), config=FitConfig(iterations=40, focal_px=1.1 * F))
    assert _rot_err_deg(res.cameras[0].R, cam.R) < 2.0
    err = np.linalg.norm(res.vertices[0] - verts, axis=1).mean()
    base = np.linalg.norm(model.shape.mean - verts, axis=1).mean()
    assert err < 0.6 * base, (err, base)
    np.testing.assert_allclose(res.expression[0], [0.4, 0.3, 0.0], atol=0.25)
    assert res.losses["photometric"][0] > 0 and res.state.visible_fraction[0] > 0.2
    # the albedo held from the first step instead of re-solved at every step: another
    # refinement (the colour term then keeps each vertex on the colour it first saw), as
    # close to the truth
    held = fit(model, FitTarget(y, image=img),
               config=FitConfig(iterations=40, focal_px=1.1 * F, albedo_update="first"))
    assert not np.allclose(held.vertices[0], res.vertices[0])
    assert _rot_err_deg(held.cameras[0].R, cam.R) < 2.0
    assert np.linalg.norm(held.vertices[0] - verts, axis=1).mean() < 0.6 * base


def test_batch_of_two_equals_two_single_fits(model):
    # Adam is element-wise and the terms are per image, so a batch is its items fitted
    # one by one (float64; differences are rounding, < 1e-7).
    targets = []
    for seed, yaw, size in ((4, -15.0, (W, H)), (6, 12.0, (360, 300))):
        c, verts, _ = _truth(model, seed, yaw)
        cam = Camera.orbit(yaw, 0.0, 650.0, (0, 0, 30), F, *size)
        img = np.full((size[1], size[0], 3), 128, np.uint8)
        targets.append(FitTarget(model_landmarks_2d(model, verts, cam, IBUG68), image=img))
    cfg = FitConfig(iterations=8, photometric_samples=300, visibility_every=3)
    both = fit(model, targets, config=cfg, dtype=torch.float64)
    for i, tg in enumerate(targets):
        one = fit(model, tg, config=cfg, dtype=torch.float64)
        np.testing.assert_allclose(both.identity[i], one.identity[0], atol=1e-7)
        np.testing.assert_allclose(both.state.axis_angle[i], one.state.axis_angle[0],
                                   atol=1e-9)
        np.testing.assert_allclose(both.vertices[i], one.vertices[0], atol=1e-6)
        for k, v in both.losses.items():
            np.testing.assert_allclose(v[i], one.losses[k][0], rtol=1e-7, atol=1e-9)


def test_photometric_hold_keeps_the_named_parameters_at_the_landmark_solve(model):
    c, verts, cam = _truth(model, 4, -15.0)
    g = np.random.default_rng(3)
    img = g.integers(60, 200, (H, W, 3)).astype(np.uint8)
    tg = FitTarget(model_landmarks_2d(model, verts, cam, IBUG68), image=img)
    lm = fit(model, tg, config=FitConfig(), dtype=torch.float64)
    cfg = FitConfig(iterations=8, photometric_samples=300,
                    photometric_hold=("focal", "distance", "identity"))
    held = fit(model, tg, config=cfg, dtype=torch.float64)
    free = fit(model, tg, config=replace(cfg, photometric_hold=()), dtype=torch.float64)
    np.testing.assert_allclose(held.state.focal_px, lm.state.focal_px, rtol=1e-12)
    np.testing.assert_allclose(held.state.translation[:, 2], lm.state.translation[:, 2],
                               rtol=1e-12)
    np.testing.assert_allclose(held.identity, lm.identity, atol=1e-12)
    # the rest still moves, and without the hold the same stage moves all of them
    assert not np.allclose(held.state.translation[:, :2], lm.state.translation[:, :2])
    assert not np.allclose(held.state.axis_angle, lm.state.axis_angle)
    assert not np.allclose(free.identity, lm.identity)
    assert not np.allclose(free.state.focal_px, lm.state.focal_px)
    assert FitConfig().with_overrides(["photometric_hold=focal:distance"]).photometric_hold \
        == ("focal", "distance")
    assert FitConfig().with_overrides(["photometric_hold=none"]).photometric_hold == ()
    with pytest.raises(InvalidInputError, match="photometric_hold"):
        FitConfig().with_overrides(["photometric_hold=focal:size"])


def test_bad_inputs_raise_headrecon_errors(model):
    y = np.zeros((68, 2))
    y[5] = np.nan
    with pytest.raises(NonFiniteError, match="landmarks"):
        FitTarget(y, size=(W, H))
    with pytest.raises(ShapeMismatchError, match="landmarks"):
        FitTarget(np.zeros((67, 2)), size=(W, H))
    with pytest.raises(InvalidInputError, match="size"):
        FitTarget(np.zeros((68, 2)))
    with pytest.raises(ShapeMismatchError, match="image"):
        FitTarget(np.zeros((68, 2)), image=np.zeros((10, 10), np.uint8))
    with pytest.raises(InvalidInputError, match="at least 4"):
        fit(model, FitTarget(np.zeros((3, 2)), names=("a", "b", "c"), size=(W, H)))
    a = FitTarget(np.random.default_rng(0).uniform(0, 300, (68, 2)), size=(W, H))
    b = FitTarget(a.landmarks[:60], names=IBUG68[:60], size=(W, H))
    with pytest.raises(InvalidInputError, match="same landmark names"):
        fit(model, [a, b])
    with pytest.raises(InvalidInputError, match="FitConfig.landmark_sigma"):
        FitConfig(landmark_sigma=0.0)
    with pytest.raises(InvalidInputError, match="model"):
        fit("not a model", a)  # type: ignore[arg-type]


def test_no_face_gives_a_typed_error(model, landmark_cache):
    from headrecon.landmarks2d import find_landmark_models

    cache = landmark_cache
    find_landmark_models(cache)
    blank = np.full((240, 320, 3), 90, np.uint8)
    with pytest.raises(NoFaceError, match="blank.png: expected a face"):
        # the test model has no refined dense map: its NICP map, asked for
        fit_image(blank, model, cache=cache, name="blank.png", allow_initial_map=True)


def test_select_contour_picks_the_outermost_candidate_of_each_line():
    # independent check: a per-line numpy argmax of the outward score; candidates behind
    # the camera never win.
    from headrecon.fitting import select_contour

    rng = np.random.default_rng(5)
    line_index = np.repeat(np.arange(4), [3, 5, 1, 4])
    pix = rng.uniform(0, 100, (2, len(line_index), 2))
    depth = rng.uniform(-1, 10, (2, len(line_index)))
    depth[:, [0, 3, 8]] = 5.0  # keep at least one candidate per line in front
    outward = np.array([[1.0, 0.0], [0.6, 0.8]])
    side = np.array([1.0, -1.0, 1.0, -1.0])
    got = select_contour(torch.as_tensor(pix), torch.as_tensor(depth),
                         torch.as_tensor(line_index), 4, torch.as_tensor(outward),
                         torch.as_tensor(side)).numpy()
    for b in range(2):
        for j in range(4):
            ids = np.flatnonzero(line_index == j)
            sc = (pix[b, ids] @ outward[b]) * side[j]
            sc[depth[b, ids] <= 0] = -np.inf
            assert got[b, j] == ids[int(np.argmax(sc))]


def test_lm_batch_equals_single_and_float32_equals_float64(model):
    # The LM solve is per fit (per-fit damping and acceptance), so a batch gives its fits
    # one by one (float64: rounding only, 1e-9); float32 layers solve in float64 from
    # float32 basis rows, so they agree with float64 to the basis' rounding (pose 1e-4 deg,
    # identity 1e-3 sd, measured ~1e-6 / 1e-5).
    targets = []
    for seed, yaw in ((4, -15.0), (6, 12.0), (8, 3.0)):
        c, verts, cam = _truth(model, seed, yaw)
        y = model_landmarks_2d(model, verts, cam, IBUG68)
        targets.append(FitTarget(y + np.random.default_rng(seed).normal(0, 1.0, y.shape),
                                 size=(W, H)))
    cfg = FitConfig(photometric_weight=0.0)
    both = fit(model, targets, config=cfg, dtype=torch.float64)
    f32 = fit(model, targets, config=cfg, dtype=torch.float32)
    for i, tg in enumerate(targets):
        one = fit(model, tg, config=cfg, dtype=torch.float64)
        np.testing.assert_allclose(both.identity[i], one.identity[0], atol=1e-9)
        np.testing.assert_allclose(both.state.axis_angle[i], one.state.axis_angle[0],
                                   atol=1e-9)
        assert _rot_err_deg(f32.cameras[i].R, both.cameras[i].R) < 1e-4
        np.testing.assert_allclose(f32.identity[i], both.identity[i], atol=1e-3)


def test_fit_result_round_trips_through_fit_json(model, tmp_path):
    # to_dict -> FIT.json -> from_dict keeps every parameter, camera and landmark, and the
    # vertices re-evaluated from the model equal the fitted ones (float64, 1e-9 mm).
    from headrecon.io import read_fit_json, write_fit_json

    c, verts, cam = _truth(model, 2, 5.0)
    y = model_landmarks_2d(model, verts, cam, IBUG68)
    res = fit(model, FitTarget(y, size=(W, H)), config=FitConfig(), dtype=torch.float64)
    path = write_fit_json(tmp_path / "fit.json", res, extra={"image": "x.png"})
    back = read_fit_json(path, model)
    np.testing.assert_allclose(back.vertices, res.vertices, atol=1e-9)
    for k in ("identity", "expression", "axis_angle", "translation", "focal_px", "total"):
        np.testing.assert_array_equal(getattr(back.state, k), getattr(res.state, k))
    np.testing.assert_array_equal(back.cameras[0].K, res.cameras[0].K)
    np.testing.assert_array_equal(back.landmarks_fitted, res.landmarks_fitted)
    assert back.landmark_names == res.landmark_names and back.config == res.config
    from headrecon.errors import FileFormatError

    old = tmp_path / "old.json"
    old.write_text(path.read_text().replace('"format_version": 1', '"format_version": 0'))
    with pytest.raises(FileFormatError, match="old.json.*format_version"):
        read_fit_json(old, model)


def test_dense_target_fit_recovers_pose_and_identity_from_exact_dense_points(model):
    # A hand-made dense map (150 random surface points of the test face, isotropic
    # covariance) and the exact projections of those points on a known head: the dense
    # path (dense_target -> fit with the map's landmarks) recovers the pose within 0.1 deg
    # and the identity within 0.05 sd (σ small, so the prior's pull is tiny; measured
    # ~0.01 deg / 0.003 sd), like the iBUG-68 path does from exact iBUG points.
    from headrecon.fitting.image import dense_target

    L = 150
    dmap = _random_dense_map(model, L, 0.002, np.random.default_rng(11))
    c, verts, cam = _truth(model, 3, -12.0)
    pts = np.full((468, 2), np.nan)
    pts[:L] = cam.project(dmap.positions(verts))[0]
    target = dense_target(pts, dmap, size=(W, H))
    assert target.names == dmap.landmarks().names and target.covariance.shape == (L, 2, 2)
    res = fit(model, target, config=FitConfig(focal_px=F), landmarks=dmap.landmarks(),
              dtype=torch.float64)
    assert _rot_err_deg(res.cameras[0].R, cam.R) < 0.1
    np.testing.assert_allclose(res.identity[0], c, atol=0.05)
    assert res.landmark_names == dmap.landmarks().names


def test_grazing_weights_fall_towards_the_silhouette(model):
    # With the head turned 50 deg, the landmarks whose surface turns away from the camera
    # (the far eye's outer corner) get a smaller weight than those facing it (the near
    # one's); with exponent 0 every weight is 1, and they never exceed 1. The test face's
    # iBUG points sit on vertices (no normal), so they are put on their triangles here.
    from headrecon.fitting.init import initial_params
    from headrecon.fitting.solver import LMConfig, _grazing, _Point
    from headrecon.landmarks import LandmarkSet

    lms = model.landmarks.subset(IBUG68)
    vid = lms.vertex_ids()
    tri = np.array([model.faces[np.flatnonzero((model.faces == v).any(1))[0]] for v in vid])
    w = (tri == vid[:, None]).astype(float)  # the same points, now on real triangles
    on_tri = LandmarkSet(IBUG68, tri, w)
    c, verts, cam = _truth(model, 1, 50.0)
    y = model_landmarks_2d(model, verts, cam, IBUG68)
    cfg = FitConfig(use_contour=False)
    layer = _as_layer(model, None, torch.float64)
    prob = FitProblem(layer, IBUG68, cfg, extra_landmarks=on_tri)
    data = landmark_data(prob, (FitTarget(y, size=(W, H)),), cfg, layer.n_identity,
                         layer.n_expressions, "cpu", torch.float64)
    sys = prob.systems(torch.float64)
    x = _Point.of(initial_params(sys, data, layer.n_identity).replace(
        axis_angle=matrix_to_axis_angle(torch.as_tensor(cam.R))[None],
        translation=torch.as_tensor(cam.t)[None]), sys, data)
    weight = (_grazing(sys, data, x, LMConfig(grazing_power=1.0)).W_fixed[0, :, 0, 0]
              / data.W_fixed[0, :, 0, 0])
    names = list(prob.fixed_names)
    a, b = weight[names.index("ibug37")], weight[names.index("ibug46")]
    assert float(weight.max()) <= 1.0 + 1e-12 and float(weight.min()) >= 0.1 - 1e-12
    assert abs(float(a) - float(b)) > 0.1  # one eye corner faces the camera, one turns away
    same = _grazing(sys, data, x, LMConfig(grazing_power=0.0)).W_fixed
    torch.testing.assert_close(same, data.W_fixed)


def test_noise_passes_recover_the_true_landmark_noise(model):
    # exact landmarks plus Gaussian noise of a known σ; the fit assumes twice (and half)
    # that σ. The first residual-scale estimate must point the right way (< 1 / > 1; it is
    # biased towards the assumed σ, because a wrong σ weights the prior wrongly), and after
    # three rescaled solves (noise_passes) the σ in effect must be the true one within 15 %
    # on average over 12 seeded images (measured: 0.5-3 %).
    from headrecon.fitting.fitter import _rescaled_solves
    from headrecon.fitting.init import initial_params
    from headrecon.fitting.solver import LMConfig, residual_scale, solve_landmarks

    sigma_true = 0.01
    layer = _as_layer(model, None, torch.float64)
    g = np.random.default_rng(14)
    for assumed in (2 * sigma_true, sigma_true / 2):
        cfg = FitConfig(iterations=0, focal_px=F, use_contour=False, landmark_sigma=assumed,
                        sliding_landmarks=(), noise_passes=3)
        targets = []
        for seed in range(12):
            _, verts, cam = _truth(model, 20 + seed, float(g.uniform(-20, 20)))
            y = cam.project(model.landmarks.subset(IBUG68).positions(verts))[0]
            s = FitTarget(y, size=(W, H)).face_size_px
            targets.append(FitTarget(y + g.normal(0, sigma_true * s, y.shape), size=(W, H)))
        prob = FitProblem(layer, IBUG68, cfg)
        data = landmark_data(prob, tuple(targets), cfg, layer.n_identity,
                             layer.n_expressions, None, torch.float64)
        sys = prob.systems(torch.float64)
        lm = LMConfig(robust_scale=cfg.robust_scale, tolerance=cfg.lm_tolerance)
        p, _ = solve_landmarks(sys, data, initial_params(sys, data, layer.n_identity), lm)
        c = residual_scale(sys, data, p, lm).numpy()
        assert ((c < 1) if assumed > sigma_true else (c > 1)).all(), (assumed, c)
        data2, _, _ = _rescaled_solves(sys, data, p, lm, cfg, 0)
        scale = (data.W_fixed[:, 0, 0, 0] / data2.W_fixed[:, 0, 0, 0]).numpy()
        assert abs((assumed * scale).mean() / sigma_true - 1) < 0.15, (assumed, scale)


def test_error_modes_absorb_correlated_detector_errors(model):
    # Detections corrupted by a known low-rank pattern M c (c ~ N(0, I), 3 modes of 0.02
    # face sizes at every point, 10x the independent noise): fitting with the modes (the
    # map's modes and the independent covariance) recovers pose and identity much better
    # than with the same total per-point covariance treated as independent (D + M Mᵀ
    # blocks: the right marginal variance, correlations ignored). Measured 0.08 deg /
    # 0.02 sd against 0.96 deg / 0.14 sd.
    from dataclasses import replace

    from headrecon.fitting.dense import DenseMap
    from headrecon.fitting.image import dense_target

    rng = np.random.default_rng(5)
    L, k = 150, 3
    tri = model.faces[rng.choice(len(model.faces), L, replace=False)]
    w = rng.dirichlet(np.ones(3), L)
    modes = rng.normal(size=(L, 2, k)) * 0.02
    D = np.broadcast_to(np.eye(2) * 0.002 ** 2, (L, 2, 2))
    full = D + np.einsum("lik,ljk->lij", modes, modes)
    dmap = DenseMap(point_ids=np.arange(L), triangles=tri, weights=w, covariance=full,
                    model_digest=model.digest(), n_dropped=468 - L, source="test")
    with_modes = replace(dmap, modes=modes, mode_covariance=D)
    cfg = FitConfig(focal_px=F, dense_noise_scale=1.0, dense_mode_noise_scale=1.0)
    errs = {"modes": [], "independent": []}
    for seed in range(4):
        c, verts, cam = _truth(model, 20 + seed, -12.0 + 8 * seed)
        pts = np.full((468, 2), np.nan)
        p = cam.project(dmap.positions(verts))[0]
        size = float(np.sqrt(np.prod(p.max(0) - p.min(0))))
        pts[:L] = p + size * (modes @ rng.normal(size=k) + rng.normal(size=(L, 2)) * 0.002)
        for key, m in (("modes", with_modes), ("independent", dmap)):
            tg = dense_target(pts, m, size=(W, H))
            assert (tg.error_modes is not None) == (key == "modes")
            res = fit(model, tg, config=cfg, landmarks=m.landmarks(), dtype=torch.float64)
            errs[key].append((_rot_err_deg(res.cameras[0].R, cam.R),
                              float(np.abs(res.identity[0] - c).mean())))
    e_m, e_i = np.mean(errs["modes"], 0), np.mean(errs["independent"], 0)
    assert e_m[0] < 0.5 * e_i[0] and e_m[1] < 0.5 * e_i[1], (e_m, e_i)


def test_fit_takes_the_expression_bounds_the_model_declares(model):
    # a prepared PCA expression space declares [-3, 3]: a fit of a face made with negative
    # expression weights recovers them, where the rig default [0, 1] clips them at 0
    from dataclasses import replace as dc_replace

    pca = model.replace(info=dc_replace(model.info, extra={
        **model.info.extra, "expression_bounds": [-3.0, 3.0]}))
    expr = np.array([-0.8, 0.0, 0.6])
    c, verts, cam = _truth(model, 5, 10.0, expr=expr)
    names = model.landmarks.subset(IBUG68)
    y = cam.project(names.positions(verts))[0]
    cfg = FitConfig(iterations=0, use_contour=False, focal_px=F, optimize_focal=False,
                    photometric_weight=0.0, expression_sigma=2.0)
    got = {}
    for name, m in (("rig", model), ("pca", pca)):
        res = fit(m, FitTarget(y, size=(W, H)), config=cfg, dtype=torch.float64)
        got[name] = res
    assert got["rig"].config.expression_bounds == (0.0, 1.0)
    assert got["pca"].config.expression_bounds == (-3.0, 3.0)
    assert got["rig"].expression[0].min() >= -1e-9
    assert got["pca"].expression[0][0] < -0.4
    assert (got["pca"].landmark_rmse_px()[0] < 0.5 * got["rig"].landmark_rmse_px()[0])
    explicit = fit(pca, FitTarget(y, size=(W, H)), dtype=torch.float64,
                   config=dc_replace(cfg, expression_bounds=(0.0, 1.0)))  # the user's win
    assert explicit.config.expression_bounds == (0.0, 1.0)


def test_fit_config_overrides_are_typed_and_validated():
    cfg = FitConfig().with_overrides(["noise_passes=2", "robust_scale=2", "use_contour=0",
                                      "sliding_landmarks=ibug28:ibug29;",
                                      "expression_bounds=none", "focal_px=900",
                                      "albedo_update=first"])
    assert FitConfig().expression_bounds == "model"
    assert FitConfig().with_overrides(["expression_bounds=model"]) == FitConfig()
    assert (cfg.noise_passes, cfg.robust_scale, cfg.use_contour) == (2, 2.0, False)
    assert isinstance(cfg.noise_passes, int) and isinstance(cfg.robust_scale, float)
    assert cfg.sliding_landmarks == (("ibug28", "ibug29"),)
    assert cfg.expression_bounds is None and cfg.focal_px == 900.0
    assert cfg.albedo_update == "first"
    assert FitConfig().with_overrides([]) == FitConfig()
    for word, value in (("False", False), ("off", False), ("TRUE", True), ("yes", True)):
        assert FitConfig().with_overrides([f"optimize_focal={word}"]).optimize_focal is value
    for bad, msg in ((["nonsense=1"], "FitConfig field"), (["noise_passes=1.5"], "valid"),
                     (["robust_scale=abc"], "valid"), (["robust_scale=-1"], "> 0"),
                     (["use_contour=maybe"], "expected true or false"),
                     (["noise_passes"], "FIELD=VALUE"),
                     (["albedo_update=sometimes"], "albedo_update"),
                     (["expression_bounds=wide"], "valid")):
        with pytest.raises(InvalidInputError, match=msg):
            FitConfig().with_overrides(bad)


def test_refit_with_points_adds_observed_landmarks_and_keeps_the_face_noise_in_pixels(model):
    """A fit to noisy dense points, then again with exact projections of the nose and eye
    points (standing in for the detected ear points of the pipeline): they reproject
    closer, NaN rows are left out, the face points keep their covariance in pixels (the
    target's face size grows with the added points), and nothing observed changes
    nothing."""
    from headrecon.fitting.image import ImageFit, dense_target, refit_with_points
    from headrecon.landmarks import IBUG68

    rng = np.random.default_rng(5)
    L = 120
    dmap = _random_dense_map(model, L, 0.02, rng)
    c, verts, cam = _truth(model, 4, 15.0)
    pts = np.full((468, 3), np.nan)  # x, y and the detector's relative depth
    pts[:L, :2] = cam.project(dmap.positions(verts))[0] + rng.normal(scale=4.0, size=(L, 2))
    pts[:L, 2] = rng.normal(scale=10.0, size=L)
    target = dense_target(pts, dmap, size=(W, H))
    assert target.depth is not None and target.depth.shape == (L,)
    cfg = FitConfig(focal_px=F)
    first = ImageFit(fit(model, target, config=cfg, landmarks=dmap.landmarks()), None, None,
                     target=target, extra_landmarks=dmap.landmarks())
    pts_named = IBUG68[27:48]
    px = cam.project(model.landmarks.subset(pts_named).positions(verts))[0]
    px[3] = np.nan
    again = refit_with_points(first, model, pts_named, px, 0.002, config=cfg)
    assert again.target.names == target.names + tuple(n for i, n in enumerate(pts_named) if i != 3)
    assert again.target.depth is None  # the added points have no depth

    def added_error(f):
        got = f.result.cameras[0].project(
            model.landmarks.subset(pts_named).positions(f.result.vertices[0]))[0]
        return np.nanmean(np.linalg.norm(got - px, axis=1))

    assert added_error(again) < 0.5 * added_error(first), (added_error(again), added_error(first))
    px2 = again.target.covariance[:L] * again.target.face_size_px ** 2
    np.testing.assert_allclose(px2, target.covariance * target.face_size_px ** 2, rtol=1e-9)
    assert refit_with_points(first, model, pts_named, np.full_like(px, np.nan), 0.002) is first


def test_refit_with_points_refuses_a_noise_that_is_not_positive(model):
    from headrecon.errors import InvalidInputError
    from headrecon.fitting.image import ImageFit, refit_with_points

    first = ImageFit(None, None, None)
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(InvalidInputError, match="sigma"):
            refit_with_points(first, model, ("ibug31",), np.zeros((1, 2)), bad)


def test_pipeline_fit_config_is_none_by_default_and_holds_the_scale_when_photometric():
    from headrecon.fitting import pipeline_fit_config
    from headrecon.fitting.config import PIPELINE_PHOTOMETRIC_OVERRIDES

    assert pipeline_fit_config() is None
    assert pipeline_fit_config(photometric=True) == FitConfig(**PIPELINE_PHOTOMETRIC_OVERRIDES)
    cfg = pipeline_fit_config(photometric=True, overrides=["iterations=50"])
    assert cfg.iterations == 50 and cfg.photometric_hold == ("focal", "distance")
    assert pipeline_fit_config(overrides=("noise_passes=1",)) == FitConfig(noise_passes=1)
    with pytest.raises(InvalidInputError, match="no_such_field"):
        pipeline_fit_config(overrides=["no_such_field=1"])
