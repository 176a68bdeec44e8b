"""Optimal-step NICP: ground-truth recovery and the behaviour of each option."""

import logging

import numpy as np
import pytest
import torch

from headrecon import Mesh
from headrecon.errors import InvalidInputError
from headrecon.registration import (
    NICPConfig,
    NICPFactorCache,
    cholmod_available,
    nricp,
    nricp_iter,
    stiffness_from_distance,
    surface_centroid,
)
from headrecon.registration.testing import face_patch, head_surface, registration_problem

log = logging.getLogger(__name__)


@pytest.fixture(scope="module")
def problem():
    return registration_problem(source_subdiv=4, target_subdiv=5)


@pytest.fixture(scope="module")
def small_problem():
    return registration_problem(source_subdiv=3, target_subdiv=4, n_landmarks=16)


def _run(pb, **kw):
    s, t = pb["source"], pb["target"]
    return nricp(s.vertices, s.faces, t.vertices, t.faces,
                 source_landmarks=pb["source_landmarks"],
                 target_landmarks=pb["target_landmarks"], **kw)


def test_recovers_a_known_deformation_and_similarity(problem):
    """Source: 1,551-vertex open head patch. Target: a different (5,639-vertex) meshing of
    the same surface under a smooth sinusoidal displacement (up to ~12 mm) and an 18°
    rotation, 1.08 scale, 55 mm translation; 21 landmarks.

    Measured (default config, CHOLMOD or SuperLU alike): mean per-vertex error to the
    true positions 0.48 mm = 0.18 % of the 273 mm bounding-box diagonal (max 1.6 mm, at
    the border the target does not cover); landmarks within 0.07 mm.
    Required: mean < 2 % of the diagonal, landmarks < 0.5 mm.
    """
    res = _run(problem)
    truth = problem["truth"]
    err = np.linalg.norm(res.vertices - truth, axis=1)
    diag = problem["source"].bbox_diagonal
    before = np.linalg.norm(problem["source"].vertices - truth, axis=1).mean()
    log.info("NICP ground truth: mean error %.3f mm (%.3f %% of %.0f mm), landmarks max "
             "%.3f mm, initial %.1f mm", err.mean(), 100 * err.mean() / diag, diag,
             res.landmark_errors.max(), before)
    assert before > 40  # the problem is not trivially solved
    assert err.mean() < 0.02 * diag, f"mean error {err.mean():.3f} mm"
    assert err.mean() < 1.0, f"mean error {err.mean():.3f} mm (measured 0.48 mm)"
    assert res.landmark_errors.max() < 0.5, f"landmarks {res.landmark_errors.max():.3f} mm"
    # The similarity part is found by the landmark Procrustes start.
    assert res.alignment.scale == pytest.approx(1.08, abs=0.03)
    # Registered vertices lie on the target wherever the target exists.
    assert np.median(res.distances[res.valid]) < 0.05


def test_drops_correspondences_on_the_target_border(problem):
    """The source patch reaches further down (z > -0.2 on the unit sphere) than the target
    (z > -0.1): vertices below the target's border must not be pulled onto it."""
    res = _run(problem)
    z = problem["source_sphere"][:, 2]
    outside = z < -0.13  # clearly below the target border
    inside = z > -0.07
    assert not res.valid[outside].any()
    assert res.valid[inside].mean() > 0.98
    # Without boundary dropping they snap onto the border and the error there grows.
    res2 = _run(problem, config=NICPConfig(drop_boundary=False, normal_threshold_deg=None))
    e1 = np.linalg.norm(res.vertices - problem["truth"], axis=1)[outside].mean()
    e2 = np.linalg.norm(res2.vertices - problem["truth"], axis=1)[outside].mean()
    assert e1 < e2


def test_torch_in_torch_out_and_states(small_problem):
    pb = small_problem
    s, t = pb["source"], pb["target"]
    src = torch.tensor(s.vertices, dtype=torch.float32)
    states = []
    gen = nricp_iter(src, torch.tensor(s.faces), torch.tensor(t.vertices), t.faces,
                     source_landmarks=torch.tensor(pb["source_landmarks"]),
                     target_landmarks=torch.tensor(pb["target_landmarks"]))
    while True:
        try:
            states.append(next(gen))
        except StopIteration as stop:
            result = stop.value
            break
    assert all(isinstance(st.vertices, torch.Tensor) for st in states)
    assert states[-1].vertices.dtype == torch.float32
    assert isinstance(result.vertices, torch.Tensor) and result.vertices.shape == src.shape
    alphas = [st.stiffness for st in states]
    assert alphas == sorted(alphas, reverse=True)  # stiffness decreases
    assert len({st.step for st in states}) == len(NICPConfig().stiffness)
    assert states[-1].residual < states[0].residual
    assert all(st.n_valid > 0 for st in states)
    # The caller may stop early: a partial run is fine.
    first = next(iter(nricp_iter(s.vertices, s.faces, t.vertices, t.faces)))
    assert isinstance(first.vertices, np.ndarray)


