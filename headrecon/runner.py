"""One runner for every batch command: a task per input, in-process or on Ray.

Two levels:

- :func:`map_tasks` runs ``fn(item, context)`` for every item and yields a
  :class:`TaskOutcome` per item as it finishes (in finishing order). ``context`` is built
  once per worker process by ``setup(shared)``, where ``shared`` (the big read-only objects:
  a model, a regressor) is made once on the driver and reaches each worker once through
  Ray's object store. An exception in a task, or a worker process that dies, becomes a
  failed outcome naming the item; it never stops the others.
- :func:`run_batch` adds files: each input is keyed by the SHA-256 of its bytes and the
  resolved configuration (:func:`task_key`); each task writes its outputs into a temporary
  folder beside its final one and renames it into place when complete
  (:func:`replace_folder`), so a finished folder is never partial; only the driver appends
  to ``manifest.jsonl`` (one :class:`BatchRecord` per input and run). An input whose
  folder already holds a ``task.json`` with the same key is skipped unless ``force``.

Execution (:class:`RunnerConfig`): ``workers=0`` and no ``address`` run in this process,
one item after another. ``workers=N`` starts a local Ray with N CPUs for the call and
shuts it down after; ``address`` joins a running cluster (``ray start --head``), whose
CPUs Ray schedules. Each task asks Ray for one CPU; each worker runs with ``threads``
torch / BLAS / onnxruntime / llvmpipe (Mesa's software OpenGL) threads (default 1: two
jobs of two threads each on two cores
were measured 4-6x slower than one thread each). Ray is optional (``pip install
'headrecon[ray]'``). Any ``workers >= 1`` (one included: a worker process apart from the
driver, with its own thread settings) or an ``address`` is a request for Ray: without Ray
installed, :func:`map_tasks` and :func:`run_batch` raise
:class:`~headrecon.errors.DependencyError` naming :data:`RAY_INSTALL_HINT` before any work
(:func:`require_ray`), never a quiet in-process run. In-process is what ``workers=0`` and no
``address`` (the defaults) ask for. The output folder must be on a file system every node
sees.

Example:
    >>> from headrecon.runner import Job, RunnerConfig, run_batch      # doctest: +SKIP
    >>> job = Job(name="reconstruct", run=reconstruct_one, config={"model": "synthetic-head"},
    ...           shared=load_model, setup=warm_up)                    # doctest: +SKIP
    >>> summary = run_batch(job, ["photos/"], "out", RunnerConfig(workers=2))  # doctest: +SKIP
    >>> summary.counts                                                 # doctest: +SKIP
    {'ok': 9, 'failed': 1, 'skipped': 0}
"""

from __future__ import annotations

import datetime
import glob
import hashlib
import json
import logging
import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import DependencyError, InvalidInputError
from .provenance import file_sha256

__all__ = [
    "BatchRecord",
    "BatchSummary",
    "Job",
    "MANIFEST",
    "RAY_INSTALL_HINT",
    "RunnerConfig",
    "TaskOutcome",
    "TASK_FILE",
    "expand_inputs",
    "final_folder",
    "is_batch",
    "map_tasks",
    "ray_available",
    "read_manifest",
    "replace_folder",
    "require_ray",
    "run_batch",
    "task_key",
    "worker_env",
]

log = logging.getLogger(__name__)

MANIFEST = "manifest.jsonl"
TASK_FILE = "task.json"
RAY_INSTALL_HINT = "pip install 'headrecon[ray]'"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
MESH_SUFFIXES = (".obj", ".ply")
# LP_NUM_THREADS: Mesa's llvmpipe (software OpenGL, the renderer without a GPU), read when
# its first context is made.
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS")


@dataclass(frozen=True, kw_only=True)
class RunnerConfig:
    """Where and how tasks run.

    Attributes:
        workers: local Ray workers to start (0: in-process, one item after another; any
            N >= 1 needs Ray, see :func:`require_ray`).
        address: a running Ray cluster to join (``"auto"``, ``"HOST:6379"``); overrides
            ``workers``; needs Ray.
        force: redo inputs whose outputs are already complete.
        threads: torch / BLAS / onnxruntime / llvmpipe threads per Ray worker (default 1);
            in-process runs keep the process's settings unless it is given.
    """

    workers: int = 0
    address: str | None = None
    force: bool = False
    threads: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.workers, int) or self.workers < 0:
            raise InvalidInputError(f"workers: expected an integer >= 0, got {self.workers!r}")
        if self.threads is not None and (not isinstance(self.threads, int)
                                         or self.threads < 1):
            raise InvalidInputError(f"threads: expected an integer >= 1, got {self.threads!r}")

    @property
    def distributed(self) -> bool:
        return self.workers > 0 or bool(self.address)


