"""The unknowns of a fit, as one typed value.

A :class:`FitParams` holds a batch of B fits' parameters as torch tensors on one device and
dtype. It is never mutated: solver steps return new values (:meth:`FitParams.replace`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

from ..camera import axis_angle_to_matrix

__all__ = ["FitParams"]


@dataclass(frozen=True, eq=False)
class FitParams:
    """Per-image unknowns of the fit (the model frame is the world).

    Attributes:
        identity: (B, K) standard-normal identity coefficients α.
        expression: (B, E) blendshape weights w.
        axis_angle: (B, 3) rad, the rotation of ``cam_from_world`` (OpenCV camera).
        translation: (B, 3) mm, ``cam_from_world`` translation.
        log_focal: (B,) log of the focal length in pixels (square pixels, principal point
            at the image centre).
    """

    identity: torch.Tensor
    expression: torch.Tensor
    axis_angle: torch.Tensor
    translation: torch.Tensor
    log_focal: torch.Tensor

    def __post_init__(self) -> None:
        b = self.identity.shape[0]
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, torch.Tensor) or v.shape[:1] != (b,):
                raise ValueError(f"FitParams.{f.name}: expected a tensor with batch {b}, "
                                 f"got {getattr(v, 'shape', type(v).__name__)}")

    @property
    def batch(self) -> int:
        return int(self.identity.shape[0])

    @property
    def coefficients(self) -> torch.Tensor:
        """(B, K + E) identity and expression stacked (the layer's coefficient order)."""
        return torch.cat([self.identity, self.expression], 1)

    @property
    def rotation(self) -> torch.Tensor:
        """(B, 3, 3) ``cam_from_world`` rotation matrices."""
        return axis_angle_to_matrix(self.axis_angle)

    @property
    def focal(self) -> torch.Tensor:
        """(B,) focal lengths, pixels."""
        return torch.exp(self.log_focal)

    def replace(self, **changes: torch.Tensor) -> FitParams:
        return replace(self, **changes)

    def with_coefficients(self, theta: torch.Tensor) -> FitParams:
        """A copy with identity/expression taken from stacked coefficients (B, K + E)."""
        k = self.identity.shape[1]
        return replace(self, identity=theta[:, :k], expression=theta[:, k:])

    def detach(self) -> FitParams:
        return FitParams(**{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def to(self, dtype: torch.dtype) -> FitParams:
        return FitParams(**{f.name: getattr(self, f.name).to(dtype) for f in fields(self)})

    def select(self, index: int) -> FitParams:
        """The ``index``-th fit as a batch of one."""
        return FitParams(**{f.name: getattr(self, f.name)[index:index + 1]
                            for f in fields(self)})
