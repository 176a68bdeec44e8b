"""JSON text of results: dataclasses, numpy arrays and scalars, paths (what the commands
and benchmarks write beside their outputs)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

__all__ = ["dump_json", "to_jsonable"]


def to_jsonable(obj: object) -> object:
    """Dataclasses, numpy arrays/scalars and paths to JSON-friendly values (dicts, lists,
    numbers, strings), recursively; anything else is returned as it is."""
    import numpy as np

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dump_json(obj: object) -> str:
    """``obj`` as indented JSON text (:func:`to_jsonable` first; keys in their order).

    Example::

        atomic_write_text(out / "report.json", dump_json(report) + "\\n")
    """
    return json.dumps(to_jsonable(obj), indent=2, sort_keys=False)
