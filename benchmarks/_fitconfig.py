"""``--set FIELD=VALUE`` overrides of :class:`headrecon.fitting.FitConfig` for benchmarks
(:meth:`headrecon.fitting.FitConfig.with_overrides`, as ``headrecon fit --set``)."""

from __future__ import annotations

import argparse
import dataclasses

from headrecon.fitting.config import OVERRIDE_HELP as HELP

__all__ = ["HELP", "overrides"]


def overrides(items: list[str], parser: argparse.ArgumentParser) -> dict:
    """``{field: value}`` from ``FIELD=VALUE`` strings, typed like FitConfig's fields."""
    from headrecon.errors import InvalidInputError
    from headrecon.fitting import FitConfig

    default = FitConfig()
    try:
        cfg = default.with_overrides(items)
    except InvalidInputError as e:
        parser.error(f"--set {e}")
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
            if any(i.partition("=")[0] == f.name for i in items)}
