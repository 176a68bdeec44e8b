"""A small TensorFlow Lite graph reader, a NumPy reference evaluator and an ONNX translator.

Only what MediaPipe's face detectors (BlazeFace short and full range) and face meshes
(plain and with attention) use is supported: CONV_2D, DEPTHWISE_CONV_2D, MAX_POOL_2D, ADD,
MUL, RELU, PRELU, PAD, RESHAPE, CONCATENATION, RESIZE_BILINEAR, DEPTH_TO_SPACE,
STRIDED_SLICE (no masks), DENSIFY / DEQUANTIZE of (sparse) float16 constants (folded into
dense float32 weights), and MediaPipe's custom operators (version 2)
``Landmarks2TransformMatrix``, ``TransformTensorBilinear`` and ``TransformLandmarks``
(:func:`landmarks_to_transform_matrix`, :func:`transform_tensor_bilinear`). Anything else raises
:class:`~headrecon.errors.FileFormatError` naming the operator, never a silent
approximation.

Three layers, each usable on its own:

* :func:`read_tflite` parses the flatbuffer (with the generated schema classes of the
  ``tflite`` package, a conversion-time dependency: ``pip install headrecon[convert]``)
  into a :class:`Graph` of plain NumPy constants and op descriptions.
* :func:`evaluate_numpy` runs a :class:`Graph` literally as TFLite defines it (NHWC tensors,
  TensorFlow's "SAME" padding rule). It is slow and exists as the independent reference the
  tests compare the ONNX translation against.
* :func:`graph_to_onnx` translates a :class:`Graph` into an ONNX model that computes in NCHW
  inside and keeps the TFLite NHWC layout at its inputs and outputs.

TFLite semantics used (TensorFlow Lite schema ``schema.fbs`` and its kernels): conv filters
are ``(O, KH, KW, I)``, depthwise filters ``(1, KH, KW, C·M)``; "SAME" padding gives
``out = ceil(in / stride)`` with ``pad_total = max((out - 1)·stride + k - in, 0)`` split as
``pad_total // 2`` before and the rest after. RESIZE_BILINEAR maps output pixel ``o`` to
input ``(o + 0.5)·in/out − 0.5`` with ``half_pixel_centers`` (clamped to the edge),
``o·(in − 1)/(out − 1)`` with ``align_corners``, else ``o·in/out``. DEPTH_TO_SPACE is
TensorFlow's (NHWC): ``out[h·b + i, w·b + j, c] = in[h, w, (i·b + j)·C + c]``, ONNX's "DCR"
mode. Sparse constants (``SparsityParameters``: per traversal level a DENSE size or CSR
segments + indices, optional block map) are expanded as TFLite's ``FormatConverter`` does.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ..errors import DependencyError, FileFormatError

__all__ = ["Graph", "Op", "Tensor", "read_tflite", "evaluate_numpy", "graph_to_onnx",
           "densify", "landmarks_to_transform_matrix", "transform_tensor_bilinear"]

SUPPORTED_OPS = (
    "CONV_2D", "DEPTHWISE_CONV_2D", "MAX_POOL_2D", "ADD", "MUL", "RELU", "PRELU", "PAD",
    "RESHAPE", "CONCATENATION", "RESIZE_BILINEAR", "DEPTH_TO_SPACE", "STRIDED_SLICE",
    # MediaPipe's custom operators (version 2) of face_landmark_with_attention
    "CUSTOM:Landmarks2TransformMatrix", "CUSTOM:TransformTensorBilinear",
    "CUSTOM:TransformLandmarks",
)
_ACTIVATIONS = {0: None, 1: "RELU", 3: "RELU6"}


@dataclass(frozen=True, eq=False)
class Tensor:
    """One TFLite tensor: ``shape`` as stored (NHWC for images); ``data`` for constants."""

    name: str
    shape: tuple[int, ...]
    data: np.ndarray | None = None


@dataclass(frozen=True)
class Op:
    """One operator: ``kind`` is the TFLite builtin name; tensor ids index ``Graph.tensors``."""

    kind: str
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    options: Mapping[str, object] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Graph:
    """A TFLite subgraph with float16 dequantisation folded into float32 constants."""

    tensors: tuple[Tensor, ...]
    ops: tuple[Op, ...]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]

    def input_shapes(self) -> dict[str, tuple[int, ...]]:
        return {self.tensors[i].name: self.tensors[i].shape for i in self.inputs}

    def output_names(self) -> tuple[str, ...]:
        return tuple(self.tensors[i].name for i in self.outputs)


# ---------------------------------------------------------------------------------- reader
def _tflite_module():
    try:
        import tflite
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise DependencyError(
            "converting MediaPipe models needs the 'tflite' package (schema classes): "
            "pip install 'headrecon[convert]'"
        ) from exc
    return tflite


def read_tflite(data: bytes, source: str | os.PathLike[str] = "<bytes>") -> Graph:
    """Parse a ``.tflite`` flatbuffer into a :class:`Graph`.

    Args:
        data: the file's bytes.
        source: a name for error messages.

    Raises:
        FileFormatError: not a TFLite model, several subgraphs, an unsupported operator or
            a non-float tensor type where a float one is needed.
    """
    tfl = _tflite_module()
    if len(data) < 8 or data[4:8] != b"TFL3":
        raise FileFormatError(source, "expected a TFLite flatbuffer (identifier TFL3)")
    model = tfl.Model.GetRootAsModel(data, 0)
    if model.SubgraphsLength() != 1:
        raise FileFormatError(source, f"expected 1 subgraph, got {model.SubgraphsLength()}")
    builtin = {v: k for k, v in vars(tfl.BuiltinOperator).items() if not k.startswith("_")}
    codes = []
    for i in range(model.OperatorCodesLength()):
        oc = model.OperatorCodes(i)
        code = max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())
        name = builtin.get(code, str(code))
        if name == "CUSTOM":
            name = "CUSTOM:" + oc.CustomCode().decode()
            if oc.Version() != 2:
                raise FileFormatError(source, f"operator {name} version {oc.Version()}: "
                                              "expected version 2")
        codes.append(name)
    g = model.Subgraphs(0)
    np_types = {tfl.TensorType.FLOAT32: np.float32, tfl.TensorType.FLOAT16: np.float16,
                tfl.TensorType.INT32: np.int32, tfl.TensorType.INT64: np.int64}
    tensors: list[Tensor] = []
    for i in range(g.TensorsLength()):
        t = g.Tensors(i)
        shape = tuple(int(s) for s in t.ShapeAsNumpy()) if t.ShapeLength() else ()
        raw = model.Buffers(t.Buffer()).DataAsNumpy() if t.Buffer() else 0
        data_arr = None
        if not isinstance(raw, int) and raw.size:
            if t.Type() not in np_types:
                raise FileFormatError(source, f"tensor {t.Name().decode()!r}: unsupported "
                                              f"constant type {t.Type()}")
            flat = np.frombuffer(raw.tobytes(), np_types[t.Type()])
            sp = t.Sparsity()
            if sp is not None:
                data_arr = densify(flat, shape, *_sparsity(tfl, sp, source))
            else:
                data_arr = flat.reshape(shape).copy()
        tensors.append(Tensor(t.Name().decode(), shape, data_arr))

    ops: list[Op] = []
    for i in range(g.OperatorsLength()):
        op = g.Operators(i)
        kind = codes[op.OpcodeIndex()]
        ins = tuple(int(x) for x in op.InputsAsNumpy())
        outs = tuple(int(x) for x in op.OutputsAsNumpy())
        if kind == "DENSIFY":  # the sparse constant was expanded when it was read
            src = tensors[ins[0]]
            if src.data is None:
                raise FileFormatError(source, "DENSIFY: expected a constant input")
            o = tensors[outs[0]]
            tensors[outs[0]] = Tensor(o.name, o.shape, src.data)
            continue
        if kind == "DEQUANTIZE":
            src = tensors[ins[0]]
            if src.data is None or src.data.dtype != np.float16:
                raise FileFormatError(source, "DEQUANTIZE: expected a float16 constant input")
            o = tensors[outs[0]]
            tensors[outs[0]] = Tensor(o.name, o.shape, src.data.astype(np.float32))
            continue
        if kind not in SUPPORTED_OPS:
            raise FileFormatError(source, f"operator {kind}: not supported by this converter "
                                          f"(supported: {', '.join(SUPPORTED_OPS)})")
        ops.append(Op(kind, ins, outs, _options(tfl, kind, op)))
    return Graph(tuple(tensors), tuple(ops), tuple(int(x) for x in g.InputsAsNumpy()),
                 tuple(int(x) for x in g.OutputsAsNumpy()))


def _sparsity(tfl, sp, source) -> tuple[list[int], list[int], list[tuple]]:
    """Traversal order, block map and per-level ``(format, dense_size, segments, indices)``
    of a ``SparsityParameters`` table."""
    vec = {tfl.SparseIndexVector.Int32Vector: tfl.Int32Vector,
           tfl.SparseIndexVector.Uint16Vector: tfl.Uint16Vector,
           tfl.SparseIndexVector.Uint8Vector: tfl.Uint8Vector}

    def values(kind, table):
        if kind not in vec:
            raise FileFormatError(source, f"sparse index vector type {kind}: not supported")
        v = vec[kind]()
        v.Init(table.Bytes, table.Pos)
        return v.ValuesAsNumpy().astype(np.int64)

    order = [int(x) for x in sp.TraversalOrderAsNumpy()]
    block_map = [int(x) for x in sp.BlockMapAsNumpy()] if sp.BlockMapLength() else []
    levels = []
    for d in range(sp.DimMetadataLength()):
        dm = sp.DimMetadata(d)
        if dm.Format() == tfl.DimensionType.DENSE:
            levels.append(("dense", int(dm.DenseSize()), None, None))
        else:
            levels.append(("csr", 0, values(dm.ArraySegmentsType(), dm.ArraySegments()),
                           values(dm.ArrayIndicesType(), dm.ArrayIndices())))
    return order, block_map, levels


def densify(values: np.ndarray, shape: tuple[int, ...], traversal_order: list[int],
            block_map: list[int], levels: list[tuple]) -> np.ndarray:
    """Expand a TFLite sparse tensor to a dense array of ``shape``.

    Args:
        values: (nnz,) the stored values, in traversal order.
        shape: the dense shape (rank R).
        traversal_order: (R + B,) dimension visited at each level; dimensions ``R + k`` are
            the inner block dimensions of ``block_map[k]``.
        block_map: (B,) the original dimension each block dimension splits.
        levels: per level ``("dense", size, None, None)`` or ``("csr", 0, segments,
            indices)`` (TFLite's ``DimensionMetadata``, in traversal order).
    Returns:
        The dense array (zeros where nothing is stored), dtype of ``values``.
    """
    rank = len(shape)
    n = len(traversal_order)
    if len(levels) != n or n != rank + len(block_map):
        raise FileFormatError("<tflite>", f"sparsity: expected {rank + len(block_map)} "
                                          f"dimension metadata, got {len(levels)}")
    pos = np.zeros(1, np.int64)
    coords = np.zeros((1, n), np.int64)
    for level, (fmt, size, seg, idx) in enumerate(levels):
        if fmt == "dense":
            coords = np.repeat(coords, size, axis=0)
            c = np.tile(np.arange(size), len(pos))
            pos = (pos[:, None] * size + np.arange(size)[None]).ravel()
        else:
            starts, counts = seg[pos], seg[pos + 1] - seg[pos]
            coords = np.repeat(coords, counts, axis=0)
            pos = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(
                counts.sum())
            c = idx[pos]
        coords[:, traversal_order[level]] = c
    if len(pos) != values.size:
        raise FileFormatError("<tflite>", f"sparsity: expected {len(pos)} stored values, "
                                          f"got {values.size}")
    dense_coords = coords[:, :rank].copy()
    for k, d in enumerate(block_map):
        block = levels[traversal_order.index(rank + k)][1]
        dense_coords[:, d] = coords[:, d] * block + coords[:, rank + k]
    out = np.zeros(shape, values.dtype)
    out[tuple(dense_coords.T)] = values[pos]
    return out


def _options(tfl, kind: str, op) -> dict[str, object]:
    if kind.startswith("CUSTOM:"):
        if not op.CustomOptionsLength():
            return {}
        from flatbuffers import flexbuffers

        raw = flexbuffers.Loads(bytes(op.CustomOptionsAsNumpy().tobytes()))
        return {k: (tuple(int(i) for i in v) if isinstance(v, list) else v)
                for k, v in raw.items()}
    table = op.BuiltinOptions()

    def load(cls):
        o = cls()
        o.Init(table.Bytes, table.Pos)
        return o

    if kind in ("CONV_2D", "DEPTHWISE_CONV_2D"):
        o = load(tfl.Conv2DOptions if kind == "CONV_2D" else tfl.DepthwiseConv2DOptions)
        d = {"padding": "SAME" if o.Padding() == tfl.Padding.SAME else "VALID",
             "stride": (o.StrideH(), o.StrideW()),
             "dilation": (o.DilationHFactor(), o.DilationWFactor()),
             "activation": _activation(o.FusedActivationFunction())}
        if kind == "DEPTHWISE_CONV_2D":
            d["depth_multiplier"] = o.DepthMultiplier()
        return d
    if kind == "MAX_POOL_2D":
        o = load(tfl.Pool2DOptions)
        return {"padding": "SAME" if o.Padding() == tfl.Padding.SAME else "VALID",
                "stride": (o.StrideH(), o.StrideW()),
                "kernel": (o.FilterHeight(), o.FilterWidth()),
                "activation": _activation(o.FusedActivationFunction())}
    if kind in ("ADD", "MUL"):
        if table is None:
            return {"activation": None}
        o = load(tfl.AddOptions if kind == "ADD" else tfl.MulOptions)
        return {"activation": _activation(o.FusedActivationFunction())}
    if kind == "CONCATENATION":
        o = load(tfl.ConcatenationOptions)
        return {"axis": o.Axis(), "activation": _activation(o.FusedActivationFunction())}
    if kind == "RESIZE_BILINEAR":
        o = load(tfl.ResizeBilinearOptions)
        return {"align_corners": bool(o.AlignCorners()),
                "half_pixel_centers": bool(o.HalfPixelCenters())}
    if kind == "DEPTH_TO_SPACE":
        return {"block_size": load(tfl.DepthToSpaceOptions).BlockSize()}
    if kind == "STRIDED_SLICE":
        o = load(tfl.StridedSliceOptions)
        masks = (o.BeginMask(), o.EndMask(), o.EllipsisMask(), o.NewAxisMask(),
                 o.ShrinkAxisMask())
        if any(masks):
            raise FileFormatError("<tflite>", f"STRIDED_SLICE masks {masks}: not supported")
        return {}
    return {}


def _activation(code: int) -> str | None:
    if code not in _ACTIVATIONS:
        raise FileFormatError("<tflite>", f"fused activation {code}: not supported")
    return _ACTIVATIONS[code]


def same_padding(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TensorFlow's "SAME" padding (before, after) along one axis."""
    eff = (kernel - 1) * dilation + 1
    out = math.ceil(size / stride)
    total = max((out - 1) * stride + eff - size, 0)
    return total // 2, total - total // 2


# ------------------------------------------------------------------------ numpy reference
def _act(x: np.ndarray, activation: str | None) -> np.ndarray:
    if activation == "RELU":
        return np.maximum(x, 0)
    if activation == "RELU6":
        return np.clip(x, 0, 6)
    return x


def _spatial_pad(x: np.ndarray, kernel, stride, padding, fill=0.0) -> np.ndarray:
    if padding == "VALID":
        return x
    ph = same_padding(x.shape[1], kernel[0], stride[0])
    pw = same_padding(x.shape[2], kernel[1], stride[1])
    return np.pad(x, ((0, 0), ph, pw, (0, 0)), constant_values=fill)


def _windows(x: np.ndarray, kernel, stride) -> np.ndarray:
    # (N, H, W, C) -> (N, Ho, Wo, C, KH, KW)
    w = np.lib.stride_tricks.sliding_window_view(x, kernel, axis=(1, 2))
    return w[:, :: stride[0], :: stride[1]]


def landmarks_to_transform_matrix(landmarks: np.ndarray, *, left_rotation_idx: int,
                                  right_rotation_idx: int, subset_idxs, output_width: int,
                                  output_height: int, scale_x: float, scale_y: float,
                                  target_rotation_radians: float = 0.0) -> np.ndarray:
    """MediaPipe's ``Landmarks2TransformMatrix`` (v2): the (B, 4, 4) matrix taking
    output-grid coordinates of a crop to input coordinates.

    The crop is rotated so that landmark ``left → right`` points along
    ``target_rotation_radians``, centred on the rotated bounding box of ``subset_idxs``,
    and ``scale · box size`` wide over ``output_width × output_height`` cells:
    ``T = shift(centre) · rot(θ − target) · diag(sx, sy) · shift(−w/2, −h/2)`` with
    ``sx = scale_x · box_w / w``. Args: landmarks (B, N, 3).
    """
    xy = np.asarray(landmarks, np.float64)[..., :2]
    d = xy[:, right_rotation_idx] - xy[:, left_rotation_idx]  # (B, 2)
    theta = np.arctan2(d[:, 1], d[:, 0]) - target_rotation_radians
    c, s = np.cos(theta), np.sin(theta)
    sub = xy[:, list(subset_idxs)]
    # into the crop's orientation: rot(−θ)
    rx = c[:, None] * sub[..., 0] + s[:, None] * sub[..., 1]
    ry = -s[:, None] * sub[..., 0] + c[:, None] * sub[..., 1]
    w_box, h_box = rx.max(1) - rx.min(1), ry.max(1) - ry.min(1)
    cx_r, cy_r = (rx.max(1) + rx.min(1)) / 2, (ry.max(1) + ry.min(1)) / 2
    cx, cy = c * cx_r - s * cy_r, s * cx_r + c * cy_r
    sx, sy = scale_x * w_box / output_width, scale_y * h_box / output_height
    m = np.zeros((len(xy), 4, 4))
    m[:, 0, 0], m[:, 0, 1] = c * sx, -s * sy
    m[:, 1, 0], m[:, 1, 1] = s * sx, c * sy
    m[:, 0, 3] = cx - (m[:, 0, 0] * output_width + m[:, 0, 1] * output_height) / 2
    m[:, 1, 3] = cy - (m[:, 1, 0] * output_width + m[:, 1, 1] * output_height) / 2
    m[:, 2, 2] = m[:, 3, 3] = 1.0
    return m


def transform_tensor_bilinear(x: np.ndarray, matrix: np.ndarray, out_h: int,
                              out_w: int) -> np.ndarray:
    """MediaPipe's ``TransformTensorBilinear`` (v2): (B, H, W, C) features sampled at
    ``matrix · (X + ½, Y + ½, 0, 1) − ½`` (cell centres) for every output cell (X, Y),
    bilinearly (neighbours outside the input read as 0); cells mapping outside
    ``[0, W − 1] × [0, H − 1]`` are 0.

    The half-pixel convention is not documented; it was found by comparison: with it the
    converted attention model's eye, lip and iris points agree with MediaPipe 0.10.21's
    ``refine_landmarks=True`` face mesh to < 0.04 px on 70 FRL photos, without it they are
    1–6 px off."""
    b_, h, w, _ = x.shape
    ys, xs = np.meshgrid(np.arange(out_h, dtype=np.float64),
                         np.arange(out_w, dtype=np.float64), indexing="ij")
    out = np.zeros((b_, out_h, out_w, x.shape[3]))
    pad = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))  # zero neighbours outside
    for b in range(b_):
        m = matrix[b]
        px = m[0, 0] * (xs + 0.5) + m[0, 1] * (ys + 0.5) + m[0, 3] - 0.5
        py = m[1, 0] * (xs + 0.5) + m[1, 1] * (ys + 0.5) + m[1, 3] - 0.5
        inside = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
        x0, y0 = np.floor(px), np.floor(py)
        tx, ty = (px - x0)[..., None], (py - y0)[..., None]
        xi = np.clip(x0.astype(np.int64) + 1, 0, w + 1)
        yi = np.clip(y0.astype(np.int64) + 1, 0, h + 1)
        xj, yj = np.clip(xi + 1, 0, w + 1), np.clip(yi + 1, 0, h + 1)
        v = ((pad[b, yi, xi] * (1 - tx) + pad[b, yi, xj] * tx) * (1 - ty)
             + (pad[b, yj, xi] * (1 - tx) + pad[b, yj, xj] * tx) * ty)
        out[b] = np.where(inside[..., None], v, 0.0)
    return out


