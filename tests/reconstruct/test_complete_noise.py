"""The measured noise of a kind of face mesh (headrecon.reconstruct.complete_noise) and
the completion with it: the bias is taken off, the spread weighs the input, the input is
kept only where the kind is reliable; the calibration on renders, stored and reused."""

import numpy as np
import pytest

from headrecon.artifacts import ArtifactStore
from headrecon.errors import InvalidInputError
from headrecon.mesh import Mesh, vertex_normals
from headrecon.reconstruct.complete import CompleteConfig, complete_head
from headrecon.reconstruct.complete_noise import (
    InputNoise,
    calibrate_input_noise,
    load_input_noise,
    save_input_noise,
)
from headrecon.registration import SurfaceIndex, procrustes
from headrecon.synthetic import default_models, get_template


@pytest.fixture(scope="module")
def model():
    return default_models().head_model


def _noise(model, ids, bias, sd, rms):
    v = model.n_vertices
    b, s, r = np.zeros(v), np.full(v, np.nan), np.full(v, np.nan)
    b[ids], s[ids], r[ids] = bias, sd, rms
    return InputNoise(b, s, r, np.isfinite(s).astype(float), "test", "made in the test", 10)


def test_from_residuals_bias_spread_and_unobserved_vertices():
    d = np.array([[1.0, 2.0, np.nan], [3.0, np.nan, np.nan], [2.0, 4.0, 5.0]])
    n = InputNoise.from_residuals(d, kind="k", source="s")
    np.testing.assert_allclose(n.bias_mm, [2.0, 3.0, 0.0])
    np.testing.assert_allclose(n.sd_mm[:2], [np.std([1, 3, 2]), 1.0])
    np.testing.assert_allclose(n.rms_mm[:2], [np.sqrt(14 / 3), np.sqrt(10)])
    # the third vertex is seen in one view of three (< half): not an observation
    assert np.isnan(n.sd_mm[2]) and n.observed().tolist() == [True, True, False]
    np.testing.assert_allclose(n.sigma_mm(2.0)[1], np.sqrt(5.0))
    with pytest.raises(InvalidInputError, match="residuals"):
        InputNoise.from_residuals(d[:1], kind="k", source="s")


def test_save_and_load_round_trip(tmp_path):
    n = InputNoise.from_residuals(np.array([[1.0, np.nan], [2.0, 1.0]]), kind="mediapipe",
                                  source="two views")
    save_input_noise(n, tmp_path / "n.npz")
    m = load_input_noise(tmp_path / "n.npz")
    assert (m.kind, m.source, m.n_views) == ("mediapipe", "two views", 2)
    np.testing.assert_array_equal(m.sd_mm, n.sd_mm)
    np.testing.assert_array_equal(m.bias_mm, n.bias_mm)


def _biased_face(model, offset):
    """A sample of the model, its face given as the face of another head ``offset``
    standard deviations away along the model's second to fourth modes: a systematic
    error that the model can take (a face-mesh tool's). Returns (head, face, landmarks,
    face vertex ids, the offset along the true normals at them)."""
    c = np.random.default_rng(5).standard_normal(model.shape.n_components) * 0.8
    head = model.shape.instance(c)
    d = np.zeros_like(c)
    d[1:4] = offset
    other = model.shape.instance(c + d)
    ids = model.region("face")
    face, _ = model.mesh(other).submesh(ids)
    pos = model.landmarks.positions(head)
    lm = {n: pos[i] for i, n in enumerate(model.landmarks.names) if n.startswith("ibug")}
    n = vertex_normals(head, model.faces)[ids]
    return head, face, lm, ids, np.einsum("pd,pd->p", other[ids] - head[ids], n)


def _rigid_error(out, head, ids):
    """Mean distance over ``ids`` after the rigid alignment of those vertices."""
    a, b = out[ids], head[ids]
    return np.linalg.norm(procrustes(a, b, scale=False).apply(a) - b, axis=1).mean()


