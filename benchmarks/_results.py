"""Result files of the benchmarks: ``benchmarks/results/NAME.md``, which the docs cite.

:func:`write_result` writes one atomically: a header with the command as run, the date
(UTC), the git commit of the checkout ("+dirty" when tracked files differ from it) and the
machine (CPU model, cores, load average, Python, numpy, torch, GPU), then the
benchmark's Markdown. :func:`recording` writes what a block prints, as a text block,
with the block's wall time; :func:`run` does that for a benchmark's ``main``::

    if __name__ == "__main__":
        import _results

        sys.exit(_results.run("layer", main))

Nothing is written when the block fails, or when ``HEADRECON_BENCH_NO_RESULTS`` is set
(``python -m benchmarks --no-results NAME``); ``HEADRECON_BENCH_RESULTS`` names another
folder. A later run replaces the file: git keeps the earlier ones.

Not part of the package; numpy and torch are only asked for their versions when already
imported by the benchmark.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["COMMAND_ENV", "NO_RESULTS_ENV", "RESULTS_DIR", "RESULTS_ENV", "Recording",
           "git_commit", "machine", "recording", "result_header", "run", "write_result"]

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "benchmarks" / "results"
#: The command line a user typed (set by ``python -m benchmarks``; else ``sys.argv``).
COMMAND_ENV = "HEADRECON_BENCH_COMMAND"
NO_RESULTS_ENV = "HEADRECON_BENCH_NO_RESULTS"
RESULTS_ENV = "HEADRECON_BENCH_RESULTS"


def _command() -> str:
    return os.environ.get(COMMAND_ENV) or shlex.join(["python", *sys.argv])


def git_commit(repo: Path = REPO) -> str:
    """``git rev-parse --short HEAD`` of ``repo``, with ``+dirty`` when a tracked file
    differs from it (result files aside); ``unknown`` without git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, check=True,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":(exclude)benchmarks/results"], cwd=repo, check=True,
                               capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine() -> dict[str, str]:
    """What the figures depend on: CPU model and cores, load average, Python, numpy and
    torch (their versions where the benchmark imported them), torch's threads and GPU,
    and the thread-count variables."""
    info = {"cpu": _cpu_model(), "cores": str(os.cpu_count())}
    with contextlib.suppress(OSError):
        info["load average"] = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    info["python"] = platform.python_version()
    np = sys.modules.get("numpy")
    if np is not None:
        info["numpy"] = np.__version__
    torch = sys.modules.get("torch")
    if torch is not None:
        info["torch"] = f"{torch.__version__}, threads {torch.get_num_threads()}"
        gpu = "none"
        with contextlib.suppress(Exception):
            if torch.cuda.is_available():
                gpu = ", ".join(torch.cuda.get_device_name(i)
                                for i in range(torch.cuda.device_count()))
        info["gpu"] = gpu
    env = [f"{v}={os.environ[v]}" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS", "PYOPENGL_PLATFORM")
           if v in os.environ]
    info["environment"] = " ".join(env) or "(none set)"
    return info


def result_header(name: str, *, command: str | None = None,
                  seconds: float | None = None) -> str:
    """The Markdown header of ``NAME.md``: title, command, date, commit, wall time (when
    given), machine."""
    lines = [f"# benchmarks/{name}.py", "",
             f"- command: `{command or _command()}`",
             f"- date: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}",
             f"- commit: {git_commit()}"]
    if seconds is not None:
        lines.append(f"- wall time: {seconds:.1f} s (the measured block: main, after the "
                     "module's imports)")
    lines += [f"- {k}: {v}" for k, v in machine().items()]
    return "\n".join(lines) + "\n"


def write_result(name: str, markdown_body: str, *, command: str | None = None,
                 seconds: float | None = None) -> Path | None:
    """Write ``benchmarks/results/NAME.md`` (:func:`result_header`, then
    ``markdown_body``) atomically; the path, or None when results are switched off."""
    if os.environ.get(NO_RESULTS_ENV):
        return None
    folder = Path(os.environ.get(RESULTS_ENV) or RESULTS_DIR)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.md"
    text = (result_header(name, command=command, seconds=seconds) + "\n"
            + markdown_body.rstrip("\n") + "\n")
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self._streams = streams

    def write(self, s: str) -> int:
        for st in self._streams:
            st.write(s)
        return len(s)

    def flush(self) -> None:
        for st in self._streams:
            st.flush()


class Recording:
    """What :func:`recording` has captured so far (``text``); set ``keep = False`` to
    write nothing (a run that failed without raising)."""

    def __init__(self) -> None:
        self._buf = io.StringIO()
        self.keep = True

    @property
    def text(self) -> str:
        return self._buf.getvalue()


@contextlib.contextmanager
def recording(name: str, *, command: str | None = None) -> Iterator[Recording]:
    """Print as usual and, when the block ends normally, write what it printed to stdout
    as ``NAME.md``'s body (a text block). An exception or ``SystemExit`` (``--help``, an
    argument error) writes nothing."""
    rec = Recording()
    t0 = time.perf_counter()
    out = sys.stdout
    sys.stdout = _Tee(out, rec._buf)
    ok = False
    try:
        yield rec
        ok = True
    finally:
        sys.stdout = out
        if ok and rec.keep and rec.text.strip():
            path = write_result(name, "```text\n" + rec.text.rstrip("\n") + "\n```",
                                command=command, seconds=time.perf_counter() - t0)
            if path is not None:
                print(f"wrote {path}", file=sys.stderr)


def run(name: str, main: Callable[[], int | None]) -> int | None:
    """``main()`` inside :func:`recording` (kept only when it returns None or 0); its
    return value, for ``sys.exit``. A benchmark ends with::

        if __name__ == "__main__":
            import _results

            sys.exit(_results.run("NAME", main))
    """
    with recording(name) as rec:
        rc = main()
        rec.keep = rc in (None, 0)
    return rc
