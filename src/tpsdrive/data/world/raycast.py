"""Ray casting against oriented boxes and the ground: LIDAR_TOP simulation and box visibility.

Boxes are yaw-only oriented boxes: centre (x, y, z) with z the box CENTRE height, size
(length, width, height), yaw about +z (length along the heading). The ground is the plane
global z = 0. Everything is vectorised over rays; the only Python loops run over boxes or
cameras.

Rules written down once (and what the nuScenes writer stores):
- num_lidar_pts of a box = the number of lidar rays whose FIRST hit (among all boxes and the
  ground, within max range) is that box.
- visibility of a box = the fraction of its potentially visible surface samples that some
  camera sees; see ``box_visibility``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from tpsdrive.constants import DETECTION_CLASSES, VISIBILITY_LEVELS
from tpsdrive.frames import Pose, box_corners_2d

from .sensors import CameraSpec, LidarConfig, lidar_rays

if TYPE_CHECKING:  # annotation only: render imports this module
    from .render import GroundRaster

# Box faces as corner indices into ``box_corners_3d`` (bottom face skipped) and their
# outward normals in the box frame. Corner order: the 4 bottom corners counter-clockwise
# from front-left (as ``box_corners_2d``), then the 4 top corners in the same order.
BOX_FACES = np.array(
    [
        [0, 3, 7, 4],  # front (+x)
        [1, 5, 6, 2],  # rear (-x)
        [0, 4, 5, 1],  # left (+y)
        [3, 2, 6, 7],  # right (-y)
        [4, 7, 6, 5],  # top (+z)
    ]
)
BOX_FACE_NORMALS = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]])
FACE_FRONT, FACE_REAR, FACE_LEFT, FACE_RIGHT, FACE_TOP = range(5)

# Lidar reflectivity in [0, 1] per detection class (DETECTION_CLASSES order).
CLASS_REFLECTIVITY = np.array([0.55, 0.5, 0.5, 0.45, 0.5, 0.25, 0.45, 0.35, 0.8, 0.7])
assert len(CLASS_REFLECTIVITY) == len(DETECTION_CLASSES)

# Surface samples per face for visibility: a 3 x 3 grid at the cell centres (+-2/3 of the
# half extent, so inset from the edges), on the 4 side faces and the top = 45 samples.
VISIBILITY_GRID = np.array([-2.0 / 3.0, 0.0, 2.0 / 3.0])
VISIBILITY_SAMPLES_PER_BOX = 5 * len(VISIBILITY_GRID) ** 2
# A segment camera -> sample is blocked by a box entered before this fraction of its length.
VISIBILITY_BLOCK_FRACTION = 0.999
MIN_CAMERA_DEPTH_M = 0.1

_PARALLEL_EPS = 1e-12
_DENSE_PAIRS_PER_CHUNK = 1 << 18


@dataclass
class BoxArrays:
    """M oriented boxes in one frame (the GLOBAL frame for the sensor simulation).

    center: (M, 3) float, box centre (z = centre height).
    size: (M, 3) float, (length, width, height).
    yaw: (M,) float, rad.
    class_index: (M,) int, index into DETECTION_CLASSES.
    colour: (M, 3) uint8 RGB override for rendering, or None for the per-class colour.
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    class_index: np.ndarray
    colour: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64).reshape(-1, 3)
        m = len(self.center)
        self.size = np.asarray(self.size, dtype=np.float64).reshape(m, 3)
        self.yaw = np.asarray(self.yaw, dtype=np.float64).reshape(m)
        self.class_index = np.asarray(self.class_index, dtype=np.int64).reshape(m)
        if self.colour is not None:
            self.colour = np.asarray(self.colour, dtype=np.uint8).reshape(m, 3)
        if m and (self.class_index.min() < 0 or self.class_index.max() >= len(DETECTION_CLASSES)):
            raise ValueError(f"BoxArrays.class_index out of range [0, {len(DETECTION_CLASSES)}): {self.class_index}")
        if np.any(self.size <= 0):
            raise ValueError(f"BoxArrays.size must be positive, got {self.size}")

    def __len__(self) -> int:
        return len(self.yaw)

    @staticmethod
    def empty() -> "BoxArrays":
        return BoxArrays(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))


