"""Synthetic raw scans with ground truth: a head in template topology turned into what a
multi-view scanner gives.

A head mesh (template topology, mm, head frame: x to the head's left, y up, z forward
out of the face) is captured by a simulated multi-view range scanner in the manner of
3dMD/structured-light systems (the scans of LSFM and LYHM, Booth et al. 2016/2018;
Dai et al. 2017): several orthographic range views around the head (each a depth image
at ``pixel_mm`` spacing, z-buffered against everything in the scene), samples at grazing
angles dropped, each view's pixel grid triangulated where the depth is continuous, the
views kept where they see a surface best (with a small overlap, as unfused multi-view
scans have). The scan is thus **another topology and resolution**: its vertices are
new surface samples, not a subset of the template's. On top of that: depth noise along
each view's ray, holes, missing regions (the top of the head under hair, the underside of
the chin), clutter (shoulders, a cap), a random similarity pose and scale, and per-vertex
colours transferred from the template where given.

The truth is kept apart (:class:`ScanTruth`): the template-topology head in the scan's
frame, the true landmark positions, which template vertices the scan really observes,
and the pose. :func:`make_broken_scan` makes the failures a registration pipeline must
catch: half a head, two heads fused, a wrong object, and a view misplaced by the
scanner's calibration.

Only numpy, scipy (KD-trees) and torch (random numbers) are used.

Example:
    >>> import torch
    >>> from headrecon.synthetic import sample_individuals, head_mesh, get_template
    >>> from headrecon.synthetic.scans import make_scan
    >>> t = get_template("head")
    >>> head = head_mesh(sample_individuals(1, torch.Generator().manual_seed(0)).latents[0],
    ...                  t)
    >>> scan = make_scan(head.vertices, head.faces, landmarks=t.landmarks,
    ...                  generator=torch.Generator().manual_seed(1))
    >>> scan.n_vertices > 0 and scan.truth.vertices.shape == head.vertices.shape
    True
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from .._validate import as_array, check_faces
from ..camera import axis_angle_to_matrix
from ..errors import InvalidInputError
from ..landmarks import LandmarkSet
from ..mesh import face_normals, vertex_normals
from ..rng import standard_normal, uniform

__all__ = [
    "BROKEN_KINDS",
    "RawScan",
    "ScanConfig",
    "ScanTruth",
    "make_broken_scan",
    "make_scan",
    "random_rotation",
]

log = logging.getLogger(__name__)

BROKEN_KINDS = ("half", "fused", "wrong_object", "misaligned_view")

# Labels of what each scene triangle belongs to.
_HEAD, _SECOND, _CLUTTER = 0, 1, 2


# --------------------------------------------------------------------------- config
@dataclass(frozen=True, kw_only=True)
class ScanConfig:
    """Settings of :func:`make_scan` (all keyword-only; lengths in mm, angles in degrees).

    Attributes:
        pixel_mm: sampling step of each range view (the scan's resolution).
        views: (yaw, elevation) of each range view around the head's centre; yaw 0 looks
            at the face, elevation > 0 looks from above.
        grazing_deg: drop samples whose surface normal is farther than this from the
            direction back to the view (structured light fails at grazing angles).
        seam_overlap: a sample is kept in every view whose cosine to its triangle is
            within this of the best view's (0: each triangle from one view only).
        depth_jump_mm: no scan triangle across a depth step larger than this.
        noise_mm: standard deviation of the Gaussian depth noise along each view's ray.
        holes: (min, max) number of random holes.
        hole_radius_mm: (min, max) hole radius.
        hair_probability: probability that the top of the head is missing (under hair).
        hair_depth_mm: (min, max) depth below the crown of the hair line; it slopes down
            to the back of the head by ``hair_tilt_deg`` (min, max).
        chin_probability: probability that the underside of the chin and jaw is missing.
        shoulders_probability: probability of shoulders in the scan (clutter).
        cap_probability: probability of a cap over the hair region (clutter: the cap is
            scanned, not the head under it).
        cap_offset_mm: distance of the cap from the scalp.
        rotation_deg: largest angle of the random rotation (180: any rotation).
        translation_mm: largest distance of the random translation.
        scale_range: (min, max) of the random scale applied to the whole scan (and truth).
        observed_mm: a template vertex counts as observed when a head sample of the scan
            (before noise) lies within this distance.
        clutter_rgb: colour of clutter (sRGB in [0, 1]).
    """

    pixel_mm: float = 2.5
    views: tuple[tuple[float, float], ...] = (
        (0.0, 10.0), (60.0, 10.0), (-60.0, 10.0), (120.0, 15.0), (-120.0, 15.0),
        (180.0, 15.0),
    )
    grazing_deg: float = 78.0
    seam_overlap: float = 0.1
    depth_jump_mm: float = 8.0
    noise_mm: float = 0.25
    holes: tuple[int, int] = (1, 5)
    hole_radius_mm: tuple[float, float] = (4.0, 12.0)
    hair_probability: float = 0.7
    hair_depth_mm: tuple[float, float] = (15.0, 45.0)
    hair_tilt_deg: tuple[float, float] = (5.0, 30.0)
    chin_probability: float = 0.8
    shoulders_probability: float = 0.5
    cap_probability: float = 0.2
    cap_offset_mm: float = 8.0
    rotation_deg: float = 180.0
    translation_mm: float = 300.0
    scale_range: tuple[float, float] = (0.9, 1.1)
    observed_mm: float = 3.0
    clutter_rgb: tuple[float, float, float] = (0.30, 0.33, 0.40)

    def __post_init__(self) -> None:
        if not self.pixel_mm > 0:
            raise InvalidInputError(f"pixel_mm: expected > 0, got {self.pixel_mm}")
        views = tuple((float(a), float(b)) for a, b in self.views)
        if not views or any(abs(b) >= 80 for _, b in views):
            raise InvalidInputError(
                f"views: expected at least one (yaw, elevation) with |elevation| < 80, got {views}"
            )
        object.__setattr__(self, "views", views)
        if not 0 < self.grazing_deg < 90:
            raise InvalidInputError(f"grazing_deg: expected (0, 90), got {self.grazing_deg}")
        for name in ("holes", "hole_radius_mm", "hair_depth_mm", "hair_tilt_deg",
                     "scale_range"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise InvalidInputError(f"{name}: expected 0 <= min <= max, got {(lo, hi)}")
        if not self.scale_range[0] > 0:
            raise InvalidInputError(f"scale_range: expected > 0, got {self.scale_range}")
        for name in ("hair_probability", "chin_probability", "shoulders_probability",
                     "cap_probability"):
            p = getattr(self, name)
            if not 0 <= p <= 1:
                raise InvalidInputError(f"{name}: expected a probability in [0, 1], got {p}")
        for name in ("noise_mm", "seam_overlap", "cap_offset_mm", "translation_mm"):
            if not getattr(self, name) >= 0:
                raise InvalidInputError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if not 0 <= self.rotation_deg <= 180:
            raise InvalidInputError(f"rotation_deg: expected [0, 180], got {self.rotation_deg}")
        if not (self.depth_jump_mm > 0 and self.observed_mm > 0):
            raise InvalidInputError("depth_jump_mm/observed_mm: expected > 0")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in self.__dict__.items()}


# --------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class ScanTruth:
    """What the scan really shows, kept apart from it for scoring.

    Attributes:
        vertices: (V, 3) mm, the head in template topology in the scan's frame (same pose
            and scale as the scan).
        landmark_names: L names (the template's landmark names).
        landmarks: (L, 3) mm, scan frame: where a perfect landmarker would put each
            landmark on this scan — the true positions on the head; on a broken scan the
            intended head's landmarks snapped to the closest scan point (so that a failure
            detector cannot rely on missing landmarks).
        observed: (V,) bool, template vertices the scan really observes (within
            ``observed_mm`` of a head sample); all False on a wrong object.
        rotation: (3, 3), ``scan = scale * rotation @ head + translation``.
        translation: (3,) mm.
        scale: the scan's scale relative to the head.
        broken: ``None`` for a usable scan, else one of :data:`BROKEN_KINDS`.
        features: what went into the scan (hair, chin, shoulders, cap, holes).
    """

    vertices: np.ndarray
    landmark_names: tuple[str, ...]
    landmarks: np.ndarray
    observed: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    broken: str | None
    features: dict = field(default_factory=dict)

    def landmark_dict(self) -> dict[str, list[float]]:
        """name -> [x, y, z] mm (the JSON form ``headrecon register`` reads)."""
        return {n: [float(x) for x in p]
                for n, p in zip(self.landmark_names, self.landmarks, strict=True)}


@dataclass(frozen=True, eq=False)
class RawScan:
    """A synthetic raw scan.

    Attributes:
        vertices: (P, 3) mm, scan frame.
        faces: (Q, 3) int64, counter-clockwise seen from outside (towards the views).
        colors: (P, 3) sRGB in [0, 1], or ``None`` when no colours were given.
        truth: :class:`ScanTruth`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    truth: ScanTruth

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)


