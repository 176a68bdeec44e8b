"""Batch reconstruction on Ray: throughput, memory per worker, a two-node cluster, faults,
and ``evaluate reconstruction`` with its views in parallel (headrecon.runner).

Photos: the committed example (``assets/example_synthetic.png``), ``--views`` renders of
the synthetic default's held-out heads (yaws -20..+20 degrees, the evaluation's renders,
written to a temporary folder) and, when ``../shared/data/frl-london`` is there, its first
``--frl`` neutral frontal photos (read in place, never copied).

Sections (each prints its figures):

1. ``headrecon reconstruct PHOTOS -o OUT``, each run a fresh process as a user runs it:
   in-process (serial) with ``--threads 1`` (one torch, BLAS, onnxruntime and llvmpipe
   thread, as each worker has; the baseline) and with the default threads, with
   ``--workers 1`` and with ``--workers 2`` (local Ray started and stopped by the
   command); photos per second of each from the
   command's wall time (imports, model loading and Ray's start included) and after each
   worker's first photo, ``scaling 2 workers / serial: X``, the time Ray takes to start
   and stop (measured apart), each worker's set-up and peak resident memory (manifest);
   then 2 workers with 2 threads each (oversubscribed on 2 cores) against 2 x 1.
2. The same photos on a two-node Ray cluster started here (``ray start --head`` with one CPU
   plus one ``ray start --address`` node with one CPU; stopped after), joined with
   ``--address``; which nodes ran tasks and the largest difference of the outputs (head
   vertices, coefficients) from the serial run, and the same for 2 workers.
3. Faults: the first ``--fault-photos`` photos plus a truncated file, a file that is no
   image and a photo without a face, on 2 workers, one worker process killed (SIGKILL) as
   soon as it has finished its first photo (it dies in its second); the manifest's
   failures, that every other photo finished with complete outputs, and that a rerun
   finishes only what is missing.
4. ``evaluate_reconstruction`` (mode fitted) on ``--eval-heads`` rendered test heads,
   in this process (one thread) and on 2 workers in the same run: wall time of each and
   the largest difference of the per-view errors.

Run: ``.venv/bin/python -m benchmarks batch [--views 10] [--all-yaws]
[--frl 4]
[--eval-heads 8] [--fault-photos 12] [--skip threads,cluster,faults,evaluate,one-worker,
default-threads]``. The
command's fixed costs (Ray's start, each worker's imports and first photo: about 13 s here)
are amortised over the batch: use a few dozen photos for a scaling figure. Needs ray (``pip install
'headrecon[ray]'``) and the landmark networks (``headrecon setup-landmarks``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


YAWS = (-20.0, -10.0, 0.0, 10.0, 20.0)  # the evaluation's yaws, degrees


def _photos(work: Path, views: int, frl: int, all_yaws: bool = False) -> list[Path]:
    from headrecon.evaluation.reconstruction import synthetic_head_test_set
    from headrecon.render import render_test_views, save_png

    out = [REPO / "assets" / "example_synthetic.png"]
    if views:
        tests = synthetic_head_test_set(views)
        for k, v in enumerate(render_test_views(tests, YAWS,
                                                all_yaws=all_yaws, seed=3)):
            out.append(save_png(work / f"render{k:02d}_yaw{v.yaw_deg:+.0f}.png", v.image))
    frl_dir = REPO.parent / "shared" / "data" / "frl-london" / "neutral_front"
    if frl and frl_dir.is_dir():
        out += sorted(frl_dir.glob("*.jpg"))[:frl]
    elif frl:
        print(f"(no {frl_dir}: FRL photos left out)")
    return out


def _cli(argv: list) -> tuple[int, float]:
    """Run ``python -m headrecon ...`` in a fresh process from the checkout (what a user
    runs: imports, model loading, Ray's start all count); (exit code, wall seconds)."""
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "headrecon", *map(str, argv)], cwd=REPO,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if r.returncode not in (0, 1):
        print(r.stderr[-2000:], file=sys.stderr)
    return r.returncode, time.perf_counter() - t


def _steady_rate(records: list[dict]) -> float:
    """Photos per second after each worker's first photo: per worker, (photos - 1) over
    the time from the end of its first to the end of its last, summed over workers."""
    by: dict[int, list[float]] = {}
    for r in records:
        if r["status"] == "ok" and r.get("worker"):
            by.setdefault(r["worker"]["pid"], []).append(r["worker"]["ended"])
    rate = 0.0
    for ends in by.values():
        ends.sort()
        if len(ends) >= 2 and ends[-1] > ends[0]:
            rate += (len(ends) - 1) / (ends[-1] - ends[0])
    return rate


def _records(out: Path) -> list[dict]:
    from headrecon.runner import MANIFEST, read_manifest

    return read_manifest(out / MANIFEST)


