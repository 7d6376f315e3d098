"""Ground raster and camera rendering for the synthetic world.

The ground is a semantic raster in the GLOBAL frame (``GroundRaster``); a camera image is
made by casting every pixel's ray to the ground plane z = 0 (sky above the horizon), looking
the label up and colouring it, then painting the boxes' faces far-to-near with PIL
(painter's algorithm), and finally applying the lighting / weather ``Conditions``.

Raster convention (one place, here): ``labels[row, col]`` is the cell whose CENTRE is at
global (x, y) = (origin_xy[0] + col * resolution, origin_xy[1] + row * resolution). The row
index INCREASES WITH y and the column index with x, so ``labels`` shown with
``imshow(origin="lower")`` looks like the map seen from above with north (+y) up.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from PIL import Image, ImageDraw

from tpsdrive.constants import DETECTION_CLASSES, VEHICLE_CLASSES
from tpsdrive.frames import Pose

from .raycast import BOX_FACE_NORMALS, BOX_FACES, FACE_FRONT, FACE_REAR, as_box_arrays, box_corners_3d
from .sensors import CameraSpec

# --- Ground label ids (uint8 values of GroundRaster.labels) ---
OFFROAD = 0  # grass / dirt
SIDEWALK = 1  # walkways and kerbs
ROAD = 2  # asphalt
LANE_MARKING = 3  # painted lane / road dividers
CROSSWALK = 4  # zebra crossing area (stripes: GroundRaster.zebra)
STOP_LINE = 5
PARKING = 6
GROUND_LABEL_NAMES = ("offroad", "sidewalk", "road", "lane_marking", "crosswalk", "stop_line", "parking")
NUM_GROUND_LABELS = len(GROUND_LABEL_NAMES)

# RGB (0..255) per ground label under daylight. A CROSSWALK cell is white where zebra is
# True and asphalt otherwise.
GROUND_COLOURS = np.array(
    [
        [78, 122, 52],  # offroad: grass
        [178, 176, 170],  # sidewalk: light grey concrete
        [88, 88, 92],  # road: asphalt
        [232, 232, 222],  # lane marking: white paint
        [88, 88, 92],  # crosswalk between the stripes: asphalt
        [240, 240, 236],  # stop line
        [104, 104, 112],  # parking: lighter, bluish asphalt
    ],
    dtype=np.float32,
)
ZEBRA_COLOUR = np.array([236, 236, 230], dtype=np.float32)
ZEBRA_STRIPE_M = 0.5  # width of one white bar and of one gap, metres
# Lidar reflectivity in [0, 1] per ground label (paint is retro-reflective).
GROUND_LIDAR_REFLECTIVITY = np.array([0.2, 0.25, 0.12, 0.7, 0.5, 0.7, 0.12])

# Base colour per detection class (DETECTION_CLASSES order), overridable per box.
CLASS_COLOURS = np.array(
    [
        [170, 35, 35],  # car
        [40, 85, 165],  # truck
        [225, 170, 30],  # bus
        [130, 130, 140],  # trailer
        [240, 140, 20],  # construction_vehicle
        [70, 45, 120],  # pedestrian
        [35, 35, 40],  # motorcycle
        [20, 150, 150],  # bicycle
        [255, 110, 0],  # traffic_cone
        [225, 225, 225],  # barrier
    ],
    dtype=np.float32,
)
assert len(CLASS_COLOURS) == len(DETECTION_CLASSES)
_VEHICLE_MASK = np.array([c in VEHICLE_CLASSES and c not in ("bicycle", "trailer") for c in DETECTION_CLASSES])

SUN_DIRECTION = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])  # global, towards the sun
NEAR_PLANE_M = 0.1
MAX_GROUND_DISTANCE_M = 2000.0
_TEXTURE_CELL_M = 0.25


@dataclass
class GroundRaster:
    """Semantic ground map in the GLOBAL frame.

    labels: (H, W) uint8 ground label ids (OFFROAD ... PARKING).
    origin_xy: global (x, y) of the CENTRE of cell (row 0, col 0), metres.
    resolution: cell size, metres. Row index increases with global y, column with global x.
    zebra: (H, W) bool, True on the white bars of crosswalks (None = no stripes).
    """

    labels: np.ndarray
    origin_xy: tuple[float, float]
    resolution: float
    zebra: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.labels.ndim != 2 or self.labels.dtype != np.uint8:
            raise ValueError(f"GroundRaster.labels must be (H, W) uint8, got {self.labels.shape} {self.labels.dtype}")
        if self.resolution <= 0:
            raise ValueError(f"{self.resolution=} must be > 0 metres")
        if self.zebra is not None and self.zebra.shape != self.labels.shape:
            raise ValueError(f"GroundRaster.zebra has shape {self.zebra.shape}, labels {self.labels.shape}")
        self.origin_xy = (float(self.origin_xy[0]), float(self.origin_xy[1]))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the covered area (cell edges), global metres."""
        h, w = self.labels.shape
        x0, y0 = self.origin_xy[0] - self.resolution / 2, self.origin_xy[1] - self.resolution / 2
        return (x0, y0, x0 + w * self.resolution, y0 + h * self.resolution)

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest cell of (..., 2) global points: (row, col, inside) with row/col clipped in range."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin_xy[0]) / self.resolution + 0.5).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin_xy[1]) / self.resolution + 0.5).astype(np.int64)
        h, w = self.labels.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return np.clip(row, 0, h - 1), np.clip(col, 0, w - 1), inside

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Labels (...,) uint8 at (..., 2) global points (nearest cell; OFFROAD outside the raster)."""
        row, col, inside = self.cell_of(xy)
        return np.where(inside, self.labels[row, col], OFFROAD).astype(np.uint8)

    def lidar_reflectivity(self, xy: np.ndarray) -> np.ndarray:
        """Lidar reflectivity (...,) in [0, 1] of the ground at (..., 2) global points (GROUND_LIDAR_REFLECTIVITY)."""
        return GROUND_LIDAR_REFLECTIVITY[self.lookup(xy)]

    def lookup_zebra(self, xy: np.ndarray) -> np.ndarray:
        """(...,) bool: on a crosswalk's white bar."""
        if self.zebra is None:
            return np.zeros(np.shape(xy)[:-1], bool)
        row, col, inside = self.cell_of(xy)
        return inside & self.zebra[row, col]


