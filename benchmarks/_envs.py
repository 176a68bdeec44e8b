"""Throw-away virtual environments for comparison runs (MediaPipe 0.10.21, eos-py 1.5.0, ...).

A comparison tool often cannot live in the project's own venv (MediaPipe 0.10.21 needs
numpy < 2). :func:`venv` creates one under the repository's ignored ``.cache/envs/NAME``
with ``python -m venv`` and ``pip install REQUIREMENTS``, and returns its interpreter.
It is reused while the requirements are the same (a stamp file records them) and the
interpreter still imports the modules named in ``check``; otherwise it is rebuilt.

Benchmarks import it as a sibling module (the script's folder is on ``sys.path``)::

    import _envs
    py = _envs.venv("mediapipe-0.10.21", ["mediapipe==0.10.21", "numpy<2"],
                    check=["mediapipe"])
    subprocess.run([str(py), "-c", "import mediapipe"], check=True)

Not part of the package.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["ENVS_DIR", "venv"]

log = logging.getLogger(__name__)

# <repo>/.cache/envs (``/.cache/`` is in .gitignore).
ENVS_DIR = Path(__file__).resolve().parents[1] / ".cache" / "envs"
_STAMP = ".headrecon-requirements"


def _base_python() -> str:
    """The interpreter the current venv was made from (a venv's python makes nested venvs
    that see the outer site-packages on some set-ups; the base one does not)."""
    return getattr(sys, "_base_executable", None) or sys.executable


def _python_of(env: Path) -> Path:
    return env / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _imports_ok(py: Path, modules: Sequence[str]) -> bool:
    if not py.exists():
        return False
    if not modules:
        return True
    code = "; ".join(f"import {m}" for m in modules)
    return subprocess.run([str(py), "-c", code], capture_output=True).returncode == 0


def venv(name: str, requirements: Sequence[str], *, check: Sequence[str] = (),
         root: str | os.PathLike[str] | None = None, python: str | None = None) -> Path:
    """The python of venv ``root/name`` holding ``requirements``, created on first use.

    Args:
        name: folder name, e.g. ``"mediapipe-0.10.21"``.
        requirements: pip requirement strings, e.g. ``["mediapipe==0.10.21", "numpy<2"]``.
        check: modules that must import in the env for it to count as ready.
        root: parent folder (default :data:`ENVS_DIR`, ``<repo>/.cache/envs``).
        python: interpreter to create the venv with (default: the base interpreter of the
            running one).

    Returns:
        Path of the env's ``python``.

    Raises:
        RuntimeError: venv creation or ``pip install`` failed (pip's last output included).
    """
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"venv name: expected a plain folder name, got {name!r}")
    env = Path(root) if root is not None else ENVS_DIR
    env = env / name
    py = _python_of(env)
    want = "\n".join(requirements) + "\n"
    stamp = env / _STAMP

    def ready() -> bool:
        return (stamp.exists() and stamp.read_text(encoding="utf-8") == want
                and _imports_ok(py, check))

    if ready():
        return py
    env.parent.mkdir(parents=True, exist_ok=True)
    # two benchmarks started together would build the same env at once and break each
    # other's pip: the first builds it, the second waits and then finds it ready
    with open(env.parent / f".{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if ready():
            return py
        if env.exists():
            log.info("rebuilding %s (requirements changed or env broken)", env)
            shutil.rmtree(env)
        print(f"creating the venv {env} ({' '.join(requirements)}; a minute or two) ...",
              file=sys.stderr, flush=True)
        steps = [[python or _base_python(), "-m", "venv", str(env)]]
        if requirements:
            steps.append([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                          *requirements])
        for cmd in steps:
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                shutil.rmtree(env, ignore_errors=True)
                raise RuntimeError(f"{' '.join(cmd)} failed (exit {r.returncode}): "
                                   f"{(r.stderr or r.stdout).strip()[-800:]}")
        if not _imports_ok(py, check):
            raise RuntimeError(f"venv {env}: installed {list(requirements)} but "
                               f"{list(check)} do not import")
        stamp.write_text(want, encoding="utf-8")
        return py
