"""One store for everything built for a model: dense maps, regressors, noise calibrations.

An artifact is found by what the model *declares* it is (``ModelInfo.source_id``: the
importer, its version and the SHA-256 of the source files, or a built model's recipe),
never by hashing computed floats, which differ with the BLAS thread count and the CPU.
Every artifact is keyed by ``(kind, source id, resolved settings)``::

    key = sha256(canonical JSON of {"kind", "source_id", "settings"})[:16]

and lives at ``<root>/<kind>/<key><suffix>`` with a JSON record beside it
(``<key>.json``: kind, source id, settings, the payload's SHA-256 and size, when and by
which headrecon version it was made). The records are the manifest
(:meth:`ArtifactStore.records`).

Two roots are read: the writable one (``<cache dir>/artifacts``, :func:`headrecon.cache.
cache_dir`) and, read-only, the artifacts shipped with the package
(``headrecon/data/artifacts``). A payload whose SHA-256 differs from its record (a torn or
edited file) is treated as missing, with a WARNING naming the file.

Building is safe across processes (:meth:`ArtifactStore.build_once`): an exclusive
``fcntl.flock`` on ``<key>.lock`` serialises the builders of one key; the one that gets
the lock second finds the first one's artifact and reuses it. The payload is written to a
temporary file in the same folder, fsynced, checked, and only then renamed into place
(``os.replace`` is atomic on POSIX), so a build killed at any point leaves no file a reader
would take (its temporary file is removed by the next build of that key).

This module needs only the standard library (numpy is not imported).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import enum
import fcntl
import hashlib
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from .errors import HeadreconError, InvalidInputError

__all__ = ["Artifact", "ArtifactError", "ArtifactStore", "SHIPPED_ROOT", "artifact_key",
           "canonical_json", "default_store"]

log = logging.getLogger(__name__)

#: Where the artifacts shipped with the package live (read-only).
SHIPPED_ROOT = Path(__file__).resolve().parent / "data" / "artifacts"
#: Format version of the JSON records.
RECORD_VERSION = 1
_KEY_HEX = 16
_TMP_PREFIX = ".tmp-"


class ArtifactError(HeadreconError):
    """An artifact could not be built or does not belong to the model it was asked for."""


def _plain(value: object) -> object:
    """``value`` as JSON types only: dataclasses to dicts, tuples to lists, enums to their
    value, numpy scalars to Python numbers; anything else is an error (a setting that
    cannot be written cannot key an artifact)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise InvalidInputError(f"artifact settings: expected finite numbers, got {value}")
        return float(value)
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise InvalidInputError(f"artifact settings: expected str keys, got {k!r}")
            out[k] = _plain(v)
        return out
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "shape", None) == ():
        return _plain(value.item())  # a numpy scalar
    raise InvalidInputError(
        f"artifact settings: expected JSON values (str, number, bool, None, list, dict, "
        f"dataclass), got {type(value).__name__}")


def canonical_json(value: object) -> str:
    """The one JSON text of ``value`` (sorted keys, no spaces, finite floats by ``repr``)."""
    return json.dumps(_plain(value), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=True, allow_nan=False)


def artifact_key(kind: str, source_id: str, settings: Mapping | None = None) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of kind, source id and settings."""
    _check_kind(kind)
    if not isinstance(source_id, str) or not source_id:
        raise InvalidInputError(f"source_id: expected a non-empty str, got {source_id!r}")
    blob = canonical_json({"kind": kind, "source_id": source_id, "settings": settings or {}})
    return hashlib.sha256(blob.encode()).hexdigest()[:_KEY_HEX]


def _check_kind(kind: str) -> None:
    if not isinstance(kind, str) or not kind or not all(c.isalnum() or c in "-_" for c in kind):
        raise InvalidInputError(f"kind: expected letters, digits, '-' or '_', got {kind!r}")


def _sha256_file(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
            n += len(chunk)
    return h.hexdigest(), n


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f"{_TMP_PREFIX}{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@dataclass(frozen=True)
class Artifact:
    """One artifact found in (or just written to) a store.

    Attributes:
        kind: what it is (``"dense-map"``, ``"regressor"``, ``"noise"``...).
        source_id: the declared source id of the model it was built for.
        settings: the resolved settings it was built with (JSON values).
        key: :func:`artifact_key` of the three.
        path: the payload file.
        sha256: the payload's SHA-256, as recorded (and checked on reading).
        record: the whole JSON record (adds ``created``, ``headrecon``, ``size``...).
    """

    kind: str
    source_id: str
    settings: Mapping
    key: str
    path: Path
    sha256: str
    record: Mapping

    @property
    def shipped(self) -> bool:
        """Whether it comes from the package's read-only root."""
        return SHIPPED_ROOT in self.path.parents

    def to_dict(self) -> dict:
        """What a result file lists for an artifact it used (``kind``, ``key``, ``path``,
        ``source_id``, ``sha256``)."""
        return {"kind": self.kind, "key": self.key, "path": str(self.path),
                "source_id": self.source_id, "sha256": self.sha256}