def _outputs(out: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """folder -> (head vertices, predicted coefficients) of every finished photo."""
    from headrecon.io import read_mesh

    res = {}
    for r in _records(out):
        if r["status"] == "ok":
            d = Path(r["output"])
            params = json.loads((d / "parameters.json").read_text())
            res[d.name] = (read_mesh(d / "head.ply").vertices, np.asarray(params["identity"]))
    return res


def _max_diff(a: dict, b: dict) -> float:
    if set(a) != set(b):
        return float("inf")
    return max(max(float(np.abs(a[k][0] - b[k][0]).max()), float(np.abs(a[k][1] - b[k][1])
                                                                  .max())) for k in a)


def _worker_memory(records: list[dict]) -> dict[int, float]:
    peak: dict[int, float] = {}
    for r in records:
        if r.get("worker") and r.get("peak_rss_mb"):
            pid = r["worker"]["pid"]
            peak[pid] = max(peak.get(pid, 0.0), r["peak_rss_mb"])
    return peak


def _ray_start_seconds() -> float:
    import ray

    from headrecon.runner import worker_env

    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING",
             runtime_env={"env_vars": worker_env(1)}, _system_config={"worker_niceness": 0})

    @ray.remote(num_cpus=1)
    def noop() -> int:
        return os.getpid()

    ray.get([noop.remote() for _ in range(2)])
    ray.shutdown()
    return time.perf_counter() - t


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _two_node_cluster(tmp: Path):
    """``ray start --head`` (1 CPU) and one ``ray start --address`` node (1 CPU), each a
    ``--block`` process of ours, stopped by their process ids afterwards."""
    ray_bin = Path(sys.executable).with_name("ray")
    port = _free_port()
    common = ["--num-cpus", "1", "--block", "--disable-usage-stats",
              "--object-store-memory", str(400 * 2**20)]
    # Ray 2.61's `ray start` needs an authentication token; the nodes, this process's
    # ray.init and the `headrecon --address` driver read it from the environment
    saved_token = os.environ.get("RAY_AUTH_TOKEN")
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
    # workers at nice 0 as the local Ray of --workers (docs/scale-out.md)
    env = {**os.environ, "RAY_worker_niceness": "0"}
    logs = [open(tmp / "ray-head.log", "w"), open(tmp / "ray-node.log", "w")]
    procs = [subprocess.Popen([str(ray_bin), "start", "--head", "--port", str(port),
                               "--include-dashboard", "false", "--temp-dir",
                               str(tmp / "ray"), *common], stdout=logs[0],
                              stderr=subprocess.STDOUT, start_new_session=True, env=env)]
    address = f"127.0.0.1:{port}"
    try:
        import ray

        for _ in range(60):  # the head answers once the GCS is up
            time.sleep(1)
            try:
                ray.init(address=address, logging_level="WARNING")
                break
            except Exception:  # noqa: BLE001 - not up yet
                continue
        else:
            raise RuntimeError(f"the Ray head did not start: {tmp / 'ray-head.log'}")
        procs.append(subprocess.Popen([str(ray_bin), "start", "--address", address,
                                       *common], stdout=logs[1], stderr=subprocess.STDOUT,
                                      start_new_session=True, env=env))
        for _ in range(60):
            if sum(n["Alive"] for n in ray.nodes()) >= 2:
                break
            time.sleep(1)
        nodes = sum(n["Alive"] for n in ray.nodes())
        ray.shutdown()
        yield address, nodes
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs:
            f.close()
        if saved_token is None:
            os.environ.pop("RAY_AUTH_TOKEN", None)


