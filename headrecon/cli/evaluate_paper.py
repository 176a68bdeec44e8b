"""``headrecon evaluate paper -o DIR``: the paper's experiments in one command.

Builds the models and runs Fig. 5 (a, b), Tables 1–2 (with Fig. 8's CED plots) and the
head-from-face-only experiment on the synthetic paper-like regime
(:mod:`headrecon.synthetic.paper`) and, where the shared data folder holds ICT-FaceKit and
the Surrey Face Model, on those (:mod:`headrecon.evaluation.paper`). Writes
``DIR/report.md`` (every number beside the paper's, a verdict per claim), the PNG plots,
``DIR/paper.json`` and ``DIR/evaluate-paper.config.json``. Nothing is written outside
``DIR`` and the cache (the real models are derived from third-party data: keep ``DIR``
out of version control).

Registered from :mod:`headrecon.cli.evaluate` (one line there).
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import threading
import time
from pathlib import Path

from ._common import (
    add_batch_flags,
    add_cache_flag,
    add_json_flag,
    dump_json,
    emit,
    runner_config,
    write_config,
)

log = logging.getLogger(__name__)


def _tree_rss_mb(root: int) -> float:
    """Resident memory of ``root`` and all its descendants (Ray's raylet and workers are
    the driver's descendants), MB, from /proc (0 where /proc is missing)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as fh:
                stat = fh.read()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            with open(f"/proc/{pid}/statm") as fh:
                rss[pid] = int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(pid)
    total, stack = 0, [root]
    while stack:
        p = stack.pop()
        total += rss.get(p, 0)
        stack.extend(children.get(p, []))
    return total / 2**20


class _MemorySampler:
    """Samples the process tree's resident memory every ``interval`` s; ``peak_mb``."""

    def __init__(self, interval: float = 1.0) -> None:
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval,), daemon=True)

    def _run(self, interval: float) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, _tree_rss_mb(me))
            self._stop.wait(interval)

    def __enter__(self) -> _MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, _tree_rss_mb(os.getpid()))


def _peak_memory(tree_sampled_mb: float, driver_mb: float) -> tuple[float, str]:
    """(peak MB, report text) of the process tree. Sampling each second can miss the
    driver's own peak, which ``getrusage`` records exactly, and the tree holds the driver:
    the peak is the larger of the two."""
    peak = max(tree_sampled_mb, driver_mb)
    return peak, (f"{peak:.0f} MB resident (process tree sampled each second: "
                  f"{tree_sampled_mb:.0f} MB; driver alone, getrusage: {driver_mb:.0f} MB)")


