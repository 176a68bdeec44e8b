"""The starting point of a fit: the head pose from the landmarks (SQPnP).

The mean shape's landmarks (at the lower expression bound, i.e. neutral) and the detected
2D points give the pose by OpenCV's SQPnP (Terzakis & Lourakis, ECCV 2020;
:func:`headrecon.camera.solve_pnp`) at the prior focal length; identity and expression
start at the prior's mode. The second-order solver (:mod:`.solver`) takes it from there.
"""

from __future__ import annotations

import torch

from ..camera import intrinsics, matrix_to_axis_angle, solve_pnp
from ..errors import InvalidInputError
from .params import FitParams
from .problem import LandmarkSystems
from .solver import LandmarkData

__all__ = ["initial_params"]


def initial_params(sys: LandmarkSystems, data: LandmarkData, n_identity: int) -> FitParams:
    """PnP pose of the mean shape for every fit; θ at the prior mode (clipped to the box).

    Args:
        sys: the landmark systems (only the fixed landmarks are used).
        data: targets (``y_fixed``), principal points and the prior focal length.
        n_identity: K (the rest of θ is expression weights).

    Raises:
        InvalidInputError: PnP fails or puts the face behind the camera (names the fit).
    """
    dev, dt = data.y_fixed.device, data.y_fixed.dtype
    B = data.y_fixed.shape[0]
    P = data.prior_precision.shape[0]
    theta = torch.zeros(B, P, dtype=dt, device=dev)
    theta = torch.minimum(torch.maximum(theta, data.lo.to(dt)), data.hi.to(dt))
    X0 = sys.landmarks.to(dt)(theta)  # (B, L, 3)
    K = intrinsics(torch.exp(data.log_f0), data.principal)
    rs, ts = [], []
    for b in range(B):
        pnp = solve_pnp(X0[b].double().cpu().numpy(), data.y_fixed[b].double().cpu().numpy(),
                        K[b].double().cpu().numpy())
        if not pnp.success:
            raise InvalidInputError(f"targets[{b}]: PnP failed on the landmarks "
                                    "(degenerate or inconsistent points)")
        if float(pnp.t[2]) <= 0:
            raise InvalidInputError(f"targets[{b}]: PnP put the face behind the camera")
        rs.append(torch.as_tensor(pnp.R, dtype=dt, device=dev))
        ts.append(torch.as_tensor(pnp.t, dtype=dt, device=dev))
    return FitParams(identity=theta[:, :n_identity], expression=theta[:, n_identity:],
                     axis_angle=matrix_to_axis_angle(torch.stack(rs)),
                     translation=torch.stack(ts), log_focal=data.log_f0.clone())
