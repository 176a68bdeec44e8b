import numpy as np
import pytest
import torch

from headrecon import MorphableModel, ShapeMismatchError

from .helpers import random_model

TOL = {torch.float32: 1e-4, torch.float64: 1e-10}


@pytest.fixture
def model():
    return random_model(np.random.default_rng(3))


def test_forward_matches_numpy(model, dtype):
    layer = MorphableModel(model, dtype=dtype)
    rng = np.random.default_rng(5)
    c = rng.standard_normal((5, layer.n_identity))
    w = rng.uniform(0, 1, (5, layer.n_expressions))
    expected = model.instance(c, w)
    got = layer(torch.tensor(c, dtype=dtype), torch.tensor(w, dtype=dtype))
    assert got.dtype == dtype and got.shape == (5, model.n_vertices, 3)
    # float32: values ~100 mm, basis sums of ~10 terms; 1e-4 relative covers rounding.
    np.testing.assert_allclose(got.numpy(), expected, rtol=TOL[dtype], atol=TOL[dtype] * 100)


def test_neutral_expression_is_identity_only(model):
    layer = MorphableModel(model, dtype=torch.float64)
    c = torch.randn(2, layer.n_identity, dtype=torch.float64)
    np.testing.assert_allclose(
        layer(c).numpy(), layer(c, torch.zeros(2, layer.n_expressions, dtype=torch.float64))
    )


def test_subsets_of_modes_and_expressions(model):
    layer = MorphableModel(model, n_identity=2, expressions=["expr2", "expr0"], dtype=torch.float64)
    c = np.array([[0.5, -1.0]])
    w = np.array([[0.3, 0.7]])
    full_c = np.zeros((1, model.shape.n_components))
    full_c[:, :2] = c
    full_w = np.zeros((1, 3))
    full_w[0, 2], full_w[0, 0] = 0.3, 0.7
    np.testing.assert_allclose(
        layer(torch.tensor(c), torch.tensor(w)).numpy(), model.instance(full_c, full_w), atol=1e-10
    )


def test_landmarks_match_numpy(model):
    layer = MorphableModel(model, dtype=torch.float64)
    ident, expr = layer.zeros(3)
    v = layer(ident + 0.3, expr + 0.1)
    np.testing.assert_allclose(
        layer.landmarks(v).numpy(), model.landmarks.positions(v.numpy()), atol=1e-12
    )


def test_gradcheck_float64(model):
    layer = MorphableModel(model, dtype=torch.float64)
    c = torch.randn(2, layer.n_identity, dtype=torch.float64, requires_grad=True)
    w = torch.rand(2, layer.n_expressions, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: layer.landmarks(layer(a, b)), (c, w))


def test_buffers_only_and_moves_with_to(model):
    layer = MorphableModel(model)
    assert list(layer.parameters()) == []
    layer64 = layer.to(torch.float64)
    assert layer64.mean.dtype == torch.float64 and layer64.faces.dtype == torch.long
    assert layer64.region_mask("face").dtype == torch.bool


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(model):
    layer = MorphableModel(model, dtype=torch.float64)
    c = torch.randn(4, layer.n_identity, dtype=torch.float64)
    w = torch.rand(4, layer.n_expressions, dtype=torch.float64)
    cpu = layer(c, w)
    gpu = layer.to("cuda")(c.cuda(), w.cuda()).cpu()
    torch.testing.assert_close(cpu, gpu)


def test_shape_errors(model):
    layer = MorphableModel(model)
    with pytest.raises(ShapeMismatchError, match="identity: expected shape"):
        layer(torch.zeros(2, layer.n_identity + 1))
    with pytest.raises(ShapeMismatchError, match="expression: expected shape"):
        layer(torch.zeros(2, layer.n_identity), torch.zeros(3, layer.n_expressions))


# ----------------------------------------------------------------------------- restrict
def _restrict_ids(model) -> np.ndarray:
    """A shuffled subset of the template that keeps some faces, landmarks and regions and
    drops others: the vertices of the first 60 % of the faces, without vertex 6 (so
    landmarks touching it are dropped)."""
    ids = np.unique(model.faces[: int(0.6 * len(model.faces))])
    ids = ids[ids != model.landmarks.triangles[-1, 1]]
    perm = np.random.default_rng(0).permutation(len(ids))
    return ids[perm].astype(np.int64)


def test_restrict_equals_slicing_the_full_forward(model, dtype):
    layer = MorphableModel(model, dtype=dtype)
    ids = _restrict_ids(model)
    sub = layer.restrict(ids)
    g = torch.Generator().manual_seed(7)
    c = torch.randn(4, layer.n_identity, generator=g, dtype=torch.float64).to(dtype)
    w = torch.rand(4, layer.n_expressions, generator=g, dtype=torch.float64).to(dtype)
    got = sub(c, w)
    assert got.dtype == dtype and got.shape == (4, len(ids), 3)
    assert sub.mean.dtype == dtype and sub.mean.device == layer.mean.device
    # the same dot products over a subset of the columns: only summation order differs
    torch.testing.assert_close(got, layer(c, w)[:, ids], rtol=TOL[dtype], atol=TOL[dtype])
    torch.testing.assert_close(sub(c), layer(c)[:, ids], rtol=TOL[dtype], atol=TOL[dtype])
    np.testing.assert_array_equal(sub.vertex_ids, ids)


