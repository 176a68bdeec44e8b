"""Domain errors.

Every error raised on purpose by headrecon derives from :class:`HeadreconError`, so a
caller can catch one type. Messages name the input and the problem in the form
"expected X, got Y".
"""

from __future__ import annotations

import os

__all__ = [
    "HeadreconError",
    "InvalidInputError",
    "FileFormatError",
    "ShapeMismatchError",
    "TopologyError",
    "NonFiniteError",
    "ModelNotFoundError",
    "DependencyError",
    "MissingArtifactError",
]


class HeadreconError(Exception):
    """Base class of all headrecon errors."""


class InvalidInputError(HeadreconError, ValueError):
    """An argument has the wrong type, shape, dtype or value."""


class ShapeMismatchError(InvalidInputError):
    """Arrays whose shapes must agree do not."""


class TopologyError(InvalidInputError):
    """A mesh has a different vertex count or face list than the model expects."""


class NonFiniteError(InvalidInputError):
    """An array holds NaN or infinite values."""


class FileFormatError(HeadreconError, ValueError):
    """A file is not what it claims to be (truncated, corrupt, wrong layout).

    Attributes:
        path: the offending file.
        problem: what is wrong with it.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ModelNotFoundError(HeadreconError, FileNotFoundError):
    """A model name or path could not be resolved."""


class DependencyError(HeadreconError, ImportError):
    """An optional dependency (OpenGL, onnxruntime, ...) is missing or unusable."""


class MissingArtifactError(HeadreconError):
    """Something built once per model (a refined dense map, a noise calibration) is not
    there, and the caller did not opt in to working without it. Raised before any work;
    the message names the command that builds it and the opt-in.

    Attributes:
        kind: the artifact kind (``"dense-map"``, ``"noise"``).
        command: the command that builds it (``headrecon models calibrate MODEL``).
    """

    def __init__(self, message: str, *, kind: str, command: str) -> None:
        self.kind = kind
        self.command = command
        super().__init__(message)
