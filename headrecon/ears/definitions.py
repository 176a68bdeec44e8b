"""Ear landmark definitions: the 20 points per ear and the geometric rule that places them.

Names are ``ear_left_NN`` / ``ear_right_NN`` (``NN`` = 01..20), left and right being the
**subject's** sides (``docs/conventions.md``). The points and their meanings are those of
the synthetic default (``headrecon/data/synthetic_landmarks.toml``; :data:`EAR_POINTS`),
so one ear network serves every template. Points 01–10 are the equivalents of the 10 ear
points per ear of the FRL London template (``FRL-template-points.csv`` rows 109–124 and
185–188; FRL's "left" is the *image* left, i.e. the subject's right, see
:data:`FRL_EAR_INDICES`).

ICT-FaceKit's ear landmarks are not stored anywhere: :func:`ear_landmarks_from_geometry`
computes them at run time from the mesh by a procedural rule (nothing derived from ICT's
geometry is committed), and :func:`ict_ear_landmarks` applies it to a loaded ICT model.
The rule, per side, in the head frame built from the iBUG landmarks (x towards the
subject's left, y up, z out of the face; :func:`head_frame`):

1. **Candidates**: skin vertices lateral to the head (``s·x > 0`` for side ``s``), between
   the chin and 0.5 eye–chin heights above the eyes, behind the jaw contour point
   (iBUG 1 / 17).
2. **Smooth head**: a cubic polynomial ``h(y, z)`` fitted to the lateral coordinate
   ``s·x`` of the candidates by trimmed least squares (10 rounds, keeping the outermost
   60 % band and residuals below 2 mm), so the head surface is fitted and the ear,
   which sticks out of it, is rejected. The **protrusion** is ``p = s·x − h(y, z)``.
3. **Auricle**: the mesh-connected component of ``p > 5 mm`` holding the largest
   protrusion, grown by the vertices with ``p > 1.5 mm`` within 4 mm of it in the side
   view (z, y). Its height ``H`` runs from its lowest to its highest vertex, its side-view
   bounding box gives the ear-local frame (centre, half width, half height).
4. **Points** (vertex landmarks; "side-visible" = the most lateral vertex of its 1 mm cell
   of the side view): 01–05 the side-visible vertex nearest the front edge of the
   auricle's side-view convex hull at 85 / 68 / 50 / 32 / 12 % of ``H`` (where the ear
   meets the face); 06 the highest auricle vertex; 07–09 the outline (farthest auricle
   vertex in normalised radius within ±15°) at 0.75, 0, −0.75 rad from backwards; 10 the
   lowest vertex; 15 the deepest side-visible vertex within 0.45 normalised radius of the
   centre; 12 the most lateral side-visible vertex up to 0.3 ``H`` in front of 15 between
   30 and 60 % of ``H``; 13, 11, 17, 18, 19 the most lateral (ridges) and 16 the least
   lateral (hollow) side-visible vertex within 3 mm of the synthetic template's
   ear-local coordinates of that point (scaled to a 60 mm ear); 14 the side-visible
   vertex nearest the point between 12 and 13, lowered by 4 % of ``H``; 20 the nearest
   to the lobe centre (24 mm below the centre on a 60 mm ear).

The rule was checked on renders of the ICT template and identity samples (both ears,
side and three-quarter views; ``docs/ears.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..errors import InvalidInputError
from ..landmarks import IBUG68, LandmarkSet

__all__ = [
    "EarPoint",
    "EAR_POINTS",
    "N_EAR_POINTS",
    "EAR_SIDES",
    "FRL_EAR_INDICES",
    "FRL_EQUIVALENT",
    "ear_names",
    "head_frame",
    "ear_landmarks_from_geometry",
    "ict_ear_landmarks",
    "with_ear_landmarks",
    "ensure_ear_landmarks",
]

EAR_SIDES = ("left", "right")

# Protrusion thresholds of the rule (mm above the smooth head surface): the core auricle,
# the edge it grows into, and how far (side view) it may grow.
CORE_MM = 5.0
EDGE_MM = 1.5
GROW_MM = 4.0


@dataclass(frozen=True)
class EarPoint:
    """One ear landmark.

    Attributes:
        number: 1-based index ``NN`` in ``ear_<side>_NN``.
        description: what the point is.
        frl_subject_left, frl_subject_right: the FRL template row (0-based ``n`` of the csv) of
            this point on the **subject's** left / right ear, or ``None``.
    """

    number: int
    description: str
    frl_subject_left: int | None = None
    frl_subject_right: int | None = None


# The 20 points and their meanings are those of the synthetic default
# (headrecon/data/synthetic_landmarks.toml), so ear_<side>_NN means the same anatomical
# point on every template. FRL "left" = image left = the subject's right: rows 109-111,
# 115-119, 185-186 are the subject's right ear; 112-114, 120-124, 187-188 the left ear.
EAR_POINTS: tuple[EarPoint, ...] = (
    EarPoint(1, "attach_top: where the top of the ear (helix root) meets the head", 112, 109),
    EarPoint(2, "attach_upper_middle: upper-middle of where the ear meets the face", 187, 185),
    EarPoint(3, "attach_middle: middle of where the ear meets the head (in front of the "
             "tragus)", 113, 110),
    EarPoint(4, "attach_lower_middle: lower-middle of where the ear meets the face", 188, 186),
    EarPoint(5, "attach_bottom: where the lobe meets the head (otobasion inferius)", 114, 111),
    EarPoint(6, "helix_top: top of the ear, on the helix rim", 120, 115),
    EarPoint(7, "helix_upper: upper-middle of the outer (posterior) helix rim", 121, 116),
    EarPoint(8, "helix_middle: middle of the outer helix rim", 122, 117),
    EarPoint(9, "helix_lower: lower-middle of the outer helix rim", 123, 118),
    EarPoint(10, "lobe_bottom: bottom of the earlobe", 124, 119),
    EarPoint(11, "helix_crus: root of the helix over the concha"),
    EarPoint(12, "tragus: tip of the tragus"),
    EarPoint(13, "antitragus: tip of the antitragus"),
    EarPoint(14, "intertragic_notch: between tragus and antitragus"),
    EarPoint(15, "cavum_conchae: deepest part of the concha"),
    EarPoint(16, "cymba_conchae: the upper concha, above the helix crus"),
    EarPoint(17, "antihelix_fork: where the antihelix splits into its crura"),
    EarPoint(18, "antihelix_upper: antihelix ridge, upper part"),
    EarPoint(19, "antihelix_lower: antihelix ridge, lower part"),
    EarPoint(20, "lobe_center: middle of the earlobe"),
)
N_EAR_POINTS = len(EAR_POINTS)

# Points 01..10 in the FRL template, per subject side: {side: (10 csv rows)}.
FRL_EAR_INDICES: dict[str, tuple[int, ...]] = {
    "left": tuple(p.frl_subject_left for p in EAR_POINTS[:10]),
    "right": tuple(p.frl_subject_right for p in EAR_POINTS[:10]),
}
# The 0-based positions (within one ear's 20 points) that have an FRL equivalent.
FRL_EQUIVALENT: tuple[int, ...] = tuple(range(10))


def ear_names(side: str) -> tuple[str, ...]:
    """``('ear_<side>_01', ..., 'ear_<side>_20')``."""
    if side not in EAR_SIDES:
        raise InvalidInputError(f"side: expected 'left' or 'right', got {side!r}")
    return tuple(f"ear_{side}_{p.number:02d}" for p in EAR_POINTS)


def head_frame(ibug: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, origin)`` of the head frame from iBUG-68 positions ``(68, 3)`` (mm).

    x: from the subject's right outer eye corner (iBUG 37) to the left one (iBUG 46);
    y: up, from the chin (iBUG 9) towards the eyes, orthogonalised; z = x × y (out of the
    face). ``R`` has the axes as rows, so ``head = (p - origin) @ R.T``; origin = the mid
    point of the outer eye corners.
    """
    p = np.asarray(ibug, dtype=np.float64)
    if p.shape != (68, 3):
        raise InvalidInputError(f"ibug: expected shape (68, 3), got {p.shape}")
    x = p[45] - p[36]
    x /= np.linalg.norm(x)
    origin = (p[45] + p[36]) / 2
    up = origin - p[8]
    y = up - x * (up @ x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z]), origin


