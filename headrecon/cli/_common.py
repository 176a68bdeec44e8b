"""Shared CLI plumbing: output, resolved configs, progress bars, error exits."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from ..io.atomic import atomic_write_text

T = TypeVar("T")


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


def add_cache_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cache-dir",
        default=None,
        help="cache directory (default: $HEADRECON_CACHE or ~/.cache/headrecon)",
    )


def _writable_parent(path: Path, flag: str) -> None:
    """The nearest existing ancestor of ``path`` must be a writable folder (the rest of
    the chain is created later)."""
    from ..errors import InvalidInputError

    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise InvalidInputError(f"{flag} {path}: expected a folder at {parent}, got an "
                                f"existing file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InvalidInputError(f"{flag} {path}: expected a writable folder, got {parent} "
                                f"(not writable)")


def check_output_dir(path: str | os.PathLike[str], flag: str = "-o") -> Path:
    """Fail early (before any work) unless ``path`` can be used as an output folder: it is
    a writable folder, or it does not exist and can be created. Returns it as a Path."""
    from ..errors import InvalidInputError

    out = Path(path)
    if out.exists():
        if not out.is_dir():
            raise InvalidInputError(f"{flag} {out}: expected a folder, got an existing file")
        if not os.access(out, os.W_OK | os.X_OK):
            raise InvalidInputError(f"{flag} {out}: expected a writable folder, got a "
                                    f"folder that is not writable")
        return out
    _writable_parent(out, flag)
    return out


def check_output_file(path: str | os.PathLike[str], flag: str = "-o") -> Path:
    """Fail early unless ``path`` can be written as a file: not an existing folder, and
    its folder exists writable or can be created. Returns it as a Path."""
    from ..errors import InvalidInputError

    out = Path(path)
    if out.is_dir():
        raise InvalidInputError(f"{flag} {out}: expected a file name, got an existing folder")
    if out.exists():
        if not os.access(out, os.W_OK):
            raise InvalidInputError(f"{flag} {out}: expected a writable file, got a file "
                                    f"that is not writable")
        parent = out.parent
        if not os.access(parent, os.W_OK | os.X_OK):  # atomic writes replace via the folder
            raise InvalidInputError(f"{flag} {out}: expected a writable folder, got "
                                    f"{parent} (not writable)")
        return out
    _writable_parent(out, flag)
    return out


def to_jsonable(obj: object) -> object:
    """Dataclasses, numpy arrays/scalars and paths to JSON-friendly values."""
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
    return json.dumps(to_jsonable(obj), indent=2, sort_keys=False)


def emit(result: object, as_json: bool, text: str | None = None) -> None:
    """Print ``result`` as JSON, or ``text`` (default: the JSON anyway)."""
    if as_json or text is None:
        sys.stdout.write(dump_json(result) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")


def write_config(out_dir: Path, command: str, args: argparse.Namespace, **resolved) -> Path:
    """Write the resolved configuration of a command beside its outputs."""
    cfg = {k: v for k, v in vars(args).items() if k != "func"}
    cfg.update(resolved)
    path = Path(out_dir) / f"{command}.config.json"
    atomic_write_text(path, dump_json({"command": command, "config": cfg}) + "\n")
    return path


def progress(it: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
    """A tqdm progress bar on stderr (silent when stderr is not a terminal and CI is set)."""
    from tqdm import tqdm

    yield from tqdm(it, desc=desc, total=total, file=sys.stderr, dynamic_ncols=True, leave=False)


def progress_callback():
    """A ``progress(stage, done, total)`` callback drawing one tqdm bar per stage."""
    from tqdm import tqdm

    bars: dict[str, tqdm] = {}

    def update(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, file=sys.stderr, leave=False)
        bar.n = done
        bar.refresh()
        if done >= total:
            bar.close()

    return update
