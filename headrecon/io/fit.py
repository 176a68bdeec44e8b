"""FIT.json: a fit's result on disk (a leaf; the core's :meth:`FitResult.to_dict` /
:meth:`FitResult.from_dict` define the content).

The file is one JSON object: the versioned result (``format_version``, ``kind``,
``state``, ``initial``, ``cameras``, landmarks, ``config``) plus, for a single image,
convenience keys that other tools and ``headrecon ears --fit`` read without headrecon's
classes (``identity``, ``expression`` by name, ``camera``, ``focal_px``, ``losses``, ...).
Written atomically.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import FileFormatError, HeadreconError
from ..model import Model
from .atomic import atomic_write_text

__all__ = ["write_fit_json", "read_fit_json", "read_fit_document"]


def write_fit_json(path: str | os.PathLike[str], result, *, index: int | None = 0,
                   extra: dict | None = None) -> Path:
    """Write ``result`` (a :class:`headrecon.fitting.FitResult`) to ``path``.

    Args:
        index: add the convenience keys of this image (None: none; a batch's result is
            written whole either way).
        extra: more top-level keys (e.g. ``image``, ``model``, ``detector``); they may
            not replace the result's own keys.
    """
    doc = result.to_dict()
    if index is not None:
        conv = result.parameters(index)
        conv["landmark_rmse_px"] = float(result.landmark_rmse_px()[index])
        conv["units"] = "mm; model frame; camera OpenCV (cam_from_world)"
        doc = {**conv, **doc}
    for k, v in (extra or {}).items():
        if k in doc and k not in ("image", "model"):
            raise ValueError(f"extra: key {k!r} is part of the result")
        doc[k] = v
    p = Path(path)
    atomic_write_text(p, json.dumps(doc, indent=1) + "\n")
    return p


def read_fit_document(path: str | os.PathLike[str]) -> dict:
    """The JSON object in a FIT.json, unparsed beyond JSON.

    Raises:
        FileFormatError: missing, not JSON, or not a JSON object (names the file).
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileFormatError(p, "no such FIT.json") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(p, f"expected JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise FileFormatError(p, f"expected a JSON object, got {type(doc).__name__}")
    return doc


def read_fit_json(path: str | os.PathLike[str], model: Model):
    """The :class:`headrecon.fitting.FitResult` in a FIT.json, its vertices evaluated
    with ``model`` (the fitted model).

    Raises:
        FileFormatError: not JSON, not a headrecon fit, another format version, or a
            model that does not match (the message names the file).
    """
    from ..fitting import FitResult

    p = Path(path)
    doc = read_fit_document(p)
    try:
        return FitResult.from_dict(doc, model)
    except HeadreconError as exc:
        raise FileFormatError(p, str(exc)) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise FileFormatError(p, f"expected a headrecon fit ({type(exc).__name__}: {exc})"
                              ) from None