def _parts(geom: Any) -> Iterable[Any]:
    """Polygons and LineStrings of any shapely geometry (collections flattened)."""
    for part in shapely.get_parts(geom):
        if isinstance(part, shapely.GeometryCollection | shapely.MultiPolygon | shapely.MultiLineString):
            yield from _parts(part)
        elif not part.is_empty:
            yield part


def rasterize_ground(
    layers: Sequence[tuple], bounds: tuple[float, float, float, float], resolution: float = 0.1
) -> GroundRaster:
    """Draw ground layers, in order (later ones on top), into a ``GroundRaster``.

    layers: items ``(label, geometry)`` for (Multi)Polygons (holes keep what lies beneath),
        or ``(label, geometry, line_width_m)`` for (Multi)LineStrings, drawn as their
        flat-capped, round-joined buffer of that width (polygons ignore a width).
        Geometries are in GLOBAL metres; GeometryCollections are flattened.
    bounds: (xmin, ymin, xmax, ymax), global metres; cells outside every layer are OFFROAD.
    resolution: metres per cell. A cell takes a polygon's label when its centre is inside
        (PIL's fill rule).
    CROSSWALK polygons also get zebra bars ``ZEBRA_STRIPE_M`` wide, alternating along the
    long axis of their minimum rotated rectangle (bars parallel to the traffic).
    """
    xmin, ymin, xmax, ymax = map(float, bounds)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"{bounds=} must be (xmin, ymin, xmax, ymax) with max > min")
    if resolution <= 0:
        raise ValueError(f"{resolution=} must be > 0 metres")
    w = int(np.ceil((xmax - xmin) / resolution))
    h = int(np.ceil((ymax - ymin) / resolution))
    x0, y0 = xmin + resolution / 2.0, ymin + resolution / 2.0  # centre of cell (0, 0)
    labels = np.zeros((h, w), np.uint8)
    zebra = np.zeros((h, w), bool)
    for item in layers:
        if len(item) not in (2, 3):
            raise ValueError(f"layer item must be (label, geom) or (label, geom, line_width_m), got {len(item)} values")
        label, geom = int(item[0]), item[1]
        width_m = float(item[2]) if len(item) == 3 and item[2] is not None else None
        if not 0 <= label < NUM_GROUND_LABELS:
            raise ValueError(f"{label=} is not a ground label id (0..{NUM_GROUND_LABELS - 1})")
        for part in _parts(geom):
            if isinstance(part, shapely.LineString):
                if width_m is None:
                    raise ValueError(f"a {part.geom_type} needs a line width: pass (label, geom, line_width_m)")
                polys = list(_parts(part.buffer(width_m / 2.0, cap_style="flat", join_style="round")))
            elif isinstance(part, shapely.Polygon):
                polys = [part]
            else:
                raise ValueError(f"cannot rasterise a {part.geom_type} (label {label})")
            for poly in polys:
                _fill_polygon(labels, zebra, poly, label, (x0, y0), resolution)
    return GroundRaster(labels, (x0, y0), resolution, zebra)


