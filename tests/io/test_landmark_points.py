"""3D landmark files: the same points from .pts, .ljson, .json and .csv."""

import json

import numpy as np
import pytest

from headrecon.errors import FileFormatError
from headrecon.io.landmark_files import read_landmark_points as read_landmarks
from headrecon.landmarks import IBUG68

PTS = np.random.default_rng(0).normal(size=(68, 3)) * 40
ROWS = PTS.tolist()  # python floats: repr round-trips exactly


@pytest.mark.parametrize("suffix", [".pts", ".ljson", ".json", ".csv", "named.json",
                                    "named.csv"])
def test_every_format_reads_the_same_points(tmp_path, suffix):
    path = tmp_path / ("lm" + suffix if suffix.startswith(".") else suffix)
    if suffix == ".pts":
        path.write_text("version: 1\nn_points: 68\n{\n"
                        + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in ROWS) + "}\n")
    elif suffix == ".ljson":
        path.write_text(json.dumps({"version": 2, "labels": [],
                                    "landmarks": {"points": PTS.tolist(), "connectivity": []}}))
    elif suffix == ".json":
        path.write_text(json.dumps(PTS.tolist()))
    elif suffix == ".csv":
        path.write_text("x,y,z\n" + "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in ROWS))
    elif suffix == "named.json":
        path.write_text(json.dumps({n: p.tolist() for n, p in zip(IBUG68, PTS, strict=True)}))
    else:
        path.write_text("".join(f"{n},{x!r},{y!r},{z!r}\n"
                                for n, (x, y, z) in zip(IBUG68, ROWS, strict=True)))
    lm = read_landmarks(path)
    assert list(lm) == list(IBUG68)
    np.testing.assert_array_equal(np.stack(list(lm.values())), PTS)


def test_bad_files_say_what_was_expected(tmp_path):
    (tmp_path / "a.pts").write_text("version: 1\nn_points: 2\n{\n1 2\n3 4\n}\n")
    with pytest.raises(FileFormatError, match="3D points"):
        read_landmarks(tmp_path / "a.pts")
    (tmp_path / "b.json").write_text("[[1, 2, 3]]")
    with pytest.raises(FileFormatError, match="expected 68, 51, 40 or 108 unnamed"):
        read_landmarks(tmp_path / "b.json")
    (tmp_path / "c.txt").write_text("")
    with pytest.raises(FileFormatError, match="expected a landmark file"):
        read_landmarks(tmp_path / "c.txt")
    with pytest.raises(FileFormatError, match="no such"):
        read_landmarks(tmp_path / "none.csv")