class ArtifactStore:
    """Artifacts keyed by (kind, source id, settings), one writable root and read-only ones.

    Args:
        root: the writable root (default ``<cache dir>/artifacts``).
        read_only: further roots that are read, never written, after ``root`` (default:
            the package's shipped artifacts, :data:`SHIPPED_ROOT`).
    """

    def __init__(self, root: str | os.PathLike[str] | None = None, *,
                 read_only: tuple[str | os.PathLike[str], ...] | None = None) -> None:
        if root is None:
            from .cache import cache_dir

            root = cache_dir() / "artifacts"
        self.root = Path(root)
        self.read_only = tuple(Path(p) for p in ((SHIPPED_ROOT,) if read_only is None
                                                  else read_only))

    def __repr__(self) -> str:
        return f"ArtifactStore({str(self.root)!r}, read_only={[str(p) for p in self.read_only]})"

    # ------------------------------------------------------------------ naming
    key = staticmethod(artifact_key)

    def path(self, kind: str, source_id: str, settings: Mapping | None = None, *,
             suffix: str = ".npz") -> Path:
        """Where the payload of this key is (or would be) in the writable root."""
        return self.root / kind / f"{artifact_key(kind, source_id, settings)}{suffix}"

    # ------------------------------------------------------------------ reading
    def get(self, kind: str, source_id: str, settings: Mapping | None = None
            ) -> Artifact | None:
        """The artifact of this key, from the writable root, else a read-only one; ``None``
        when there is none or its payload does not match its record (WARNING)."""
        key = artifact_key(kind, source_id, settings)
        for root in (self.root, *self.read_only):
            art = self._read(root / kind, key)
            if art is not None:
                return art
        return None

    def _read(self, folder: Path, key: str) -> Artifact | None:
        rec_path = folder / f"{key}.json"
        if not rec_path.is_file():
            return None
        try:
            rec = json.loads(rec_path.read_text(encoding="utf-8"))
            payload = folder / rec["payload"]
            want = rec["sha256"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("artifact record %s is unreadable (%s); treating it as missing",
                        rec_path, exc)
            return None
        if not payload.is_file():
            log.warning("artifact %s: its record %s names a payload that is not there; "
                        "treating it as missing", payload, rec_path)
            return None
        got, _ = _sha256_file(payload)
        if got != want:
            log.warning("artifact %s is torn or changed (sha256 %s, its record says %s); "
                        "treating it as missing", payload, got[:16], str(want)[:16])
            return None
        return Artifact(kind=rec["kind"], source_id=rec["source_id"],
                        settings=rec.get("settings", {}), key=key, path=payload,
                        sha256=want, record=rec)

    def records(self, kind: str | None = None) -> Iterator[dict]:
        """The manifest: every record in every root (optionally of one kind), each with
        ``root`` added."""
        for root in (self.root, *self.read_only):
            if not root.is_dir():
                continue
            folders = [root / kind] if kind else sorted(p for p in root.iterdir() if p.is_dir())
            for folder in folders:
                for p in sorted(folder.glob("*.json")):
                    if p.name.startswith("."):
                        continue
                    try:
                        rec = json.loads(p.read_text(encoding="utf-8"))
                    except (OSError, ValueError):
                        continue
                    if not isinstance(rec, dict) or "record_version" not in rec:
                        continue  # another JSON file beside the artifacts (a CLI config)
                    yield {**rec, "root": str(root)}

    # ------------------------------------------------------------------ writing
    def put(self, kind: str, source_id: str, settings: Mapping | None,
            write: Callable[[Path], object], *, suffix: str = ".npz",
            verify: Callable[[Path], object] | None = None) -> Artifact:
        """Write an artifact: ``write(tmp_path)`` fills a temporary file in the target
        folder, which is fsynced, checked by ``verify(tmp_path)`` (raise to refuse it),
        hashed and renamed into place; then its record is written atomically. Not locked:
        use :meth:`build_once` where another process may build the same key."""
        _check_kind(kind)
        settings = _plain(settings or {})
        key = artifact_key(kind, source_id, settings)
        folder = self.root / kind
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{key}{suffix}"
        fd, tmp_name = tempfile.mkstemp(prefix=f"{_TMP_PREFIX}{key}.", suffix=suffix,
                                        dir=folder)
        os.close(fd)
        tmp = Path(tmp_name)
        try:
            write(tmp)
            if not tmp.is_file() or tmp.stat().st_size == 0:
                raise ArtifactError(f"building {kind} {key}: the builder wrote nothing to {tmp}")
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            if verify is not None:
                verify(tmp)
            sha, size = _sha256_file(tmp)
            from . import __version__

            record = {
                "record_version": RECORD_VERSION, "kind": kind, "key": key,
                "source_id": source_id, "settings": settings, "payload": target.name,
                "sha256": sha, "size": size,
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "headrecon": __version__,
            }
            os.replace(tmp, target)
            _write_atomic(folder / f"{key}.json",
                          (json.dumps(record, indent=1, sort_keys=True) + "\n").encode())
            _fsync_dir(folder)
        finally:
            if tmp.exists():
                tmp.unlink()
        return Artifact(kind=kind, source_id=source_id, settings=settings, key=key,
                        path=target, sha256=sha, record=record)

    @contextlib.contextmanager
    def lock(self, kind: str, source_id: str, settings: Mapping | None = None
             ) -> Iterator[None]:
        """Hold the exclusive lock of this key (``<root>/<kind>/<key>.lock``, ``flock``,
        released when the holder exits or dies)."""
        key = artifact_key(kind, source_id, settings)
        folder = self.root / kind
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / f"{key}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                log.info("waiting for another process building %s %s", kind, key)
                fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing the descriptor releases the lock

    def build_once(self, kind: str, source_id: str, settings: Mapping | None,
                   builder: Callable[[Path], object], *, suffix: str = ".npz",
                   verify: Callable[[Path], object] | None = None) -> Artifact:
        """The artifact of this key, built by ``builder(tmp_path)`` if no root has it.

        Safe across processes: the builders of one key take its lock in turn and look
        again once they hold it, so the second reuses the first one's result; a build
        killed midway leaves only a temporary file, removed here, and no record."""
        got = self.get(kind, source_id, settings)
        if got is not None:
            return got
        key = artifact_key(kind, source_id, settings)
        with self.lock(kind, source_id, settings):
            got = self.get(kind, source_id, settings)
            if got is not None:
                return got
            for stale in (self.root / kind).glob(f"{_TMP_PREFIX}{key}.*"):
                log.warning("removing %s, left by a build of %s %s that did not finish",
                            stale, kind, key)
                stale.unlink(missing_ok=True)
            t0 = time.perf_counter()
            art = self.put(kind, source_id, settings, builder, suffix=suffix, verify=verify)
            log.info("built %s %s for %s in %.1f s: %s", kind, key, source_id,
                     time.perf_counter() - t0, art.path)
            return art


def default_store(cache: str | os.PathLike[str] | None = None) -> ArtifactStore:
    """The store under ``cache`` (a cache dir, as ``--cache-dir`` gives; default
    :func:`headrecon.cache.cache_dir`) with the shipped artifacts as its read-only root."""
    from .cache import cache_dir

    return ArtifactStore(cache_dir(cache) / "artifacts")