def _kill_after_first(out: Path, killed: list[int]) -> threading.Thread:
    """Kill (SIGKILL) the worker of the first photo that finishes: it has started on its
    next photo, which dies with it."""

    def watch() -> None:
        for _ in range(3000):
            for r in _records(out) if (out / "manifest.jsonl").exists() else []:
                if r["status"] == "ok" and r.get("worker"):
                    pid = r["worker"]["pid"]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.1)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def _complete(folder: Path) -> bool:
    """Every file the task's summary names exists, and the task file says it finished."""
    meta = json.loads((folder / "task.json").read_text())
    files = meta["summary"]["files"].values()
    return all(Path(f).is_file() and Path(f).stat().st_size > 0 for f in files)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=10, help="rendered synthetic heads")
    ap.add_argument("--all-yaws", action="store_true",
                    help="render every head at all five yaws (5 photos per head) instead "
                    "of one yaw per head: a large batch (the held-out heads are 60)")
    ap.add_argument("--frl", type=int, default=4, help="FRL London photos (when present)")
    ap.add_argument("--eval-heads", type=int, default=8, help="views of section 4")
    ap.add_argument("--fault-photos", type=int, default=12,
                    help="good photos in the batch of section 3")
    ap.add_argument("--skip", default="", help="comma list of: scaling (one-worker, "
                    "default-threads: parts of it), threads, cluster, "
                    "faults, evaluate")
    ap.add_argument("--keep", default=None, help="keep the outputs in this folder")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))

    import torch

    torch.set_num_threads(1)
    from headrecon.runner import RAY_INSTALL_HINT, ray_available

    if not ray_available():
        sys.exit(f"benchmarks/batch.py needs ray: {RAY_INSTALL_HINT}")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="headrecon-batch-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f} (before), "
          f"work folder {work}")
    photos = _photos(work / "photos", args.views, args.frl, args.all_yaws)
    n = len(photos)
    n_renders = args.views * (len(YAWS) if args.all_yaws else 1)
    print(f"photos: {n} (example + {n_renders} renders of {args.views} heads + "
          f"{n - 1 - n_renders} FRL)")
    # the model's regressor is built and cached before any timing
    rc, secs = _cli(["reconstruct", photos[0], "-o", work / "warmup"])
    print(f"warm-up (one photo in a fresh process; builds caches): {secs:.1f} s, exit {rc}")

    serial = None
    if "scaling" not in skip or "cluster" not in skip:
        rc, t_serial = _cli(["reconstruct", *photos, "-o", work / "serial", "--threads", 1])
        recs = _records(work / "serial")
        serial = _outputs(work / "serial")
        rss = max(r["peak_rss_mb"] or 0 for r in recs)
        s_rate = _steady_rate(recs)
        print(f"serial (in-process, --threads 1: torch, BLAS, onnxruntime, llvmpipe): "
              f"{t_serial:.1f} s, {n / t_serial:.3f} photos/s ({s_rate:.3f} after the first "
              f"photo), {len(serial)} ok; peak RSS of the process {rss:.0f} MiB")
    t_default = None
    if "scaling" not in skip and "default-threads" not in skip:
        rc, t_default = _cli(["reconstruct", *photos, "-o", work / "serial-default"])
        print(f"serial (in-process, default threads: OMP/BLAS "
              f"{os.environ['OMP_NUM_THREADS']}, onnxruntime and llvmpipe their own): "
              f"{t_default:.1f} s, {n / t_default:.3f} photos/s")
    if "scaling" not in skip:
        t_start = _ray_start_seconds()
        print(f"Ray start + 2 workers' first task + stop (measured apart): {t_start:.1f} s")
        walls, rates = {}, {}
        for w in (2,) if "one-worker" in skip else (1, 2):
            rc, walls[w] = _cli(["reconstruct", *photos, "-o", work / f"workers{w}",
                                 "--workers", w])
            recs = _records(work / f"workers{w}")
            mem = _worker_memory(recs)
            rates[w] = _steady_rate(recs)
            first: dict[int, dict] = {}
            for r in recs:
                if r.get("worker"):
                    pid = r["worker"]["pid"]
                    if pid not in first or r["worker"]["started"] < first[pid]["started"]:
                        first[pid] = r["worker"]
            setup = [w["setup_s"] for w in first.values()]
            print(f"{w} worker(s): {walls[w]:.1f} s, {n / walls[w]:.3f} photos/s "
                  f"({rates[w]:.3f} after each worker's first photo), "
                  f"{sum(r['status'] == 'ok' for r in recs)} ok; peak RSS per worker "
                  + ", ".join(f"{v:.0f} MiB" for v in sorted(mem.values()))
                  + "; worker set-up (shared objects, networks) "
                  + ", ".join(f"{v:.1f} s" for v in setup))
        if 1 in walls:
            print(f"scaling 1 worker / serial: {t_serial / walls[1]:.2f}")
        print(f"scaling 2 workers / serial: {t_serial / walls[2]:.2f}")
        if 1 in walls:
            print(f"scaling 2 workers / 1 worker: {walls[1] / walls[2]:.2f}")
        if t_default is not None:
            print(f"scaling 2 workers / serial with default threads: "
                  f"{t_default / walls[2]:.2f}")
        print(f"scaling after each worker's first photo, 2 workers / serial: "
              f"{rates[2] / s_rate:.2f}")
        if "threads" not in skip:
            rc, t22 = _cli(["reconstruct", *photos, "-o", work / "workers2x2", "--workers", 2,
                            "--threads", 2])
            print(f"2 workers x 2 threads each: {t22:.1f} s, {n / t22:.3f} photos/s: "
                  f"{t22 / walls[2]:.2f}x the time of 2 workers x 1 thread")
        d2 = _max_diff(serial, _outputs(work / "workers2"))
        print(f"max |serial - 2 workers| (head vertices mm, coefficients): {d2:.3g}")

    if "cluster" not in skip:
        with _two_node_cluster(work) as (address, nodes):
            rc, t_cl = _cli(["reconstruct", *photos, "-o", work / "cluster", "--address",
                             address])
            recs = _records(work / "cluster")
        used = {r["worker"].get("ray_node") for r in recs if r.get("worker")}
        nice = sorted({r["worker"].get("nice") for r in recs if r.get("worker")})
        dc = _max_diff(serial, _outputs(work / "cluster"))
        print(f"two-node cluster ({nodes} nodes alive, tasks ran on {len(used)}, worker "
              f"niceness {nice}): "
              f"{t_cl:.1f} s, {n / t_cl:.3f} photos/s, "
              f"{sum(r['status'] == 'ok' for r in recs)} ok; "
              f"max |serial - cluster|: {dc:.3g} ({'identical' if dc == 0 else 'differs'})")

    if "faults" not in skip:
        bad = work / "bad"
        bad.mkdir(exist_ok=True)
        src = photos[0].read_bytes()
        (bad / "truncated.png").write_bytes(src[: len(src) // 3])
        (bad / "garbage.jpg").write_bytes(b"not a jpeg at all" * 100)
        from PIL import Image

        Image.fromarray(np.full((300, 300, 3), 180, np.uint8)).save(bad / "noface.png")
        inputs = [*photos[: args.fault_photos], *sorted(bad.iterdir())]
        out = work / "faults"
        killed: list[int] = []
        watcher = _kill_after_first(out, killed)
        rc, t_f = _cli(["reconstruct", *inputs, "-o", out, "--workers", 2])
        watcher.join(1)
        recs = _records(out)
        failed = {Path(r["input"]).name: r["error"] for r in recs if r["status"] == "failed"}
        ok = [r for r in recs if r["status"] == "ok"]
        complete = all(_complete(Path(r["output"])) for r in ok)
        leftovers = [p.name for p in out.iterdir() if p.name.startswith(".")]
        print(f"faults: {len(inputs)} inputs, worker pid {killed} killed; exit {rc}, "
              f"{len(ok)} ok, {len(failed)} failed in {t_f:.1f} s; finished outputs "
              f"complete: {complete}; temporary folders left: {leftovers}")
        for name, err in sorted(failed.items()):
            print(f"  failed {name}: {err[:150]}")
        rc, t_r = _cli(["reconstruct", *inputs, "-o", out, "--workers", 2])
        again = _records(out)[len(recs):]
        by = {}
        for r in again:
            by.setdefault(r["status"], []).append(Path(r["input"]).name)
        print(f"rerun: exit {rc} in {t_r:.1f} s; " + "; ".join(
            f"{k} {len(v)}" + (f" ({', '.join(sorted(v))})" if k != "skipped" else "")
            for k, v in sorted(by.items())))
        missing = {k for k in failed if k not in {p.name for p in bad.iterdir()}}
        print(f"rerun finished exactly the photos that were missing: "
              f"{set(by.get('ok', [])) == missing} (missing {sorted(missing)})")

    if "evaluate" not in skip and args.eval_heads:
        from headrecon.evaluation.reconstruction import (
            evaluate_reconstruction,
            synthetic_head_test_set,
        )
        from headrecon.io import resolve_model
        from headrecon.reconstruct import cached_regressor
        from headrecon.render import render_test_views
        from headrecon.runner import RunnerConfig

        model = resolve_model("synthetic-head")
        reg = cached_regressor(model)
        tests = synthetic_head_test_set(args.eval_heads)
        views = render_test_views(tests, YAWS)
        res, walls = {}, {}
        for label, runner in (("serial", RunnerConfig(threads=1)),
                              ("2 workers", RunnerConfig(workers=2))):
            t = time.perf_counter()
            (res[label],) = evaluate_reconstruction([("synthetic-head", model)], tests, views,
                                                    modes=("fitted",),
                                                    regressors={"synthetic-head": reg},
                                                    runner=runner)
            walls[label] = time.perf_counter() - t
        d = max(abs(a["mean_mm"] - b["mean_mm"]) for a, b in
                zip(res["serial"].per_view, res["2 workers"].per_view, strict=True))
        print(f"evaluate reconstruction ({len(views)} views, mode fitted): serial "
              f"{walls['serial']:.1f} s, 2 workers {walls['2 workers']:.1f} s, ratio "
              f"{walls['serial'] / walls['2 workers']:.2f}; AUC "
              f"{res['serial'].curve.auc_simpson:.4f} vs "
              f"{res['2 workers'].curve.auc_simpson:.4f}, max per-view |difference| "
              f"{d:.3g} mm")
    print(f"load average {os.getloadavg()[0]:.2f} (after)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    import _results

    sys.exit(_results.run("batch", main))
