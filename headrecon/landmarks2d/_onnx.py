"""Lazily created onnxruntime sessions (one per model file and thread count)."""

from __future__ import annotations

import threading
from pathlib import Path

from ..errors import DependencyError, FileFormatError, InvalidInputError

_SESSIONS: dict[tuple[str, int, str], object] = {}
_LOCK = threading.Lock()
# Process-wide defaults set by configure(): threads for sessions asked with threads=0
# (0: onnxruntime's own default), and the device whose provider sessions use.
_DEFAULTS = {"threads": 0, "device": "cpu"}


def configure(*, threads: int | None = None, device: str | None = None) -> None:
    """Set this process's defaults for new sessions: intra-op ``threads`` where a caller
    asks for 0, and ``device`` (``"cpu"`` or ``"cuda"``: the CUDA provider first when
    onnxruntime-gpu offers it, the CPU provider otherwise)."""
    if threads is not None:
        _DEFAULTS["threads"] = int(threads)
    if device is not None:
        if str(device).split(":")[0] not in ("cpu", "cuda"):
            raise InvalidInputError(f"device: expected 'cpu' or 'cuda', got {device!r}")
        _DEFAULTS["device"] = str(device).split(":")[0]


def providers_in_use() -> list[str]:
    """The onnxruntime execution providers of this process's sessions so far, sorted
    (e.g. ``["CPUExecutionProvider", "CUDAExecutionProvider"]``; ``[]`` before any)."""
    with _LOCK:
        sessions = list(_SESSIONS.values())
    return sorted({p for s in sessions for p in s.get_providers()})


def _providers(ort) -> list[str]:
    if _DEFAULTS["device"] == "cuda" and "CUDAExecutionProvider" in \
            ort.get_available_providers():
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


def session(path: Path, threads: int = 0):
    """An ``onnxruntime.InferenceSession`` for ``path`` (cached) on the provider of the
    device set by :func:`configure` (CPU by default)."""
    threads = int(threads) or int(_DEFAULTS["threads"])
    key = (str(path), threads, str(_DEFAULTS["device"]))
    with _LOCK:
        if key in _SESSIONS:
            return _SESSIONS[key]
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise DependencyError("the ONNX networks need onnxruntime: pip install onnxruntime") \
                from exc
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            sess = ort.InferenceSession(str(path), sess_options=opts,
                                        providers=_providers(ort))
        except Exception as exc:  # onnxruntime raises its own exception types
            raise FileFormatError(path, f"expected an ONNX model onnxruntime can load: {exc}") \
                from exc
        _SESSIONS[key] = sess
        return sess
