"""Set-up: MediaPipe 0.10.21's face detectors and face mesh, converted to ONNX, in the cache.

MediaPipe (Apache-2.0) is the only permissively licensed, offline source of face-landmark
weights on PyPI; its 0.10.21 wheel bundles the BlazeFace short-range and full-range
(sparse) detectors and the 468-point face mesh as ``.tflite``. MediaPipe itself needs
numpy < 2, so it is never imported: the wheel is a zip, the ``.tflite`` files are read out
of it, checked against pinned SHA-256 sums, and translated to ONNX by :mod:`.tflite_graph`.
The result goes to ``cache_dir()/landmarks/`` beside MediaPipe's licence and a NOTICE
naming the source.

Conversion is idempotent: a ``manifest.json`` records the converter version and the hash
of every output; when all outputs are present and match, nothing is done.

Conversion-time needs: ``tflite`` (schema classes) and ``flatbuffers``, the ``convert``
extra. Run-time needs only onnxruntime, numpy and OpenCV.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

from ..cache import cache_dir
from ..errors import DependencyError, FileFormatError, ModelNotFoundError
from ..provenance import file_sha256

__all__ = [
    "MEDIAPIPE_VERSION",
    "MODELS",
    "ConvertedModels",
    "landmark_models_dir",
    "download_mediapipe_wheel",
    "setup_landmark_models",
    "find_landmark_models",
]

log = logging.getLogger(__name__)

MEDIAPIPE_VERSION = "0.10.21"
# Bump when the converter's output changes, so caches are rebuilt.
CONVERTER_VERSION = 1
# The wheel we download (the .tflite files are the same in every platform's wheel; this one
# is named so that `pip download` works from any host).
_WHEEL_PLATFORM = ("manylinux_2_28_x86_64", "3.11")


@dataclass(frozen=True)
class _Source:
    member: str
    sha256: str


# name -> file inside the wheel and its pinned SHA-256 (of MediaPipe 0.10.21's wheel).
MODELS: dict[str, _Source] = {
    "face_detection_short_range": _Source(
        "mediapipe/modules/face_detection/face_detection_short_range.tflite",
        "bbff11cebd1eb27a1e004cae0b0e63ec8c551cbf34a4451148b4908b8db3eca8",
    ),
    "face_landmark": _Source(
        "mediapipe/modules/face_landmark/face_landmark.tflite",
        "1055cb9d4a9ca8b8c688902a3a5194311138ba256bcc94e336d8373a5f30c814",
    ),
    # BlazeFace full range, 192x192 input, weights stored sparse (DENSIFY) in float16.
    "face_detection_full_range_sparse": _Source(
        "mediapipe/modules/face_detection/face_detection_full_range_sparse.tflite",
        "2c3728e6da56f21e21a320433396fb06d40d9088f2247c05e5635a688d45dfe1",
    ),
    # Face mesh with attention (468 points with refined lips and eyes, plus 10 iris points).
    "face_landmark_with_attention": _Source(
        "mediapipe/modules/face_landmark/face_landmark_with_attention.tflite",
        "e06a804e0144f9929eda782122916b35d60c697c3c9344013ca2bbe76a6ce2b4",
    ),
}
# face_landmark_with_attention: which mesh points each refined output replaces, keyed by the
# left_rotation_idx of the Landmarks2TransformMatrix op whose crop it comes from (its
# subset_idxs are the refined points, in output order; checked against MediaPipe's
# refine_landmarks output).
_REFINED_OUTPUTS = {61: "output_lips", 33: "output_left_eye", 362: "output_right_eye"}
_LICENSE_MEMBER = f"mediapipe-{MEDIAPIPE_VERSION}.dist-info/LICENSE"

_NOTICE = f"""\
The ONNX files in this folder were converted by headrecon (headrecon.landmarks2d.convert)
from TensorFlow Lite models distributed in MediaPipe {MEDIAPIPE_VERSION}
(PyPI package "mediapipe", wheel file {{wheel}}):

{{members}}