def test_fixed_vertices_keep_their_aligned_position(small_problem):
    pb = small_problem
    s = pb["source"]
    fixed = np.arange(0, s.n_vertices, 7)
    res = _run(pb, fixed_vertices=fixed)
    aligned = res.alignment.apply(s.vertices)
    np.testing.assert_allclose(res.vertices[fixed], aligned[fixed], atol=1e-9)
    free = np.setdiff1d(np.arange(s.n_vertices), fixed)
    assert np.abs(res.vertices[free] - aligned[free]).max() > 1.0


def test_uniform_stiffness_weights_equal_a_scaled_schedule(small_problem):
    """Edge stiffness = alpha * mean(w_i, w_j): weights 2 everywhere is alpha doubled."""
    cfg = NICPConfig(stiffness=(20.0, 4.0, 1.0), landmark_weights=(5.0, 2.0, 2.0))
    cfg2 = NICPConfig(stiffness=(40.0, 8.0, 2.0), landmark_weights=(5.0, 2.0, 2.0))
    n = small_problem["source"].n_vertices
    a = _run(small_problem, config=cfg, stiffness_weights=np.full(n, 2.0))
    b = _run(small_problem, config=cfg2)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6)


def test_lower_stiffness_where_weights_are_low(problem):
    """Weights from the nose tip: the outer parts are free to follow the data, so with a
    stiff schedule the fit error away from the nose is lower than with uniform weights."""
    pb = problem
    s = pb["source"]
    nose = s.vertices[np.argmax(s.vertices[:, 2])]
    w = stiffness_from_distance(s.vertices, nose, inner=1.0, outer=0.05)
    cfg = NICPConfig(stiffness=(50.0, 20.0), landmark_weights=(10.0, 5.0))
    uni = _run(pb, config=cfg)
    wtd = _run(pb, config=cfg, stiffness_weights=w)
    far = w < 0.2
    assert wtd.distances[far & wtd.valid].mean() < 0.7 * uni.distances[far & uni.valid].mean()


def test_stiffness_from_distance_profiles():
    v = np.array([[0.0, 0, 0], [5, 0, 0], [10, 0, 0], [20, 0, 0]])
    for profile in ("linear", "smooth", "gaussian"):
        w = stiffness_from_distance(v, np.zeros(3), inner=1.0, outer=0.1, radius=10.0,
                                    profile=profile)
        assert w[0] == pytest.approx(1.0)
        assert np.all(np.diff(w) <= 0)
        if profile != "gaussian":
            assert w[2] == pytest.approx(0.1) and w[3] == pytest.approx(0.1)
    assert stiffness_from_distance(v, np.zeros(3), profile="linear")[1] == pytest.approx(0.775)
    wt = stiffness_from_distance(torch.tensor(v), torch.zeros(3))
    assert isinstance(wt, torch.Tensor)
    with pytest.raises(InvalidInputError, match="profile"):
        stiffness_from_distance(v, np.zeros(3), profile="cubic")


def test_surface_centroid_of_a_sphere_is_its_centre():
    m = face_patch(3, cut_z=-2.0)  # the whole unit sphere
    c = surface_centroid(m.vertices + np.array([1.0, 2.0, 3.0]), m.faces)
    np.testing.assert_allclose(c, [1.0, 2.0, 3.0], atol=1e-12)


def test_normal_and_distance_thresholds_drop_correspondences(small_problem):
    pb = small_problem
    s, t = pb["source"], pb["target"]
    flipped = t.faces[:, ::-1]  # inward normals: every pair is incompatible
    cfg = NICPConfig(stiffness=(50.0,), landmark_weights=(5.0,), max_iterations=2)
    res = nricp(s.vertices, s.faces, t.vertices, flipped, config=cfg,
                source_landmarks=pb["source_landmarks"],
                target_landmarks=pb["target_landmarks"])
    assert res.valid.sum() == 0
    cfg_any = NICPConfig(stiffness=(50.0,), landmark_weights=(5.0,), max_iterations=2,
                         normal_threshold_deg=None, drop_boundary=False)
    res2 = nricp(s.vertices, s.faces, t.vertices, flipped, config=cfg_any)
    assert res2.valid.all()
    cfg_d = NICPConfig(stiffness=(50.0,), landmark_weights=(0.0,), max_iterations=1,
                       distance_threshold=1.0, initial_alignment="none")
    res3 = nricp(s.vertices, s.faces, t.vertices, t.faces, config=cfg_d)
    assert (res3.distances[res3.valid] <= 1.0 + 1e-9).all()


@pytest.mark.skipif(not cholmod_available(), reason="scikit-sparse (CHOLMOD) not installed")
def test_cholmod_and_superlu_agree(small_problem):
    a = _run(small_problem, config=NICPConfig(solver="cholmod"))
    b = _run(small_problem, config=NICPConfig(solver="superlu"))
    # Same equations, two factorisations (CG refinements to rtol 1e-7): equal to ~1e-6 mm.
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-4)


