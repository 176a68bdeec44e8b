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
        self.vertex_ids: np.ndarray | None = None  # set on a restricted layer
        self._landmark_set = model.landmarks
        self.n_identity = k
        self.expression_names: tuple[str, ...] = () if blend is None else blend.names
        self.n_expressions = len(self.expression_names)
        self.n_vertices = shape.n_vertices
        self.landmark_names = model.landmarks.names
        self.region_names = tuple(model.regions)

        def buf(name: str, arr: np.ndarray, as_dtype: torch.dtype) -> None:
            self.register_buffer(name, torch.tensor(np.array(arr), dtype=as_dtype))

        buf("mean", shape.mean.reshape(-1), dtype)
        buf("basis_t", basis_t, dtype)
        buf("faces", shape.faces, torch.long)
        buf("landmark_triangles", model.landmarks.triangles, torch.long)
        buf("landmark_weights", model.landmarks.weights, dtype)
        for name, ids in model.regions.items():
            mask = np.zeros(shape.n_vertices, dtype=bool)
            mask[ids] = True
            buf(f"region_{name}", mask, torch.bool)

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
        idx = [self._landmark_set.index(n) for n in names]
        return torch.as_tensor(idx, dtype=torch.long, device=self.mean.device)

    def region_mask(self, name: str) -> torch.Tensor:
        """(V,) bool mask of a region."""
        if name not in self.region_names:
            raise InvalidInputError(
                f"region {name!r}: not defined (have {', '.join(self.region_names) or 'none'})"
            )
        return getattr(self, f"region_{name}")

    def restrict(self, vertex_ids: Sequence[int] | np.ndarray | torch.Tensor) -> MorphableModel:
        """The layer over a vertex subset: same coefficients, ``V' = len(vertex_ids)``.

        ``restrict(ids)(α, w)`` equals ``self(α, w)[:, ids]`` (the same rows of the mean and
        the basis, not a re-orthonormalised marginal as :meth:`Model.marginal`); faces whose
        three corners are kept, landmarks whose triangle lies in the subset and regions
        are re-indexed to it. Same device and dtype; ``model`` stays the full model and
        ``vertex_ids`` says which of its vertices the layer evaluates.

        Args:
            vertex_ids: (V',) distinct vertex ids of this layer.
        """
        ids = np.asarray(vertex_ids.detach().cpu() if isinstance(vertex_ids, torch.Tensor)
                         else vertex_ids)
        if ids.ndim != 1 or not (np.issubdtype(ids.dtype, np.integer) or ids.size == 0):
            raise InvalidInputError(
                f"vertex_ids: expected a 1-D array of integers, got {ids.dtype} {ids.shape}")
        ids = ids.astype(np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_vertices):
            raise InvalidInputError(f"vertex_ids: expected ids in 0..{self.n_vertices - 1}, "
                                    f"got {ids.min()}..{ids.max()}")
        if len(np.unique(ids)) != len(ids):
            raise InvalidInputError("vertex_ids: expected distinct ids, got repeats")
        lookup = np.full(self.n_vertices, -1, np.int64)
        lookup[ids] = np.arange(len(ids))
        dev = self.mean.device
        idx = torch.as_tensor(ids, device=dev)
        p = self.basis_t.shape[0]
        new = MorphableModel.__new__(MorphableModel)
        nn.Module.__init__(new)
        new.model = self.model
        base = self.vertex_ids
        new.vertex_ids = ids if base is None else base[ids]
        new.n_identity = self.n_identity
        new.expression_names = self.expression_names
        new.n_expressions = self.n_expressions
        new.n_vertices = len(ids)
        lms = self._landmark_set.remap(lookup)
        new._landmark_set = lms
        new.landmark_names = lms.names
        faces = lookup[self.faces.cpu().numpy()]
        faces = faces[(faces >= 0).all(1)]
        new.register_buffer("mean", self.mean.view(-1, 3)[idx].reshape(-1).clone())
        new.register_buffer("basis_t", self.basis_t.view(p, -1, 3)[:, idx].reshape(p, -1)
                            .clone())
        new.register_buffer("faces", torch.as_tensor(faces, device=dev))
        new.register_buffer("landmark_triangles",
                            torch.as_tensor(np.array(lms.triangles), device=dev))
        new.register_buffer("landmark_weights", torch.as_tensor(
            np.array(lms.weights), dtype=self.mean.dtype, device=dev))
        names = []
        for name in self.region_names:
            mask = getattr(self, f"region_{name}")[idx]
            if bool(mask.any()):
                new.register_buffer(f"region_{name}", mask.clone())
                names.append(name)
        new.region_names = tuple(names)
        return new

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