def as_box_arrays(boxes: Any) -> BoxArrays:
    """Accept a BoxArrays, a ``tpsdrive.types.Boxes`` (its frame is kept), a mapping with keys
    'center', 'size', 'yaw', 'class_index' (+ optional 'colour'), or None (no boxes)."""
    if boxes is None:
        return BoxArrays.empty()
    if isinstance(boxes, BoxArrays):
        return boxes
    if isinstance(boxes, Mapping):
        return BoxArrays(boxes["center"], boxes["size"], boxes["yaw"], boxes["class_index"], boxes.get("colour"))
    if all(hasattr(boxes, k) for k in ("center", "size", "yaw", "class_index")):
        return BoxArrays(boxes.center, boxes.size, boxes.yaw, boxes.class_index, getattr(boxes, "colour", None))
    raise TypeError(f"cannot read boxes from {type(boxes).__name__}")


def box_corners_3d(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners: bottom 4 counter-clockwise from front-left, then the top 4."""
    center, size, yaw = np.asarray(center, float), np.asarray(size, float), np.asarray(yaw, float)
    xy = box_corners_2d(center[:, 0], center[:, 1], size[:, 0], size[:, 1], yaw)  # (M, 4, 2)
    zb = (center[:, 2] - size[:, 2] / 2.0)[:, None, None] * np.ones((1, 4, 1))
    zt = zb + size[:, 2][:, None, None]
    return np.concatenate([np.concatenate([xy, zb], -1), np.concatenate([xy, zt], -1)], axis=1)


def _to_box_frame(vec: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by -yaw (global -> box axes); cos/sin broadcast to (...)."""
    x, y = vec[..., 0], vec[..., 1]
    return np.stack([cos * x + sin * y, -sin * x + cos * y, vec[..., 2]], axis=-1)


def _slab(o_local: np.ndarray, d_local: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Slab test in box frames (all (..., 3), broadcast): entry parameter t (...), inf = miss.

    An origin inside its box gives t = 0. t is in units of |d| (metres for unit directions).
    """
    parallel = np.abs(d_local) < _PARALLEL_EPS
    inv = 1.0 / np.where(parallel, _PARALLEL_EPS, d_local)
    t1 = (-half - o_local) * inv
    t2 = (half - o_local) * inv
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    outside_parallel = (parallel & (np.abs(o_local) > half)).any(axis=-1)
    t_near = np.maximum(t_near, 0.0)
    hit = (t_far >= t_near) & ~outside_parallel
    return np.where(hit, t_near, np.inf)


def _pair_t(origins: np.ndarray, dirs: np.ndarray, boxes: BoxArrays, box_idx: np.ndarray) -> np.ndarray:
    """Entry t of ray p against box box_idx[p]: origins / dirs (P, 3) global -> (P,)."""
    c, s = np.cos(boxes.yaw[box_idx]), np.sin(boxes.yaw[box_idx])
    o_local = _to_box_frame(origins - boxes.center[box_idx], c, s)
    d_local = _to_box_frame(dirs, c, s)
    return _slab(o_local, d_local, boxes.size[box_idx] / 2.0)


def ray_box_intersections(
    origins: np.ndarray, dirs: np.ndarray, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray
) -> np.ndarray:
    """Entry distance of every ray into every box.

    origins, dirs: (R, 3) in the boxes' frame (dirs need not be unit: t is in units of |dir|).
    centers: (M, 3) box centres (z = centre height); sizes: (M, 3) (length, width, height);
    yaws: (M,) rad. Returns t: (R, M) float64, np.inf where the ray misses (hits behind the
    origin are misses); 0 where the origin is inside the box. Chunked over rays so memory
    stays O(2^18 * 3) floats whatever R * M is.
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    half = np.asarray(sizes, dtype=np.float64).reshape(-1, 3) / 2.0
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    r, m = len(origins), len(centers)
    out = np.full((r, m), np.inf)
    if r == 0 or m == 0:
        return out
    c, s = np.cos(yaws)[None, :], np.sin(yaws)[None, :]  # (1, M)
    chunk = max(1, _DENSE_PAIRS_PER_CHUNK // m)
    for start in range(0, r, chunk):
        o = origins[start : start + chunk, None, :] - centers[None]  # (Rc, M, 3)
        d = np.broadcast_to(dirs[start : start + chunk, None, :], o.shape)
        out[start : start + chunk] = _slab(_to_box_frame(o, c, s), _to_box_frame(d, c, s), half[None])
    return out


def _first_hits(t: np.ndarray, ray: np.ndarray, box: np.ndarray, num_rays: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest box per ray from candidate pairs: (t_best (R,), box_best (R,) int, -1 = none)."""
    t_best = np.full(num_rays, np.inf)
    box_best = np.full(num_rays, -1, dtype=np.int64)
    keep = np.isfinite(t)
    t, ray, box = t[keep], ray[keep], box[keep]
    if len(t):
        order = np.lexsort((t, ray))  # by ray, then by t
        ray_sorted = ray[order]
        first = np.flatnonzero(np.r_[True, ray_sorted[1:] != ray_sorted[:-1]])
        sel = order[first]
        t_best[ray[sel]] = t[sel]
        box_best[ray[sel]] = box[sel]
    return t_best, box_best


def _lidar_candidates(
    boxes: BoxArrays, lidar_to_global: Pose, cfg: LidarConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (ray, box) pairs from conservative angular bounds of each box in the lidar frame.

    Azimuth bounds are exact (a convex polytope's azimuth extent is reached at its corners);
    elevation bounds use the box's bounding sphere. Rays index the ``lidar_rays`` order.
    """
    n_az, n_beams = cfg.num_azimuth, cfg.num_beams
    step = 2.0 * np.pi / n_az
    elev = np.deg2rad(np.linspace(cfg.elevation_min_deg, cfg.elevation_max_deg, n_beams))
    beam_gap = (elev[1] - elev[0]) if n_beams > 1 else 0.0
    corners = lidar_to_global.inverse().apply(box_corners_3d(boxes.center, boxes.size, boxes.yaw))  # (M, 8, 3)
    centre = corners.mean(axis=1)  # (M, 3) lidar frame
    radius = np.linalg.norm(boxes.size, axis=1) / 2.0
    dist = np.linalg.norm(centre, axis=1)
    hdist = np.linalg.norm(centre[:, :2], axis=1)
    rays, pair_box = [], []
    for m in np.flatnonzero(dist - radius <= cfg.max_range_m):
        if hdist[m] <= radius[m] * 1.01:
            cols = np.arange(n_az)
        else:
            az_c = np.arctan2(centre[m, 1], centre[m, 0])
            d_az = (np.arctan2(corners[m, :, 1], corners[m, :, 0]) - az_c + np.pi) % (2 * np.pi) - np.pi
            lo = int(np.floor((az_c + d_az.min()) / step)) - 1
            hi = int(np.ceil((az_c + d_az.max()) / step)) + 1
            cols = np.arange(lo, hi + 1) % n_az
        if dist[m] <= radius[m] * 1.01:
            rings = np.arange(n_beams)
        else:
            el_c = np.arcsin(np.clip(centre[m, 2] / dist[m], -1, 1))
            half_angle = np.arcsin(min(1.0, radius[m] / dist[m]))
            rings = np.flatnonzero(np.abs(elev - el_c) <= half_angle + beam_gap)
        if len(cols) and len(rings):
            rays.append((rings[:, None] * n_az + cols[None, :]).ravel())
            pair_box.append(np.full(len(rings) * len(cols), m))
    if not rays:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rays), np.concatenate(pair_box)


def simulate_lidar(
    lidar_to_global: Pose,
    boxes: Any,
    cfg: LidarConfig | None = None,
    ground: "GroundRaster | None" = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One LIDAR_TOP sweep against the boxes and the ground plane global z = 0.

    lidar_to_global: lidar -> global pose (ego_pose ∘ lidar_mount).
    boxes: GLOBAL boxes (anything ``as_box_arrays`` reads), M of them.
    ground: optional raster; its labels set the ground's reflectivity (lane paint is bright).
    rng: optional; when given, Gaussian range noise of ``cfg.range_noise_m`` is added.

    Returns:
        points: (N, 5) float32 in the LIDAR frame: x, y, z, intensity (0..255), ring index
            (0 = lowest beam) — the nuScenes .pcd.bin layout. Only returns within max range.
        hits_per_box: (M,) int64, rays whose first hit is that box (nuScenes num_lidar_pts).
    """
    cfg = cfg or LidarConfig()
    boxes = as_box_arrays(boxes)
    dirs_lidar, ring = lidar_rays(cfg)  # (R, 3), (R,)
    num_rays = len(dirs_lidar)
    origin = lidar_to_global.translation  # (3,)
    dirs = dirs_lidar @ lidar_to_global.rotation.T  # (R, 3) global, unit

    # Boxes: candidate pairs only, then the nearest box per ray.
    ray_idx, box_idx = _lidar_candidates(boxes, lidar_to_global, cfg)
    t_pair = _pair_t(np.broadcast_to(origin, (len(ray_idx), 3)), dirs[ray_idx], boxes, box_idx)
    t_box, hit_box = _first_hits(t_pair, ray_idx, box_idx, num_rays)  # (R,), (R,)

    # Ground plane z = 0 (global).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dirs[:, 2] < -_PARALLEL_EPS, -origin[2] / dirs[:, 2], np.inf)
    if origin[2] <= 0:
        t_ground[:] = np.inf
    is_box = t_box <= t_ground
    t = np.where(is_box, t_box, t_ground)
    hit_box = np.where(is_box, hit_box, -1)
    if rng is not None and cfg.range_noise_m > 0:
        t = t + rng.normal(0.0, cfg.range_noise_m, size=num_rays)
    keep = np.isfinite(t) & (t <= cfg.max_range_m) & (t > 0)

    # Intensity: reflectivity * (0.3 + 0.7 cos(incidence)).
    cos_inc = np.abs(dirs[:, 2]).copy()  # ground normal is +z
    refl = np.full(num_rays, 0.12)  # asphalt
    if ground is not None:
        gk = np.flatnonzero(keep & ~is_box)
        hit_xy = origin[None, :2] + t[gk, None] * dirs[gk, :2]
        refl[gk] = ground.lidar_reflectivity(hit_xy)
    bk = np.flatnonzero(keep & is_box)
    if len(bk):
        b = hit_box[bk]
        c, s = np.cos(boxes.yaw[b]), np.sin(boxes.yaw[b])
        p_local = _to_box_frame(origin + t[bk, None] * dirs[bk] - boxes.center[b], c, s)
        axis = np.argmax(np.abs(p_local) / (boxes.size[b] / 2.0), axis=1)  # face hit: largest normalised coord
        d_local = _to_box_frame(dirs[bk], c, s)
        cos_inc[bk] = np.abs(d_local[np.arange(len(bk)), axis])
        refl[bk] = CLASS_REFLECTIVITY[boxes.class_index[b]]
    intensity = np.clip(255.0 * refl * (0.3 + 0.7 * cos_inc), 0.0, 255.0)

    k = np.flatnonzero(keep)
    xyz = t[k, None] * dirs_lidar[k]  # lidar frame (origin at the sensor)
    points = np.column_stack([xyz, intensity[k], ring[k]]).astype(np.float32)
    hits_per_box = np.bincount(hit_box[k][hit_box[k] >= 0], minlength=len(boxes)).astype(np.int64)
    return points, hits_per_box


def box_surface_samples(boxes: Any) -> tuple[np.ndarray, np.ndarray]:
    """Visibility samples: points (M, 45, 3) on the 4 side faces and the top (3 x 3 grid each,
    inset at the cell centres) and their outward normals (M, 45, 3), in the boxes' frame."""
    boxes = as_box_arrays(boxes)
    g = VISIBILITY_GRID
    a, b = np.meshgrid(g, g, indexing="ij")
    a, b = a.ravel(), b.ravel()  # (9,)
    one = np.ones_like(a)
    # Unit-box coordinates (in half extents) of each face's 9 samples.
    unit = np.concatenate(
        [
            np.stack([one, a, b], -1),  # front
            np.stack([-one, a, b], -1),  # rear
            np.stack([a, one, b], -1),  # left
            np.stack([a, -one, b], -1),  # right
            np.stack([a, b, one], -1),  # top
        ]
    )  # (45, 3)
    normals_local = np.repeat(BOX_FACE_NORMALS, len(a), axis=0)  # (45, 3)
    local = unit[None] * (boxes.size / 2.0)[:, None, :]  # (M, 45, 3)
    c, s = np.cos(boxes.yaw)[:, None], np.sin(boxes.yaw)[:, None]
    # Rotate by +yaw (box -> global): inverse of _to_box_frame.
    rot = lambda v: np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], -1)  # noqa: E731
    points = rot(local) + boxes.center[:, None, :]
    normals = rot(np.broadcast_to(normals_local, local.shape))
    return points, normals


def visible_samples(cameras: Sequence[CameraSpec], ego_pose: Pose, boxes: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample visibility of each box's 45 surface samples (``box_surface_samples`` order).

    A sample FACES a camera when the segment camera centre -> sample does not enter the
    sample's own box before VISIBILITY_BLOCK_FRACTION of its length (self-occlusion, by the
    ray test). It is SEEN by a camera when it faces it, projects inside its image with depth
    > 0.1 m, and no other box is entered before VISIBILITY_BLOCK_FRACTION of the segment.

    cameras: the rig (sensor -> ego poses); ego_pose: ego -> global; boxes: GLOBAL boxes.
    Returns seen (M, 45) bool (by some camera) and facing (M, 45) bool (some camera).
    """
    boxes = as_box_arrays(boxes)
    m = len(boxes)
    points, _ = box_surface_samples(boxes)  # (M, 45, 3)
    n_per = points.shape[1]
    points = points.reshape(-1, 3)  # (P, 3)
    own = np.repeat(np.arange(m), n_per)  # (P,)
    faces_any = np.zeros(len(points), bool)
    seen_any = np.zeros(len(points), bool)
    for spec in cameras:
        cam_to_global = ego_pose.compose(spec.sensor_to_ego)
        centre = cam_to_global.translation
        seg = points - centre  # (P, 3): t = 1 at the sample
        t_own = _pair_t(np.broadcast_to(centre, seg.shape), seg, boxes, own)
        faces = t_own >= VISIBILITY_BLOCK_FRACTION
        faces_any |= faces
        p_cam = seg @ cam_to_global.rotation  # (P, 3) = R^T (p - c)
        depth = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p_cam @ spec.intrinsic.T)[:, :2] / depth[:, None]
        in_img = (depth > MIN_CAMERA_DEPTH_M) & (uv[:, 0] >= 0) & (uv[:, 0] < spec.width)
        in_img &= (uv[:, 1] >= 0) & (uv[:, 1] < spec.height)
        cand = np.flatnonzero(faces & in_img & ~seen_any)
        if len(cand) == 0:
            continue
        t_all = ray_box_intersections(
            np.broadcast_to(centre, (len(cand), 3)), seg[cand], boxes.center, boxes.size, boxes.yaw
        )  # (Q, M)
        t_all[np.arange(len(cand)), own[cand]] = np.inf  # own box: handled by `faces`
        blocked = (t_all < VISIBILITY_BLOCK_FRACTION).any(axis=1)
        seen_any[cand[~blocked]] = True
    return seen_any.reshape(m, n_per), faces_any.reshape(m, n_per)


def box_visibility(cameras: Sequence[CameraSpec], ego_pose: Pose, boxes: Any) -> np.ndarray:
    """Fraction of each box visible in the camera rig, (M,) float in [0, 1].

    The rule: visibility = (# of its 45 surface samples SEEN by some camera) / (# FACING
    some camera), as defined in ``visible_samples``; 0 when none faces the rig.

    Deviation from "seen / 45": a box shows at most 3 of its 5 sampled faces to one
    viewpoint, so seen / 45 could never exceed 0.6 and the nuScenes bins 60-100 % would be
    unreachable; dividing by the samples that face the rig measures occlusion and
    truncation only, which is what nuScenes' visibility levels describe.

    cameras: the rig (sensor -> ego poses); ego_pose: ego -> global; boxes: GLOBAL boxes.
    """
    if len(as_box_arrays(boxes)) == 0:
        return np.zeros(0)
    seen, facing = visible_samples(cameras, ego_pose, boxes)
    n_facing = facing.sum(axis=1)
    return np.where(n_facing > 0, seen.sum(axis=1) / np.maximum(n_facing, 1), 0.0)


def visibility_level(fraction: float) -> int:
    """nuScenes visibility level 1..4 (bins 0-40, 40-60, 60-80, 80-100 %) of a visible fraction."""
    f = float(np.clip(fraction, 0.0, 1.0))
    for token, (_, lo, hi) in sorted(VISIBILITY_LEVELS.items()):
        if lo <= f < hi:
            return int(token)
    return int(max(VISIBILITY_LEVELS))  # f == 1.0


def visibility_levels(fractions: np.ndarray) -> np.ndarray:
    """Vectorised ``visibility_level``: (M,) fractions -> (M,) int levels 1..4."""
    f = np.clip(np.asarray(fractions, dtype=np.float64), 0.0, 1.0)
    uppers = np.array([hi for _, (_, _, hi) in sorted(VISIBILITY_LEVELS.items())][:-1])  # (0.4, 0.6, 0.8)
    return (np.searchsorted(uppers, f, side="right") + 1).astype(np.int64)