def _fill_polygon(
    labels: np.ndarray, zebra: np.ndarray, poly: Any, label: int, origin: tuple[float, float], res: float
) -> None:
    """Fill one shapely Polygon into ``labels`` / ``zebra`` in place, over its bounding crop only."""
    h, w = labels.shape
    bx0, by0, bx1, by1 = poly.bounds
    c0 = max(int(np.floor((bx0 - origin[0]) / res)), 0)
    r0 = max(int(np.floor((by0 - origin[1]) / res)), 0)
    c1 = min(int(np.ceil((bx1 - origin[0]) / res)), w - 1)
    r1 = min(int(np.ceil((by1 - origin[1]) / res)), h - 1)
    if c1 < c0 or r1 < r0:
        return  # outside the raster
    crop_origin = np.array([origin[0] + c0 * res, origin[1] + r0 * res])
    rings = [np.asarray(poly.exterior.coords)[:, :2]] + [np.asarray(r.coords)[:, :2] for r in poly.interiors]
    rings = [(ring - crop_origin) / res for ring in rings]  # crop (col, row) units, cell centres at integers
    mask = _scanline_fill(rings, (r1 - r0 + 1, c1 - c0 + 1))
    labels[r0 : r1 + 1, c0 : c1 + 1][mask] = label
    zeb = zebra[r0 : r1 + 1, c0 : c1 + 1]
    if label == CROSSWALK:
        zeb[mask] = _zebra_bars(poly, crop_origin[0], crop_origin[1], res, mask.shape)[mask]
    else:
        zeb[mask] = False