def test_restrict_batch_items_are_independent(model):
    sub = MorphableModel(model, dtype=torch.float64).restrict(_restrict_ids(model))
    g = torch.Generator().manual_seed(1)
    c = torch.randn(3, sub.n_identity, generator=g, dtype=torch.float64)
    w = torch.rand(3, sub.n_expressions, generator=g, dtype=torch.float64)
    batch = sub(c, w)
    for b in range(3):
        torch.testing.assert_close(batch[b:b + 1], sub(c[b:b + 1], w[b:b + 1]),
                                   rtol=0, atol=1e-12)


def test_restrict_gradients_match_the_full_layer(model):
    layer = MorphableModel(model, dtype=torch.float64)
    ids = _restrict_ids(model)
    sub = layer.restrict(ids)
    g = torch.Generator().manual_seed(2)
    weight = torch.randn(len(ids), 3, generator=g, dtype=torch.float64)
    grads = []
    for f in (lambda c, w: sub(c, w), lambda c, w: layer(c, w)[:, ids]):
        c = torch.randn(2, layer.n_identity, generator=torch.Generator().manual_seed(3),
                        dtype=torch.float64).requires_grad_()
        w = torch.zeros(2, layer.n_expressions, dtype=torch.float64).requires_grad_()
        (f(c, w) * weight).sum().backward()
        grads.append((c.grad, w.grad))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_restrict_reindexes_faces_landmarks_and_regions(model):
    layer = MorphableModel(model, dtype=torch.float64)
    ids = _restrict_ids(model)
    sub = layer.restrict(ids)
    # faces: exactly those with three kept corners, mapped back to the same triangles
    keep = np.isin(model.faces, ids).all(1)
    assert 0 < keep.sum() < len(keep)
    back = ids[sub.faces.numpy()]
    assert sorted(map(tuple, back)) == sorted(map(tuple, model.faces[keep]))
    # landmarks on the subset give the same points as on the full mesh
    lm_keep = np.isin(model.landmarks.triangles, ids).all(1)
    assert 0 < lm_keep.sum() < len(lm_keep)
    assert sub.landmark_names == tuple(
        n for n, k in zip(model.landmarks.names, lm_keep, strict=True) if k)
    c = torch.randn(2, layer.n_identity, dtype=torch.float64)
    full_lm = layer.landmarks(layer(c))[:, torch.as_tensor(np.flatnonzero(lm_keep))]
    torch.testing.assert_close(sub.landmarks(sub(c)), full_lm, rtol=0, atol=1e-10)
    if sub.landmark_names:
        assert sub.landmark_index(sub.landmark_names[:1]).tolist() == [0]
    assert sub.region_names
    for name in sub.region_names:
        np.testing.assert_array_equal(sub.region_mask(name).numpy(),
                                      layer.region_mask(name).numpy()[ids])
    # restricting twice composes
    twice = sub.restrict(np.arange(0, len(ids), 2))
    np.testing.assert_array_equal(twice.vertex_ids, ids[::2])
    torch.testing.assert_close(twice(c), layer(c)[:, ids[::2]], rtol=0, atol=1e-10)


def test_restrict_rejects_bad_ids(model):
    from headrecon import InvalidInputError

    layer = MorphableModel(model)
    V = model.n_vertices
    with pytest.raises(InvalidInputError, match=rf"vertex_ids: expected indices in \[0, {V}\)"):
        layer.restrict([0, V])
    with pytest.raises(InvalidInputError, match="indices in"):
        layer.restrict([-1, 2])
    with pytest.raises(InvalidInputError, match="unique indices, got 1 repeated"):
        layer.restrict([3, 1, 3])
    with pytest.raises(InvalidInputError, match="integer indices, got dtype float64"):
        layer.restrict(np.array([0.0, 1.0]))
    with pytest.raises(InvalidInputError, match="flatnonzero"):
        layer.restrict(np.ones(V, bool))
    with pytest.raises(ShapeMismatchError, match=r"shape \(V',\)"):
        layer.restrict(np.zeros((2, 2), np.int64))
    with pytest.raises(InvalidInputError, match="at least one"):
        layer.restrict([])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_restrict_on_cuda_stays_there(model):
    ids = _restrict_ids(model)
    layer = MorphableModel(model, dtype=torch.float64)
    sub = layer.to("cuda").restrict(torch.as_tensor(ids, device="cuda"))
    assert all(b.device.type == "cuda" for b in sub.buffers())
    c = torch.randn(2, layer.n_identity, dtype=torch.float64)
    torch.testing.assert_close(sub(c.cuda()).cpu(), layer.to("cpu")(c)[:, ids])
