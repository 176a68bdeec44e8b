"""Toy jobs for the runner tests: module-level, so Ray workers import them by name."""

from __future__ import annotations

import os
from pathlib import Path

from headrecon.errors import InvalidInputError


def shared(config):
    """The driver's 'big object': a prefix, and a count of how often it was built."""
    calls = Path(config["log_dir"]) / f"shared-{os.getpid()}-{os.urandom(4).hex()}"
    calls.touch()
    return {"prefix": config["prefix"]}


def setup(config, shared_obj):
    """Once per worker process: log the call, return the context."""
    (Path(config["log_dir"]) / f"setup-{os.getpid()}-{os.urandom(4).hex()}").touch()
    return {"prefix": shared_obj["prefix"], "pid": os.getpid()}


def run(path: Path, folder: Path, ctx) -> dict:
    """Upper-case a text file into ``folder/out.txt``; 'corrupt' raises, 'die' (while the
    sentinel file beside it exists) kills the worker process."""
    text = Path(path).read_text()
    if text.startswith("corrupt"):
        raise InvalidInputError(f"{path}: expected text without 'corrupt', got it")
    (folder / "part1.txt").write_text("first half")
    if text.startswith("die") and Path(str(path) + ".sentinel").exists():
        os._exit(1)
    (folder / "out.txt").write_text(ctx["prefix"] + text.upper())
    return {"n": len(text), "pid": ctx["pid"]}


def square(item, ctx):
    if item < 0:
        raise ValueError(f"expected item >= 0, got {item}")
    return item * item + ctx
