"""Every command with the batch flags (``--workers``, ``--address``) stops before any work
when Ray is asked for and not installed: exit 2 and the install command, nothing read,
loaded or written (no quiet in-process run)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from headrecon import runner as R
from headrecon.cli.main import build_parser, main


def _batch_commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """``(command words, sub-parser)`` of every (nested) command that has ``--workers``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _batch_commands(sub, (*prefix, name))
    if "--workers" in parser._option_string_actions:
        yield prefix, parser


def _minimal_argv(parser: argparse.ArgumentParser, tmp) -> list[str]:
    """Values for the required arguments: files that do not exist (a command that ran
    would fail on them with another message), the first of any choices."""
    argv: list[str] = []
    for action in parser._actions:
        if action.option_strings and not action.required:
            continue
        if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        value = (str(action.choices[0]) if action.choices else
                 "1" if action.type in (int, float) else str(tmp / "missing-input"))
        if action.option_strings:
            argv.append(action.option_strings[0])
        argv.append(value)
    return argv


def test_every_batch_command_is_found():
    found = {" ".join(words) for words, _ in _batch_commands(build_parser())}
    assert {"reconstruct", "fit", "landmarks", "register", "models build",
            "evaluate reconstruction", "evaluate paper"} <= found


@pytest.mark.parametrize("flags", [["--workers", "1"], ["--workers", "2"],
                                   ["--address", "127.0.0.1:1"]],
                         ids=["workers1", "workers2", "address"])
def test_ray_flags_without_ray_fail_fast_in_every_command(tmp_path, monkeypatch, capsys,
                                                          flags):
    monkeypatch.setattr(R, "ray_available", lambda: False)
    out = tmp_path / "out"
    for words, sub in _batch_commands(build_parser()):
        argv = [*words, *_minimal_argv(sub, tmp_path), *flags]
        if "-o" in sub._option_string_actions and "-o" not in argv:
            argv += ["-o", str(out)]
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2, (argv, err)
        assert R.RAY_INSTALL_HINT in err and " ".join(flags) in err, (argv, err)
        assert "Traceback" not in err
    assert not any(tmp_path.iterdir())  # no output folder, nothing else written


def test_workers_zero_is_the_in_process_default(monkeypatch):
    monkeypatch.setattr(R, "ray_available", lambda: False)
    from headrecon.cli._common import check_batch_flags

    for words, sub in _batch_commands(build_parser()):
        args = sub.parse_args(_minimal_argv(sub, Path("/nonexistent")))
        assert args.workers == 0 and args.address is None, words
        check_batch_flags(args)  # nothing asked of Ray: no error
