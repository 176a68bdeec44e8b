"""Shapes in correspondence read on demand, one batch at a time.

A :class:`ShapeSource` stands for ``N`` shapes ``(V, 3)`` (mm, one template) that are not
held in memory together: the streaming generalized Procrustes analysis
(:func:`headrecon.registration.generalized_procrustes_stream`) and PCA
(:func:`headrecon.pca.fit_pca_stream`) make several passes over it, each reading
``batch_size`` shapes at a time. The core never reads files itself (``io`` is a leaf): the
caller gives the reader, e.g. the CLI's ``models build`` reads mesh files with
:func:`headrecon.io.read_mesh` and checks their topology there.

Every shape read is checked here: shape ``(V, 3)`` and finite values, with errors naming
the item (the file path for path items).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import InvalidInputError, NonFiniteError, ShapeMismatchError

__all__ = ["ProgressHook", "ShapeSource"]

#: ``progress(stage, done, total)``: called with the number of shapes read so far in a
#: pass (0 at its start), one stage name per pass (e.g. ``"GPA iteration 2"``).
ProgressHook = Callable[[str, int, int], None]


def _item_name(item: Any, index: int) -> str:
    if isinstance(item, (str, os.PathLike)):
        return os.fspath(item)
    return f"shapes[{index}]"


@dataclass(frozen=True, eq=False, kw_only=True)
class ShapeSource:
    """``N`` shapes ``(V, 3)`` float, mm, in correspondence, read ``batch_size`` at a time.

    Attributes:
        items: N items handed to ``read`` (file paths, indices, ...).
        read: ``read(items) -> (b, V, 3)`` array (or a sequence of ``(V, 3)`` arrays) for
            a batch of items, in order. It may raise; a :class:`~headrecon.HeadreconError`
            should name the item.
        n_vertices: V, the template's vertex count.
        batch_size: shapes read at once (memory: ``batch_size * 3V`` float64).
        progress: optional :data:`ProgressHook` called after each batch of a pass.
        rotations, scales, translations: optional per-shape similarity ``x -> s R x + t``
            ((N, 3, 3), (N,), (N, 3)) applied after reading (see :meth:`transformed`).

    Example::

        src = ShapeSource.from_array(x)            # (N, V, 3) in memory
        for start, batch in src.batches("pass"):   # batch: (b, V, 3) float64
            ...
    """

    items: tuple
    read: Callable[[Sequence[Any]], Any]
    n_vertices: int
    batch_size: int = 64
    progress: ProgressHook | None = None
    rotations: np.ndarray | None = field(default=None, repr=False)
    scales: np.ndarray | None = field(default=None, repr=False)
    translations: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "items", tuple(self.items))
        if not isinstance(self.n_vertices, (int, np.integer)) or self.n_vertices < 1:
            raise InvalidInputError(f"n_vertices: expected a positive integer, got "
                                    f"{self.n_vertices!r}")
        if not isinstance(self.batch_size, (int, np.integer)) or self.batch_size < 1:
            raise InvalidInputError(f"batch_size: expected a positive integer, got "
                                    f"{self.batch_size!r}")
        given = [a is not None for a in (self.rotations, self.scales, self.translations)]
        if any(given) and not all(given):
            raise InvalidInputError("rotations, scales, translations: expected all or none")
        if all(given):
            n = len(self.items)
            for name, shape in (("rotations", (n, 3, 3)), ("scales", (n,)),
                                ("translations", (n, 3))):
                arr = np.array(getattr(self, name), dtype=np.float64)
                if arr.shape != shape:
                    raise ShapeMismatchError(f"{name}: expected shape {shape}, got "
                                             f"{arr.shape}")
                arr.setflags(write=False)
                object.__setattr__(self, name, arr)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_array(cls, shapes: object, *, batch_size: int = 64,
                   progress: ProgressHook | None = None) -> ShapeSource:
        """A source over an in-memory ``(N, V, 3)`` array (tests, small sets)."""
        x = np.asarray(shapes)
        if x.ndim != 3 or x.shape[2] != 3:
            raise ShapeMismatchError(f"shapes: expected shape (N, V, 3), got {x.shape}")
        return cls(items=tuple(range(len(x))), read=lambda idx: x[list(idx)],
                   n_vertices=x.shape[1], batch_size=batch_size, progress=progress)

    @classmethod
    def from_loader(cls, items: Sequence[Any], load: Callable[[Any], Any], *,
                    n_vertices: int, batch_size: int = 64,
                    progress: ProgressHook | None = None) -> ShapeSource:
        """A source whose ``load(item) -> (V, 3)`` reads one shape (e.g. one file)."""
        return cls(items=tuple(items), read=lambda its: [load(i) for i in its],
                   n_vertices=n_vertices, batch_size=batch_size, progress=progress)

    # ------------------------------------------------------------------ use
    def __len__(self) -> int:
        return len(self.items)

    @property
    def dim(self) -> int:
        """D = 3V, the length of one flattened shape."""
        return 3 * self.n_vertices

    def name(self, index: int) -> str:
        """How errors name shape ``index``: its path, else ``shapes[index]``."""
        return _item_name(self.items[index], index)

    def transformed(self, rotations: object, scales: object,
                    translations: object) -> ShapeSource:
        """The same shapes under per-shape similarities ``x_i -> s_i R_i x_i + t_i``
        (applied after any transform this source already has)."""
        r = np.asarray(rotations, dtype=np.float64)
        s = np.asarray(scales, dtype=np.float64)
        t = np.asarray(translations, dtype=np.float64)
        if self.rotations is not None:  # compose: new(old(x))
            r, s, t = (np.einsum("nij,njk->nik", r, self.rotations), s * self.scales,
                       s[:, None] * np.einsum("nij,nj->ni", r, self.translations) + t)
        return replace(self, rotations=r, scales=s, translations=t)

    def batches(self, stage: str, start: int = 0,
                stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Read shapes ``start..stop`` (default: all) a batch at a time.

        Yields:
            ``(offset, batch)``: the index of the batch's first shape and a fresh
            ``(b, V, 3)`` float64 array (transformed when the source has transforms).

        Raises:
            ShapeMismatchError: a shape is not ``(V, 3)``; NonFiniteError: NaN/inf.
        """
        n = len(self.items)
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise InvalidInputError(f"start, stop: expected 0 <= start <= stop <= {n}, "
                                    f"got {start}, {stop}")
        total = stop - start
        if self.progress is not None:
            self.progress(stage, 0, total)
        for lo in range(start, stop, self.batch_size):
            hi = min(lo + self.batch_size, stop)
            yield lo, self._read(lo, hi)
            if self.progress is not None:
                self.progress(stage, hi - start, total)

    def _read(self, lo: int, hi: int) -> np.ndarray:
        raw = self.read(self.items[lo:hi])
        if isinstance(raw, np.ndarray):
            parts = list(raw) if raw.ndim == 3 else [raw]
        else:
            parts = list(raw)
        if len(parts) != hi - lo:
            raise InvalidInputError(f"read: expected {hi - lo} shapes for items {lo}..{hi - 1},"
                                    f" got {len(parts)}")
        out = np.empty((hi - lo, self.n_vertices, 3), dtype=np.float64)
        for k, p in enumerate(parts):
            a = np.asarray(p)
            if a.shape != (self.n_vertices, 3):
                raise ShapeMismatchError(f"{self.name(lo + k)}: expected vertices of shape "
                                         f"({self.n_vertices}, 3), got {a.shape}")
            out[k] = a
            bad = ~np.isfinite(out[k])
            if bad.any():
                v = np.flatnonzero(bad.any(1))
                raise NonFiniteError(f"{self.name(lo + k)}: expected finite vertex positions, "
                                     f"got NaN/inf at {len(v)} vertices (first: {v[0]})")
        if self.rotations is not None:
            sl = slice(lo, hi)
            out = (self.scales[sl, None, None] * np.einsum("nij,nvj->nvi", self.rotations[sl],
                                                           out) + self.translations[sl, None])
        return out
