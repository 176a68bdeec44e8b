"""The torch 3DMM layer: identity (CFHM) basis plus expression blendshapes.

``vertices = mean + B_id · c_id + B_exp · w_exp``   (paper Eq. 2 with blendshapes added)

``B_id = U · diag(sqrt(lambda))`` so identity coefficients are standard normal; ``B_exp``
holds the expression offsets, so expression coefficients are blendshape weights. The two
bases are stacked into one ``(K + E, 3V)`` buffer and evaluated with a single ``addmm``;
the module holds buffers only, so ``.to(device, dtype)`` moves everything and the forward
is stateless (batch size comes from the inputs).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .errors import InvalidInputError, ShapeMismatchError
from .landmarks import LandmarkSet
from .model import Model

__all__ = ["MorphableModel"]


class MorphableModel(nn.Module):
    """Differentiable evaluation of a :class:`~headrecon.model.Model`.

    Args:
        model: the model data.
        n_identity: use the first ``n_identity`` identity modes (default all).
        expressions: names of the expressions to include, in this order (default all;
            ``()`` for none).
        dtype: float32 (default) or float64.

    Attributes:
        model: the model data (of the whole template, also for a :meth:`restrict` ed
            layer).
        vertex_ids: (V,) int64, the template vertex of each of this layer's vertices
            (``arange(V)`` unless restricted).
        landmark_set: the landmarks on this layer's vertices.

    Example:
        >>> import torch, headrecon
        >>> model = headrecon.io.load_model("head.npz")            # doctest: +SKIP
        >>> layer = headrecon.MorphableModel(model)                 # doctest: +SKIP
        >>> ident, expr = layer.zeros(batch=4)                      # doctest: +SKIP
        >>> layer(ident, expr).shape  # (B, V, 3)                   # doctest: +SKIP
    """

    mean: torch.Tensor
    basis_t: torch.Tensor
    faces: torch.Tensor
    landmark_triangles: torch.Tensor
    landmark_weights: torch.Tensor

    def __init__(
        self,
        model: Model,
        *,
        n_identity: int | None = None,
        expressions: Sequence[str] | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        shape = model.shape
        k = shape.n_components if n_identity is None else int(n_identity)
        if not 0 <= k <= shape.n_components:
            raise InvalidInputError(f"n_identity: expected 0..{shape.n_components}, got {k}")
        if expressions is None:
            blend = model.expressions
        elif len(expressions) == 0:
            blend = None
        else:
            if model.expressions is None:
                raise InvalidInputError("expressions: this model has none")
            blend = model.expressions.subset(expressions)
        rows = [(shape.basis[:, :k] * shape.std[None, :k]).T]
        if blend is not None:
            rows.append(blend.offsets.reshape(blend.n_expressions, -1))
        basis_t = np.concatenate(rows, axis=0) if rows else np.zeros((0, 3 * shape.n_vertices))

        self.model = model
        self.n_identity = k
        self.expression_names: tuple[str, ...] = () if blend is None else blend.names
        self.n_expressions = len(self.expression_names)

        def t(arr: np.ndarray, as_dtype: torch.dtype) -> torch.Tensor:
            return torch.tensor(np.array(arr), dtype=as_dtype)

        masks = {}
        for name, ids in model.regions.items():
            mask = np.zeros(shape.n_vertices, dtype=bool)
            mask[ids] = True
            masks[name] = t(mask, torch.bool)
        self._set_geometry(
            np.arange(shape.n_vertices), t(shape.mean.reshape(-1), dtype), t(basis_t, dtype),
            t(shape.faces, torch.long), model.landmarks, masks)

    def _set_geometry(self, vertex_ids: np.ndarray, mean: torch.Tensor, basis_t: torch.Tensor,
                      faces: torch.Tensor, landmarks: LandmarkSet,
                      masks: dict[str, torch.Tensor]) -> None:
        """Register the buffers of a layer over ``vertex_ids`` of ``self.model``'s template."""
        ids = np.array(vertex_ids, dtype=np.int64)
        ids.setflags(write=False)
        self.vertex_ids = ids
        self.n_vertices = len(ids)
        self.landmark_set = landmarks
        self.landmark_names = landmarks.names
        self.region_names = tuple(masks)
        dev, dt = mean.device, mean.dtype
        self.register_buffer("mean", mean)
        self.register_buffer("basis_t", basis_t)
        self.register_buffer("faces", faces)
        self.register_buffer("landmark_triangles", torch.as_tensor(
            np.array(landmarks.triangles), dtype=torch.long, device=dev))
        self.register_buffer("landmark_weights", torch.as_tensor(
            np.array(landmarks.weights), dtype=dt, device=dev))
        for name, mask in masks.items():
            self.register_buffer(f"region_{name}", mask)

    # ------------------------------------------------------------------ new layers
    def restrict(self, vertex_ids: object) -> MorphableModel:
        """The same layer over a subset of its vertices (a view of the same model, unlike
        :meth:`Model.marginal`, which re-orthonormalises and changes the coefficients).

        ``restrict(ids)(identity, expression)`` equals ``self(identity, expression)[:, ids]``
        for every batch, with the same coefficients and gradients: the mean and the basis
        columns of those vertices, evaluated by the same forward. Vertex ``i`` of the new
        layer is ``vertex_ids[i]`` of this one (``vertex_ids`` of the result maps it to the
        model's template). Faces are those whose three corners are kept, re-indexed;
        landmarks whose triangles lie in the subset are kept (the others dropped); region
        masks are re-indexed (regions left empty are dropped). Device and dtype stay.

        Args:
            vertex_ids: (V',) unique integer vertex indices into this layer, in ``[0, V)``.

        Returns:
            a :class:`MorphableModel` with ``n_vertices == V'``.
        """
        ids = self._check_vertex_ids(vertex_ids)
        dev = self.mean.device
        idx = torch.as_tensor(ids, device=dev)
        cols = (3 * idx[:, None] + torch.arange(3, device=dev)).reshape(-1)
        lookup = np.full(self.n_vertices, -1, dtype=np.int64)
        lookup[ids] = np.arange(len(ids))
        lookup_t = torch.as_tensor(lookup, device=dev)
        faces = lookup_t[self.faces]
        faces = faces[(faces >= 0).all(1)]
        masks = {}
        for name in self.region_names:
            m = self.region_mask(name)[idx]
            if bool(m.any()):
                masks[name] = m
        new = MorphableModel.__new__(MorphableModel)
        nn.Module.__init__(new)
        new.model = self.model
        new.n_identity = self.n_identity
        new.expression_names = self.expression_names
        new.n_expressions = self.n_expressions
        new._set_geometry(self.vertex_ids[ids], self.mean[cols], self.basis_t[:, cols],
                          faces, self.landmark_set.remap(lookup), masks)
        return new

    def _check_vertex_ids(self, vertex_ids: object) -> np.ndarray:
        if isinstance(vertex_ids, torch.Tensor):
            vertex_ids = vertex_ids.detach().cpu().numpy()
        ids = np.asarray(vertex_ids)
        if ids.dtype == bool or not (np.issubdtype(ids.dtype, np.integer) or ids.size == 0):
            raise InvalidInputError(
                f"vertex_ids: expected integer indices, got dtype {ids.dtype}"
                + (" (pass np.flatnonzero(mask) for a mask)" if ids.dtype == bool else ""))
        if ids.ndim != 1:
            raise ShapeMismatchError(f"vertex_ids: expected shape (V',), got {ids.shape}")
        if ids.size == 0:
            raise InvalidInputError("vertex_ids: expected at least one vertex, got none")
        lo, hi = int(ids.min()), int(ids.max())
        if lo < 0 or hi >= self.n_vertices:
            raise InvalidInputError(
                f"vertex_ids: expected indices in [0, {self.n_vertices}), got range [{lo}, {hi}]")
        uniq, counts = np.unique(ids, return_counts=True)
        if len(uniq) != len(ids):
            dup = uniq[counts > 1]
            raise InvalidInputError(
                f"vertex_ids: expected unique indices, got {len(dup)} repeated "
                f"(e.g. {int(dup[0])})")
        return ids.astype(np.int64)

    # ------------------------------------------------------------------ forward
    def forward(
        self, identity: torch.Tensor, expression: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Vertices for a batch of coefficients.

        Args:
            identity: (B, K) standard-normal identity coefficients.
            expression: (B, E) blendshape weights, or ``None`` for neutral.

        Returns:
            (B, V, 3) vertices, mm, model frame.
        """
        if identity.ndim != 2 or identity.shape[1] != self.n_identity:
            raise ShapeMismatchError(
                f"identity: expected shape (B, {self.n_identity}), got {tuple(identity.shape)}"
            )
        b = identity.shape[0]
        if expression is None or self.n_expressions == 0:
            if expression is not None and expression.shape[-1] != 0:
                raise ShapeMismatchError(
                    f"expression: expected shape (B, 0), got {tuple(expression.shape)}"
                )
            coeffs, basis = identity, self.basis_t[: self.n_identity]
        else:
            if expression.shape != (b, self.n_expressions):
                raise ShapeMismatchError(
                    f"expression: expected shape ({b}, {self.n_expressions}), "
                    f"got {tuple(expression.shape)}"
                )
            coeffs, basis = torch.cat([identity, expression], dim=1), self.basis_t
        # (B, 3V) = mean[None] + coeffs (B, K+E) @ basis_t (K+E, 3V)
        flat = torch.addmm(self.mean.unsqueeze(0).expand(b, -1), coeffs, basis)
        return flat.view(b, self.n_vertices, 3)

    # ------------------------------------------------------------------ helpers
    def landmarks(self, vertices: torch.Tensor) -> torch.Tensor:
        """Landmark positions (B, L, 3) on vertices (B, V, 3)."""
        tri = vertices[:, self.landmark_triangles]  # (B, L, 3, 3): landmark, corner, xyz
        return torch.einsum("blkd,lk->bld", tri, self.landmark_weights)

    def landmark_index(self, names: Sequence[str]) -> torch.Tensor:
        """(L',) long indices of ``names`` into :meth:`landmarks`' output."""
        idx = [self.landmark_set.index(n) for n in names]
        return torch.as_tensor(idx, dtype=torch.long, device=self.mean.device)

    def region_mask(self, name: str) -> torch.Tensor:
        """(V,) bool mask of a region."""
        if name not in self.region_names:
            raise InvalidInputError(
                f"region {name!r}: not defined (have {', '.join(self.region_names) or 'none'})"
            )
        return getattr(self, f"region_{name}")

    def zeros(self, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero identity (B, K) and expression (B, E) tensors on this layer's device/dtype."""
        kw = {"device": self.mean.device, "dtype": self.mean.dtype}
        return torch.zeros(batch, self.n_identity, **kw), torch.zeros(
            batch, self.n_expressions, **kw
        )

    def extra_repr(self) -> str:
        return (
            f"vertices={self.n_vertices}, identity={self.n_identity}, "
            f"expressions={self.n_expressions}, landmarks={len(self.landmark_names)}"
        )