def _components(faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Connected-component label per vertex of the sub-graph on ``mask`` (-1 outside)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(mask)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = e[mask[e[:, 0]] & mask[e[:, 1]]]
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    return np.where(mask, labels, -1)


def _poly(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(y), y, z, y * y, y * z, z * z,
                     y ** 3, y * y * z, y * z * z, z ** 3], 1)


def _grow(v: np.ndarray, prot: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Core auricle plus the vertices with ``p > EDGE_MM`` whose side-view position (z, y)
    lies within ``GROW_MM`` of a core vertex."""
    from scipy.spatial import cKDTree

    cand = np.flatnonzero(prot > EDGE_MM)
    d, _ = cKDTree(v[core][:, 1:]).query(v[cand][:, 1:])
    return np.union1d(core, cand[d <= GROW_MM])


def _hull(points: np.ndarray) -> np.ndarray:
    """(M, 2) convex hull polygon of 2D points."""
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices]


def _hull_front(hull: np.ndarray, y: float) -> float:
    """Largest first coordinate (most anterior z) of the hull polygon at height ``y``."""
    a, b = hull, np.roll(hull, -1, axis=0)
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    m = (lo <= y) & (hi >= y) & (hi > lo)
    t = (y - a[m, 1]) / (b[m, 1] - a[m, 1])
    return float((a[m, 0] + t * (b[m, 0] - a[m, 0])).max())


def _one_ear(v: np.ndarray, faces: np.ndarray, skin: np.ndarray, ibug_h: np.ndarray,
             side: str) -> np.ndarray:
    """Vertex ids (20,) of one ear; ``v`` in the head frame."""
    s = 1.0 if side == "left" else -1.0
    lat = s * v[:, 0]
    eye_y, chin_y = 0.0, ibug_h[8, 1]
    jaw_z = ibug_h[16 if side == "left" else 0, 2]
    cand = skin & (lat > 0) & (v[:, 1] > chin_y) & (v[:, 1] < eye_y + 0.5 * (eye_y - chin_y)) \
        & (v[:, 2] < jaw_z)
    idx = np.flatnonzero(cand)
    if len(idx) < 50:
        raise InvalidInputError(
            f"{side} ear: expected lateral head vertices behind the jaw, got {len(idx)}")
    y, z, la = v[idx, 1], v[idx, 2], lat[idx]
    a = _poly(y / 100.0, z / 100.0)  # scaled for conditioning
    band = la > 0.6 * la.max()
    use = band.copy()
    for _ in range(10):
        coef, *_ = np.linalg.lstsq(a[use], la[use], rcond=None)
        r = la - a @ coef
        use = band & (r < 2.0)
    prot = np.full(len(v), -np.inf)
    prot[idx] = r
    labels = _components(faces, prot > CORE_MM)
    top = int(np.argmax(prot))
    core = np.flatnonzero(labels == labels[top])
    ear = _grow(v, prot, core)
    if len(ear) < 30:
        raise InvalidInputError(f"{side} ear: expected a protruding auricle, got {len(ear)} "
                                "vertices above the smooth head surface")
    ey, ez = v[ear, 1], v[ear, 2]
    y0, y1 = ey.min(), ey.max()
    h = y1 - y0
    band_half = max(0.03 * h, 1.0)

    def in_band(frac: float) -> np.ndarray:
        m = np.abs(ey - (y0 + frac * h)) <= band_half
        if not m.any():
            m = np.abs(ey - (y0 + frac * h)) <= np.sort(np.abs(ey - (y0 + frac * h)))[2]
        return m

    def best(mask: np.ndarray, score: np.ndarray) -> int:
        sel = np.flatnonzero(mask)
        return int(ear[sel[np.argmax(score[sel])]])

    # side-visible lateral skin vertices around the ear: the most lateral one per 1 mm
    # cell of the side view (z, y)
    box = skin & (lat > 0) & np.isfinite(prot) \
        & (np.abs(v[:, 1] - (y0 + y1) / 2) < 0.8 * h) \
        & (np.abs(v[:, 2] - (ez.min() + ez.max()) / 2) < 0.8 * h)
    near = np.flatnonzero(box)
    cell = np.floor(v[near][:, [2, 1]]).astype(np.int64)
    key = cell[:, 0] * 100003 + cell[:, 1]
    order = np.lexsort((-lat[near], key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    vis = near[order][first]

    def nearest_visible(zy: np.ndarray) -> int:
        return int(vis[np.argmin(np.hypot(v[vis, 2] - zy[0], v[vis, 1] - zy[1]))])

    hull = _hull(np.stack([ez, ey], 1))
    cz, cy = (ez.min() + ez.max()) / 2, (y0 + y1) / 2
    half_w, half_h = (ez.max() - ez.min()) / 2, h / 2
    dz, dy = ez - cz, ey - cy
    back_ang = np.arctan2(dy / half_h, -dz / half_w)  # 0 = backwards, +pi/2 = up
    rad = np.hypot(dz / half_w, dy / half_h)

    def outline(angle: float) -> int:
        """The auricle vertex farthest out (normalised radius) within ±15° of ``angle``."""
        d = np.abs(np.angle(np.exp(1j * (back_ang - angle))))
        m = d <= np.radians(15.0)
        return best(m, rad) if m.any() else best(np.ones_like(m), -d)

    def at(angle: float | None = None, r: float = 0.0, u: float = 0.0, w: float = 0.0,
           pick: str = "nearest", radius: float = 3.0) -> int:
        """A side-visible vertex near an ear-local position: (angle, normalised radius)
        or (u mm up, w mm backwards, on a 60 mm tall ear); ``pick`` = nearest, the most
        lateral (ridge) or the least lateral (hollow) within ``radius`` mm."""
        if angle is not None:
            zq, yq = cz - r * half_w * np.cos(angle), cy + r * half_h * np.sin(angle)
        else:
            k = h / 60.0
            zq, yq = cz - w * k, cy + u * k
        dist = np.hypot(v[vis, 2] - zq, v[vis, 1] - yq)
        if pick == "nearest":
            return int(vis[np.argmin(dist)])
        m = dist <= max(radius, float(dist.min()) + 0.5)
        score = lat[vis] if pick == "ridge" else -lat[vis]
        sel = np.flatnonzero(m)
        return int(vis[sel[np.argmax(score[sel])]])

    out = []
    for f in (0.85, 0.68, 0.50, 0.32, 0.12):  # 01-05: the anterior root line
        yq = y0 + f * h
        out.append(nearest_visible(np.array([_hull_front(hull, yq), yq])))
    out.append(int(ear[np.argmax(ey)]))  # 06 helix top
    out += [outline(a) for a in (0.75, 0.0, -0.75)]  # 07-09 posterior helix rim
    out.append(int(ear[np.argmin(ey)]))  # 10 lobe bottom
    # concha (15): the deepest side-visible vertex near the centre of the auricle
    inner = vis[np.hypot((v[vis, 2] - cz) / half_w, (v[vis, 1] - cy) / half_h) < 0.45]
    if not len(inner):
        raise InvalidInputError(f"{side} ear: expected a concha inside the auricle outline")
    concha = int(inner[np.argmin(lat[inner])])
    # tragus (12): the most lateral side-visible vertex just in front of the concha
    front = vis[(v[vis, 2] > v[concha, 2]) & (v[vis, 2] < v[concha, 2] + 0.3 * h)
                & (v[vis, 1] > y0 + 0.3 * h) & (v[vis, 1] < y0 + 0.6 * h)]
    if not len(front):
        raise InvalidInputError(f"{side} ear: expected skin in front of the concha")
    tragus = int(front[np.argmax(lat[front])])
    antitragus = at(u=-15.0, w=1.0, pick="ridge")
    notch_zy = (v[tragus, [2, 1]] + v[antitragus, [2, 1]]) / 2 - np.array([0.0, 0.04 * h])
    out += [
        at(u=4.0, w=-6.0, pick="ridge"),  # 11 helix crus
        tragus,  # 12
        antitragus,  # 13
        nearest_visible(notch_zy),  # 14 intertragic notch
        concha,  # 15 cavum conchae
        at(u=9.0, w=-0.5, pick="hollow"),  # 16 cymba conchae
        at(u=14.0, w=2.0, pick="ridge"),  # 17 antihelix fork
        at(angle=0.3, r=0.55, pick="ridge"),  # 18 antihelix upper
        at(angle=-0.6, r=0.55, pick="ridge"),  # 19 antihelix lower
        at(u=-24.0, w=0.0, pick="nearest"),  # 20 lobe centre
    ]
    return np.asarray(out, dtype=np.int64)


def ear_landmarks_from_geometry(
    vertices: np.ndarray,
    faces: np.ndarray,
    ibug68: np.ndarray,
    skin: np.ndarray | None = None,
    sides: Sequence[str] = EAR_SIDES,
) -> LandmarkSet:
    """Ear landmarks ``ear_<side>_01..20`` on a head mesh by the rule of the module docstring.

    Args:
        vertices: (V, 3) mm, any frame (the rule works in the frame of :func:`head_frame`).
        faces: (F, 3) triangles (connectivity decides what belongs to the auricle).
        ibug68: (68, 3) iBUG-68 positions on this mesh, mm.
        skin: optional (R,) vertex ids of the outer surface (default: all); inner parts
            (mouth socket, eyeballs) must be excluded when the mesh has them.
        sides: which ears.

    Returns:
        :class:`~headrecon.landmarks.LandmarkSet` of vertex landmarks, left ear first.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    R, o = head_frame(ibug68)
    vh = (v - o) @ R.T
    ib = (np.asarray(ibug68, np.float64) - o) @ R.T
    mask = np.zeros(len(v), bool)
    if skin is None:
        mask[:] = True
    else:
        mask[np.asarray(skin, np.int64)] = True
    items: list[tuple[str, int]] = []
    for side in sides:
        ids = _one_ear(vh, f, mask, ib, side)
        items += list(zip(ear_names(side), ids.tolist(), strict=True))
    return LandmarkSet.from_vertex_ids(items)


def ict_ear_landmarks(model) -> LandmarkSet:
    """Ear landmarks of an ICT-FaceKit :class:`~headrecon.model.Model` (its mean shape).

    Uses the model's ``ibug01..ibug68`` landmarks and its ``skin`` region (the outer
    surface, vertices 0–11,247 in ICT's layout) when present.
    """
    missing = [n for n in IBUG68 if n not in model.landmarks]
    if missing:
        raise InvalidInputError(f"model: expected landmarks ibug01..ibug68, missing {missing[:5]}")
    mean = model.shape.mean
    ibug = model.landmarks.subset(IBUG68).positions(mean)
    skin = model.regions.get("skin")
    return ear_landmarks_from_geometry(mean, model.shape.faces, ibug, skin)


def with_ear_landmarks(model):
    """``model`` with its ear landmarks replaced by :func:`ict_ear_landmarks` (a new Model;
    for ICT-FaceKit models from :func:`headrecon.io.load_ict_facekit`)."""
    from ..provenance import recipe_source_id

    ears = ict_ear_landmarks(model)
    keep = [n for n in model.landmarks.names if not n.startswith("ear_")]
    # derived deterministically from the model: its source id says so (the artifacts of a
    # model with and without the ear landmarks differ)
    info = model.info
    if info.source_id:
        info = replace(info, source_id=recipe_source_id("ear-landmarks", "1", {},
                                                        [info.source_id]))
    return replace(model, landmarks=model.landmarks.subset(keep).merge(ears), info=info)


def ensure_ear_landmarks(model):
    """``model`` itself when it already has ear landmarks (``ear_left_01`` and
    ``ear_right_20``, e.g. a native model saved with them), else
    :func:`with_ear_landmarks` of it (a new Model; the reconstruction pipeline needs them).

    Example::

        model = ensure_ear_landmarks(resolve_model("ict-facekit:FaceXModel"))
    """
    if "ear_left_01" in model.landmarks and "ear_right_20" in model.landmarks:
        return model
    return with_ear_landmarks(model)