@dataclass(frozen=True)
class TaskOutcome:
    """What one task produced.

    Attributes:
        status: ``"ok"`` or ``"failed"``.
        value: ``fn``'s return value (``None`` when failed).
        error: ``"ExceptionType: message"`` when failed.
        seconds: wall time of the task in its worker.
        worker: the process that ran it (``None`` when the worker died): ``pid``,
            ``node`` (host name), on Ray ``ray_node`` (node id); ``started``/``ended`` (Unix
            time, s), ``setup_s`` (the part spent building the worker's context: its first
            task only) and ``nice`` (the process's scheduling niceness).
        peak_rss_mb: the worker process's peak resident memory so far, MiB.
    """

    status: str
    value: Any = None
    error: str | None = None
    seconds: float = 0.0
    worker: dict | None = None
    peak_rss_mb: float | None = None


@dataclass(frozen=True, kw_only=True)
class Job:
    """A batch command.

    Attributes:
        name: the command (``"reconstruct"``), for the manifest and the logs.
        run: ``run(input_path, folder, context) -> dict`` writes the outputs of one input
            into ``folder`` (an empty temporary folder) and returns a JSON-able summary. A
            module-level function (Ray sends it by reference).
        config: the resolved configuration, JSON-able; part of every task's key.
        shared: ``shared(config) -> object``, run once on the driver; the result (the big
            read-only objects) reaches each worker once.
        setup: ``setup(config, shared) -> context``, run once per worker process (warm
            networks, per-process caches); default: the shared object itself.
        suffixes: file suffixes a directory input contributes.
    """

    name: str
    run: Callable[[Path, Path, Any], Mapping]
    config: Mapping = field(default_factory=dict)
    shared: Callable[[Mapping], Any] | None = None
    setup: Callable[[Mapping, Any], Any] | None = None
    suffixes: tuple[str, ...] = IMAGE_SUFFIXES


@dataclass(frozen=True)
class BatchRecord:
    """One manifest line: the fate of one input in one run."""

    input: str
    status: str
    output: str | None
    key: str | None
    error: str | None
    seconds: dict
    worker: dict | None
    peak_rss_mb: float | None
    summary: dict | None
    command: str
    finished: str

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class BatchSummary:
    """The records of one :func:`run_batch` call (input order), the manifest and wall time."""

    records: tuple[BatchRecord, ...]
    manifest: Path
    seconds: float

    @property
    def counts(self) -> dict:
        return {s: sum(r.status == s for r in self.records) for s in ("ok", "failed", "skipped")}

    @property
    def failed(self) -> tuple[BatchRecord, ...]:
        return tuple(r for r in self.records if r.status == "failed")


# ----------------------------------------------------------------------------- inputs


def expand_inputs(specs: Iterable[str | os.PathLike[str]],
                  suffixes: Sequence[str] = IMAGE_SUFFIXES) -> list[Path]:
    """Files named by ``specs``: a file as it is, a directory's files with one of
    ``suffixes`` (not recursive), or a glob pattern (``**`` recursive). Sorted, without
    duplicates.

    Raises:
        InvalidInputError: a spec that names nothing.
    """
    out: list[Path] = []
    sfx = tuple(s.lower() for s in suffixes)
    for spec in specs:
        s = os.fspath(spec)
        p = Path(s)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in sfx)
            if not found:
                raise InvalidInputError(f"{s}: expected a folder with files ending in "
                                        f"{', '.join(sfx)}, got none")
            out.extend(found)
        elif p.exists():
            out.append(p)
        elif glob.has_magic(s):
            found = sorted(Path(q) for q in glob.glob(s, recursive=True) if Path(q).is_file())
            if not found:
                raise InvalidInputError(f"{s}: expected a pattern matching files, got no match")
            out.extend(found)
        else:
            # A missing file is an input of its own: recorded as failed, not fatal.
            out.append(p)
    seen, unique = set(), []
    for p in out:
        k = os.path.abspath(p)
        if k not in seen:
            seen.add(k)
            unique.append(p)
    return unique


def is_batch(specs: Sequence[str]) -> bool:
    """Whether command-line inputs ask for a batch: several, a folder or a pattern."""
    return len(specs) != 1 or Path(specs[0]).is_dir() or (
        not Path(specs[0]).exists() and glob.has_magic(specs[0]))