def _data_dir(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    env = os.environ.get("HEADRECON_SHARED_DATA")
    return Path(env) if env else Path.cwd().parent / "shared" / "data"


def _real_models(data: Path, cache_dir):
    """(ICT skin head with ear landmarks, SFM) from ``data``, or None when either is
    missing; ICT's archive is unpacked into the cache once."""
    import tarfile

    from ..cache import cache_dir as root
    from ..ears import with_ear_landmarks
    from ..io import load_ict_facekit, load_sfm

    archive = data / "ict-facekit" / "FaceXModel.tar.xz"
    sfm = data / "sfm"
    if not archive.is_file() or not (sfm / "sfm_shape_3448.bin").is_file():
        return None
    dest = root(cache_dir) / "paper" / "ict-facekit"
    if not (dest / ".complete").exists():
        dest.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tar:
            tar.extractall(dest, filter="data")
        (dest / ".complete").touch()
    ict = load_ict_facekit(dest / "FaceXModel")
    head = with_ear_landmarks(ict.marginal(ict.region("skin"), name="ict-facekit-skin"))
    return head, load_sfm(sfm)


def _render(tests, yaws, size):
    from ..render import render_test_views

    return render_test_views(tests, yaws, size=size, seed=0)


def _run_paper(args: argparse.Namespace) -> int:
    from ..errors import InvalidInputError
    from ..evaluation.paper import PaperConfig, run_real, run_synthetic, write_report
    from ..io.atomic import atomic_write_text

    t0 = time.perf_counter()
    cfg = PaperConfig.quick() if args.quick else PaperConfig()
    regimes = ("synthetic", "real") if args.regime == "both" else (args.regime,)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    runner = runner_config(args)

    def say(msg: str) -> None:
        import sys

        sys.stderr.write(f"[{time.perf_counter() - t0:7.0f} s] {msg}\n")
        sys.stderr.flush()

    data = _data_dir(args.data)
    results, skipped = [], []

    def write(mem_mb: float):
        """The report and paper.json of what has run so far (after each regime, so a
        failure in the second leaves the first one's report)."""
        wall = time.perf_counter() - t0
        peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        peak, peak_text = _peak_memory(mem_mb, peak_self)
        header = {
            "command": "headrecon evaluate paper " + " ".join(
                a for a in (f"--workers {args.workers}" if args.workers else "",
                            f"--regime {args.regime}", "--quick" if args.quick else "")
                if a),
            "wall time": f"{wall:.0f} s on {os.cpu_count()} CPUs (load average at the end, "
                         "1/5/15 min: " + " / ".join(f"{x:.1f}" for x in os.getloadavg())
                         + ")",
            "peak memory": peak_text,
            "regimes": ", ".join(r["regime"] for r in results) + (
                f" ({'; '.join(skipped)})" if skipped else ""),
        }
        report = write_report(out, results, header=header)
        doc = {"config": cfg.to_dict(), "wall_seconds": wall, "peak_rss_mb": peak,
               "sampled_tree_peak_rss_mb": mem_mb, "driver_peak_rss_mb": peak_self,
               "skipped": skipped, "regimes": results}
        atomic_write_text(out / "paper.json", dump_json(doc) + "\n")
        return report, doc, wall

    with _MemorySampler() as mem:
        if "synthetic" in regimes:
            results.append(run_synthetic(out, cfg, cache_dir=args.cache_dir,
                                         render_views=_render, runner=runner, progress=say))
            write(mem.peak_mb)
        if "real" in regimes:
            models = _real_models(data, args.cache_dir)
            if models is None:
                msg = (f"real regime skipped: {data} has no ict-facekit/FaceXModel.tar.xz "
                       "and sfm/")
                if args.regime == "real":
                    raise InvalidInputError(f"--regime real: {msg}")
                log.warning(msg)
                skipped.append(msg)
            else:
                results.append(run_real(out, *models, cfg, render_views=_render,
                                        runner=runner, progress=say))
    report, doc, wall = write(mem.peak_mb)
    write_config(out, "evaluate-paper", args, resolved=cfg.to_dict())
    lines = [f"wrote {report}, {out / 'paper.json'} and the plots; {wall:.0f} s, "
             f"peak {doc['peak_rss_mb']:.0f} MB"]
    for r in results:
        held = sum(c["verdict"] == "holds" for c in r["claims"])
        lines.append(f"{r['regime']}: {held} of {len(r['claims'])} claims hold")
        for c in r["claims"]:
            lines.append(f"  {c['verdict']:<18} {c['id']}")
    emit(doc if args.json else {}, args.json, "\n".join(lines))
    return 0


def register_paper(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper",
        help="the paper's experiments (Fig. 5, Tables 1-2, face-only) with verdicts",
        description="Build the models and run the paper's experiments on the synthetic "
        "paper-like regime and, where the shared data is present, on ICT-FaceKit + Surrey: "
        "Fig. 5 (compactness, generalization, specificity; bespoke models against a "
        "random-subset control), Tables 1-2 (fitted and ground-truth faces; Fig. 8 CED "
        "plots) and the head from the face alone. Writes report.md (each number beside "
        "the paper's, a verdict per claim), the PNG plots and paper.json.",
    )
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--regime", default="both", choices=("synthetic", "real", "both"),
                   help="which regime(s); 'both' skips the real one, with a warning, "
                   "when the data is missing")
    p.add_argument("--quick", action="store_true",
                   help="a tiny regime (smoke run, ~2-3 min on 2 cores)")
    p.add_argument("--data", default=None,
                   help="shared data folder with ict-facekit/ and sfm/ (default: "
                   "$HEADRECON_SHARED_DATA or ../shared/data)")
    add_batch_flags(p, force=False, title="fitted views in parallel (headrecon.runner)")
    add_json_flag(p)
    add_cache_flag(p)
    p.set_defaults(func=_run_paper)
