"""``python -m benchmarks [--no-results] NAME [ARGS...]``: run one benchmark with the
environment it needs; ``python -m benchmarks`` lists them.

The environment (:func:`benchmarks._suite.environment`): one BLAS/OpenMP thread unless the
benchmark says otherwise or the variables are set, ``PYOPENGL_PLATFORM=egl`` unless set,
and this checkout first on ``PYTHONPATH``. Thread counts are read when numpy and torch
load, so the benchmark runs as a fresh process (``os.execve`` of ``benchmarks/NAME.py``,
ARGS passed through; its exit status is this command's). ``--no-results``: the benchmark
writes no ``benchmarks/results/NAME.md``. ``--markdown``: print the README's index table.
"""

from __future__ import annotations

import os
import shlex
import sys

from ._results import COMMAND_ENV, NO_RESULTS_ENV
from ._suite import BENCHMARKS, by_name, environment, readme_table


def _list() -> str:
    width = max(len(b.name) for b in BENCHMARKS)
    lines = ["usage: python -m benchmarks [--no-results] NAME [ARGS...]   (NAME --help: its "
             "options)", "", "benchmarks (benchmarks/README.md):"]
    lines += [f"  {b.name:<{width}}  {b.measures.replace('`', '')}" for b in BENCHMARKS]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    no_results = False
    while argv and argv[0].startswith("-"):
        if argv[0] == "--no-results":
            no_results = True
            argv = argv[1:]
        elif argv[0] == "--markdown":
            sys.stdout.write(readme_table())
            return 0
        elif argv[0] in ("-h", "--help", "--list"):
            sys.stdout.write(__doc__.split("\n\n")[0] + "\n\n" + _list())
            return 0
        else:
            sys.stderr.write(f"python -m benchmarks: unknown option {argv[0]!r}\n\n{_list()}")
            return 2
    if not argv:
        sys.stdout.write(_list())
        return 0
    name, args = argv[0], argv[1:]
    bench = by_name(name.removesuffix(".py"))
    if bench is None:
        sys.stderr.write(f"python -m benchmarks: expected a benchmark name, got {name!r}\n\n"
                         f"{_list()}")
        return 2
    env = environment(bench)
    env[COMMAND_ENV] = shlex.join(["python", "-m", "benchmarks", bench.name, *args])
    if no_results:
        env[NO_RESULTS_ENV] = "1"
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable, str(bench.path), *args], env)
    return 1  # not reached


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
