"""Entry point of the ``headrecon`` command.

Each sub-command lives in its own module exposing ``register(subparsers)``; this file only
collects them. Commands parse, load, call one public function, save, and return an exit
code: 0 on success, 2 on a domain error (bad input), 1 on anything unexpected.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ..errors import HeadreconError

# Sub-command modules, in the order their commands appear in --help.
COMMAND_MODULES = [
    "models",
    "render",
    "landmarks",
    "fit",
    "register",
    "combine",
    "demo",
    "ears",
    "reconstruct",
    "complete",
    "evaluate",
    "synthetic",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="headrecon",
        description="3D morphable models of the human head: import, combine, fit, reconstruct.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        if hasattr(args, "workers"):  # a command with the batch flags (add_batch_flags)
            from ._common import check_batch_flags

            check_batch_flags(args)  # before the command loads or reads anything
        return int(args.func(args) or 0)
    except HeadreconError as exc:
        print(f"headrecon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
