"""Running the ear-landmark network (ONNX, onnxruntime on the CPU) and finding its weights.

Where the weights come from (``docs/ears.md``):

* ``"default"`` — the synthetic network fine-tuned on the FRL London training people
  (CC BY 4.0, 50 people; the 20 of ``headrecon.ears.train.frl_split`` held out), committed
  as ``headrecon/models/ear_landmarks_frl.onnx`` (package data; attribution in NOTICE and
  models/README.md), so it works on a fresh machine;
* ``"synthetic"`` — the network trained only on the project's own synthetic renders
  (``headrecon/models/ear_landmarks_synthetic.onnx``, also package data; it has seen no
  photo);
* any other name — ``cache_dir()/ears/<name>.onnx``, built by ``headrecon ears-train``
  (e.g. ``ict`` from ICT-FaceKit renders); also ``default`` / ``synthetic`` when the
  packaged file is absent;
* a path to an ``.onnx`` file.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import numpy as np

from .._validate import as_array
from ..cache import cache_dir as _cache_dir
from ..errors import FileFormatError, ModelNotFoundError
from ..landmarks2d._onnx import session as onnx_session
from .crop import CROP_SIZE
from .definitions import N_EAR_POINTS

__all__ = ["EarLandmarker", "find_ear_model", "PACKAGED_MODEL", "PACKAGED_MODELS"]

#: package-relative files of the committed networks, by name
PACKAGED_MODELS = {
    "default": "models/ear_landmarks_frl.onnx",
    "synthetic": "models/ear_landmarks_synthetic.onnx",
}
PACKAGED_MODEL = PACKAGED_MODELS["default"]


def find_ear_model(spec: str | os.PathLike[str] | None = None,
                   cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """The ``.onnx`` file named by ``spec`` (see the module docstring)."""
    text = "default" if spec is None else os.fspath(spec)
    if text.endswith(".onnx") or os.sep in text:
        p = Path(text)
        if not p.is_file():
            raise ModelNotFoundError(f"{p}: no such ear-landmark model file")
        return p
    if text in PACKAGED_MODELS:
        packaged = resources.files("headrecon").joinpath(PACKAGED_MODELS[text])
        if packaged.is_file():
            return Path(str(packaged))
    p = _cache_dir(cache_dir) / "ears" / f"{text}.onnx"
    if p.is_file():
        return p
    raise ModelNotFoundError(
        f"ear-landmark model {text!r}: not packaged and not in {p.parent} "
        f"(build it with `headrecon ears-train --name {text} ...`, see docs/ears.md)"
    )


class EarLandmarker:
    """The ONNX ear network: ``(B, S, S)`` grey crops in [0, 1] -> ``(B, 20, 2)`` crop px.

    Args:
        model: a spec for :func:`find_ear_model` (default: the packaged FRL-fine-tuned
            network; ``"synthetic"``: the synthetic-only one).
        threads: onnxruntime intra-op threads (0 = its default).
    """

    def __init__(self, model: str | os.PathLike[str] | None = None, *, threads: int = 0,
                 cache_dir: str | os.PathLike[str] | None = None) -> None:
        self.path = find_ear_model(model, cache_dir)
        self._sess = onnx_session(self.path, threads)
        meta = self._sess.get_modelmeta().custom_metadata_map
        self.metadata: dict[str, str] = dict(meta)
        shape = self._sess.get_inputs()[0].shape
        if list(shape[1:]) != [1, CROP_SIZE, CROP_SIZE]:
            raise FileFormatError(self.path, f"expected input (B, 1, {CROP_SIZE}, {CROP_SIZE}),"
                                  f" got {shape}")

    def __call__(self, crops: np.ndarray) -> np.ndarray:
        x = as_array(crops, "crops", shape=(None, CROP_SIZE, CROP_SIZE), dtype=np.float32)
        out = self._sess.run(None, {"crops": np.ascontiguousarray(x[:, None])})[0]
        if out.shape[1:] != (N_EAR_POINTS, 2):
            raise FileFormatError(self.path, f"expected output (B, {N_EAR_POINTS}, 2), "
                                  f"got {out.shape}")
        return out.astype(np.float64)
