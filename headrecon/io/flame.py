"""FLAME (Li et al. 2017) model files, ``.npz`` or ``.pkl``, read without chumpy.

Layout (``generic_model.pkl`` / ``flame2020``/``flame2023`` releases, or an ``.npz``
conversion with the same keys)::

    v_template   (V, 3)     float, metres
    f            (F, 3)     int, 0-based
    shapedirs    (V, 3, S+E) float, metres per unit coefficient: the first ``n_shape``
                            (300) are identity, the rest (100) expression components
    posedirs     (V, 3, 36) pose correctives         } kept out of the headrecon model:
    J_regressor  (5, V)     joint regressor (sparse) } it is linear in shape and
    weights      (V, 5)     skinning weights         } expression only, without the
    kintree_table (2, 5)                             } jaw/neck/eye joints

The ``.pkl`` files are Python-2 pickles whose arrays are chumpy objects. They are read
with a restricted unpickler: it rebuilds numpy arrays and dtypes, ``scipy.sparse``
matrices, basic containers and a few data builtins (``set``, ``frozenset``, ``complex``,
``slice``, ``object``: chumpy's saved state holds sets), and maps chumpy classes to an
inert placeholder that only keeps the pickled state dict, from which the array ``x`` is
taken. Any other global (functions, classes, ``os.system``, ``eval`` ...) is refused
with a ``FileFormatError``, so a malicious pickle cannot run code. Nothing imports chumpy.

What the importer makes of it:

* positions x ``scale`` (default 1000: metres -> mm);
* identity: FLAME's shape blendshapes are PCA components already scaled so the
  coefficients (betas) are standard normal; they go through
  :func:`headrecon.io._common.pca_from_scaled_modes` (normalised columns if they are
  orthogonal, else an SVD basis with the same distribution and rotated coefficients;
  ``ModelInfo.extra`` says which);
* expression: FLAME's expression directions are PCA components too (standard-normal
  ``psi``), not ARKit-like blendshapes. They are stored as
  :class:`~headrecon.blendshapes.Blendshapes` named ``flame_expr_NNN`` whose offsets are
  the scaled directions, so the blendshape weights *are* FLAME's expression
  coefficients (standard normal, not [0, 1]).
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import numpy as np

from ..blendshapes import Blendshapes
from ..errors import FileFormatError, HeadreconError
from ..model import Model, ModelInfo
from ..provenance import files_source_id
from ._common import checked, faces_from, pca_from_scaled_modes
from .mesh_io import _read_bytes

try:
    from numpy._core import multiarray as _multiarray
except ImportError:  # numpy < 2
    from numpy.core import multiarray as _multiarray

__all__ = ["load_flame", "read_flame_arrays", "restricted_unpickle"]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER_VERSION = "1"


class _Inert:
    """Placeholder for a tolerated class (chumpy, scipy.sparse): keeps only its state.

    ``find_class`` hands out one subclass per pickled class name, so the pickle's
    ``NEWOBJ`` (which needs a real type) works; nothing of the original class runs.
    """

    cls_name = "?"
    state = None
    args: tuple = ()

    def __init__(self, *args) -> None:
        self.args = args

    def __setstate__(self, state) -> None:
        self.state = state


_PLACEHOLDERS: dict[str, type] = {}


def _placeholder(full_name: str) -> type:
    if full_name not in _PLACEHOLDERS:
        _PLACEHOLDERS[full_name] = type("Inert_" + full_name.replace(".", "_"), (_Inert,),
                                        {"cls_name": full_name})
    return _PLACEHOLDERS[full_name]


def _reconstructor(cls, base, state):
    """Safe ``copyreg._reconstructor``: only for inert placeholders."""
    if not (isinstance(cls, type) and issubclass(cls, _Inert)) or base is not object:
        raise pickle.UnpicklingError("copyreg._reconstructor for a non-placeholder class")
    return object.__new__(cls)


_TOLERATED_PREFIXES = ("chumpy.", "scipy.sparse.")

# Builtins a pickle may call: constructors of plain data that run no code of the pickle's
# choosing. chumpy's saved state holds sets (``_dirty_vars`` ...), which a Python-2
# protocol-2 pickle names ``__builtin__.set``. Anything else (eval, exec, getattr,
# __import__, open ...) stays refused.
_SAFE_BUILTINS = {"set": set, "frozenset": frozenset, "complex": complex, "slice": slice,
                  "object": object}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        full = f"{module}.{name}"
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name in (
            "_reconstruct", "scalar"
        ):
            return getattr(_multiarray, name)
        if full in ("numpy.ndarray", "numpy.dtype"):
            return getattr(np, name)
        if full == "copyreg._reconstructor" or full == "copy_reg._reconstructor":
            return _reconstructor
        if full == "_codecs.encode":  # protocol-2 pickles of bytes (numpy array data)
            import codecs

            return codecs.encode
        if module in ("__builtin__", "builtins") and name in _SAFE_BUILTINS:
            return _SAFE_BUILTINS[name]
        if module.startswith(_TOLERATED_PREFIXES) or module in ("chumpy", "scipy.sparse"):
            return _placeholder(full)
        raise pickle.UnpicklingError(f"refusing global {full!r} (only numpy arrays, scipy "
                                     "sparse matrices, basic containers and data builtins "
                                     f"{sorted(_SAFE_BUILTINS)} are allowed)")


def _loads(data: bytes):
    u = _Unpickler(io.BytesIO(data), encoding="latin1")
    # NEWOBJ calls cls.__new__(cls, *args): give placeholders that hook.
    return u.load()


def restricted_unpickle(path: str | os.PathLike[str]) -> object:
    """Unpickle ``path`` allowing only arrays, sparse matrices and containers."""
    path = Path(path)
    data = _read_bytes(path)
    try:
        return _loads(data)
    except pickle.UnpicklingError as exc:
        raise FileFormatError(path, f"unsafe or corrupt pickle: {exc}") from None
    except Exception as exc:  # truncated pickles raise EOFError, ValueError, TypeError...
        raise FileFormatError(path, f"corrupt pickle ({type(exc).__name__}: {exc})") from None


def _to_array(path: Path, key: str, obj) -> np.ndarray:
    """A plain ndarray from an array, chumpy placeholder or sparse placeholder."""
    if isinstance(obj, np.ndarray):
        return obj
    if isinstance(obj, _Inert):
        st = obj.state
        if isinstance(st, tuple) and len(st) == 2:  # (dict, slots) state
            st = {**(st[0] or {}), **(st[1] or {})}
        st = st if isinstance(st, dict) else {}
        if obj.cls_name.startswith("chumpy") and isinstance(st.get("x"), np.ndarray):
            return st["x"]
        if obj.cls_name.startswith("scipy.sparse"):
            try:
                import scipy.sparse as sp

                shape = tuple(st.get("_shape", st.get("shape")))
                kind = obj.cls_name.rsplit(".", 1)[-1].split("_")[0]
                if kind in ("csc", "csr"):
                    cls = sp.csc_matrix if kind == "csc" else sp.csr_matrix
                    m = cls((st["data"], st["indices"], st["indptr"]), shape=shape)
                elif kind == "coo":
                    m = sp.coo_matrix((st["data"], (st["row"], st["col"])), shape=shape)
                else:
                    raise KeyError(kind)
                return m.toarray()
            except (KeyError, TypeError, ValueError) as exc:
                raise FileFormatError(path, f"{key}: unreadable sparse matrix ({exc})") from None
        raise FileFormatError(path, f"{key}: {obj.cls_name} object without array data")
    try:
        return np.asarray(obj)
    except Exception:  # pragma: no cover
        raise FileFormatError(path, f"{key}: not an array ({type(obj).__name__})") from None


def read_flame_arrays(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """FLAME's arrays from an ``.npz`` (``allow_pickle=False``) or a ``.pkl``."""
    path = Path(path).expanduser()
    if path.suffix == ".npz":
        import zipfile

        try:
            with np.load(path, allow_pickle=False) as z:
                if not isinstance(z, np.lib.npyio.NpzFile):  # pragma: no cover
                    raise FileFormatError(path, "expected an .npz archive")
                return {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise FileFormatError(path, "no such file") from None
        except FileFormatError:
            raise
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
            raise FileFormatError(path, f"not a readable .npz of plain arrays ({exc})") from None
    obj = restricted_unpickle(path)
    if not isinstance(obj, dict):
        raise FileFormatError(path, f"expected a pickled dict, got {type(obj).__name__}")
    out = {}
    for k, v in obj.items():
        if isinstance(v, str | bytes | int | float) or v is None:
            continue  # 'bs_style', 'bs_type' ...
        out[str(k)] = _to_array(path, str(k), v)
    return out


def load_flame(
    path: str | os.PathLike[str],
    *,
    n_shape: int = 300,
    scale: float = 1000.0,
    orthonormalize: bool | None = None,
    name: str = "flame",
) -> Model:
    """Import a FLAME model (layout and conventions in the module docstring)."""
    path = Path(path).expanduser()
    arrs = read_flame_arrays(path)
    for key in ("v_template", "f", "shapedirs"):
        if key not in arrs:
            raise FileFormatError(path, f"missing {key!r} (have {sorted(arrs)})")
    v = checked(path, arrs["v_template"], "v_template", ndim=2)
    if v.shape[1] != 3:
        raise FileFormatError(path, f"v_template: expected shape (V, 3), got {v.shape}")
    n = len(v)
    sd = checked(path, arrs["shapedirs"], "shapedirs", ndim=3)
    if sd.shape[:2] != (n, 3):
        raise FileFormatError(path, f"shapedirs: expected shape ({n}, 3, K), got {sd.shape}")
    faces = faces_from(path, arrs["f"], n, one_based=False, name="f")
    k_total = sd.shape[2]
    ns = min(n_shape, k_total)
    modes = sd[:, :, :ns].reshape(3 * n, ns) * scale
    shape, facts = pca_from_scaled_modes(path, v * scale, modes, faces,
                                         orthonormalize=orthonormalize)
    expressions = None
    if k_total > ns:
        e = sd[:, :, ns:] * scale  # (V, 3, E)
        names = tuple(f"flame_expr_{i:03d}" for i in range(k_total - ns))
        expressions = Blendshapes(names, np.transpose(e, (2, 0, 1)))
    try:
        return Model(
            shape=shape,
            expressions=expressions,
            info=ModelInfo(
                source_id=files_source_id(
                    "flame", IMPORTER_VERSION, [path],
                    settings={"n_shape": ns, "scale": scale,
                              "orthonormalize": orthonormalize}),
                name=name, source_format="flame",
                licence="FLAME (MPI non-commercial scientific research licence)",
                provenance=f"FLAME {path.name} imported by headrecon from {path}",
                extra={"scale": scale, "n_shape": ns, "n_expression": k_total - ns,
                       "expression_weights": "FLAME expression coefficients (standard normal)",
                       "dropped": sorted(set(arrs) - {"v_template", "f", "shapedirs"}),
                       **facts},
            ),
        )
    except HeadreconError as exc:
        raise FileFormatError(path, f"inconsistent model: {exc}") from exc