def task_key(command: str, input_digest: str, config: Mapping) -> str:
    """The key of one task: SHA-256 of the command, the input's digest and the resolved
    configuration (canonical JSON)."""
    blob = json.dumps({"command": command, "input": input_digest, "config": config},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _folder_names(inputs: Sequence[Path]) -> list[str]:
    """One folder name per input: its stem, or stem-<hash of the path> where stems clash."""
    stems = [p.stem or "input" for p in inputs]
    count: dict[str, int] = {}
    for s in stems:
        count[s] = count.get(s, 0) + 1
    return [s if count[s] == 1 else
            f"{s}-{hashlib.sha256(os.path.abspath(p).encode()).hexdigest()[:8]}"
            for s, p in zip(stems, inputs, strict=True)]


# ----------------------------------------------------------------------------- folders


def replace_folder(tmp: Path, final: Path) -> None:
    """Move the complete folder ``tmp`` to ``final`` (same file system), replacing an
    existing ``final``: the old one is renamed aside first and deleted after, so ``final``
    is at every moment either absent, the old complete folder or the new one."""
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def final_folder(folder: str | os.PathLike[str]) -> Path:
    """The folder a task's temporary ``folder`` becomes when complete (for outputs that
    name their own location, like a resolved-config file)."""
    p = Path(folder)
    name = p.name
    if name.startswith(".") and ".tmp-" in name:
        return p.parent / name[1:name.rindex(".tmp-")]
    return p


def _done_key(folder: Path) -> str | None:
    try:
        return json.loads((folder / TASK_FILE).read_text(encoding="utf-8")).get("key")
    except (OSError, ValueError, AttributeError):
        return None


def read_manifest(path: str | os.PathLike[str]) -> list[dict]:
    """The records of a ``manifest.jsonl`` (a truncated last line is ignored)."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            log.warning("%s: skipping a line that is not JSON", p)
    return out


# ----------------------------------------------------------------------------- workers

_WORKER: dict[str, Any] = {}  # per process: {"key": ..., "context": ...}


def _peak_rss_mb() -> float | None:
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Windows
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / (1 << 20) if sys.platform == "darwin" else kb / 1024


def _set_threads(threads: int) -> None:
    import torch

    os.environ["LP_NUM_THREADS"] = str(threads)  # before the first OpenGL context
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:  # already set once in this process
        pass
    from .landmarks2d import _onnx

    _onnx.configure(threads=threads)


def _context(token, setup, config, shared_ref, threads: int | None, get) -> Any:
    """The worker's context for this call of :func:`map_tasks` (``token``), built on the
    worker's first task only."""
    if _WORKER.get("key") != token:
        _WORKER.clear()
        if threads is not None:
            _set_threads(threads)
        shared = get(shared_ref)
        _WORKER["context"] = shared if setup is None else setup(config, shared)
        _WORKER["key"] = token
    return _WORKER["context"]


def _execute(token, fn, item, setup, config, shared_ref, threads, get) -> TaskOutcome:
    t = time.perf_counter()
    worker = {"pid": os.getpid(), "node": socket.gethostname(), "started": time.time(),
              "setup_s": 0.0, "nice": os.nice(0) if hasattr(os, "nice") else None}
    try:
        ctx = _context(token, setup, config, shared_ref, threads, get)
        worker["setup_s"] = time.perf_counter() - t
        value = fn(item, ctx)
    except Exception as exc:  # any failure of one input is recorded, never fatal
        log.debug("task failed", exc_info=True)
        worker["ended"] = time.time()
        return TaskOutcome("failed", None, f"{type(exc).__name__}: {exc}",
                           time.perf_counter() - t, worker, _peak_rss_mb())
    worker["ended"] = time.time()
    return TaskOutcome("ok", value, None, time.perf_counter() - t, worker, _peak_rss_mb())


def _ray_execute(token, fn, item, setup, config, boxed_ref, threads) -> TaskOutcome:
    import ray

    # The shared object's reference arrives boxed in a list, so Ray does not fetch and
    # deserialise it for every task: the worker fetches it on its first task only.
    out = _execute(token, fn, item, setup, config, boxed_ref[0], threads, ray.get)
    out.worker["ray_node"] = ray.get_runtime_context().get_node_id()
    return out


def ray_available() -> bool:
    """Whether the ``ray`` package imports in this process."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def require_ray(runner: RunnerConfig, request: str | None = None) -> None:
    """Stop, before any work, a request for Ray (``workers >= 1`` or an ``address``) that
    this environment cannot serve; nothing happens for an in-process runner.

    Args:
        runner: the execution settings.
        request: how the caller spelled the request, for the message (a CLI passes
            ``"--workers 2"``); default ``"RunnerConfig(workers=2)"`` or the address.

    Raises:
        DependencyError: Ray is asked for and ``ray`` does not import; the message holds
            :data:`RAY_INSTALL_HINT`.
    """
    if not runner.distributed or ray_available():
        return
    if request is None:
        request = (f"RunnerConfig(address={runner.address!r})" if runner.address
                   else f"RunnerConfig(workers={runner.workers})")
    raise DependencyError(
        f"{request} asks for Ray: expected the ray package, got none importable in "
        f"{sys.executable}; install it with {RAY_INSTALL_HINT} (in a checkout: "
        f"HEADRECON_EXTRAS=ray bash scripts/setup.sh), or leave out workers and address "
        f"to run in this process, one input after another")


def worker_env(threads: int) -> dict[str, str]:
    """Environment variables of the Ray workers (what :func:`map_tasks` gives a cluster's
    job as its ``runtime_env``): ``threads`` for each thread count (torch/OpenMP, OpenBLAS,
    MKL, llvmpipe), this process's headrecon first on ``PYTHONPATH`` (a development
    checkout beside an installed copy), and this process's ``PYOPENGL_PLATFORM`` and
    ``HEADRECON_CACHE`` where set.

    Example::

        ray.init(runtime_env={"env_vars": worker_env(1)})
    """
    import headrecon

    root = str(Path(headrecon.__file__).resolve().parents[1])
    path = os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(
        os.pathsep) if p])
    env = {v: str(threads) for v in _THREAD_VARS}
    env["PYTHONPATH"] = path
    for v in ("PYOPENGL_PLATFORM", "HEADRECON_CACHE"):  # rendering platform, the cache
        if v in os.environ:
            env[v] = os.environ[v]
    return env


def _ray_map(token, fn, items, setup, config, shared, runner: RunnerConfig) -> Iterator:
    import ray

    threads = runner.threads or 1
    own = not ray.is_initialized()
    if own:
        env = worker_env(threads)
        kw: dict = {"logging_level": logging.WARNING, "log_to_driver": True}
        if runner.address:
            # a cluster's workers get the settings through the job's runtime environment
            ray.init(address=runner.address, runtime_env={"env_vars": env}, **kw)
        else:
            # A local Ray inherits this process's environment: its prestarted workers
            # then serve the tasks (a runtime environment would start new ones, paying
            # for the imports twice on a small machine).
            saved = {k: os.environ.get(k) for k in env}
            os.environ.update(env)
            try:
                # Ray runs its workers at nice 15 by default: on a machine shared with
                # other work they then get a sliver of a core (measured: one worker at
                # half the speed of the same work in-process). Our workers are the job.
                ray.init(num_cpus=runner.workers, include_dashboard=False,
                         _system_config={"worker_niceness": 0}, **kw)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
    try:
        ref = ray.put(shared)
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_execute)
        pending = {task.remote(token, fn, item, setup, config, [ref], threads): i
                   for i, item in enumerate(items)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for r in done:
                i = pending.pop(r)
                try:
                    out = ray.get(r)
                except ray.exceptions.RayError as exc:  # the worker died under the task
                    msg = str(exc).strip().splitlines()
                    out = TaskOutcome("failed", None, f"{type(exc).__name__}: "
                                      f"{msg[0] if msg else 'worker lost'}")
                yield i, out
    finally:
        if own:
            ray.shutdown()


def map_tasks(
    fn: Callable[[Any, Any], Any],
    items: Sequence[Any],
    *,
    runner: RunnerConfig | None = None,
    shared: Any = None,
    setup: Callable[[Mapping, Any], Any] | None = None,
    config: Mapping | None = None,
) -> Iterator[tuple[int, TaskOutcome]]:
    """Run ``fn(item, context)`` for every item; the returned iterator yields
    ``(index, TaskOutcome)`` as each finishes.

    Args:
        fn: a module-level function (Ray sends it by reference); its return value must be
            picklable.
        shared: read-only objects for every task, put into Ray's object store once.
        setup: ``setup(config, shared) -> context``, once per worker process (default:
            the context is ``shared``).
        config: JSON-able settings handed to ``setup``.

    Raises:
        DependencyError: ``runner`` asks for Ray and it is not installed (raised by this
            call, before any task runs; :func:`require_ray`).
    """
    runner = runner or RunnerConfig()
    require_ray(runner)
    return _map_tasks(fn, items, runner, shared, setup, dict(config or {}))


def _map_tasks(fn, items, runner: RunnerConfig, shared, setup, config: dict) -> Iterator:
    token = uuid.uuid4().hex
    if not runner.distributed:
        try:
            for i, item in enumerate(items):
                yield i, _execute(token, fn, item, setup, config, shared, runner.threads,
                                  lambda s: s)
        finally:
            _WORKER.clear()
        return
    yield from _ray_map(token, fn, items, setup, config, shared, runner)


# ----------------------------------------------------------------------------- batches


@dataclass(frozen=True)
class _Task:
    input: str
    folder: str
    key: str


def _batch_item(task: _Task, ctx: Any) -> dict:
    """Run one input into a temporary folder and rename it into place when complete."""
    job_run, context = ctx["run"], ctx["context"]
    final = Path(task.folder)
    tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        t = time.perf_counter()
        summary = dict(job_run(Path(task.input), tmp, context) or {})
        seconds = time.perf_counter() - t
        # paths in the summary name the final folder, not the temporary one
        summary = json.loads(json.dumps(summary, default=str).replace(str(tmp), str(final)))
        meta = {"key": task.key, "input": task.input, "summary": summary, "seconds": seconds}
        (tmp / TASK_FILE).write_text(json.dumps(meta, indent=2, default=str) + "\n",
                                     encoding="utf-8")
        replace_folder(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return summary


def _batch_setup(config: Mapping, shared: Any) -> dict:
    job: Job = shared["job"]
    inner = shared["shared"]
    ctx = inner if job.setup is None else job.setup(job.config, inner)
    return {"run": job.run, "context": ctx}


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def run_batch(
    job: Job,
    inputs: Sequence[str | os.PathLike[str]],
    output: str | os.PathLike[str],
    runner: RunnerConfig | None = None,
    *,
    progress: Callable[[BatchRecord], None] | None = None,
) -> BatchSummary:
    """Run ``job`` on every input (files, folders, patterns; :func:`expand_inputs`), one
    output folder per input under ``output``, and append one record per input to
    ``output/manifest.jsonl``.

    ``progress(record)`` is called on the driver after each input (skipped ones first).

    Raises:
        DependencyError: ``runner`` asks for Ray and it is not installed (before the
            inputs are read or ``job.shared`` is built; :func:`require_ray`).
    """
    runner = runner or RunnerConfig()
    require_ray(runner)
    t0 = time.perf_counter()
    files = expand_inputs(inputs, job.suffixes)
    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / MANIFEST
    names = _folder_names(files)
    records: dict[int, BatchRecord] = {}
    todo: list[tuple[int, _Task]] = []

    def record(i, status, folder, key, error=None, seconds=None, outcome=None, summary=None):
        rec = BatchRecord(
            input=str(files[i]), status=status, output=folder, key=key, error=error,
            seconds=seconds or {}, worker=outcome.worker if outcome else None,
            peak_rss_mb=outcome.peak_rss_mb if outcome else None, summary=summary,
            command=job.name, finished=_now())
        records[i] = rec
        with open(manifest, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec.to_dict(), default=str) + "\n")
        if progress is not None:
            progress(rec)

    for i, (path, name) in enumerate(zip(files, names, strict=True)):
        folder = out / name
        try:
            digest = file_sha256(path)
        except OSError as exc:
            record(i, "failed", None, None, f"{path}: expected a readable file, got "
                   f"{type(exc).__name__}: {exc.strerror or exc}")
            continue
        key = task_key(job.name, digest, job.config)
        if not runner.force and _done_key(folder) == key:
            record(i, "skipped", str(folder), key)
            continue
        todo.append((i, _Task(str(path), str(folder), key)))

    shared = job.shared(job.config) if (job.shared is not None and todo) else None
    bundle = {"job": job, "shared": shared}
    for j, outcome in map_tasks(_batch_item, [t for _, t in todo], runner=runner,
                                shared=bundle, setup=_batch_setup, config=job.config):
        i, task = todo[j]
        if outcome.status == "ok":
            summ = outcome.value
            secs = {"task": outcome.seconds}
            secs.update({k: v for k, v in (summ.get("timings_s") or {}).items()})
            record(i, "ok", task.folder, task.key, seconds=secs, outcome=outcome,
                   summary=summ)
        else:
            # a worker that died under its task left its temporary folder behind
            final = Path(task.folder)
            for stale in final.parent.glob(f".{glob.escape(final.name)}.tmp-*"):
                shutil.rmtree(stale, ignore_errors=True)
            record(i, "failed", None, task.key, outcome.error, {"task": outcome.seconds},
                   outcome)
    ordered = tuple(records[i] for i in sorted(records))
    return BatchSummary(ordered, manifest, time.perf_counter() - t0)