def _scanline_fill(rings: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: cells whose CENTRE (col, row) is inside the rings (even-odd rule, so holes work).

    rings: closed (N, 2) (col, row) vertex lists. Vectorised over rows x edges; exact where PIL's
    ImageDraw.polygon truncates vertices to whole pixels (a one-cell bias at 0.1 m cells).
    """
    h, w = shape
    a = np.concatenate([r[:-1] for r in rings])  # (E, 2) edge starts
    b = np.concatenate([r[1:] for r in rings])  # (E, 2) edge ends
    yc = np.arange(h, dtype=np.float64)[:, None]  # (h, 1) scanlines through cell centres
    crosses = ((a[:, 1] <= yc) & (yc < b[:, 1])) | ((b[:, 1] <= yc) & (yc < a[:, 1]))  # (h, E) half-open
    rows, edges = np.nonzero(crosses)
    ea, eb = a[edges], b[edges]
    x = ea[:, 0] + (rows - ea[:, 1]) * (eb[:, 0] - ea[:, 0]) / (eb[:, 1] - ea[:, 1])  # crossing abscissa
    first_col = np.clip(np.floor(x).astype(np.int64) + 1, 0, w)  # cells with centre > x see this crossing
    counts = np.zeros((h, w + 1), np.int32)
    np.add.at(counts, (rows, first_col), 1)
    return (np.cumsum(counts, axis=1)[:, :w] % 2).astype(bool)


def _zebra_bars(poly: Any, x0: float, y0: float, res: float, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) bool bars of a crosswalk polygon over a crop whose cell (0, 0) centre is (x0, y0)."""
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    axis = e1 if np.linalg.norm(e1) >= np.linalg.norm(e2) else e2
    axis = axis / max(np.linalg.norm(axis), 1e-9)
    cx, cy = poly.centroid.x, poly.centroid.y
    ys = y0 + np.arange(shape[0]) * res
    xs = x0 + np.arange(shape[1]) * res
    proj = (xs[None, :] - cx) * axis[0] + (ys[:, None] - cy) * axis[1]
    return (np.floor(proj / ZEBRA_STRIPE_M + 0.5).astype(np.int64) % 2) == 0


@dataclass
class Conditions:
    """Scene conditions the renderer shows.

    lighting: 'day' or 'night' (dark sky and ground, surfaces lit by the ego's headlights
        falling off with distance, vehicle lights as bright dots).
    weather: 'clear' or 'rain' (grey sky, desaturated blue-tinted low-contrast image, haze,
        wet darker ground, rain streaks).
    """

    lighting: str = "day"
    weather: str = "clear"

    def __post_init__(self) -> None:
        if self.lighting not in ("day", "night"):
            raise ValueError(f"{self.lighting=} must be 'day' or 'night'")
        if self.weather not in ("clear", "rain"):
            raise ValueError(f"{self.weather=} must be 'clear' or 'rain'")


# Sky (horizon, zenith) colours and haze distance (m) per condition.
_SKY = {
    ("day", "clear"): ((205, 222, 240), (95, 150, 225)),
    ("day", "rain"): ((168, 171, 176), (125, 130, 138)),
    ("night", "clear"): ((22, 25, 38), (4, 5, 14)),
    ("night", "rain"): ((26, 28, 34), (8, 9, 13)),
}
_HAZE_M = {"clear": 300.0, "rain": 70.0}
_NIGHT_AMBIENT = 0.1
_RAIN_STREAKS_PER_MPIX = 2000.0  # streak count per million pixels
_RAIN_CONTRAST_PIVOT = 120.0
_NOISE_STD = {"day": 1.5, "night": 3.0}


def _hash01(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """Deterministic value noise in [0, 1) of integer cell coordinates (world-fixed texture)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


def _headlight(points_ego: np.ndarray) -> np.ndarray:
    """Illumination factor (...,) of the ego's low beams at ego-frame points (..., 3)."""
    dx = points_ego[..., 0] - 3.0  # lamps near the front bumper
    dy = points_ego[..., 1]
    dist = np.hypot(dx, dy)
    angle = np.arctan2(np.abs(dy), np.maximum(dx, 1e-3))
    beam = np.where(dx > 0, np.exp(-((angle / 0.5) ** 2)), 0.0)
    return 1.4 * beam / (1.0 + (dist / 15.0) ** 2) + 0.25 / (1.0 + (dist / 6.0) ** 2)  # cone + spill


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a (K, 3) camera-frame polygon against the plane z >= near."""
    out = []
    k = len(poly)
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def render_camera(
    spec: CameraSpec,
    ego_pose: Pose,
    ground: GroundRaster,
    boxes: Any,
    conditions: Conditions | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one camera image.

    spec: the camera (sensor -> ego pose, intrinsic, size).
    ego_pose: ego -> global.
    ground: the semantic ground raster (global frame, ground plane z = 0).
    boxes: GLOBAL boxes (anything ``raycast.as_box_arrays`` reads: center (M, 3) with z the
        box centre height, size (M, 3) (length, width, height), yaw (M,), class_index (M,),
        optional colour (M, 3) uint8).
    conditions: lighting / weather (default day, clear).
    rng: drives the sensor noise and rain streaks; the same rng state gives the same image
        (None = a fixed seed).

    Returns rgb (H, W, 3) uint8 and instance_mask (H, W) int32: index of the box painted at
    each pixel (the nearest one, by the painter's algorithm), -1 for ground / sky.
    """
    cond = conditions or Conditions()
    rng = rng if rng is not None else np.random.default_rng(0)
    boxes = as_box_arrays(boxes)
    w, h = spec.width, spec.height
    cam_to_global = ego_pose.compose(spec.sensor_to_ego)
    rot, centre = cam_to_global.rotation, cam_to_global.translation
    night = cond.lighting == "night"
    rain = cond.weather == "rain"
    horizon, zenith = (np.asarray(c, np.float32) for c in _SKY[(cond.lighting, cond.weather)])
    haze_m = _HAZE_M[cond.weather]

    # --- Background: per-pixel rays to the ground plane, sky above the horizon ---
    u = np.arange(w) + 0.5
    v = np.arange(h) + 0.5
    pix = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)  # (H, W, 3)
    rays = pix @ (rot @ np.linalg.inv(spec.intrinsic)).T  # (H, W, 3) global, z_cam = 1
    rays_norm = np.linalg.norm(rays, axis=-1)  # (H, W)
    dz = rays[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(dz < -1e-9, -centre[2] / dz, np.inf)  # ray parameter at z = 0
    dist = s * rays_norm  # (H, W) metres along the ray
    on_ground = np.isfinite(dist) & (dist < MAX_GROUND_DISTANCE_M) & (centre[2] > 0)

    elev = np.arcsin(np.clip(dz / rays_norm, -1.0, 1.0))
    t_sky = np.clip(elev / 0.5, 0.0, 1.0)[..., None]
    img = (horizon * (1 - t_sky) + zenith * t_sky).astype(np.float32)  # (H, W, 3)

    gi = np.flatnonzero(on_ground.ravel())
    if len(gi):
        hit = centre[None, :2] + s.ravel()[gi, None] * rays.reshape(-1, 3)[gi, :2]  # (G, 2) global
        lab = ground.lookup(hit)
        col = GROUND_COLOURS[lab]
        zeb = (lab == CROSSWALK) & ground.lookup_zebra(hit)
        col[zeb] = ZEBRA_COLOUR
        d = dist.ravel()[gi].astype(np.float32)
        cells = np.floor(hit / _TEXTURE_CELL_M)
        grain = (_hash01(cells[:, 0], cells[:, 1]) - 0.5) * 16.0 * np.exp(-d / 40.0)
        col = col + grain[:, None]
        if rain:
            col *= 0.82  # wet surfaces
        if night:
            hit_ego = ego_pose.inverse().apply(np.column_stack([hit, np.zeros(len(hit))]))
            col *= (_NIGHT_AMBIENT + _headlight(hit_ego)).astype(np.float32)[:, None]
        fog = (1.0 - np.exp(-d / haze_m))[:, None]
        img.reshape(-1, 3)[gi] = col * (1 - fog) + horizon * fog

    # --- Boxes: painter's algorithm over camera-facing faces, far to near ---
    canvas = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8), "RGB")
    ids = Image.new("I", (w, h), 0)  # box index + 1
    if len(boxes):
        _paint_boxes(canvas, ids, boxes, spec, cam_to_global, ego_pose, cond)
    img = np.asarray(canvas, dtype=np.float32).copy()
    mask = (np.asarray(ids, dtype=np.int32) - 1).astype(np.int32)

    # --- Weather grading, rain streaks, sensor noise ---
    if rain:
        lum = img @ np.array([0.299, 0.587, 0.114], np.float32)
        img = lum[..., None] + 0.55 * (img - lum[..., None])  # desaturate
        img *= np.array([0.93, 0.97, 1.07], np.float32)  # blue tint
        img = _RAIN_CONTRAST_PIVOT + 0.75 * (img - _RAIN_CONTRAST_PIVOT)  # lower contrast (fixed pivot: same for all cameras)
        _rain_streaks(img, rng, brightness=(60.0 if night else 170.0))
    img += rng.standard_normal(img.shape, dtype=np.float32) * _NOISE_STD[cond.lighting]
    return np.clip(img + 0.5, 0, 255).astype(np.uint8), mask


