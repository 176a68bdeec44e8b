"""``headrecon reconstruct DIR --address`` on a two-node Ray cluster started here.

The cluster is the recipe of docs/scale-out.md ("A cluster"), on one machine: ``ray start
--head`` with one CPU and a second node joined with ``ray start --address``, with one CPU
too, each a ``--block`` process of this test, with a private temporary folder, free ports
(none of Ray's defaults, so it cannot meet another Ray on the machine) and a random
authentication token. The batch is six small photos made from the committed render:

1. a serial run (in-process, one thread: the workers' setting) is the reference;
2. the cluster run: both nodes run tasks (``worker.ray_node`` in the manifest); node 2's
   worker process is killed (SIGKILL) while it works on its second photo, which is
   recorded as failed while the others finish; every finished photo matches the serial
   run within float noise;
3. the rerun on the cluster skips the finished photos and recomputes only the killed one.

The cluster is stopped by the process ids of its two ``ray start --block`` processes in
the fixture's teardown, also when the test fails: not with ``ray stop``, which stops every
Ray on the machine, other people's included. Needs Linux (``/proc``) and offscreen OpenGL.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from headrecon.runner import MANIFEST, read_manifest

from ..conftest import REPO, unavailable

pytestmark = [pytest.mark.usefixtures("needs_ray"), pytest.mark.render]

EXAMPLE = REPO / "assets" / "example_synthetic.png"
N_PHOTOS = 6
# Vertices in mm and coefficients in standard-normal units; the serial run and the workers
# use one thread each, so they are expected to agree to float32 rounding (measured: 0).
TOLERANCE = 1e-3
START_TIMEOUT_S = 120   # the head's GCS up, the second node registered (each)
RUN_TIMEOUT_S = 300     # one `headrecon reconstruct` command
THREAD_ENV = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                               "LP_NUM_THREADS")}


def _ray_executable() -> Path:
    """The ``ray`` command of this Python's environment (the checkout's .venv in CI)."""
    ray = Path(sys.executable).with_name("ray")
    if not ray.exists():
        unavailable(f"needs the ray command beside {sys.executable}, got no {ray}")
    return ray


def _free_ports(n: int) -> list[int]:
    """``n`` distinct ports that are free on 127.0.0.1 now."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _children() -> dict[int, list[int]]:
    """Parent pid -> child pids of every process (from /proc)."""
    out: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            # the command name in field 2 may hold spaces and parentheses: split after it
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        out.setdefault(ppid, []).append(int(d.name))
    return out


