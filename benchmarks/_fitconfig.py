"""``--set FIELD=VALUE`` overrides of :class:`headrecon.fitting.FitConfig` for benchmarks."""

from __future__ import annotations

import argparse

HELP = ("override a FitConfig field (repeatable): numbers as numbers, use_contour 0/1, "
        "sliding_landmarks as groups split by ';' of names split by ':' (empty: none)")


def overrides(items: list[str], parser: argparse.ArgumentParser) -> dict:
    """``{field: value}`` from ``FIELD=VALUE`` strings, typed like FitConfig's defaults."""
    from headrecon.fitting import FitConfig

    default = FitConfig()
    out: dict = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not hasattr(default, k):
            parser.error(f"--set {item!r}: expected FIELD=VALUE with a FitConfig field")
        if k == "sliding_landmarks":
            out[k] = tuple(tuple(g.split(":")) for g in v.split(";") if g)
        elif k == "use_contour":
            out[k] = v == "1"
        elif k == "expression_bounds":
            out[k] = None if v in ("", "none") else tuple(float(x) for x in v.split(":"))
        else:
            out[k] = type(getattr(default, k))(float(v))
    return out
