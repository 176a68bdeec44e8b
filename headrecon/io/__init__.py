"""Reading and writing models and meshes (a leaf: the core never imports it).

``import headrecon.io`` needs only numpy (and torch through the core); scipy, h5py and
friends are imported by the functions that need them.

Model importers (all return a :class:`headrecon.Model` in millimetres)::

    import_model("ict-facekit", "FaceXModel/")    ICT-FaceKit folder      load_ict_facekit
    import_model("sfm", "share/")                  eos / Surrey .bin       load_sfm
    import_model("lsfm", "all_all_all.mat")        LSFM .mat               load_lsfm
    import_model("lyhm", "LYHM_global.mat")        LYHM .mat               load_lyhm
    import_model("statismo", "model2019.h5")       statismo / BFM HDF5     load_statismo
    import_model("flame", "generic_model.pkl")     FLAME .pkl / .npz       load_flame
    import_model("native", "model.npz")            headrecon .npz          load_model

Model exporters (``headrecon models export --format``; formats and the peers that read
them: ``docs/formats.md``)::

    export_model(model, "native", "m.npz")         headrecon .npz          save_model
    export_model(model, "statismo", "m.h5")        statismo 0.9 HDF5       save_statismo
    export_model(model, "eos", "m.bin")            eos MorphableModel      save_eos
"""

from __future__ import annotations

import os

from ..errors import InvalidInputError
from ..model import Model
from .fit import read_fit_json, write_fit_json
from .mesh_io import read_mesh, write_mesh
from .native import load_model, save_model
from .resolve import resolve_model

__all__ = [
    "EXPORT_FORMATS",
    "read_fit_json",
    "write_fit_json",
    "FORMATS",
    "export_model",
    "import_model",
    "load_flame",
    "load_ict_facekit",
    "load_lsfm",
    "load_lyhm",
    "load_model",
    "load_sfm",
    "load_statismo",
    "read_eos_blendshapes",
    "read_eos_model",
    "read_mesh",
    "resolve_model",
    "save_eos",
    "save_model",
    "save_statismo",
    "write_mesh",
]

FORMATS = ("ict-facekit", "sfm", "lsfm", "lyhm", "statismo", "flame", "native")
EXPORT_FORMATS = ("native", "statismo", "eos")


def load_ict_facekit(path, **kwargs) -> Model:
    """See :func:`headrecon.io.ict.load_ict_facekit`."""
    from .ict import load_ict_facekit as f

    return f(path, **kwargs)


def load_sfm(path, **kwargs) -> Model:
    """See :func:`headrecon.io.eos.load_sfm`."""
    from .eos import load_sfm as f

    return f(path, **kwargs)


def read_eos_model(path):
    """See :func:`headrecon.io.eos.read_eos_model`."""
    from .eos import read_eos_model as f

    return f(path)


def read_eos_blendshapes(path):
    """See :func:`headrecon.io.eos.read_eos_blendshapes`."""
    from .eos import read_eos_blendshapes as f

    return f(path)


def load_lsfm(path, **kwargs) -> Model:
    """See :func:`headrecon.io.lsfm.load_lsfm`."""
    from .lsfm import load_lsfm as f

    return f(path, **kwargs)


def load_lyhm(path, **kwargs) -> Model:
    """See :func:`headrecon.io.lyhm.load_lyhm`."""
    from .lyhm import load_lyhm as f

    return f(path, **kwargs)


def load_statismo(path, **kwargs) -> Model:
    """See :func:`headrecon.io.statismo.load_statismo`."""
    from .statismo import load_statismo as f

    return f(path, **kwargs)


def save_statismo(model: Model, path, **kwargs):
    """See :func:`headrecon.io.statismo.save_statismo`."""
    from .statismo import save_statismo as f

    return f(model, path, **kwargs)


def save_eos(model: Model, path, **kwargs):
    """See :func:`headrecon.io.eos.save_eos`."""
    from .eos import save_eos as f

    return f(model, path, **kwargs)


def load_flame(path, **kwargs) -> Model:
    """See :func:`headrecon.io.flame.load_flame`."""
    from .flame import load_flame as f

    return f(path, **kwargs)


_LOADERS = {
    "ict-facekit": load_ict_facekit,
    "sfm": load_sfm,
    "lsfm": load_lsfm,
    "lyhm": load_lyhm,
    "statismo": load_statismo,
    "flame": load_flame,
    "native": load_model,
}


def import_model(fmt: str, path: str | os.PathLike[str], **kwargs) -> Model:
    """Import a model of format ``fmt`` (one of :data:`FORMATS`) from ``path``.

    Keyword arguments go to the format's loader (e.g. ``scale=`` for LSFM/LYHM/statismo/
    FLAME, ``orthonormalize=`` for ICT/FLAME, ``blendshapes=`` for SFM).
    """
    try:
        loader = _LOADERS[fmt]
    except KeyError:
        raise InvalidInputError(
            f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}"
        ) from None
    return loader(path, **kwargs)


_SAVERS = {"native": save_model, "statismo": save_statismo, "eos": save_eos}


def export_model(model: Model, fmt: str, path: str | os.PathLike[str], **kwargs):
    """Write ``model`` in format ``fmt`` (one of :data:`EXPORT_FORMATS`) to ``path``,
    atomically; returns the path. Keyword arguments go to the format's writer."""
    try:
        saver = _SAVERS[fmt]
    except KeyError:
        raise InvalidInputError(
            f"format: expected one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}"
        ) from None
    return saver(model, path, **kwargs)
