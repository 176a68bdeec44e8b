"""Shared fixtures.

Third-party data is read from ``../shared/data`` beside the checkout (override with
``HEADRECON_SHARED_DATA``). A test whose prerequisite is missing (that data, Ray, the
landmark networks, offscreen OpenGL) *fails* under ``CI=true`` and skips with a message
saying what is missing elsewhere: one helper, :func:`unavailable`, decides.

Ray: a test that needs it takes the ``needs_ray`` fixture (a module:
``pytestmark = pytest.mark.usefixtures("needs_ray")``) and gets the ``ray`` marker, so
``pytest -m ray`` runs them all; ``scripts/test.sh`` installs the ``ray`` extra under
``CI=true``.
"""

from __future__ import annotations

import os
import tarfile
from pathlib import Path
from typing import NoReturn

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
# Unpacked third-party data and other slow-to-build test inputs are kept here between runs.
TEST_CACHE = Path(os.environ.get("HEADRECON_TEST_CACHE", REPO / ".cache" / "tests"))
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def unavailable(msg: str) -> NoReturn:
    """A test's prerequisite is missing: fail under ``CI=true`` (CI runs every test),
    skip with ``msg`` elsewhere."""
    if IN_CI:
        pytest.fail(f"{msg} (CI=true: a missing prerequisite fails)")
    pytest.skip(msg)


def require_data(*parts: str) -> Path:
    """Path under the shared data folder; fail (CI) or skip (elsewhere) when missing."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        unavailable(f"needs {path} (third-party data from ../shared/data; see "
                    f"tests/conftest.py)")
    return path


def require_program(*names: str, why: str) -> str:
    """The first of ``names`` found on PATH; fail (CI) or skip (elsewhere) when none is
    (scripts/setup.sh installs the system programs the tests use where it may)."""
    import shutil

    for name in names:
        found = shutil.which(name)
        if found:
            return found
    unavailable(f"needs {' or '.join(names)} on PATH ({why}; scripts/setup.sh installs it "
                "as root)")


def require_ray():
    """The ``ray`` module; fail (CI) or skip (elsewhere) when it does not import."""
    from headrecon.runner import RAY_INSTALL_HINT

    try:
        import ray
    except ImportError as exc:
        unavailable(f"needs ray ({RAY_INSTALL_HINT}; in a checkout HEADRECON_EXTRAS=ray "
                    f"bash scripts/setup.sh): {exc}")
    return ray


@pytest.fixture
def needs_ray():
    """The ``ray`` module (:func:`require_ray`); its tests get the ``ray`` marker."""
    return require_ray()


@pytest.fixture(scope="session")
def ict_dir() -> Path:
    """The unpacked ``FaceXModel/`` folder of ICT-FaceKit (extracted once, then reused)."""
    archive = require_data("ict-facekit", "FaceXModel.tar.xz")
    out = TEST_CACHE / "ict-facekit"
    done = out / ".complete"
    if not done.exists():
        out.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tar:
            tar.extractall(out, filter="data")
        done.touch()
    return out / "FaceXModel"


@pytest.fixture(scope="session")
def sfm_dir() -> Path:
    """The Surrey Face Model folder (``sfm_shape_3448.bin`` and friends)."""
    return require_data("sfm")


def _source_hash(*modules: str) -> str:
    """Short hash of library source files, so cached imports follow code changes."""
    import hashlib

    h = hashlib.sha1()
    for m in modules:
        h.update((REPO / "headrecon" / m).read_bytes())
    return h.hexdigest()[:12]


@pytest.fixture(scope="session")
def ict_model(ict_dir: Path):
    """ICT-FaceKit imported once per session (``headrecon.Model``, mm).

    The native ``.npz`` is cached under ``TEST_CACHE/models`` keyed by a hash of the
    importer's source, so later runs load it in about a second.
    """
    from headrecon.io import load_ict_facekit, load_model, save_model

    key = _source_hash("io/ict.py", "io/mesh_io.py", "io/_common.py", "io/native.py")
    cached = TEST_CACHE / "models" / f"ict-facekit-{key}.npz"
    if cached.exists():
        return load_model(cached)
    model = load_ict_facekit(ict_dir)
    for stale in cached.parent.glob("ict-facekit-*.npz"):  # imports by older code
        stale.unlink()
    save_model(model, cached)
    return model


@pytest.fixture(scope="session")
def sfm_model(sfm_dir: Path):
    """The Surrey Face Model 3448 with its blendshapes, landmarks and contours."""
    from headrecon.io import load_sfm

    return load_sfm(sfm_dir)


@pytest.fixture(scope="session")
def frl_dir() -> Path:
    """The FRL London photo subset."""
    return require_data("frl-london")


@pytest.fixture(scope="session")
def mediapipe_wheel() -> Path:
    """MediaPipe 0.10.21's wheel in the test cache (``pip download`` on first use)."""
    from headrecon.errors import DependencyError
    from headrecon.landmarks2d.convert import download_mediapipe_wheel

    try:
        return download_mediapipe_wheel(TEST_CACHE / "mediapipe-wheel")
    except DependencyError as exc:
        unavailable(f"needs the mediapipe 0.10.21 wheel from PyPI: {exc}")


@pytest.fixture(scope="session")
def landmark_cache(mediapipe_wheel) -> Path:
    """A cache directory holding the converted ONNX models."""
    from headrecon.errors import DependencyError
    from headrecon.landmarks2d import setup_landmark_models

    cache = TEST_CACHE / "headrecon-cache"
    try:
        setup_landmark_models(cache, wheel=mediapipe_wheel)
    except DependencyError as exc:  # the 'convert' extra (tflite) is not installed
        unavailable(str(exc))
    return cache


@pytest.fixture
def generator() -> torch.Generator:
    """A seeded torch generator (tests are deterministic)."""
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(params=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return getattr(torch, request.param)


def pytest_collection_modifyitems(config, items):
    """Everything under tests/ that touches shared data gets the ``data`` marker; what
    needs Ray, the ``ray`` marker."""
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        if {"ict_dir", "sfm_dir", "frl_dir"} & fixtures:
            item.add_marker(pytest.mark.data)
        if "needs_ray" in fixtures:
            item.add_marker(pytest.mark.ray)
