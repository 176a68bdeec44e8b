"""Which model points a fit touches, built once per fit.

A fit of a dense model needs only a few hundred of its vertices during the steps: the
landmarks' triangles, the jaw-contour candidates and, for the photometric term, its
samples and their one-ring. :class:`FitProblem` collects them and evaluates the model
through :meth:`MorphableModel.restrict` (the same rows of the layer, one code path), and
gives the solver the landmarks' linear systems ``X(θ) = m + A θ``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import InvalidInputError
from ..landmarks import LandmarkSet
from ..morphable import MorphableModel
from .config import FitConfig
from .contour import ContourLines, contour_lines

__all__ = ["FitProblem", "PointSystem", "LandmarkSystems"]


class PointSystem:
    """Points linear in the coefficients: ``X(θ) = mean + basis θ``.

    Attributes:
        mean: (N, 3) mm, model frame. basis: (N, 3, P) ``∂X/∂θ``.
    """

    def __init__(self, mean: torch.Tensor, basis: torch.Tensor) -> None:
        self.mean, self.basis = mean, basis

    def __call__(self, theta: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) for coefficients (B, P)."""
        return self.mean + torch.einsum("ndp,bp->bnd", self.basis, theta)

    def to(self, dtype: torch.dtype) -> PointSystem:
        return PointSystem(self.mean.to(dtype), self.basis.to(dtype))


@dataclass(frozen=True, eq=False)
class LandmarkSystems:
    """What the landmark solver needs of a problem, in one dtype.

    Attributes:
        landmarks: the fixed landmarks' :class:`PointSystem` (L points).
        candidates: the jaw-contour candidates' (C points, lines concatenated).
        line_index: (C,) long, the contour line of each candidate. n_lines: J.
        contour_side: (J,) ±1, the side of the face of each line.
        corners: the fixed landmarks' triangle corners (3 L points, corner-major per
            landmark), for the surface normal at each landmark.
    """

    landmarks: PointSystem
    candidates: PointSystem
    line_index: torch.Tensor
    n_lines: int
    contour_side: torch.Tensor
    corners: PointSystem | None = None

    def to(self, dtype: torch.dtype) -> LandmarkSystems:
        return LandmarkSystems(self.landmarks.to(dtype), self.candidates.to(dtype),
                               self.line_index, self.n_lines, self.contour_side.to(dtype),
                               None if self.corners is None else self.corners.to(dtype))

    def landmark_normals(self, theta: torch.Tensor) -> torch.Tensor:
        """(B, L, 3) unit normals (model frame) of the fixed landmarks' triangles; zero for
        a landmark on a vertex (a degenerate triangle: no normal of its own)."""
        c = self.corners(theta).unflatten(1, (-1, 3))  # (B, L, 3 corners, 3)
        n = torch.linalg.cross(c[:, :, 1] - c[:, :, 0], c[:, :, 2] - c[:, :, 0], dim=-1)
        norm = n.norm(dim=-1, keepdim=True)
        return torch.where(norm > 1e-9, n / norm.clamp(min=1e-12), torch.zeros_like(n))