def test_the_measured_bias_is_taken_off_and_the_input_kept_only_where_reliable(model):
    head, face, lm, ids, off = _biased_face(model, 1.5)
    plain = complete_head(model, face.vertices, face.faces, lm)
    _, exact, _, _, _ = _biased_face(model, 0.0)
    best = _rigid_error(complete_head(model, exact.vertices, exact.faces, lm
                                      ).posterior_head.vertices, head, ids)
    # the kind's noise: that offset, spread 0.5 mm; reliable (rms 0.5 mm) only on the
    # first 100 face vertices (however far the biased face is there: kept as it is)
    rms = np.full(len(ids), 3.0)
    rms[:100] = 0.5
    noise = _noise(model, ids, off, 0.5, rms)
    res = complete_head(model, face.vertices, face.faces, lm, noise=noise)
    assert res.noise_source == "test: made in the test" and plain.noise_source == "isotropic"
    # the posterior face is near the exact face's, not the other head's (measured 1.79
    # mm; from the exact face 1.11, the biased face as a surface 5.73)
    err = _rigid_error(res.posterior_head.vertices, head, ids)
    worse = _rigid_error(plain.posterior_head.vertices, head, ids)
    assert err < best + 1.0 and err < 0.5 * worse
    # kept: only reliable vertices, and those on the input; the rest conditioned on
    kept = np.nonzero(res.observed)[0]
    assert 0 < len(kept) <= 100 and set(kept) <= set(ids[:100])
    assert res.n_used > 5 * len(kept)
    d = SurfaceIndex(face.vertices, face.faces).query(res.head.vertices[kept]).distances
    assert d.max() < 1e-6
    assert res.parameters()["conditioned_vertices"] == res.n_used


def test_nothing_reliable_gives_the_regression_alone(model):
    head, face, lm, ids, _ = _biased_face(model, 0.0)
    res = complete_head(model, face.vertices, face.faces, lm,
                        noise=_noise(model, ids, 0.0, 3.0, 3.0))
    assert res.n_observed == 0 and not res.blend_weight.any()
    out = res.model_from_input.apply(res.head.vertices)
    np.testing.assert_allclose(out, res.posterior_head.vertices, atol=1e-9)
    assert res.face_deviation_mm["kept_max"] is None


def test_a_noise_of_another_model_is_refused(model):
    _, face, lm, _, _ = _biased_face(model, 0.0)
    other = InputNoise(np.zeros(10), np.ones(10), np.ones(10), np.ones(10), "x", "y", 10)
    with pytest.raises(InvalidInputError, match="measured on 10 vertices"):
        complete_head(model, face.vertices, face.faces, lm, noise=other)
    with pytest.raises(InvalidInputError, match="keep_mm"):
        CompleteConfig(keep_mm=0.0)


def test_calibration_on_renders_is_measured_stored_and_reused(model, tmp_path):
    """A fake renderer and a fake tool whose face is 2 mm out along the normals: the
    calibration finds the offset and a small spread; a second call reads the store."""
    t = get_template("test")
    face_ids = np.asarray(t.regions["face"])
    seen = []

    def render_views(meshes, landmarks, yaws, *, size, seed):
        seen.append(meshes[0])
        return [np.full((4, 4, 3), len(seen) - 1, np.uint8)]

    def make_input(image):
        mesh = seen[int(image[0, 0, 0])]
        moved = mesh.vertices + 2.0 * vertex_normals(mesh.vertices, mesh.faces)
        face, _ = Mesh(moved, mesh.faces).submesh(face_ids)
        pos = t.landmarks.positions(mesh.vertices)
        lm = {n: pos[i] for i, n in enumerate(t.landmarks.names) if n.startswith("ibug")}
        return face.vertices, face.faces, lm, None, CompleteConfig()

    store = ArtifactStore(tmp_path / "store")
    settings = {"input": "fake", "offset_mm": 2.0}
    n = calibrate_input_noise(model, make_input, settings, render_views=render_views,
                              n_views=10, store=store)
    obs = n.observed()
    assert n.kind == "fake" and n.n_views == 10 and obs[model.region("face")].mean() > 0.8
    # the offset is out along the normals, the same in every view; measured after the
    # best rigid pose onto the truth, which takes part of a uniform offset (a shift
    # forward): measured 0.47 mm median, spread 0.1 mm
    assert 0.2 < np.median(n.bias_mm[obs]) < 2.1 and np.median(n.sd_mm[obs]) < 0.5
    again = calibrate_input_noise(model, lambda image: pytest.fail("measured again"),
                                  settings, render_views=render_views, n_views=10,
                                  store=store)
    np.testing.assert_array_equal(again.sd_mm, n.sd_mm)
    with pytest.raises(InvalidInputError, match="n_views"):
        calibrate_input_noise(model, make_input, settings, render_views=render_views,
                              n_views=3, store=store)
