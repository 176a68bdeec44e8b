"""Third-party data for benchmarks, read from ``../shared/data`` beside the checkout
(``HEADRECON_SHARED_DATA`` overrides), unpacked and imported into the repo's ignored
``.cache/benchmarks/`` once, the way the tests do it. Nothing here is committed."""

from __future__ import annotations

import hashlib
import os
import tarfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HEADRECON_SHARED_DATA", REPO.parent / "shared" / "data"))
CACHE = REPO / ".cache" / "benchmarks"


def shared(*parts: str) -> Path | None:
    """A path under the shared data folder, or None when it is missing."""
    p = SHARED.joinpath(*parts)
    return p if p.exists() else None


def _source_key(*modules: str) -> str:
    h = hashlib.sha1()
    for m in modules:
        h.update((REPO / "headrecon" / m).read_bytes())
    return h.hexdigest()[:12]


def ict_dir() -> Path | None:
    """The unpacked ``FaceXModel/`` folder of ICT-FaceKit, or None without the data."""
    archive = shared("ict-facekit", "FaceXModel.tar.xz")
    if archive is None:
        return None
    out = CACHE / "ict-facekit"
    if not (out / ".complete").exists():
        out.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tar:
            tar.extractall(out, filter="data")
        (out / ".complete").touch()
    return out / "FaceXModel"


def require_ict_dir(override: str | None = None) -> Path:
    """``override``, else the unpacked ICT-FaceKit folder; exits with a message without it."""
    if override:
        return Path(override)
    d = ict_dir()
    if d is None:
        raise SystemExit(f"needs {SHARED / 'ict-facekit' / 'FaceXModel.tar.xz'} (or --ict)")
    return d


def ict_model():
    """ICT-FaceKit as a native :class:`headrecon.Model` (imported once, cached by the
    importer's source), or None without the data."""
    from headrecon.io import load_ict_facekit, load_model, save_model

    src = ict_dir()
    if src is None:
        return None
    key = _source_key("io/ict.py", "io/mesh_io.py", "io/_common.py", "io/native.py")
    path = CACHE / "models" / f"ict-facekit-{key}.npz"
    if path.exists():
        return load_model(path)
    model = load_ict_facekit(src)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, path)
    return model


def sfm_model():
    """The Surrey Face Model 3448 with its expressions and iBUG map, or None."""
    from headrecon.io import import_model

    d = shared("sfm")
    return None if d is None else import_model("sfm", d)
