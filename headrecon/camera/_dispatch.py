"""numpy <-> torch dispatch for the camera package's pure torch functions (internal)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch


def dispatch(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Let a torch function accept numpy arrays: numpy in (float64) gives numpy out.

    With at least one tensor among the positional arguments, the others are converted to
    its dtype and device and the result stays a tensor. With none, every array-like
    argument becomes a float64 tensor and the result (a tensor, a tuple or a named tuple
    of tensors) comes back as numpy. ``None`` and strings pass through unchanged.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if any(isinstance(a, torch.Tensor) for a in args):
            ref = next(a for a in args if isinstance(a, torch.Tensor))
            conv = [
                a if isinstance(a, torch.Tensor) or a is None or isinstance(a, str)
                else torch.as_tensor(np.array(a), dtype=ref.dtype, device=ref.device)
                for a in args
            ]
            return fn(*conv, **kwargs)
        conv = [
            a if a is None or isinstance(a, str)
            else torch.from_numpy(np.array(a, dtype=np.float64))
            for a in args
        ]
        out = fn(*conv, **kwargs)
        if isinstance(out, tuple):
            return type(out)(*(o.numpy() for o in out)) if hasattr(out, "_fields") else tuple(
                o.numpy() for o in out
            )
        return out.numpy()

    return wrapper