class FitProblem:
    """Index sets of one fit (landmark scheme ``names``) and the restricted layer.

    Args:
        layer: the model's layer.
        names: the targets' landmark names.
        config: the fit's configuration (contour, photometric samples).
        extra_landmarks: landmark definitions beyond the model's own (e.g. a dense map's
            ``mp000``-style points); a name in both uses the extra definition.
        with_photo: collect photometric samples.
    """

    def __init__(self, layer: MorphableModel, names: tuple[str, ...], config: FitConfig, *,
                 extra_landmarks: LandmarkSet | None = None, with_photo: bool = False) -> None:
        model = layer.model
        dev, dt = layer.mean.device, layer.mean.dtype
        defs = model.landmarks
        if extra_landmarks is not None and len(extra_landmarks):
            own = [n for n in defs.names if n not in set(extra_landmarks.names)]
            defs = defs.subset(own).merge(extra_landmarks)
        known = set(defs.names)
        contour: ContourLines | None = None
        if config.use_contour:
            try:
                contour = contour_lines(model, reach_mm=config.contour_reach_mm)
            except InvalidInputError:
                contour = None
        dyn = [] if contour is None else [n for n in contour.names if n in names]
        fixed = [n for n in names if n in known and n not in dyn]
        if len(fixed) < 4:
            raise InvalidInputError(
                f"landmarks: expected at least 4 names shared with the model's landmarks, "
                f"got {len(fixed)} ({', '.join(fixed[:6]) or 'none'}; model has "
                f"{', '.join(defs.names[:6])}...)")
        self.fixed_names = tuple(fixed)
        self.contour_names = tuple(dyn)
        self.fixed_target_idx = torch.as_tensor([names.index(n) for n in fixed], device=dev)
        self.contour_target_idx = torch.as_tensor([names.index(n) for n in dyn],
                                                  dtype=torch.long, device=dev)
        lms = defs.subset(fixed)
        pieces = [lms.triangles.ravel()]
        if dyn:
            keep = [contour.names.index(n) for n in dyn]
            lines = [contour.lines[k] for k in keep]
            self.contour_side = torch.as_tensor(contour.side[keep], dtype=dt, device=dev)
            cand = np.concatenate(lines)
            line_index = np.concatenate([np.full(len(x), j) for j, x in enumerate(lines)])
            pieces.append(cand)
        else:
            cand = np.zeros(0, np.int64)
            line_index = np.zeros(0, np.int64)
            self.contour_side = torch.zeros(0, dtype=dt, device=dev)
        self.n_lines = len(dyn)
        faces = model.faces
        samples = np.zeros(0, np.int64)
        sample_faces = np.zeros((0, 3), np.int64)
        if with_photo and config.photometric_weight > 0 and config.photometric_samples > 0 \
                and config.iterations > 0:
            region = config.photometric_region
            pool = (model.regions[region] if region is not None and region in model.regions
                    else np.arange(model.n_vertices))
            on_face = np.zeros(model.n_vertices, bool)
            on_face[faces.ravel()] = True
            pool = pool[on_face[pool]]
            g = torch.Generator().manual_seed(int(config.seed))
            n = min(int(config.photometric_samples), len(pool))
            samples = np.sort(pool[torch.randperm(len(pool), generator=g)[:n].numpy()])
            mark = np.zeros(model.n_vertices, bool)
            mark[samples] = True
            sample_faces = faces[mark[faces].any(1)]
            pieces += [samples, sample_faces.ravel()]
        used = np.unique(np.concatenate(pieces))
        lookup = np.full(model.n_vertices, -1, np.int64)
        lookup[used] = np.arange(len(used))
        self.layer = layer
        self.sub = layer.restrict(used)  # (U,) vertices, the same rows of the layer
        self.used = torch.as_tensor(used, device=dev)  # (U,) their ids in the layer
        self.n_used = len(used)
        long = lambda a: torch.as_tensor(a, dtype=torch.long, device=dev)  # noqa: E731
        self.lm_tri = long(lookup[lms.triangles])
        self.lm_w = torch.as_tensor(np.array(lms.weights), dtype=dt, device=dev)
        self.cand = long(lookup[cand])
        self.cand_vertex = long(cand)
        self.line_index = long(line_index)
        self.samples = long(lookup[samples])
        self.sample_faces = long(lookup[sample_faces].reshape(-1, 3))
        self.n_samples = len(samples)
        P = self.sub.basis_t.shape[0]
        mean = self.sub.mean.view(-1, 3)
        basis = self.sub.basis_t.view(P, -1, 3).permute(1, 2, 0)  # (U, 3, P)
        self.landmarks = PointSystem(torch.einsum("lkd,lk->ld", mean[self.lm_tri], self.lm_w),
                                     torch.einsum("lkdp,lk->ldp", basis[self.lm_tri],
                                                  self.lm_w))
        self.candidates = PointSystem(mean[self.cand], basis[self.cand])
        self.corners = PointSystem(mean[self.lm_tri].reshape(-1, 3),
                                   basis[self.lm_tri].reshape(-1, 3, P))

    def systems(self, dtype: torch.dtype) -> LandmarkSystems:
        """The landmark and contour systems in ``dtype``."""
        return LandmarkSystems(self.landmarks, self.candidates, self.line_index,
                               self.n_lines, self.contour_side, self.corners).to(dtype)

    def vertices(self, theta: torch.Tensor) -> torch.Tensor:
        """(B, U, 3) the used vertices for stacked coefficients (B, K + E)."""
        k = self.sub.n_identity
        return self.sub(theta[:, :k], theta[:, k:] if self.sub.n_expressions else None)

    def landmark_points(self, verts_u: torch.Tensor) -> torch.Tensor:
        """(B, L, 3) the fixed landmarks on used vertices (B, U, 3)."""
        return torch.einsum("blkd,lk->bld", verts_u[:, self.lm_tri], self.lm_w)