def _source_coords(out: int, size: int, align_corners: bool, half_pixel: bool):
    """TFLite's bilinear source positions: lower index, upper index, upper weight."""
    o = np.arange(out, dtype=np.float64)
    if align_corners and out > 1:
        src = o * (size - 1) / (out - 1)
    elif half_pixel:
        src = np.maximum((o + 0.5) * size / out - 0.5, 0.0)
    else:
        src = o * size / out
    lo = np.floor(src).astype(np.int64)
    return np.minimum(lo, size - 1), np.minimum(lo + 1, size - 1), src - lo


def _resize_bilinear(x: np.ndarray, out_hw, align_corners: bool, half_pixel: bool):
    (y0, y1, wy), (x0, x1, wx) = (_source_coords(out_hw[0], x.shape[1], align_corners,
                                                 half_pixel),
                                  _source_coords(out_hw[1], x.shape[2], align_corners,
                                                 half_pixel))
    wy, wx = wy[None, :, None, None], wx[None, None, :, None]
    top = x[:, y0][:, :, x0] * (1 - wx) + x[:, y0][:, :, x1] * wx
    bot = x[:, y1][:, :, x0] * (1 - wx) + x[:, y1][:, :, x1] * wx
    return top * (1 - wy) + bot * wy


def evaluate_numpy(graph: Graph, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Run ``graph`` on NHWC ``inputs`` in float64 NumPy, following TFLite semantics.

    Returns the graph outputs by tensor name, in their TFLite shapes (float32).
    """
    vals: dict[int, np.ndarray] = {}
    for i, t in enumerate(graph.tensors):
        if t.data is not None:
            vals[i] = t.data.astype(np.float64) if t.data.dtype.kind == "f" else t.data
    by_name = {graph.tensors[i].name: i for i in graph.inputs}
    for name, arr in inputs.items():
        vals[by_name[name]] = np.asarray(arr, np.float64)
    for op in graph.ops:
        x = vals[op.inputs[0]]
        o = op.options
        if op.kind in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            if tuple(o["dilation"]) != (1, 1):
                raise FileFormatError("<tflite>", "dilated convolutions: not supported")
            w = vals[op.inputs[1]]
            k = w.shape[1:3]
            win = _windows(_spatial_pad(x, k, o["stride"], o["padding"]), k, o["stride"])
            if op.kind == "CONV_2D":
                y = np.einsum("nhwcij,oijc->nhwo", win, w, optimize=True)
            else:
                if o["depth_multiplier"] != 1:
                    raise FileFormatError("<tflite>", "depth multiplier != 1: not supported")
                y = np.einsum("nhwcij,ijc->nhwc", win, w[0], optimize=True)
            if len(op.inputs) > 2 and op.inputs[2] >= 0:
                y = y + vals[op.inputs[2]]
            y = _act(y, o["activation"])
        elif op.kind == "MAX_POOL_2D":
            xp = _spatial_pad(x, o["kernel"], o["stride"], o["padding"], fill=-np.inf)
            y = _act(_windows(xp, o["kernel"], o["stride"]).max(axis=(-2, -1)), o["activation"])
        elif op.kind == "ADD":
            y = _act(x + vals[op.inputs[1]], o["activation"])
        elif op.kind == "MUL":
            y = _act(x * vals[op.inputs[1]], o["activation"])
        elif op.kind == "RELU":
            y = np.maximum(x, 0)
        elif op.kind == "PRELU":
            a = vals[op.inputs[1]]
            y = np.maximum(x, 0) + a * np.minimum(x, 0)
        elif op.kind == "PAD":
            y = np.pad(x, vals[op.inputs[1]].astype(np.int64))
        elif op.kind == "RESHAPE":
            y = x.reshape(graph.tensors[op.outputs[0]].shape)
        elif op.kind == "CONCATENATION":
            y = _act(np.concatenate([vals[i] for i in op.inputs], axis=o["axis"]),
                     o["activation"])
        elif op.kind == "RESIZE_BILINEAR":
            y = _resize_bilinear(x, graph.tensors[op.outputs[0]].shape[1:3],
                                 o["align_corners"], o["half_pixel_centers"])
        elif op.kind == "STRIDED_SLICE":
            b, e, st = (vals[i].astype(np.int64) for i in op.inputs[1:4])
            y = x[tuple(slice(int(i), int(j), int(k)) for i, j, k in zip(b, e, st,
                                                                        strict=True))]
        elif op.kind == "CUSTOM:Landmarks2TransformMatrix":
            y = landmarks_to_transform_matrix(x, **o)
        elif op.kind == "CUSTOM:TransformTensorBilinear":
            y = transform_tensor_bilinear(x, vals[op.inputs[1]], o["output_height"],
                                          o["output_width"])
        elif op.kind == "CUSTOM:TransformLandmarks":
            m = vals[op.inputs[1]]
            y = x[..., :2] @ np.swapaxes(m[:, :2, :2], 1, 2) + m[:, None, :2, 3]
        elif op.kind == "DEPTH_TO_SPACE":
            b = o["block_size"]
            n_, h, w, c = x.shape
            y = (x.reshape(n_, h, w, b, b, c // (b * b)).transpose(0, 1, 3, 2, 4, 5)
                 .reshape(n_, h * b, w * b, c // (b * b)))
        else:  # pragma: no cover - read_tflite rejects these
            raise FileFormatError("<tflite>", f"operator {op.kind}: not supported")
        want = graph.tensors[op.outputs[0]].shape
        if tuple(y.shape) != tuple(want):
            raise FileFormatError("<tflite>", f"{op.kind} -> {graph.tensors[op.outputs[0]].name}:"
                                              f" expected shape {want}, got {y.shape}")
        vals[op.outputs[0]] = y
    return {graph.tensors[i].name: vals[i].astype(np.float32) for i in graph.outputs}


# -------------------------------------------------------------------------- ONNX builder
_NHWC_TO_NCHW = (0, 3, 1, 2)
_NCHW_TO_NHWC = (0, 2, 3, 1)
_AXIS_NHWC_TO_NCHW = {0: 0, 1: 2, 2: 3, 3: 1}


def _onnx_landmarks_to_matrix(nodes, fresh, const, lm: str, out: str, o) -> None:
    """ONNX nodes computing :func:`landmarks_to_transform_matrix` of (1, N, 3) ``lm``."""
    from onnx import helper

    def n(kind, ins, **kw):
        y = fresh(kind.lower())
        nodes.append(helper.make_node(kind, ins, [y], **kw))
        return y

    def f(v):
        return const(np.asarray(v, np.float32), "c")

    def i64(v):
        return const(np.asarray(v, np.int64), "i")

    xy = n("Slice", [lm, i64([0]), i64([2]), i64([2])])  # (1, N, 2)
    d = n("Sub", [n("Gather", [xy, i64([o["right_rotation_idx"]])], axis=1),
                  n("Gather", [xy, i64([o["left_rotation_idx"]])], axis=1)])
    d = n("Reshape", [d, i64([1, 2])])
    u = n("Div", [d, n("Sqrt", [n("ReduceSum", [n("Mul", [d, d]), i64([1])], keepdims=1)])])
    if o.get("target_rotation_radians", 0.0):
        t = float(o["target_rotation_radians"])  # rotate the direction by −target
        ct, st = math.cos(t), math.sin(t)
        u = n("MatMul", [u, f([[ct, -st], [st, ct]])])
    c = n("Slice", [u, i64([0]), i64([1]), i64([1])])  # (1, 1)
    s = n("Slice", [u, i64([1]), i64([2]), i64([1])])
    sub = n("Gather", [xy, i64(list(o["subset_idxs"]))], axis=1)  # (1, K, 2)
    sx_ = n("Slice", [sub, i64([0]), i64([1]), i64([2])])  # (1, K, 1)
    sy_ = n("Slice", [sub, i64([1]), i64([2]), i64([2])])
    rx = n("Add", [n("Mul", [sx_, c]), n("Mul", [sy_, s])])
    ry = n("Sub", [n("Mul", [sy_, c]), n("Mul", [sx_, s])])
    # opset 17: ReduceMin / ReduceMax take their axes as an attribute
    mn_x, mx_x = (n(k, [rx], axes=[1], keepdims=0) for k in ("ReduceMin", "ReduceMax"))
    mn_y, mx_y = (n(k, [ry], axes=[1], keepdims=0) for k in ("ReduceMin", "ReduceMax"))
    half = f(0.5)
    cxr, cyr = n("Mul", [n("Add", [mn_x, mx_x]), half]), n("Mul", [n("Add", [mn_y, mx_y]), half])
    cx = n("Sub", [n("Mul", [c, cxr]), n("Mul", [s, cyr])])  # (1, 1)
    cy = n("Add", [n("Mul", [s, cxr]), n("Mul", [c, cyr])])
    ow, oh = float(o["output_width"]), float(o["output_height"])
    sx = n("Mul", [n("Sub", [mx_x, mn_x]), f(o["scale_x"] / ow)])
    sy = n("Mul", [n("Sub", [mx_y, mn_y]), f(o["scale_y"] / oh)])
    m00, m01 = n("Mul", [c, sx]), n("Neg", [n("Mul", [s, sy])])
    m10, m11 = n("Mul", [s, sx]), n("Mul", [c, sy])
    tx = n("Sub", [cx, n("Add", [n("Mul", [m00, f(ow / 2)]), n("Mul", [m01, f(oh / 2)])])])
    ty = n("Sub", [cy, n("Add", [n("Mul", [m10, f(ow / 2)]), n("Mul", [m11, f(oh / 2)])])])
    zero, one = f([[0.0]]), f([[1.0]])
    flat = n("Concat", [m00, m01, zero, tx, m10, m11, zero, ty,
                        zero, zero, one, zero, zero, zero, zero, one], axis=1)  # (1, 16)
    nodes.append(helper.make_node("Reshape", [flat, i64([1, 4, 4])], [out]))


def _onnx_transform_bilinear(nodes, fresh, const, x: str, matrix: str, out: str,
                             in_hw: tuple[int, int], out_hw: tuple[int, int]) -> None:
    """ONNX nodes computing :func:`transform_tensor_bilinear` on NCHW ``x``: GridSample
    (align_corners, zero padding) at the mapped cell coordinates, zeroed where the point
    itself falls outside the input."""
    from onnx import helper

    def n(kind, ins, **kw):
        y = fresh(kind.lower())
        nodes.append(helper.make_node(kind, ins, [y], **kw))
        return y

    (h, w), (oh, ow) = in_hw, out_hw
    ys, xs = np.meshgrid(np.arange(oh, dtype=np.float32), np.arange(ow, dtype=np.float32),
                         indexing="ij")
    # cell centres (X + ½, Y + ½); ½ is taken off after the transform (see
    # transform_tensor_bilinear)
    grid = np.stack([xs + 0.5, ys + 0.5, np.zeros_like(xs), np.ones_like(xs)],
                    -1).reshape(1, -1, 4)
    m2 = n("Slice", [matrix, const(np.array([0], np.int64), "i"),
                     const(np.array([2], np.int64), "i"), const(np.array([1], np.int64), "i")])
    pts = n("MatMul", [const(grid, "grid"), n("Transpose", [m2], perm=[0, 2, 1])])  # (1, P, 2)
    pts = n("Sub", [n("Reshape", [pts, const(np.array([1, oh, ow, 2], np.int64), "i")]),
                    const(np.float32(0.5), "c")])
    scale = const(np.array([2.0 / (w - 1), 2.0 / (h - 1)], np.float32), "c")
    g = n("Sub", [n("Mul", [pts, scale]), const(np.float32(1.0), "c")])
    sampled = n("GridSample", [x, g], mode="bilinear", padding_mode="zeros", align_corners=1)
    lo = n("GreaterOrEqual", [pts, const(np.zeros(2, np.float32), "c")])
    hi = n("LessOrEqual", [pts, const(np.array([w - 1, h - 1], np.float32), "c")])
    ok = n("Cast", [n("And", [lo, hi])], to=1)  # (1, oh, ow, 2) float
    mask = n("ReduceMin", [ok], axes=[3], keepdims=0)
    nodes.append(helper.make_node("Mul", [sampled, n("Unsqueeze", [
        mask, const(np.array([1], np.int64), "i")])], [out]))


def graph_to_onnx(graph: Graph, *, name: str, doc: str = "", opset: int = 17):
    """Translate ``graph`` into an ``onnx.ModelProto``.

    Inputs and outputs keep their TFLite names and NHWC shapes; 4-D activations are kept
    NCHW inside, with transposes inserted only where a layout-sensitive op (RESHAPE, an
    output) needs NHWC.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes: list = []
    inits: list = []
    # value name per (tensor id, layout); layout "nhwc" is TFLite's own (also for non-4D).
    names: dict[tuple[int, str], str] = {}
    counter = [0]

    def fresh(base: str) -> str:
        counter[0] += 1
        return f"{base}__{counter[0]}"

    def const(arr: np.ndarray, base: str) -> str:
        n = fresh(base)
        inits.append(numpy_helper.from_array(np.ascontiguousarray(arr), n))
        return n

    def get(tid: int, layout: str) -> str:
        if (tid, layout) in names:
            return names[(tid, layout)]
        t = graph.tensors[tid]
        if t.data is not None:
            arr = t.data.astype(np.float32) if t.data.dtype.kind == "f" else t.data
            if layout == "nchw" and arr.ndim == 4:
                arr = arr.transpose(_NHWC_TO_NCHW)
            elif layout == "nchw" and arr.ndim in (1, 3) and arr.ndim > 0:
                # broadcast against NCHW: (..., C) -> (C, 1, 1)
                arr = arr.reshape(-1, 1, 1) if arr.size == t.shape[-1] else arr
            n = const(arr, t.name)
        else:
            other = "nhwc" if layout == "nchw" else "nchw"
            if (tid, other) not in names:
                raise FileFormatError("<tflite>", f"tensor {t.name!r} used before it is computed")
            n = fresh(t.name + "_" + layout)
            perm = _NHWC_TO_NCHW if layout == "nchw" else _NCHW_TO_NHWC
            nodes.append(helper.make_node("Transpose", [names[(tid, other)]], [n], perm=perm))
        names[(tid, layout)] = n
        return n

    def finish(out_tid: int, y: str, activation: str | None, layout: str) -> None:
        if activation == "RELU":
            z = fresh("relu")
            nodes.append(helper.make_node("Relu", [y], [z]))
            y = z
        elif activation == "RELU6":
            z = fresh("relu6")
            lo, hi = const(np.float32(0), "zero"), const(np.float32(6), "six")
            nodes.append(helper.make_node("Clip", [y, lo, hi], [z]))
            y = z
        names[(out_tid, layout)] = y

    def lay(tid: int) -> str:
        return "nchw" if len(graph.tensors[tid].shape) == 4 else "nhwc"

    for tid in graph.inputs:
        names[(tid, "nhwc")] = graph.tensors[tid].name

    for op in graph.ops:
        o = op.options
        out = op.outputs[0]
        y = fresh(graph.tensors[out].name)
        if op.kind in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            if tuple(o["dilation"]) != (1, 1):
                raise FileFormatError("<tflite>", "dilated convolutions: not supported")
            w = graph.tensors[op.inputs[1]].data.astype(np.float32)
            ih, iw = graph.tensors[op.inputs[0]].shape[1:3]
            kh, kw = w.shape[1:3]
            if op.kind == "CONV_2D":
                wn, group = w.transpose(0, 3, 1, 2), 1
            else:
                if o["depth_multiplier"] != 1:
                    raise FileFormatError("<tflite>", "depth multiplier != 1: not supported")
                wn, group = w.transpose(3, 0, 1, 2), w.shape[3]
            pads = [0, 0, 0, 0]
            if o["padding"] == "SAME":
                (t, b), (l, r) = same_padding(ih, kh, o["stride"][0]), same_padding(iw, kw,
                                                                                     o["stride"][1])
                pads = [t, l, b, r]
            ins = [get(op.inputs[0], "nchw"), const(wn, "w")]
            if len(op.inputs) > 2 and op.inputs[2] >= 0:
                ins.append(const(graph.tensors[op.inputs[2]].data.astype(np.float32), "b"))
            nodes.append(helper.make_node("Conv", ins, [y], kernel_shape=[kh, kw],
                                          strides=list(o["stride"]), pads=pads, group=group))
            finish(out, y, o["activation"], "nchw")
        elif op.kind == "MAX_POOL_2D":
            ih, iw = graph.tensors[op.inputs[0]].shape[1:3]
            kh, kw = o["kernel"]
            pads = [0, 0, 0, 0]
            if o["padding"] == "SAME":
                (t, b), (l, r) = same_padding(ih, kh, o["stride"][0]), same_padding(iw, kw,
                                                                                     o["stride"][1])
                pads = [t, l, b, r]
            nodes.append(helper.make_node("MaxPool", [get(op.inputs[0], "nchw")], [y],
                                          kernel_shape=[kh, kw], strides=list(o["stride"]),
                                          pads=pads))
            finish(out, y, o["activation"], "nchw")
        elif op.kind in ("ADD", "MUL"):
            layout = lay(out)
            nodes.append(helper.make_node(op.kind.capitalize(), [get(op.inputs[0], layout),
                                                                 get(op.inputs[1], layout)], [y]))
            finish(out, y, o["activation"], layout)
        elif op.kind == "RELU":
            layout = lay(out)
            nodes.append(helper.make_node("Relu", [get(op.inputs[0], layout)], [y]))
            finish(out, y, None, layout)
        elif op.kind == "PRELU":
            layout = lay(out)
            nodes.append(helper.make_node("PRelu", [get(op.inputs[0], layout),
                                                    get(op.inputs[1], layout)], [y]))
            finish(out, y, None, layout)
        elif op.kind == "PAD":
            p = graph.tensors[op.inputs[1]].data.astype(np.int64)  # (rank, 2) in NHWC
            layout = lay(out)
            if layout == "nchw":
                p = p[list(_NHWC_TO_NCHW)]
            pads = np.concatenate([p[:, 0], p[:, 1]])
            nodes.append(helper.make_node("Pad", [get(op.inputs[0], layout), const(pads, "pads")],
                                          [y], mode="constant"))
            finish(out, y, None, layout)
        elif op.kind == "RESHAPE":
            shape = np.array(graph.tensors[out].shape, np.int64)
            nodes.append(helper.make_node("Reshape", [get(op.inputs[0], "nhwc"),
                                                      const(shape, "shape")], [y]))
            finish(out, y, None, "nhwc")
        elif op.kind == "CONCATENATION":
            layout = lay(out)
            axis = o["axis"] % len(graph.tensors[out].shape)
            if layout == "nchw":
                axis = _AXIS_NHWC_TO_NCHW[axis]
            nodes.append(helper.make_node("Concat", [get(i, layout) for i in op.inputs], [y],
                                          axis=axis))
            finish(out, y, o["activation"], layout)
        elif op.kind == "RESIZE_BILINEAR":
            n_, c = graph.tensors[out].shape[0], graph.tensors[out].shape[3]
            oh, ow = graph.tensors[out].shape[1:3]
            mode = ("align_corners" if o["align_corners"] else
                    "half_pixel" if o["half_pixel_centers"] else "asymmetric")
            sizes = const(np.array([n_, c, oh, ow], np.int64), "sizes")
            nodes.append(helper.make_node("Resize", [get(op.inputs[0], "nchw"), "", "", sizes],
                                          [y], mode="linear",
                                          coordinate_transformation_mode=mode))
            finish(out, y, None, "nchw")
        elif op.kind == "STRIDED_SLICE":
            b, e, st = (graph.tensors[i].data.astype(np.int64) for i in op.inputs[1:4])
            axes = np.arange(len(b), dtype=np.int64)
            nodes.append(helper.make_node("Slice", [get(op.inputs[0], "nhwc"), const(b, "b"),
                                                    const(e, "e"), const(axes, "axes"),
                                                    const(st, "st")], [y]))
            finish(out, y, None, "nhwc")
        elif op.kind == "CUSTOM:Landmarks2TransformMatrix":
            _onnx_landmarks_to_matrix(nodes, fresh, const, get(op.inputs[0], "nhwc"), y, o)
            finish(out, y, None, "nhwc")
        elif op.kind == "CUSTOM:TransformTensorBilinear":
            ih, iw = graph.tensors[op.inputs[0]].shape[1:3]
            _onnx_transform_bilinear(nodes, fresh, const, get(op.inputs[0], "nchw"),
                                     get(op.inputs[1], "nhwc"), y, (ih, iw),
                                     (o["output_height"], o["output_width"]))
            finish(out, y, None, "nchw")
        elif op.kind == "CUSTOM:TransformLandmarks":
            m = get(op.inputs[1], "nhwc")
            rot, tr = fresh("rot"), fresh("tr")
            nodes.append(helper.make_node("Slice", [m, const(np.array([0, 0]), "s0"),
                                                    const(np.array([2, 2]), "s1"),
                                                    const(np.array([1, 2]), "ax")], [rot]))
            nodes.append(helper.make_node("Slice", [m, const(np.array([0, 3]), "s0"),
                                                    const(np.array([2, 4]), "s1"),
                                                    const(np.array([1, 2]), "ax")], [tr]))
            rot_t, trr, prod = fresh("rot_t"), fresh("tr_r"), fresh("prod")
            nodes.append(helper.make_node("Transpose", [rot], [rot_t], perm=[0, 2, 1]))
            nodes.append(helper.make_node("Transpose", [tr], [trr], perm=[0, 2, 1]))
            nodes.append(helper.make_node("MatMul", [get(op.inputs[0], "nhwc"), rot_t], [prod]))
            nodes.append(helper.make_node("Add", [prod, trr], [y]))
            finish(out, y, None, "nhwc")
        elif op.kind == "DEPTH_TO_SPACE":
            nodes.append(helper.make_node("DepthToSpace", [get(op.inputs[0], "nchw")], [y],
                                          blocksize=o["block_size"], mode="DCR"))
            finish(out, y, None, "nchw")
        else:  # pragma: no cover - read_tflite rejects these
            raise FileFormatError("<tflite>", f"operator {op.kind}: not supported")

    outputs = []
    for tid in graph.outputs:
        t = graph.tensors[tid]
        nodes.append(helper.make_node("Identity", [get(tid, "nhwc")], [t.name]))
        outputs.append(helper.make_tensor_value_info(t.name, TensorProto.FLOAT, list(t.shape)))
    inputs = [helper.make_tensor_value_info(graph.tensors[i].name, TensorProto.FLOAT,
                                            list(graph.tensors[i].shape)) for i in graph.inputs]
    g = helper.make_graph(nodes, name, inputs, outputs, initializer=inits, doc_string=doc)
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)],
                              producer_name="headrecon.landmarks2d")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model