def _box_colours(boxes: Any) -> np.ndarray:
    """(M, 3) float base colours: the override when given, else the class colour."""
    if boxes.colour is not None:
        return boxes.colour.astype(np.float32)
    return CLASS_COLOURS[boxes.class_index]


def _paint_boxes(
    canvas: Image.Image, ids: Image.Image, boxes: Any, spec: CameraSpec, cam_to_global: Pose, ego_pose: Pose,
    cond: Conditions,
) -> None:
    """Paint the 5 upper faces of every box into ``canvas`` (RGB) and ``ids`` (index + 1)."""
    rot, centre = cam_to_global.rotation, cam_to_global.translation
    k = spec.intrinsic
    corners = box_corners_3d(boxes.center, boxes.size, boxes.yaw)  # (M, 8, 3) global
    corners_cam = (corners - centre) @ rot  # (M, 8, 3)
    faces_cam = corners_cam[:, BOX_FACES]  # (M, 5, 4, 3)
    faces_glob = corners[:, BOX_FACES]  # (M, 5, 4, 3)
    face_centre = faces_glob.mean(axis=2)  # (M, 5, 3)
    c, s = np.cos(boxes.yaw)[:, None], np.sin(boxes.yaw)[:, None]
    nl = BOX_FACE_NORMALS[None]  # (1, 5, 3)
    normals = np.stack([c * nl[..., 0] - s * nl[..., 1], s * nl[..., 0] + c * nl[..., 1],
                        np.broadcast_to(nl[..., 2], c.shape[:1] + (5,))], -1)  # (M, 5, 3) global
    to_cam = centre - face_centre  # (M, 5, 3)
    facing = np.einsum("mfk,mfk->mf", normals, to_cam) > 0  # back-face culling
    z = faces_cam[..., 2]  # (M, 5, 4)
    in_front = z.max(axis=-1) >= NEAR_PLANE_M
    all_front = z.min(axis=-1) >= NEAR_PLANE_M
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (faces_cam @ k.T)[..., :2] / z[..., None]  # (M, 5, 4, 2), valid where all_front
    off = (
        (uv[..., 0] < 0).all(-1) | (uv[..., 0] > spec.width).all(-1) | (uv[..., 1] < 0).all(-1)
        | (uv[..., 1] > spec.height).all(-1)
    )
    draw_face = facing & in_front & ~(all_front & off)
    mi, fi = np.nonzero(draw_face)
    if len(mi) == 0:
        return
    depth = np.linalg.norm(to_cam[mi, fi], axis=-1)
    order = np.argsort(-depth, kind="stable")  # far to near
    mi, fi, depth = mi[order], fi[order], depth[order]

    # Per-face shade (vectorised over the faces to draw).
    n = normals[mi, fi]  # (F, 3)
    if cond.lighting == "night":
        pts_ego = ego_pose.inverse().apply(face_centre[mi, fi])
        shade = _NIGHT_AMBIENT + _headlight(pts_ego) * (0.75 + 0.25 * n[:, 2])
    else:
        lambert = np.clip(n @ SUN_DIRECTION, 0.0, 1.0)
        shade = (0.72 + 0.2 * lambert) if cond.weather == "rain" else (0.5 + 0.5 * lambert)
    if cond.weather == "rain":
        shade = shade * 0.9
    colours = np.clip(_box_colours(boxes)[mi] * shade[:, None], 0, 255).astype(np.uint8)  # (F, 3)

    draw_rgb, draw_id = ImageDraw.Draw(canvas), ImageDraw.Draw(ids)
    lights = cond.lighting == "night"
    for j, (m, f) in enumerate(zip(mi.tolist(), fi.tolist())):
        poly = faces_cam[m, f]
        if not all_front[m, f]:
            poly = _clip_near(poly, NEAR_PLANE_M)
            if len(poly) < 3:
                continue
            pts = (poly @ k.T)[:, :2] / poly[:, 2:3]
        else:
            pts = uv[m, f]
        # PIL puts pixel centres at integers and truncates vertices; rounding makes the
        # coverage error symmetric (+-0.5 px) instead of a 1 px bias towards the top-left.
        xy = [tuple(p) for p in np.round(pts - 0.5).tolist()]
        draw_rgb.polygon(xy, fill=tuple(colours[j].tolist()))
        draw_id.polygon(xy, fill=m + 1)
        if lights and f in (FACE_FRONT, FACE_REAR) and _VEHICLE_MASK[boxes.class_index[m]]:
            _draw_lights(draw_rgb, boxes, m, f, cam_to_global, k, depth[j])


