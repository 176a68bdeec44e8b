"""Training the ear-landmark network on crops with known ear landmarks.

Data: :class:`EarCropSet`, rendered from a morphable model by
:func:`headrecon.render.ear_crops.render_ear_crops` (rendering is a leaf the core never
imports; that module's docstring describes the random heads, poses, lighting, skin and
backgrounds), or cut from the FRL photos by :func:`frl_ear_crops`.

Training (:func:`train_ear_net`): Adam, L1 loss on crop-pixel coordinates, cosine learning
rate, per-batch photometric augmentation (contrast, brightness, gamma, Gaussian noise,
blur). :func:`export_onnx` writes the network with ``torch.onnx.export(dynamo=False)``
(the TorchScript exporter: it needs ``onnx`` but not ``onnxscript``).

Everything is seeded by one ``torch.Generator``. Provenance: the weights depend only on
the model the renders were made from; ``docs/ears.md`` says which file may be committed.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import FileFormatError, InvalidInputError
from ..rng import uniform
from .crop import CROP_SIZE, crop_from_points
from .network import EarNet

__all__ = [
    "EarCropSet",
    "TrainConfig",
    "RenderConfig",
    "train_ear_net",
    "train_ear_net_iter",
    "export_onnx",
    "TrainState",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RenderConfig:
    """How training crops are rendered (:mod:`headrecon.render.ear_crops`) and jittered
    (``shift_max``, ``scale_range``, ``rotation_max_deg``; also :func:`frl_ear_crops`)."""

    image_size: int = 256
    views_per_head: int = 4
    identity_scale: float = 1.0
    yaw_range_deg: tuple[float, float] = (-10.0, 95.0)
    pitch_max_deg: float = 25.0
    roll_max_deg: float = 20.0
    distance_mm: tuple[float, float] = (400.0, 1200.0)
    ear_height_px: tuple[float, float] = (45.0, 170.0)
    shift_max: float = 0.15
    scale_range: tuple[float, float] = (0.8, 1.3)
    rotation_max_deg: float = 12.0



@dataclass(frozen=True, eq=False)
class EarCropSet:
    """Training crops.

    Attributes:
        crops: (N, S, S) uint8 grey crops (left ears mirrored).
        points: (N, 20, 2) float32 true ear points in crop pixels.
        sides: (N,) ``"left"`` / ``"right"``.
        yaw_deg: (N,) head yaw of the view.
    """

    crops: np.ndarray
    points: np.ndarray
    sides: tuple[str, ...]
    yaw_deg: np.ndarray

    def __len__(self) -> int:
        return len(self.crops)

    def save(self, path) -> None:
        import io

        from ..atomic import atomic_write_bytes

        buf = io.BytesIO()
        np.savez_compressed(buf, crops=self.crops, points=self.points,
                            sides=np.array(self.sides), yaw_deg=self.yaw_deg)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> EarCropSet:
        with np.load(path, allow_pickle=False) as d:
            return cls(d["crops"], d["points"], tuple(str(s) for s in d["sides"]), d["yaw_deg"])

    @classmethod
    def concat(cls, sets) -> EarCropSet:
        sets = list(sets)
        return cls(np.concatenate([s.crops for s in sets]),
                   np.concatenate([s.points for s in sets]),
                   sum((s.sides for s in sets), ()),
                   np.concatenate([s.yaw_deg for s in sets]))


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Optimisation settings of :func:`train_ear_net`.

    ``point_weights`` (20,) weights the L1 loss per point (e.g. only the 10 FRL points
    for a fine-tune on FRL photos); ``None`` weights all equally.
    """

    epochs: int = 30
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 1e-4
    width: int = 16
    threads: int = 2
    point_weights: tuple[float, ...] | None = None


@dataclass(frozen=True)
class TrainState:
    """One epoch of training: ``epoch``, mean train loss (crop px) and the network."""

    epoch: int
    loss_px: float
    net: EarNet


