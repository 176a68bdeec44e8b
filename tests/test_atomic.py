"""headrecon.atomic: complete-or-absent outputs with the user's default permissions."""

import os
import stat

import pytest

from headrecon.atomic import atomic_path, atomic_write_bytes, atomic_write_text, default_file_mode


@pytest.fixture
def umask():
    """Set the process umask for one test and restore it after."""
    saved = os.umask(0o022)
    os.umask(saved)
    yield lambda mask: os.umask(mask)
    os.umask(saved)


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_get_the_mode_a_plain_open_gives(tmp_path, umask, mask, mode):
    umask(mask)
    assert default_file_mode() == mode
    atomic_write_text(tmp_path / "a.json", "{}")
    atomic_write_bytes(tmp_path / "b.bin", b"x")
    with atomic_path(tmp_path / "c.npy") as tmp:
        tmp.write_bytes(b"y")
    with open(tmp_path / "plain.txt", "w") as fh:  # what the user's tools would give
        fh.write("z")
    for name in ("a.json", "b.bin", "c.npy", "plain.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