# --------------------------------------------------------------------------- helpers
def random_rotation(max_deg: float, generator: torch.Generator | None) -> np.ndarray:
    """A random rotation (3, 3): uniform axis, angle uniform in [0, ``max_deg``] degrees."""
    axis = standard_normal((3,), generator)
    axis /= max(float(np.linalg.norm(axis)), 1e-12)
    angle = math.radians(float(uniform((1,), generator, 0.0, max_deg)[0]))
    return axis_angle_to_matrix(axis * angle)


def _chance(p: float, g) -> bool:
    return bool(uniform((1,), g)[0] < p)


def _between(lo_hi, g) -> float:
    return float(uniform((1,), g, lo_hi[0], lo_hi[1])[0])


def _view_basis(yaw_deg: float, elev_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, towards-camera) unit vectors of an orthographic view."""
    a, b = math.radians(yaw_deg), math.radians(elev_deg)
    c = np.array([math.sin(a) * math.cos(b), math.sin(b), math.cos(a) * math.cos(b)])
    right = np.cross(np.array([0.0, 1.0, 0.0]), c)
    right /= np.linalg.norm(right)
    up = np.cross(c, right)
    return right, up, c


def _rasterize(v: np.ndarray, f: np.ndarray, right, up, c, pixel: float):
    """Orthographic z-buffer of a triangle soup.

    Returns (ij (N, 2) pixel indices, face (N,), barycentric (N, 3)) of the front-most
    surface at every covered pixel centre.
    """
    x = v @ right / pixel
    y = v @ up / pixel
    depth = -(v @ c)  # larger = farther from the camera
    tx, ty = x[f], y[f]  # (F, 3)
    x0 = np.ceil(tx.min(1)).astype(np.int64)
    x1 = np.floor(tx.max(1)).astype(np.int64)
    y0 = np.ceil(ty.min(1)).astype(np.int64)
    y1 = np.floor(ty.max(1)).astype(np.int64)
    nx = np.maximum(x1 - x0 + 1, 0)
    ny = np.maximum(y1 - y0 + 1, 0)
    count = nx * ny
    fid = np.repeat(np.arange(len(f)), count)
    if not len(fid):
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    start = np.cumsum(count) - count
    local = np.arange(len(fid)) - np.repeat(start, count)
    px = x0[fid] + local % nx[fid]
    py = y0[fid] + local // nx[fid]
    ax, ay = tx[fid, 0], ty[fid, 0]
    bx, by = tx[fid, 1], ty[fid, 1]
    cx, cy = tx[fid, 2], ty[fid, 2]
    den = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    w0 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / den
    w1 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / den
    w2 = 1.0 - w0 - w1
    eps = -1e-9
    inside = ok & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    fid, px, py = fid[inside], px[inside], py[inside]
    w = np.stack([w0[inside], w1[inside], w2[inside]], 1)
    z = np.einsum("nk,nk->n", w, depth[f[fid]])
    key = (px - px.min()) * (py.max() - py.min() + 1) + (py - py.min())
    order = np.lexsort((z, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    sel = order[first]
    return np.stack([px[sel], py[sel]], 1), fid[sel], w[sel]


def _grid_faces(ij: np.ndarray, depth: np.ndarray, jump: float) -> np.ndarray:
    """Triangles of a range image: two per 2×2 block of valid, depth-continuous pixels."""
    if not len(ij):
        return np.zeros((0, 3), np.int64)
    lo = ij.min(0)
    w = int(ij[:, 0].max() - lo[0] + 2)
    h = int(ij[:, 1].max() - lo[1] + 2)
    grid = np.full((w, h), -1, np.int64)
    grid[ij[:, 0] - lo[0], ij[:, 1] - lo[1]] = np.arange(len(ij))
    a = grid[:-1, :-1].ravel()
    b = grid[1:, :-1].ravel()  # +x (right)
    c = grid[:-1, 1:].ravel()  # +y (up)
    d = grid[1:, 1:].ravel()
    out = []
    for t in (np.stack([a, b, d], 1), np.stack([a, d, c], 1)):
        t = t[(t >= 0).all(1)]
        z = depth[t]
        t = t[(z.max(1) - z.min(1)) <= jump]
        out.append(t)
    # (right, up) counter-clockwise = normal towards the camera (right × up = c)
    return np.concatenate(out)


def _compact(v: np.ndarray, f: np.ndarray, keep_v: np.ndarray, *extra):
    """Drop vertices not in ``keep_v`` and faces touching them; re-index."""
    keep_f = keep_v[f].all(1)
    f = f[keep_f]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    new = np.full(len(v), -1, np.int64)
    new[used] = np.arange(int(used.sum()))
    return (v[used], new[f], *[None if e is None else e[used] for e in extra])


def _uv_sphere(n_lat: int, n_lon: int, upper_only: bool = False):
    """Unit directions (N, 3) and outward faces of a latitude–longitude sphere (no poles
    duplicated: the poles are single vertices)."""
    lat = np.linspace(0, math.pi / 2 if upper_only else math.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * math.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    d = np.stack([np.sin(la) * np.cos(lo), np.cos(la), np.sin(la) * np.sin(lo)], -1)
    d = np.concatenate([[[0, 1, 0]], d.reshape(-1, 3)])
    if not upper_only:
        d = np.concatenate([d, [[0, -1, 0]]])
    n_rings = len(lat)
    idx = (1 + np.arange(n_rings * n_lon)).reshape(n_rings, n_lon)
    faces = [[0, idx[0, (j + 1) % n_lon], idx[0, j]] for j in range(n_lon)]
    for i in range(n_rings - 1):
        for j in range(n_lon):
            a, b = idx[i, j], idx[i, (j + 1) % n_lon]
            c, e = idx[i + 1, j], idx[i + 1, (j + 1) % n_lon]
            faces += [[a, b, e], [a, e, c]]
    if not upper_only:
        s = len(d) - 1
        faces += [[s, idx[-1, j], idx[-1, (j + 1) % n_lon]] for j in range(n_lon)]
    f = np.array(faces, np.int64)
    # orient outwards
    tri = d[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("fd,fd->f", nrm, tri.mean(1)) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return d, f


def _shoulders(head: np.ndarray, g) -> tuple[np.ndarray, np.ndarray]:
    """An upper half-ellipsoid below the neck (a torso's shoulders), mm, head frame."""
    lo = head.min(0)
    hi = head.max(0)
    width = hi[0] - lo[0]
    d, f = _uv_sphere(14, 48, upper_only=True)
    r = np.array([_between((1.7, 2.0), g) * width / 2, _between((60, 90), g),
                  _between((0.55, 0.65), g) * width])
    neck_low = head[:, 1] < lo[1] + 0.1 * (hi[1] - lo[1])
    centre_z = float(head[neck_low, 2].mean()) if neck_low.any() else float(head[:, 2].mean())
    centre = np.array([0.0, lo[1] + _between((-30, -5), g), centre_z])
    return d * r + centre, f


def _object(head: np.ndarray, g) -> tuple[np.ndarray, np.ndarray]:
    """A head-sized object that is not a head: a bumpy superellipsoid (blob to box)."""
    d, f = _uv_sphere(40, 80)
    e = _between((0.25, 1.0), g)  # < 1: box-like
    sgn = np.sign(d)
    p = sgn * np.abs(d) ** e
    p /= np.linalg.norm(p, axis=1, keepdims=True).max()
    extent = (head.max(0) - head.min(0)) / 2
    r = extent * uniform((3,), g, 0.7, 1.1)
    k = standard_normal((4, 3), g)
    bumps = 1 + 0.08 * np.sin(d @ k.T * 3).sum(1)
    return (head.max(0) + head.min(0)) / 2 + p * r * bumps[:, None], f


# --------------------------------------------------------------------------- the scanner
@dataclass(frozen=True)
class _Capture:
    vertices: np.ndarray  # (P, 3) head frame, noisy
    clean: np.ndarray  # (P, 3) head frame, noise-free
    faces: np.ndarray
    label: np.ndarray  # (P,) _HEAD / _SECOND / _CLUTTER
    view: np.ndarray  # (P,) view index
    colors: np.ndarray | None


def _capture(sv, sf, slabel, scolors, cfg: ScanConfig, g) -> _Capture:
    """Scan a scene (vertices, faces, per-face label, per-vertex colours) from the views."""
    fn = face_normals(sv, sf)
    bases = [_view_basis(a, b) for a, b in cfg.views]
    cos_g = math.cos(math.radians(cfg.grazing_deg))
    hits = []
    score = np.full((len(cfg.views), len(sf)), -np.inf)
    for k, (right, up, c) in enumerate(bases):
        ij, fid, w = _rasterize(sv, sf, right, up, c, cfg.pixel_mm)
        cosang = fn[fid] @ c
        good = cosang >= cos_g
        ij, fid, w, cosang = ij[good], fid[good], w[good], cosang[good]
        np.maximum.at(score[k], fid, cosang)
        hits.append((ij, fid, w))
    best = score.max(0)
    verts, clean, faces, labels, views, cols = [], [], [], [], [], []
    n = 0
    for k, ((_, _, c), (ij, fid, w)) in enumerate(zip(bases, hits, strict=True)):
        keep = score[k, fid] >= best[fid] - cfg.seam_overlap
        ij, fid, w = ij[keep], fid[keep], w[keep]
        p = np.einsum("nk,nkd->nd", w, sv[sf[fid]])
        depth = -(p @ c)
        tri = _grid_faces(ij, depth, cfg.depth_jump_mm)
        noisy = p - c * (cfg.noise_mm * standard_normal((len(p), 1), g))
        verts.append(noisy)
        clean.append(p)
        faces.append(tri + n)
        labels.append(slabel[fid])
        views.append(np.full(len(p), k))
        if scolors is not None:
            cols.append(np.einsum("nk,nkd->nd", w, scolors[sf[fid]]))
        n += len(p)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    keep = np.zeros(len(v), bool)
    keep[f.ravel()] = True
    v, f, clean_, lab, vw, col = _compact(
        v, f, keep, np.concatenate(clean), np.concatenate(labels), np.concatenate(views),
        np.concatenate(cols) if scolors is not None else None)
    return _Capture(v, clean_, f, lab, vw, col)


def _drop_faces_mask(head: np.ndarray, faces: np.ndarray, names, landmarks, cfg, g, feats):
    """Template faces not captured: under hair (unless a cap covers them) and under the
    chin. Returns (missing (F,) bool, hair (F,) bool)."""
    cent = head[faces].mean(1)
    fn = face_normals(head, faces)
    hair = np.zeros(len(faces), bool)
    missing = np.zeros(len(faces), bool)
    lo, hi = head.min(0), head.max(0)
    if _chance(cfg.hair_probability, g):
        depth = _between(cfg.hair_depth_mm, g)
        tilt = math.radians(_between(cfg.hair_tilt_deg, g))
        nrm = np.array([0.0, math.cos(tilt), -math.sin(tilt)])
        top = np.array([0.0, hi[1] - depth, (hi[2] + lo[2]) / 2])
        hair = (cent - top) @ nrm > 0
        feats["hair_depth_mm"] = depth
        missing |= hair
    if landmarks is not None and "ibug09" in names and _chance(cfg.chin_probability, g):
        chin = landmarks[names.index("ibug09")]
        depth = _between((25.0, 50.0), g)
        under = ((fn[:, 1] < -0.35) & (cent[:, 1] < chin[1] + 5) & (cent[:, 1] > chin[1] - depth)
                 & (cent[:, 2] > chin[2] - 90))
        missing |= under
        feats["chin_depth_mm"] = depth
    return missing, hair


def _holes(cap: _Capture, cfg: ScanConfig, g, feats) -> np.ndarray:
    """(P,) bool keep-mask after cutting random holes into the head's samples."""
    keep = np.ones(len(cap.vertices), bool)
    n = int(round(_between((cfg.holes[0], cfg.holes[1] + 0.999), g) - 0.5))
    head_ids = np.nonzero(cap.label == _HEAD)[0]
    if n <= 0 or not len(head_ids):
        feats["holes"] = 0
        return keep
    centres = head_ids[(uniform((n,), g) * len(head_ids)).astype(np.int64)]
    for c in centres:
        r = _between(cfg.hole_radius_mm, g)
        keep &= np.linalg.norm(cap.clean - cap.clean[c], axis=1) > r
    feats["holes"] = n
    return keep


def _landmark_positions(vertices, landmarks: LandmarkSet | None):
    if landmarks is None or not len(landmarks):
        return (), np.zeros((0, 3))
    return tuple(landmarks.names), landmarks.positions(vertices)


def _observed(head: np.ndarray, cap: _Capture, keep: np.ndarray, radius: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    pts = cap.clean[keep & (cap.label == _HEAD)]
    if not len(pts):
        return np.zeros(len(head), bool)
    d, _ = cKDTree(pts).query(head, k=1, distance_upper_bound=radius)
    return np.isfinite(d)


def _check_inputs(vertices, faces, colors):
    v = as_array(vertices, "vertices", shape=(None, 3))
    f = check_faces(faces, len(v))
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (len(v), 3):
            raise InvalidInputError(f"colors: expected ({len(v)}, 3), got {c.shape}")
        c = c.astype(np.float64) / 255.0 if c.dtype.kind in "iu" else c.astype(np.float64)
        if not (np.isfinite(c).all() and c.min() >= 0 and c.max() <= 1):
            raise InvalidInputError("colors: expected sRGB in [0, 1] (float) or 0..255 (uint8)")
        colors = c
    return v, f, colors


def _scan(v, f, colors, landmarks, cfg, g, *, broken=None, second=None) -> RawScan:
    """The shared pipeline (head frame -> capture -> holes -> pose)."""
    feats: dict = {}
    names, lm = _landmark_positions(v, landmarks)
    missing, hair = _drop_faces_mask(v, f, names, lm if len(lm) else None, cfg, g, feats)
    scene_v = [v]
    scene_f = [f[~missing]]
    scene_l = [np.full(int((~missing).sum()), _HEAD)]
    rgb = np.asarray(cfg.clutter_rgb, float)
    scene_c = [colors if colors is not None else np.zeros((len(v), 3))]
    n = len(v)

    def add(pv, pf, label, col=None):
        nonlocal n
        scene_v.append(pv)
        scene_f.append(pf + n)
        scene_l.append(np.full(len(pf), label))
        scene_c.append(np.tile(rgb, (len(pv), 1)) if col is None else col)
        n += len(pv)

    if broken == "wrong_object":
        # the object replaces the head
        ov, of = _object(v, g)
        scene_f[0] = np.zeros((0, 3), np.int64)
        scene_l[0] = np.zeros(0, np.int64)
        add(ov, of, _CLUTTER, np.tile(np.array([0.7, 0.6, 0.5]), (len(ov), 1)))
    if second is not None:
        add(second[0], second[1], _SECOND, second[2])
    if hair.any() and _chance(cfg.cap_probability, g):
        vn = vertex_normals(v, f)
        used = np.unique(f[hair])
        cv = v.copy()
        cv[used] += cfg.cap_offset_mm * vn[used]
        add(cv, f[hair], _CLUTTER)
        feats["cap"] = True
    if _chance(cfg.shoulders_probability, g):
        add(*_shoulders(v, g), _CLUTTER)
        feats["shoulders"] = True
    sv = np.concatenate(scene_v)
    sf = np.concatenate(scene_f)
    sc = np.concatenate(scene_c) if colors is not None else None
    # per-vertex label for the capture (through the faces)
    face_label = np.concatenate(scene_l)
    cap = _capture(sv, sf, face_label, sc, cfg, g)

    keep = _holes(cap, cfg, g, feats)
    if broken == "half":
        centre = (v.max(0) + v.min(0)) / 2
        nrm = standard_normal((3,), g)
        nrm[1] *= 0.3  # mostly a vertical cut plane (left/right or front/back)
        nrm /= np.linalg.norm(nrm)
        keep &= (cap.clean - centre) @ nrm > 0
    if broken == "misaligned_view":
        k = int(np.argmax(np.bincount(cap.view[cap.label == _HEAD], minlength=len(cfg.views))))
        rot = random_rotation(_between((4.0, 8.0), g), g)
        shift = standard_normal((3,), g)
        shift *= _between((8.0, 15.0), g) / np.linalg.norm(shift)
        centre = v.mean(0)
        sel = cap.view == k
        moved = cap.vertices.copy()
        moved[sel] = (moved[sel] - centre) @ rot.T + centre + shift
        cap = replace(cap, vertices=moved)
        feats["moved_view"] = k
    observed = (np.zeros(len(v), bool) if broken == "wrong_object"
                else _observed(v, cap, keep, cfg.observed_mm))
    sv2, sf2, clean, col = _compact(cap.vertices, cap.faces, keep, cap.clean, cap.colors)
    if not len(sf2):
        raise InvalidInputError("make_scan: expected a scan with triangles, got none "
                                "(the head is outside every view?)")
    if broken is not None and len(lm):
        from scipy.spatial import cKDTree

        _, idx = cKDTree(clean).query(lm)
        lm = sv2[idx] if broken != "misaligned_view" else lm
    rot = random_rotation(cfg.rotation_deg, g)
    s = _between(cfg.scale_range, g)
    t = standard_normal((3,), g)
    t *= _between((0.0, cfg.translation_mm), g) / max(float(np.linalg.norm(t)), 1e-12)

    def pose(p):
        return s * p @ rot.T + t

    truth = ScanTruth(
        vertices=pose(v), landmark_names=names, landmarks=pose(lm), observed=observed,
        rotation=rot, translation=t, scale=s, broken=broken, features=feats,
    )
    log.debug("scan: %d vertices, %d faces, %.0f%% of the template observed, %s",
              len(sv2), len(sf2), 100 * observed.mean(), feats)
    return RawScan(pose(sv2), sf2, col, truth)


def make_scan(
    vertices: object,
    faces: object,
    *,
    colors: object | None = None,
    landmarks: LandmarkSet | None = None,
    config: ScanConfig | None = None,
    generator: torch.Generator | None = None,
) -> RawScan:
    """Scan a head as a multi-view range scanner would (see the module docstring).

    Args:
        vertices: (V, 3) mm, the head in template topology, head frame (y up, z out of the
            face).
        faces: (F, 3) int, counter-clockwise from outside.
        colors: optional (V, 3) per-vertex sRGB ([0, 1] float or 0..255 uint8),
            transferred to the scan by the barycentric coordinates of each sample.
        landmarks: optional template landmarks (their true positions go into the truth;
            ``ibug09``, the chin, places the missing region under the chin).
        config: :class:`ScanConfig` (defaults when ``None``).
        generator: seeded ``torch.Generator`` (all randomness comes from it).

    Returns:
        :class:`RawScan` with its :class:`ScanTruth`.
    """
    v, f, c = _check_inputs(vertices, faces, colors)
    return _scan(v, f, c, landmarks, config or ScanConfig(), generator)


def make_broken_scan(
    kind: Literal["half", "fused", "wrong_object", "misaligned_view"],
    vertices: object,
    faces: object,
    *,
    colors: object | None = None,
    landmarks: LandmarkSet | None = None,
    other: object | None = None,
    config: ScanConfig | None = None,
    generator: torch.Generator | None = None,
) -> RawScan:
    """A scan a registration pipeline must reject.

    Kinds: ``half`` (half the head cut away by a random, mostly vertical plane through its
    centre), ``fused`` (a second head, ``other`` (V, 3) in the same topology or the same
    head, fused into the first side by side, overlapping), ``wrong_object`` (a head-sized
    bumpy superellipsoid, from blob to box, instead of the head), ``misaligned_view``
    (the view with most head samples displaced by a 4–8° rotation and 8–15 mm shift, a
    calibration fault). Landmarks in the truth are those of the intended head snapped to
    the scan (for ``misaligned_view`` the true ones), as a landmarker would still return
    points.

    Args: as :func:`make_scan`, plus ``kind`` and ``other``.

    Returns:
        :class:`RawScan` whose ``truth.broken`` is ``kind``.
    """
    if kind not in BROKEN_KINDS:
        raise InvalidInputError(f"kind: expected one of {BROKEN_KINDS}, got {kind!r}")
    cfg = config or ScanConfig()
    v, f, c = _check_inputs(vertices, faces, colors)
    second = None
    if kind == "fused":
        o = v if other is None else as_array(other, "other", shape=v.shape)
        width = float(v[:, 0].max() - v[:, 0].min())
        shift = np.array([
            (1 if _chance(0.5, generator) else -1) * _between((0.45, 0.75), generator) * width,
            _between((-20.0, 20.0), generator), _between((-30.0, 10.0), generator)])
        rot = random_rotation(20.0, generator)
        centre = o.mean(0)
        second = ((o - centre) @ rot.T + centre + shift, f, c if c is not None
                  else np.zeros((len(v), 3)))
    return _scan(v, f, c, landmarks, cfg, generator, broken=kind, second=second)
