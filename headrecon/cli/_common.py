"""Shared CLI plumbing: output, resolved configs, progress bars, error exits."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from ..io.atomic import atomic_write_text
from ..io.jsonable import dump_json, to_jsonable  # noqa: F401 (the commands import them here)

T = TypeVar("T")

#: headrecon.landmarks2d.landmarker.LANDMARKER_MODELS, without importing the landmark package
#: when the CLI builds its parsers (a test keeps the two equal).
LANDMARKER_MODELS = ("mesh", "attention")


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


def check_output_file(path: str | os.PathLike[str], flag: str = "-o",
                      suffixes: tuple[str, ...] = ()) -> Path:
    """Fail early unless ``path`` can be written as a file: not an existing folder, its
    folder exists writable or can be created, and (with ``suffixes``) its name ends in one
    of them (case-insensitive, e.g. ``(".png",)``). Returns it as a Path."""
    from ..errors import InvalidInputError

    out = Path(path)
    if out.is_dir():
        raise InvalidInputError(f"{flag} {out}: expected a file name, got an existing folder")
    if suffixes and out.suffix.lower() not in suffixes:
        raise InvalidInputError(f"{flag} {out}: expected a {' or '.join(suffixes)} file "
                                f"name, got {out.suffix or 'no extension'}")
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
    """A ``progress(stage, done, total)`` callback drawing one tqdm bar per stage; its
    ``close()`` removes the bars still drawn (call it when the work stops early, so that
    an error message does not follow a half-drawn bar)."""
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

    def close() -> None:
        for bar in bars.values():
            bar.close()

    update.close = close
    return update


# ----------------------------------------------------------------------------- batches

BATCH_ONLY = ("workers", "address", "force", "threads")
_NOT_CONFIG = ("func", "json", "verbose", "command", "output", "inputs", "image", "images",
               *BATCH_ONLY)


def add_device_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu",
                   help="torch device of the fit: cpu (default) or cuda[:N]; onnxruntime "
                   "uses its CUDA provider on cuda when onnxruntime-gpu is installed")


def check_device(device: str) -> str:
    """``device`` if it is ``cpu`` or an available ``cuda[:N]``; a clear error otherwise."""
    from ..errors import InvalidInputError

    kind = str(device).split(":")[0]
    if kind not in ("cpu", "cuda"):
        raise InvalidInputError(f"--device: expected cpu or cuda[:N], got {device!r}")
    if kind == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise InvalidInputError(
                f"--device {device}: expected a CUDA GPU, got none (torch "
                f"{torch.__version__} reports torch.cuda.is_available() False; the set-up "
                f"installs the CPU build of torch, see docs/scale-out.md for the CUDA one)")
    return str(device)


def add_batch_flags(p: argparse.ArgumentParser, force: bool = True,
                    title: str = "batches (a folder, a pattern or several inputs)") -> None:
    """--workers, --address, --threads and (``force``) --force (see headrecon.runner)."""
    g = p.add_argument_group(title)
    g.add_argument("--workers", type=int, default=0,
                   help="start a local Ray with N workers for this command (any N >= 1 "
                   "needs Ray: pip install 'headrecon[ray]'; without Ray the command stops "
                   "before any work; 0, the default: in this process, one input after "
                   "another)")
    g.add_argument("--address", default=None,
                   help="join a running Ray cluster (e.g. auto or HOST:6379) instead "
                   "(needs Ray too)")
    g.add_argument("--threads", type=int, default=None,
                   help="torch/BLAS/onnxruntime/llvmpipe threads per worker (default: 1 per "
                   "Ray worker; in-process: the process's own settings)")
    if force:
        g.add_argument("--force", action="store_true",
                       help="redo inputs whose outputs are already complete")


def runner_config(args: argparse.Namespace):
    """The :class:`headrecon.runner.RunnerConfig` of the batch flags."""
    from ..runner import RunnerConfig

    return RunnerConfig(workers=args.workers, address=args.address,
                        force=getattr(args, "force", False), threads=args.threads)


def check_batch_flags(args: argparse.Namespace) -> None:
    """Stop a command whose batch flags cannot be served before it does anything (the
    entry point calls this for every command with :func:`add_batch_flags`): bad values,
    and ``--workers N`` (N >= 1) or ``--address`` without Ray installed
    (:func:`headrecon.runner.require_ray`; a :class:`~headrecon.errors.DependencyError`
    naming the install command)."""
    from .. import runner as _runner

    cfg = runner_config(args)
    request = (f"--address {args.address}" if args.address
               else f"--workers {args.workers}")
    _runner.require_ray(cfg, request)


def batch_config(args: argparse.Namespace) -> dict:
    """The resolved settings of a batch command (what keys its tasks): every argument
    except the inputs, the output folder and how the batch runs, and the SHA-256 of every
    file an argument names."""
    from ..provenance import file_sha256

    cfg = {k: to_jsonable(v) for k, v in sorted(vars(args).items()) if k not in _NOT_CONFIG}
    # a file named by a setting (a model, a template, landmarks) keys by its content too
    for k, v in list(cfg.items()):
        for i, item in enumerate(v if isinstance(v, list) else [v]):
            if isinstance(item, str) and item not in ("", "-") and Path(item).is_file():
                cfg[f"{k}_sha256" + (f"_{i}" if isinstance(v, list) else "")] = \
                    file_sha256(item)
    return cfg


def batch_progress(total: int, desc: str):
    """A tqdm bar over the inputs with the counts of ok, failed and skipped ones; returns
    ``(callback(record), close())``."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, file=sys.stderr, dynamic_ncols=True, unit="input")
    counts = {"ok": 0, "failed": 0, "skipped": 0}

    def update(record) -> None:
        counts[record.status] = counts.get(record.status, 0) + 1
        bar.set_postfix(done=counts["ok"], failed=counts["failed"], skipped=counts["skipped"],
                        refresh=False)
        bar.update(1)

    return update, bar.close


