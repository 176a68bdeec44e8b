"""The artifact store: stable keys, verified reads, one build under concurrency, SIGKILL."""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from headrecon.artifacts import ArtifactStore, artifact_key, canonical_json
from headrecon.errors import InvalidInputError

SOURCE = "synthetic-default@1:0123456789abcdef"


@dataclass(frozen=True)
class _Cfg:
    ridge: float = 1e-3
    modes: tuple = (1, 2)


def test_key_is_stable_and_independent_of_how_settings_are_spelt():
    a = artifact_key("dense-map", SOURCE, {"b": 1, "a": [1.5, "x"], "c": None})
    b = artifact_key("dense-map", SOURCE, {"c": None, "a": (1.5, "x"), "b": 1})
    assert a == b and len(a) == 16
    # a fixed value: the key of a shipped artifact must not move with the code
    assert artifact_key("k", "s", {}) == artifact_key("k", "s", None) == hashlib.sha256(
            b'{"kind":"k","settings":{},"source_id":"s"}').hexdigest()[:16]
    assert artifact_key("dense-map", SOURCE, {"b": 2}) != \
        artifact_key("dense-map", SOURCE, {"b": 1})
    assert artifact_key("noise", SOURCE, {}) != artifact_key("dense-map", SOURCE, {})
    assert canonical_json(_Cfg()) == '{"modes":[1,2],"ridge":0.001}'


def test_key_refuses_settings_that_cannot_be_written():
    with pytest.raises(InvalidInputError, match="expected JSON values"):
        artifact_key("k", SOURCE, {"p": Path("/x")})
    with pytest.raises(InvalidInputError, match="finite"):
        artifact_key("k", SOURCE, {"p": float("nan")})
    with pytest.raises(InvalidInputError, match="kind"):
        artifact_key("a/b", SOURCE, {})


def test_put_get_and_the_manifest(tmp_path):
    store = ArtifactStore(tmp_path / "a", read_only=())
    assert store.get("thing", SOURCE, {"n": 1}) is None
    art = store.put("thing", SOURCE, {"n": 1}, lambda p: p.write_bytes(b"payload"),
                    suffix=".bin")
    got = store.get("thing", SOURCE, {"n": 1})
    assert got is not None and got.path == art.path and got.path.read_bytes() == b"payload"
    assert got.path == store.path("thing", SOURCE, {"n": 1}, suffix=".bin")
    (rec,) = list(store.records())
    assert rec["kind"] == "thing" and rec["source_id"] == SOURCE and rec["settings"] == {"n": 1}
    assert rec["sha256"] == art.sha256 and rec["headrecon"] and rec["created"]
    assert got.to_dict()["key"] == art.key


def test_a_read_only_root_is_read_and_never_written(tmp_path):
    shipped = ArtifactStore(tmp_path / "shipped", read_only=())
    shipped.put("thing", SOURCE, {}, lambda p: p.write_bytes(b"shipped"))
    store = ArtifactStore(tmp_path / "cache", read_only=(tmp_path / "shipped",))
    got = store.build_once("thing", SOURCE, {}, lambda p: pytest.fail("rebuilt"))
    assert got.path.read_bytes() == b"shipped" and not (tmp_path / "cache" / "thing").exists()


def test_a_torn_payload_is_missing_with_a_warning_and_rebuilt(tmp_path, caplog):
    store = ArtifactStore(tmp_path, read_only=())
    art = store.put("thing", SOURCE, {}, lambda p: p.write_bytes(b"0123456789" * 100))
    art.path.write_bytes(b"0123456789" * 50)  # torn: half of it
    with caplog.at_level(logging.WARNING, logger="headrecon.artifacts"):
        assert store.get("thing", SOURCE, {}) is None
    assert str(art.path) in caplog.text and "torn" in caplog.text
    again = store.build_once("thing", SOURCE, {}, lambda p: p.write_bytes(b"new"))
    assert again.path.read_bytes() == b"new" and store.get("thing", SOURCE, {}) is not None


def test_a_builder_that_fails_or_is_refused_leaves_nothing(tmp_path):
    store = ArtifactStore(tmp_path, read_only=())

    def boom(p):
        p.write_bytes(b"half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        store.build_once("thing", SOURCE, {}, boom)

    def refuse(p):
        raise ValueError("not a valid payload")

    with pytest.raises(ValueError, match="not a valid"):
        store.build_once("thing", SOURCE, {}, lambda p: p.write_bytes(b"x"), verify=refuse)
    assert store.get("thing", SOURCE, {}) is None
    assert sorted(p.name for p in (tmp_path / "thing").iterdir() if p.suffix != ".lock") == []


# ---------------------------------------------------------------- across processes
def _build(root: str, log_path: str, sleep_s: float) -> None:
    store = ArtifactStore(root, read_only=())

    def builder(p: Path) -> None:
        with open(log_path, "a") as f:  # one line per build that ran
            f.write(f"{os.getpid()}\n")
        with open(p, "wb") as f:
            for _ in range(20):
                f.write(os.urandom(4096))
                f.flush()
                time.sleep(sleep_s / 20)

    store.build_once("slow", SOURCE, {"n": 1}, builder)


def _check_one_complete_artifact(root: Path) -> None:
    store = ArtifactStore(root, read_only=())
    art = store.get("slow", SOURCE, {"n": 1})
    assert art is not None and art.path.stat().st_size == 20 * 4096
    names = sorted(p.name for p in (root / "slow").iterdir())
    assert names == sorted([art.path.name, f"{art.key}.json", f"{art.key}.lock"]), names


def test_two_processes_building_one_key_build_it_once_20_times(tmp_path):
    """Twenty rounds of two processes that start the same slow build together: each
    round leaves one build, one complete artifact and no temporary file."""
    ctx = mp.get_context("fork")
    for i in range(20):
        root, log_path = tmp_path / f"r{i}", tmp_path / f"r{i}.log"
        procs = [ctx.Process(target=_build, args=(str(root), str(log_path), 0.2))
                 for _ in range(2)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(60)
        assert [p.exitcode for p in procs] == [0, 0], f"round {i}"
        assert len(log_path.read_text().split()) == 1, f"round {i}: built more than once"
        _check_one_complete_artifact(root)


def test_a_build_killed_midway_is_rebuilt_not_read(tmp_path):
    ctx = mp.get_context("fork")
    root, log_path = tmp_path / "store", tmp_path / "builds.log"
    p = ctx.Process(target=_build, args=(str(root), str(log_path), 5.0))
    p.start()
    deadline = time.monotonic() + 30
    while not (log_path.exists() and log_path.read_text().strip()):
        assert time.monotonic() < deadline, "the build did not start"
        time.sleep(0.05)
    time.sleep(0.5)  # midway through writing its payload
    os.kill(p.pid, signal.SIGKILL)
    p.join(10)
    assert p.exitcode == -signal.SIGKILL
    store = ArtifactStore(root, read_only=())
    assert store.get("slow", SOURCE, {"n": 1}) is None  # the torn temporary file is not read
    assert any(n.name.startswith(".tmp-") for n in (root / "slow").iterdir())
    _build(str(root), str(log_path), 0.0)  # the next run rebuilds it and tidies up
    assert len(log_path.read_text().split()) == 2
    _check_one_complete_artifact(root)
    rec = json.loads((root / "slow" / f"{store.key('slow', SOURCE, {'n': 1})}.json").read_text())
    assert rec["size"] == 20 * 4096