def _draw_lights(draw: ImageDraw.ImageDraw, boxes: Any, m: int, f: int, cam_to_global: Pose, k: np.ndarray,
                 depth: float) -> None:
    """Head (front face) or tail (rear face) lights of vehicle ``m`` as small bright dots."""
    length, width, height = boxes.size[m]
    sign = 1.0 if f == FACE_FRONT else -1.0
    local = np.array([[sign * (length / 2 + 0.02), y, -height / 2 + 0.35 * height] for y in (0.33 * width, -0.33 * width)])
    c, s = np.cos(boxes.yaw[m]), np.sin(boxes.yaw[m])
    glob = local @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + boxes.center[m]
    cam = cam_to_global.inverse().apply(glob)
    if (cam[:, 2] < NEAR_PLANE_M).any():
        return
    uv = (cam @ k.T)[:, :2] / cam[:, 2:3]
    r = max(0.8, 0.12 * k[0, 0] / max(depth, 1e-3))
    colour = (255, 244, 200) if f == FACE_FRONT else (255, 40, 30)
    for pu, pv in uv - 0.5:
        draw.ellipse([pu - r, pv - r, pu + r, pv + r], fill=colour)


def _rain_streaks(img: np.ndarray, rng: np.random.Generator, brightness: float) -> None:
    """Blend short slanted bright streaks into ``img`` (H, W, 3) float, in place."""
    h, w = img.shape[:2]
    n = max(1, int(round(_RAIN_STREAKS_PER_MPIX * h * w / 1e6)))
    start = rng.uniform((0.0, 0.0), (w, h), size=(n, 2))
    length = rng.uniform(0.03, 0.09, size=n) * h
    angle = rng.normal(0.25, 0.05, size=n)  # slant from vertical, rad
    step = np.linspace(0.0, 1.0, 12)
    u = start[:, 0:1] + np.sin(angle)[:, None] * length[:, None] * step
    v = start[:, 1:2] + np.cos(angle)[:, None] * length[:, None] * step
    ui = np.clip(u.astype(np.int64), 0, w - 1).ravel()
    vi = np.clip(v.astype(np.int64), 0, h - 1).ravel()
    img[vi, ui] = 0.55 * img[vi, ui] + 0.45 * brightness