def run_batch_command(job, inputs, args: argparse.Namespace) -> int:
    """Run ``job`` over ``inputs`` into ``args.output`` with the batch flags of ``args``;
    print a summary (or JSON); exit code 0 when no input failed, 1 otherwise."""
    from ..runner import expand_inputs, run_batch

    runner = runner_config(args)
    total = len(expand_inputs(inputs, job.suffixes))
    from tqdm.contrib.logging import logging_redirect_tqdm

    update, close = batch_progress(total, job.name)
    try:
        with logging_redirect_tqdm():  # log lines above the bar, not through it
            summary = run_batch(job, inputs, args.output, runner, progress=update)
    finally:
        close()
    c = summary.counts
    lines = [f"{job.name}: {c['ok']} done, {c['failed']} failed, {c['skipped']} skipped "
             f"in {summary.seconds:.1f} s; manifest {summary.manifest}"]
    lines += [f"  failed {r.input}: {r.error}" for r in summary.failed]
    emit({"counts": c, "manifest": summary.manifest, "seconds": summary.seconds,
          "failed": [{"input": r.input, "error": r.error} for r in summary.failed]},
         args.json, "\n".join(lines))
    return 0 if not summary.failed else 1


def worker_setup(config: dict, shared: dict) -> dict:
    """A batch worker's once-only set-up (:class:`headrecon.runner.Job` ``setup``):
    onnxruntime follows the device; the context is the shared objects plus the resolved
    arguments."""
    from ..landmarks2d import _onnx

    _onnx.configure(device=config["device"])
    return {**shared, "args": namespace(config)}


def namespace(config: dict, **extra) -> argparse.Namespace:
    """An argparse namespace from a batch config (what the one-input code reads)."""
    return argparse.Namespace(**{**config, **extra})


def refit_sigma(args: argparse.Namespace) -> float:
    """``--ear-refit-sigma`` checked (>= 0, not NaN), or the pipeline's default when unset
    (:data:`headrecon.reconstruct.observe.EAR_REFIT_SIGMA`)."""
    from ..errors import InvalidInputError
    from ..reconstruct.observe import EAR_REFIT_SIGMA

    sigma = getattr(args, "ear_refit_sigma", None)
    if sigma is None:
        return EAR_REFIT_SIGMA
    if not sigma >= 0:      # also NaN
        raise InvalidInputError(f"--ear-refit-sigma: expected a noise >= 0 face sizes, "
                                f"got {sigma}")
    return sigma


def add_fit_settings_flags(p: argparse.ArgumentParser) -> None:
    """``--photometric`` and ``--set`` of the commands that run the reconstruction pipeline
    (read with :func:`pipeline_fit_config`)."""
    p.add_argument("--photometric", action="store_true",
                   help="after the landmark fit, the photometric stage of `headrecon fit`'s "
                        "renders preset (200 steps of weight 1000 on 6000 samples; about 7 s "
                        "more per photo) with the image scale (focal length, distance) held "
                        "at the landmark fit's; the regression then uses the noise "
                        "calibration measured on such fits (`headrecon models calibrate MODEL "
                        "--photometric`). Better heads on renders at the same ears on the "
                        "FRL London photos, a wider outline (docs/reconstruction.md): off "
                        "by default")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="FitConfig override of the face fit, repeatable, after --photometric "
                        "(e.g. iterations=100); a calibration holds only for the settings it "
                        "was measured with")


def pipeline_fit_config(args: argparse.Namespace):
    """The face fit's :class:`headrecon.fitting.FitConfig` of ``--photometric`` / ``--set``
    (None when neither is given: the pipeline's default fit)."""
    from ..fitting.config import pipeline_fit_config as config

    return config(photometric=getattr(args, "photometric", False),
                  overrides=list(getattr(args, "set", None) or []))


def add_ear_refit_flag(p: argparse.ArgumentParser) -> None:
    """``--ear-refit-sigma`` of the commands that run the reconstruction pipeline (read with
    :func:`refit_sigma`)."""
    p.add_argument("--ear-refit-sigma", type=float, default=None, metavar="FACE_SIZES",
                   help="fit again with the detected ear points at this noise (face sizes; "
                   "default 0.01, the setting the shipped calibrations were measured with; "
                   "0: the face-only fit)")



def add_dense_map_flag(p: argparse.ArgumentParser) -> None:
    """``--dense-map refined|initial`` of the commands that fit dense landmarks."""
    p.add_argument("--dense-map", choices=("refined", "initial"), default="refined",
                   help="the model's map of the detector's 468 points: refined (default; "
                        "without one the command stops and names `headrecon models "
                        "dense-map MODEL`, which builds it) or initial (the unrefined NICP "
                        "map, isotropic covariance; recorded as \"dense_map\": \"initial\" "
                        "in fit.json / parameters.json)")


def as_typed(error, model, spec: str):
    """A :class:`~headrecon.errors.MissingArtifactError` whose command names the model as
    the user typed it (``--model out/cfhm.npz``), not by its stored name."""
    from ..errors import MissingArtifactError

    name = model.info.name
    if spec == name or name not in error.command:
        return error
    command = error.command.replace(f" {name}", f" {spec}", 1)
    return MissingArtifactError(str(error).replace(error.command, command),
                                kind=error.kind, command=command)
