"""Declared provenance: what a model *is*, as a short id that keys its artifacts.

A model's ``ModelInfo.source_id`` says where it came from, never what its floats hash to
(the float64 bytes of a computed basis change with the BLAS thread count and the CPU):

- an imported model: ``"<importer>@<importer version>:<16 hex>"``, the hex digits being
  SHA-256 over the names and SHA-256 of the source files the importer read
  (:func:`files_source_id`);
- a built or combined model: ``"<recipe>@<build version>:<16 hex>"``, SHA-256 over the
  canonical JSON of the recipe: its inputs' source ids, the method and its settings
  (:func:`recipe_source_id`).

Artifacts (:mod:`headrecon.artifacts`) are keyed by it. Standard library only.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from .artifacts import canonical_json
from .errors import InvalidInputError

__all__ = ["file_sha256", "files_source_id", "recipe_source_id", "source_id_of"]

log = logging.getLogger(__name__)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_name(what: str, name: str, version: str) -> None:
    for label, v in ((what, name), ("version", version)):
        if not isinstance(v, str) or not v or any(c in v for c in "@:\n"):
            raise InvalidInputError(f"{label}: expected a non-empty str without '@', ':', "
                                    f"got {v!r}")


def files_source_id(importer: str, version: str, files: Iterable[str | os.PathLike[str]],
                    root: str | os.PathLike[str] | None = None,
                    settings: Mapping | None = None) -> str:
    """The source id of a model imported by ``importer`` (at ``version``) from ``files``.

    Each file counts by its name (relative to ``root`` when given, else its base name: a
    copy of the same files elsewhere has the same id) and the SHA-256 of its bytes; the
    order in which they are listed does not matter. ``settings``: the importer's options
    that change the model (a scale, a number of modes), when not the defaults."""
    _check_name("importer", importer, version)
    entries = []
    for p in files:
        p = Path(p)
        name = p.relative_to(root).as_posix() if root is not None else p.name
        entries.append((name, file_sha256(p)))
    if not entries:
        raise InvalidInputError(f"{importer}: expected at least one source file, got none")
    h = hashlib.sha256()
    for name, sha in sorted(entries):
        h.update(f"{name}\0{sha}\n".encode())
    if settings:
        h.update(canonical_json(settings).encode())
    return f"{importer}@{version}:{h.hexdigest()[:16]}"


def recipe_source_id(recipe: str, version: str, settings: Mapping | None = None,
                     inputs: Sequence[str] = ()) -> str:
    """The source id of a model made by ``recipe`` (at build ``version``) from models with
    the source ids ``inputs`` (in their order) and ``settings`` (JSON values)."""
    _check_name("recipe", recipe, version)
    blob = canonical_json({"inputs": list(inputs), "settings": settings or {}})
    return f"{recipe}@{version}:{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


_warned: set[str] = set()


def source_id_of(model) -> str:
    """``model.info.source_id``; a model that declares none (built in memory by code that
    does not say what it is) gets ``"undeclared@1:<Model.digest()>"`` with a WARNING once:
    its artifacts are kept in the cache but can match nothing built on another machine."""
    sid = model.info.source_id
    if sid:
        return sid
    digest = model.digest()
    if digest not in _warned:
        _warned.add(digest)
        log.warning("model %r declares no source id; its artifacts are keyed by a digest "
                    "of its arrays (undeclared@1:%s), which another machine or thread count "
                    "may not reproduce", model.info.name, digest)
    return f"undeclared@1:{digest}"