def _augment(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Photometric augmentation of a (B, 1, S, S) batch in [0, 1]."""
    b = x.shape[0]
    contrast = 0.6 + 0.8 * torch.rand(b, 1, 1, 1, generator=g)
    bright = 0.2 * (torch.rand(b, 1, 1, 1, generator=g) - 0.5)
    gamma = torch.exp(0.4 * (torch.rand(b, 1, 1, 1, generator=g) - 0.5))
    m = x.mean((2, 3), keepdim=True)
    x = ((x - m) * contrast + m + bright).clamp(1e-4, 1.0) ** gamma
    blur = torch.rand(b, generator=g) < 0.3
    if blur.any():
        k = torch.tensor([1.0, 2.0, 1.0]) / 4
        k2 = (k[:, None] * k[None, :])[None, None]
        xb = torch.nn.functional.conv2d(x[blur], k2, padding=1)
        x = x.clone()
        x[blur] = xb
    noise = 0.04 * torch.rand(b, 1, 1, 1, generator=g)
    return (x + noise * torch.randn(x.shape, generator=g)).clamp(0.0, 1.0)


def train_ear_net_iter(
    data: EarCropSet,
    generator: torch.Generator,
    config: TrainConfig = TrainConfig(),
    init: EarNet | None = None,
) -> Iterator[TrainState]:
    """Train (or fine-tune ``init``) on ``data``; yields a :class:`TrainState` per epoch."""
    if len(data) == 0:
        raise InvalidInputError("data: expected at least one crop")
    torch.set_num_threads(config.threads)
    net = init if init is not None else EarNet(width=config.width)
    net.train()
    x_all = torch.from_numpy(data.crops).float().div(255.0)[:, None]
    y_all = torch.from_numpy(data.points).float()
    w = torch.ones(y_all.shape[1]) if config.point_weights is None \
        else torch.tensor(config.point_weights, dtype=torch.float32)
    if w.shape != (y_all.shape[1],):
        raise InvalidInputError(f"point_weights: expected {y_all.shape[1]} values, got {w.shape}")
    # points with NaN targets (not annotated) do not count
    valid = torch.isfinite(y_all).all(-1)
    y_all = torch.nan_to_num(y_all)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n = len(data)
    steps = config.epochs * math.ceil(n / config.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=steps,
                                                pct_start=0.15)
    for epoch in range(config.epochs):
        perm = torch.randperm(n, generator=generator)
        total, count = 0.0, 0
        for i in range(0, n, config.batch_size):
            idx = perm[i:i + config.batch_size]
            if len(idx) < 2:
                continue
            x = _augment(x_all[idx], generator)
            pred = net(x)
            err = (pred - y_all[idx]).abs().sum(-1)  # (B, L) L1 in px
            ww = w[None] * valid[idx]
            loss = (err * ww).sum() / ww.sum().clamp(min=1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        log.info("epoch %d: L1 %.3f px", epoch, total / max(count, 1))
        yield TrainState(epoch, total / max(count, 1), net)
    net.eval()


def train_ear_net(data: EarCropSet, generator: torch.Generator,
                  config: TrainConfig = TrainConfig(), init: EarNet | None = None) -> EarNet:
    """The trained network (last state of :func:`train_ear_net_iter`), in eval mode."""
    net = init
    for st in train_ear_net_iter(data, generator, config, init):
        net = st.net
    assert net is not None
    return net.eval()


def export_onnx(net: EarNet, path, *, metadata: dict[str, str] | None = None) -> None:
    """Write ``net`` as ONNX (input ``crops (B, 1, 96, 96)``, output ``points (B, 20, 2)``),
    atomically, with ``metadata`` as ONNX metadata properties (provenance)."""
    import io

    import onnx

    from ..atomic import atomic_write_bytes

    net = net.eval()
    dummy = torch.zeros(1, 1, CROP_SIZE, CROP_SIZE)
    buf = io.BytesIO()
    torch.onnx.export(net, dummy, buf, input_names=["crops"], output_names=["points"],
                      dynamic_axes={"crops": {0: "batch"}, "points": {0: "batch"}},
                      opset_version=17, dynamo=False)
    m = onnx.load_from_string(buf.getvalue())
    for k, v in (metadata or {}).items():
        p = m.metadata_props.add()
        p.key, p.value = str(k), str(v)
    atomic_write_bytes(path, m.SerializeToString())


# ------------------------------------------------------------------------------ FRL photos
FRL_TEST_PEOPLE = 20


def read_tem(path) -> np.ndarray:
    """The points ``(N, 2)`` (pixels) of an FRL / Psychomorph ``.tem`` file."""
    try:
        lines = open(path, encoding="utf-8").read().split("\n")
        n = int(lines[0])
        pts = np.array([[float(x) for x in ln.split()[:2]] for ln in lines[1:1 + n]])
    except (OSError, ValueError, IndexError) as exc:
        raise FileFormatError(path, f"expected a .tem file (count, then x y lines): {exc}") \
            from None
    if pts.shape != (n, 2):
        raise FileFormatError(path, f"expected {n} points, got {pts.shape}")
    return pts


def frl_split(frl_dir) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(train_ids, test_ids)`` of the FRL London neutral photos: the test split is the
    ``FRL_TEST_PEOPLE`` (20) people with the highest ids (a fixed hold-out by id)."""
    from pathlib import Path

    ids = sorted(p.stem.split("_")[0] for p in (Path(frl_dir) / "neutral_front").glob("*.tem"))
    if len(ids) <= FRL_TEST_PEOPLE:
        raise InvalidInputError(f"frl_dir: expected more than {FRL_TEST_PEOPLE} annotated "
                                f"photos in neutral_front/, got {len(ids)}")
    return tuple(ids[:-FRL_TEST_PEOPLE]), tuple(ids[-FRL_TEST_PEOPLE:])


def frl_ear_points(frl_dir, person: str) -> tuple[np.ndarray, np.ndarray]:
    """``(image (H, W, 3) uint8, ears (2, 20, 2))`` of one FRL person: the 10 annotated
    points per ear in the order of :data:`EAR_POINTS` (subject's left ear first), NaN for
    points 11–20 which FRL does not annotate."""
    from pathlib import Path

    from ..landmarks2d import load_image
    from .definitions import FRL_EAR_INDICES, N_EAR_POINTS

    base = Path(frl_dir) / "neutral_front" / f"{person}_03"
    pts = read_tem(base.with_suffix(".tem"))
    ears = np.full((2, N_EAR_POINTS, 2), np.nan)
    for k, side in enumerate(("left", "right")):
        ears[k, :10] = pts[list(FRL_EAR_INDICES[side])]
    return load_image(base.with_suffix(".jpg")), ears


def frl_ear_crops(frl_dir, people, generator: torch.Generator, *, per_ear: int = 8,
                  config: RenderConfig = RenderConfig()) -> EarCropSet:
    """Jittered crops of both ears of each FRL person (targets: the 10 annotated points,
    NaN elsewhere), for fine-tuning the network on real photos."""
    crops, pts, sides = [], [], []
    for person in people:
        img, ears = frl_ear_points(frl_dir, person)
        for k, side in enumerate(("left", "right")):
            for _ in range(per_ear):
                u = uniform((4,), generator)
                crop = crop_from_points(
                    ears[k], side,
                    shift=tuple((u[:2] - 0.5) * 2 * config.shift_max),
                    scale=config.scale_range[0] + (config.scale_range[1]
                                                   - config.scale_range[0]) * u[2],
                    rotation_deg=(2 * u[3] - 1) * config.rotation_max_deg)
                crops.append(np.clip(np.rint(crop.warp(img) * 255), 0, 255).astype(np.uint8))
                p = np.full(ears[k].shape, np.nan, np.float32)
                p[:10] = crop.to_crop(ears[k, :10])
                pts.append(p)
                sides.append(side)
    return EarCropSet(np.stack(crops), np.stack(pts), tuple(sides), np.zeros(len(crops)))