def test_vertices_without_data_weight_follow_their_neighbours(small_problem):
    """Data weight 0 on every other vertex: those get no correspondence during the
    iterations (no closest-point query) and follow by stiffness; the fit still recovers
    the truth nearly as well as with every vertex (measured mean 0.93 vs 0.84 mm; bound
    1.5x + 0.2 mm), and the result's closest points cover every vertex."""
    s, t = small_problem["source"], small_problem["target"]
    dw = np.zeros(s.n_vertices)
    dw[::2] = 1.0
    full = _run(small_problem)
    half = _run(small_problem, data_weights=dw)
    truth = small_problem["truth"]
    e_full = np.linalg.norm(full.vertices - truth, axis=1).mean()
    e_half = np.linalg.norm(half.vertices - truth, axis=1).mean()
    log.info("data on half the vertices: %.3f mm (all: %.3f mm)", e_half, e_full)
    assert e_half < 1.5 * e_full + 0.2
    assert not half.valid[dw == 0].any()
    assert half.valid[dw > 0].mean() > 0.8
    # Final correspondences are real for every vertex (not the placeholders).
    inside = small_problem["source_sphere"][:, 2] > -0.07
    assert np.median(half.distances[(dw == 0) & inside]) < 0.5
    np.testing.assert_allclose(
        half.correspondence.points,
        np.einsum("pk,pkd->pd", half.correspondence.barycentric,
                  t.vertices[t.faces[half.correspondence.face_ids]]), atol=1e-9)


@pytest.mark.parametrize("solver", ["superlu", "cholmod"])
def test_factor_cache_reuses_factors_across_targets_and_keeps_the_answer(small_problem, solver):
    """One source onto three targets (the problem's target, and it moved 3 mm and
    scaled 1.02) with a shared cache: each answer equals the uncached run's to 1e-4 mm
    (the cached factor only preconditions a CG solve to a 1e-7 relative residual; measured
    1.3e-5 mm), and after the first run few or no factorisations are done. A different
    source resets the cache rather than re-using a factor that does not fit."""
    if solver == "cholmod" and not cholmod_available():
        pytest.skip("scikit-sparse (CHOLMOD) not installed")
    s, t = small_problem["source"], small_problem["target"]
    cfg = NICPConfig(solver=solver, initial_alignment="none")
    lm, lm_pos = small_problem["source_landmarks"], small_problem["target_landmarks"]
    start = s.vertices + np.array([0.0, -25.0, 40.0])  # a common start for every target
    c = t.vertices.mean(0)
    moves = [lambda x: x, lambda x: x + np.array([3.0, 0.0, 0.0]),
             lambda x: 1.02 * (x - c) + c]
    cache = NICPFactorCache()
    factors = []
    for move in moves:
        tv, lm_t = move(t.vertices), move(lm_pos)
        plain = nricp(start, s.faces, tv, t.faces, source_landmarks=lm,
                      target_landmarks=lm_t, config=cfg)
        before = cache.n_factorizations
        cached = nricp(start, s.faces, tv, t.faces, source_landmarks=lm,
                       target_landmarks=lm_t, config=cfg, cache=cache)
        factors.append(cache.n_factorizations - before)
        np.testing.assert_allclose(cached.vertices, plain.vertices, atol=1e-4)
        assert cached.n_iterations == plain.n_iterations
    steps = len(cfg.stiffness)
    assert factors[0] == steps  # the first run factors once per stiffness step
    assert sum(factors[1:]) <= steps // 2, factors
    assert cache.n_runs == 3 and cache.n_reused == 2
    nricp(start + 1.0, s.faces, t.vertices, t.faces, source_landmarks=lm,
          target_landmarks=lm_pos, config=cfg, cache=cache)
    assert cache.n_reused == 2 and cache.n_factorizations == steps


def test_config_and_input_validation(small_problem):
    with pytest.raises(InvalidInputError, match="landmark_weights"):
        NICPConfig(stiffness=(1.0, 0.5), landmark_weights=(1.0,))
    with pytest.raises(InvalidInputError, match="stiffness"):
        NICPConfig(stiffness=(1.0, -1.0), landmark_weights=(1.0, 1.0))
    with pytest.raises(InvalidInputError, match="solver"):
        NICPConfig(solver="magic")
    s, t = small_problem["source"], small_problem["target"]
    with pytest.raises(InvalidInputError, match="both or neither"):
        nricp(s.vertices, s.faces, t.vertices, t.faces, source_landmarks=[0, 1, 2])
    with pytest.raises(InvalidInputError, match="fixed_vertices"):
        nricp(s.vertices, s.faces, t.vertices, t.faces,
              fixed_vertices=np.ones(s.n_vertices, bool))
    with pytest.raises(InvalidInputError, match="source_faces"):
        nricp(s.vertices, s.faces + s.n_vertices, t.vertices, t.faces)


def test_registers_a_mesh_onto_itself_at_zero_error():
    m = face_patch(3)
    v = head_surface(m.vertices)
    res = nricp(v, m.faces, v, m.faces, config=NICPConfig(initial_alignment="none"))
    assert np.abs(res.vertices - v).max() < 1e-6
    assert isinstance(Mesh(res.vertices, m.faces), Mesh)