MediaPipe is Copyright The MediaPipe Authors and is licensed under the Apache License,
Version 2.0; the licence text is in LICENSE-mediapipe.txt beside this notice. The weights
are unchanged except that float16 constants were widened to float32 and the graphs were
re-expressed as ONNX operators (NCHW inside, NHWC at the inputs and outputs).
"""


@dataclass(frozen=True)
class ConvertedModels:
    """Paths of the converted networks.

    Attributes:
        folder: ``cache_dir()/landmarks``.
        detector: BlazeFace short-range, input ``(1, 128, 128, 3)`` in [-1, 1].
        landmarker: face mesh, input ``(1, 192, 192, 3)`` in [0, 1], 468 points.
        landmarker_attention: face mesh with attention (same input; 468 points with
            refined lips and eyes, and 10 iris points).
        converted: False when the outputs were already present and nothing was done.
        detector_full: BlazeFace full-range, input ``(1, 192, 192, 3)`` in [-1, 1].
    """

    folder: Path
    detector: Path
    landmarker: Path
    converted: bool
    detector_full: Path
    landmarker_attention: Path


def landmark_models_dir(cache: str | os.PathLike[str] | None = None) -> Path:
    return cache_dir(cache) / "landmarks"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _paths(folder: Path) -> dict[str, Path]:
    return {name: folder / f"{name}.onnx" for name in MODELS}


def _up_to_date(folder: Path) -> bool:
    manifest = folder / "manifest.json"
    if not manifest.exists():
        return False
    try:
        m = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if m.get("converter_version") != CONVERTER_VERSION:
        return False
    for name, path in _paths(folder).items():
        entry = m.get("models", {}).get(name)
        if not entry or not path.exists() or file_sha256(path) != entry.get("onnx_sha256"):
            return False
    return (folder / "LICENSE-mediapipe.txt").exists() and (folder / "NOTICE").exists()


def find_landmark_models(cache: str | os.PathLike[str] | None = None) -> ConvertedModels:
    """The converted models, or :class:`ModelNotFoundError` saying how to make them."""
    folder = landmark_models_dir(cache)
    paths = _paths(folder)
    missing = [str(p) for p in paths.values() if not p.exists()]
    if missing:
        raise ModelNotFoundError(
            f"face landmark models: expected {', '.join(missing)}; run "
            f"`headrecon setup-landmarks` once (converts MediaPipe {MEDIAPIPE_VERSION}'s "
            "models to ONNX; needs PyPI access or --wheel)"
        )
    return _converted(folder, False)


def _converted(folder: Path, converted: bool) -> ConvertedModels:
    paths = _paths(folder)
    return ConvertedModels(folder, paths["face_detection_short_range"], paths["face_landmark"],
                           converted, paths["face_detection_full_range_sparse"],
                           paths["face_landmark_with_attention"])


def _add_refinement_map(model, graph, source) -> None:
    """Store, as ONNX metadata ``headrecon.refinement`` (JSON), the mesh indices each refined
    output of the attention model replaces."""
    from onnx import helper

    refined = {}
    for op in graph.ops:
        if op.kind == "CUSTOM:Landmarks2TransformMatrix":
            out = _REFINED_OUTPUTS.get(int(op.options["left_rotation_idx"]))
            if out is None:
                raise FileFormatError(source, f"attention model: unexpected crop "
                                              f"{op.options['left_rotation_idx']}")
            refined[out] = [int(i) for i in op.options["subset_idxs"]]
    if set(refined) != set(_REFINED_OUTPUTS.values()):
        raise FileFormatError(source, f"attention model: expected crops for "
                                      f"{sorted(_REFINED_OUTPUTS.values())}, got {sorted(refined)}")
    helper.set_model_props(model, {"headrecon.refinement": json.dumps(refined)})


def download_mediapipe_wheel(dest: str | os.PathLike[str]) -> Path:
    """``pip download`` the MediaPipe 0.10.21 wheel (no dependencies) into ``dest``.

    An existing wheel in ``dest`` is reused.
    """
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    found = sorted(dest.glob(f"mediapipe-{MEDIAPIPE_VERSION}-*.whl"))
    if found:
        return found[0]
    platform, py = _WHEEL_PLATFORM
    cmd = [sys.executable, "-m", "pip", "download", f"mediapipe=={MEDIAPIPE_VERSION}",
           "--no-deps", "--only-binary=:all:", "--platform", platform,
           "--python-version", py, "-d", str(dest), "--quiet"]
    log.info("downloading the MediaPipe %s wheel: %s", MEDIAPIPE_VERSION, " ".join(cmd))
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    except FileNotFoundError as exc:  # pragma: no cover - no pip
        raise DependencyError(f"cannot run pip to fetch MediaPipe: {exc}") from exc
    except subprocess.CalledProcessError as exc:
        raise DependencyError(
            f"pip download mediapipe=={MEDIAPIPE_VERSION} failed (exit {exc.returncode}): "
            f"{exc.stderr.strip()[-500:]}; pass a downloaded wheel with --wheel"
        ) from exc
    found = sorted(dest.glob(f"mediapipe-{MEDIAPIPE_VERSION}-*.whl"))
    if not found:
        raise DependencyError(f"pip download left no mediapipe wheel in {dest}")
    return found[0]


def setup_landmark_models(
    cache: str | os.PathLike[str] | None = None,
    *,
    wheel: str | os.PathLike[str] | None = None,
    force: bool = False,
) -> ConvertedModels:
    """Convert MediaPipe's face detectors and face mesh to ONNX in the cache (idempotent).

    Args:
        cache: cache directory override (default :func:`headrecon.cache.cache_dir`).
        wheel: a MediaPipe 0.10.21 wheel already on disk; default: reuse or ``pip download``
            one into ``cache_dir()/landmarks/download/``.
        force: convert even when up-to-date outputs exist.

    Raises:
        FileFormatError: the wheel is not a zip, lacks a model, or a model's hash differs
            from the pinned one.
        DependencyError: the download or the ``tflite`` package is unavailable.
    """
    from ..atomic import atomic_write_bytes, atomic_write_text
    from .tflite_graph import graph_to_onnx, read_tflite

    folder = landmark_models_dir(cache)
    paths = _paths(folder)
    if not force and _up_to_date(folder):
        return _converted(folder, False)
    wheel_path = Path(wheel) if wheel is not None else download_mediapipe_wheel(
        folder / "download")
    try:
        zf = zipfile.ZipFile(wheel_path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise FileFormatError(wheel_path, f"expected a MediaPipe wheel (zip): {exc}") from exc
    manifest: dict = {"converter_version": CONVERTER_VERSION, "source": {
        "package": "mediapipe", "version": MEDIAPIPE_VERSION, "wheel": wheel_path.name},
        "models": {}}
    with zf:
        names = set(zf.namelist())
        for name, src in MODELS.items():
            if src.member not in names:
                raise FileFormatError(wheel_path, f"expected {src.member} in the wheel")
            data = zf.read(src.member)
            digest = _sha256(data)
            if digest != src.sha256:
                raise FileFormatError(wheel_path, f"{src.member}: expected SHA-256 {src.sha256}, "
                                                  f"got {digest}")
            graph = read_tflite(data, f"{wheel_path}!{src.member}")
            model = graph_to_onnx(graph, name=name, doc=f"MediaPipe {MEDIAPIPE_VERSION} "
                                                        f"{src.member}, converted by headrecon")
            if name == "face_landmark_with_attention":
                _add_refinement_map(model, graph, wheel_path)
            blob = model.SerializeToString()
            atomic_write_bytes(paths[name], blob)
            manifest["models"][name] = {"member": src.member, "tflite_sha256": digest,
                                        "onnx_sha256": _sha256(blob)}
            log.info("converted %s -> %s", src.member, paths[name])
        if _LICENSE_MEMBER not in names:
            raise FileFormatError(wheel_path, f"expected {_LICENSE_MEMBER} in the wheel")
        atomic_write_bytes(folder / "LICENSE-mediapipe.txt", zf.read(_LICENSE_MEMBER))
    members = "\n".join(f"  {s.member}  (sha256 {s.sha256})" for s in MODELS.values())
    atomic_write_text(folder / "NOTICE", _NOTICE.format(wheel=wheel_path.name, members=members))
    atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return _converted(folder, True)