def _descendants(pid: int) -> set[int]:
    kids, out, todo = _children(), set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _title(pid: int) -> str:
    """A process's title (Ray workers: ``ray::IDLE``, ``ray::_ray_execute`` in a task)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(
            errors="replace")
    except OSError:
        return ""


class Cluster:
    """A head and one more node, each a ``ray start --block`` process with one CPU."""

    def __init__(self, root: Path):
        self.root = root
        self.procs: list[subprocess.Popen] = []
        self.logs = []
        self.address = ""
        # The token: Ray 2.61's `ray start` requires one; every process of the cluster
        # and the driver read it from the environment.
        self.env = {**os.environ, **THREAD_ENV, "RAY_AUTH_TOKEN": secrets.token_hex(32),
                    "RAY_worker_niceness": "0", "RAY_USAGE_STATS_ENABLED": "0"}

    def _start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.root / f"{name}.log", "w")  # noqa: SIM115 - closed in stop()
        self.logs.append(log)
        common = ["--num-cpus", "1", "--block", "--disable-usage-stats",
                  "--temp-dir", str(self.root / "ray"),
                  "--object-store-memory", str(200 * 2**20),
                  "--min-worker-port", "0", "--max-worker-port", "0"]
        p = subprocess.Popen([str(_ray_executable()), "start", *args, *common], stdout=log,
                             stderr=subprocess.STDOUT, env=self.env, start_new_session=True)
        self.procs.append(p)
        return p

    def _node_args(self, ports: list[int]) -> list[str]:
        names = ("--node-manager-port", "--object-manager-port",
                 "--dashboard-agent-listen-port", "--dashboard-agent-grpc-port",
                 "--runtime-env-agent-port", "--metrics-export-port")
        return [a for n, p in zip(names, ports, strict=True) for a in (n, str(p))]

    def _wait(self, what: str, ok, timeout: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            for p in self.procs:
                if p.poll() is not None:
                    raise RuntimeError(f"{what}: expected a running `ray start`, got exit "
                                       f"{p.returncode}: {self.log_tail()}")
            if ok():
                return
            time.sleep(0.5)
        raise TimeoutError(f"{what}: expected within {timeout:.0f} s, got nothing: "
                           f"{self.log_tail()}")

    def _gcs_up(self) -> bool:
        with socket.socket() as s:
            s.settimeout(1)
            return s.connect_ex(("127.0.0.1", self.port)) == 0

    def start(self) -> None:
        ports = _free_ports(13)
        self.port = ports[0]
        self.address = f"127.0.0.1:{self.port}"
        self.head = self._start("head", ["--head", "--port", str(self.port),
                                         "--include-dashboard", "false",
                                         *self._node_args(ports[1:7])])
        self._wait("the Ray head's GCS port", self._gcs_up, START_TIMEOUT_S)
        self.node = self._start("node", ["--address", self.address,
                                         *self._node_args(ports[7:13])])
        # both nodes registered, as the cluster itself says (a driver of its own)
        check = ("import sys, time, ray\n"
                 "ray.init(address=sys.argv[1], logging_level='ERROR')\n"
                 "t = time.monotonic()\n"
                 "while (sum(n['Alive'] for n in ray.nodes()) < 2\n"
                 "       and time.monotonic() - t < float(sys.argv[2])):\n"
                 "    time.sleep(0.5)\n"
                 "print(sum(n['Alive'] for n in ray.nodes()))\n")
        r = subprocess.run([sys.executable, "-c", check, self.address,
                            str(START_TIMEOUT_S)], env=self.env, capture_output=True,
                           text=True, timeout=START_TIMEOUT_S + 60)
        alive = r.stdout.strip().splitlines()[-1:] or ["?"]
        if alive != ["2"]:
            raise RuntimeError(f"the cluster: expected 2 alive nodes, got {alive[0]}: "
                               f"{r.stderr[-1500:]} {self.log_tail()}")

    def log_tail(self) -> str:
        return " | ".join(f"{p.name}: {p.read_text()[-600:]}"
                          for p in sorted(self.root.glob("*.log")))

    def stop(self) -> None:
        """SIGTERM each ``ray start --block`` (it stops its node's Ray processes), then
        SIGKILL whatever of theirs is left."""
        left = set()
        for p in reversed(self.procs):
            left |= _descendants(p.pid)
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(self.procs):
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        for pid in left:  # Ray's workers are in process groups of their own
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        for f in self.logs:
            f.close()


@pytest.fixture
def ray_cluster():
    if not sys.platform.startswith("linux"):
        pytest.skip("the cluster test reads /proc (Linux)")
    # A short path: Ray's Unix sockets live under it (at most 107 bytes).
    root = Path(tempfile.mkdtemp(prefix="hr-ray-", dir="/tmp"))
    cluster = Cluster(root)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.stop()
        shutil.rmtree(root, ignore_errors=True)


def _photos(folder: Path) -> Path:
    """Six 384x384 photos from the committed render: mirrored or not, cropped at three
    offsets (different bytes, different fits)."""
    from PIL import Image

    folder.mkdir()
    src = Image.open(EXAMPLE).convert("RGB")
    w, h = src.size
    for k in range(N_PHOTOS):
        off = 12 * (k // 2)
        im = src.crop((off, off // 2, w - 24 + off, h - 24 + off // 2)).resize((384, 384))
        if k % 2:
            im = im.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        im.save(folder / f"photo{k}.png")
    return folder


def _command(args: list) -> list[str]:
    return [sys.executable, "-m", "headrecon", "reconstruct", *map(str, args)]


def _env(cluster: Cluster | None = None) -> dict:
    """This checkout first on the path (the workers get it from the driver), one thread."""
    path = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**(cluster.env if cluster else os.environ), **THREAD_ENV, "PYTHONPATH": path}
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def _run(args: list, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(_command(args), cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S)


def _outputs(out: Path, records: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Input name -> (head vertices mm, identity coefficients) of every ok record."""
    from headrecon.io import read_mesh

    res = {}
    for r in records:
        if r["status"] == "ok":
            d = Path(r["output"])
            params = json.loads((d / "parameters.json").read_text())
            res[Path(r["input"]).name] = (read_mesh(d / "head.ply").vertices,
                                          np.asarray(params["identity"], float))
    return res


def _max_diff(a: dict, b: dict) -> float:
    assert set(a) <= set(b), (sorted(a), sorted(b))
    return max(max(float(np.abs(a[k][0] - b[k][0]).max()),
                   float(np.abs(a[k][1] - b[k][1]).max())) for k in a)


def _kill_node2_worker_in_its_second_photo(proc: subprocess.Popen, out: Path,
                                           cluster: Cluster) -> dict:
    """While ``proc`` (the cluster run) goes on: once a worker of node 2 has finished a
    photo and is working on the next (its title ``ray::_ray_execute``), SIGKILL it."""
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < RUN_TIMEOUT_S:
        node2 = _descendants(cluster.node.pid)
        done = [r for r in read_manifest(out / MANIFEST)
                if r["status"] == "ok" and (r.get("worker") or {}).get("pid") in node2]
        for r in done:
            pid = r["worker"]["pid"]
            if _title(pid).startswith("ray::_ray_execute"):
                os.kill(pid, signal.SIGKILL)
                return {"pid": pid, "ray_node": r["worker"]["ray_node"],
                        "after": Path(r["input"]).name}
        time.sleep(0.05)
    return {}


@pytest.fixture
def offscreen_gl() -> None:
    """reconstruct renders an overlay and a turntable: offscreen OpenGL must work."""
    from headrecon.errors import DependencyError
    from headrecon.render import Renderer

    try:
        Renderer(8, 8).close()
    except DependencyError as exc:
        unavailable(f"no offscreen OpenGL: {exc}")


@pytest.mark.slow  # 66-130 s: over the default run's 10-minute budget (`-m slow` runs it)
def test_reconstruct_on_a_two_node_cluster_matches_serial_and_resumes_after_a_kill(
        offscreen_gl, tmp_path, landmark_cache, ray_cluster):
    photos = _photos(tmp_path / "photos")
    base = [photos, "--cache-dir", landmark_cache]
    t0 = time.perf_counter()
    serial = _run([*base, "-o", tmp_path / "serial", "--threads", 1], _env())
    t_serial = time.perf_counter() - t0
    assert serial.returncode == 0, serial.stderr[-3000:]
    ref = _outputs(tmp_path / "serial", read_manifest(tmp_path / "serial" / MANIFEST))
    assert len(ref) == N_PHOTOS

    # the cluster run, node 2's worker killed in its second photo
    out = tmp_path / "cluster"
    env = _env(ray_cluster)
    t0 = time.perf_counter()
    proc = subprocess.Popen(_command([*base, "-o", out, "--address", ray_cluster.address]),
                            cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        killed = _kill_node2_worker_in_its_second_photo(proc, out, ray_cluster)
        _, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    t_cluster = time.perf_counter() - t0
    assert killed, f"node 2 never worked on a second photo: {err[-3000:]}"
    assert proc.returncode == 1, err[-3000:]  # one input failed
    first = read_manifest(out / MANIFEST)
    assert len(first) == N_PHOTOS
    failed = {Path(r["input"]).name: r["error"] for r in first if r["status"] == "failed"}
    ok = [r for r in first if r["status"] == "ok"]
    assert len(failed) == 1 and len(ok) == N_PHOTOS - 1, first
    assert "WorkerCrashedError" in next(iter(failed.values())) or \
        "died" in next(iter(failed.values())), failed
    per_node: dict[str, int] = {}
    for r in ok:
        per_node[r["worker"]["ray_node"]] = per_node.get(r["worker"]["ray_node"], 0) + 1
    assert len(per_node) == 2 and killed["ray_node"] in per_node, per_node
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no tmp folder
    assert not (out / Path(next(iter(failed))).stem).exists()
    d_cluster = _max_diff(_outputs(out, ok), ref)

    # the rerun recomputes only what the kill left missing
    t0 = time.perf_counter()
    again = _run([*base, "-o", out, "--address", ray_cluster.address], env)
    t_rerun = time.perf_counter() - t0
    assert again.returncode == 0, again.stderr[-3000:]
    second = read_manifest(out / MANIFEST)[N_PHOTOS:]
    status = {Path(r["input"]).name: r["status"] for r in second}
    assert {k for k, s in status.items() if s == "ok"} == set(failed), status
    assert {k for k, s in status.items() if s == "skipped"} == \
        {Path(r["input"]).name for r in ok}, status
    d_rerun = _max_diff(_outputs(out, second), ref)
    d_all = _max_diff(_outputs(out, ok + second), ref)
    assert d_all <= TOLERANCE, (d_cluster, d_rerun)

    names = {n: f"node{i + 1}" for i, n in enumerate(
        sorted(per_node, key=lambda n: n == killed["ray_node"]))}  # node2: the killed one
    print(f"\ncluster figures: serial {t_serial:.1f} s; cluster run {t_cluster:.1f} s, tasks "
          f"per node (ok) {{{', '.join(f'{names[n]}: {c}' for n, c in per_node.items())}}}, "
          f"node2 worker pid {killed['pid']} killed after {killed['after']}, failed "
          f"{sorted(failed)}; rerun {t_rerun:.1f} s: recomputed "
          f"{sorted(k for k, s in status.items() if s == 'ok')}, skipped "
          f"{sum(s == 'skipped' for s in status.values())}; max |cluster - serial| "
          f"{d_cluster:.3g}, |rerun - serial| {d_rerun:.3g} (mm / coefficients)")
