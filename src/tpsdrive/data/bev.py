"""BEV sources: the raster (privileged, simulated perception) source, its temporal wrapper, the interface.

One concept over ~640 lines: the BEV a model reads (its grid, channels, noise model, history and sources).

The raster BEV is a PRIVILEGED, SIMULATED perception output: it is drawn from the ground-truth
vector map and GT boxes of ONE frame, passed through a perception-noise model
(`PerceptionNoiseConfig`). It stands in for BEVFormer features, which cannot be had here;
every report that uses it must say so. Maps computed elsewhere (e.g. a BEVFormer export, or this
raster exported by `tpsdrive bev export`) are read by token through `KeyedBEVSource`
(`bev_precomputed.py`).

Temporal BEV (`BEVHistoryConfig`, `TemporalBEVSource`): BEVFormer's features carry the previous
BEV aligned by the ego motion, so a planner without ego status still sees its own motion. The
temporal source appends, for each past offset h (keyframes), the chosen channels of the SAME
source's BEV at t - h (rendered from that keyframe's own map, perception boxes and rng, in ITS ego
frame) warped into the current ego frame (`warp_to_current`), and optionally the ego footprint at
t - h drawn in the current frame from the ego poses alone. Layout: the base channels first (so
`CHANNEL_INDEX` still names the current frame), then one block per offset (`history_channel_names`).

Grid convention (the ONLY place it is defined; `xy_to_cell` / `cell_to_xy` implement it)
-----------------------------------------------------------------------------------------
The ego frame is x forward, y left (metres). The BEV image reads like a map with forward up:

- row 0 is the front edge (x = +x_extent), rows grow backwards (decreasing x);
- col 0 is the left edge (y = +y_extent), cols grow to the right (decreasing y).

Continuous cell coordinates put cell (i, j)'s CENTRE at (row, col) = (i, j); the cell spans
[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5). So

    row = (x_extent - x) / resolution - 0.5        col = (y_extent - y) / resolution - 0.5

and the integer cell holding a point is ``floor(row + 0.5), floor(col + 0.5)``. With the
defaults (±51.2 m, 0.512 m) the point (x, y) = (51.2 - 0.256, 51.2 - 0.256) is cell (0, 0)'s
centre and the ego origin (0, 0) is the corner shared by cells (99, 99) and (100, 100).

Rasterization rule: a polygon (or 1 px line) fills every cell whose square its vertices' cell
span covers — vertices are snapped to their integer cell first, then PIL fills inclusively.
For axis-aligned boxes this is exactly "every cell the footprint overlaps"; small objects
(pedestrians, cones) thus always occupy at least one cell.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageDraw

from ..constants import DETECTION_CLASSES, KEYFRAME_DT_S, VISIBILITY_LEVELS
from ..frames import Pose, box_corners_2d, ego_footprint, wrap_angle
from ..types import Boxes, MapElement, VectorMap

# --- Channel layout of `RasterBEVSource` (index = channel) -------------------------------------
MAP_CHANNELS = (
    "drivable_area",  # polygons, filled
    "lane",  # lane centre lines, ~1 px
    "lane_divider",  # polylines, 1 px (segments may be dropped by the noise model)
    "road_divider",  # polylines, 1 px
    "ped_crossing",  # polygons, filled
    "walkway",  # polygons, filled
    "stop_line",  # polygons, filled
)
OCCUPANCY_CHANNELS = tuple(f"occ_{name}" for name in DETECTION_CLASSES)  # box footprints, one per class
VELOCITY_SCALE_MPS = 10.0  # vx, vy channels hold velocity / 10 (m/s)
HEIGHT_SCALE_M = 4.0  # height channel holds (box top z) / 4 (m)
ATTRIBUTE_CHANNELS = (
    "vx",  # ego-frame vx / VELOCITY_SCALE_MPS in the box's cells, 0 elsewhere
    "vy",  # ego-frame vy / VELOCITY_SCALE_MPS
    "heading_sin",  # sin(yaw) in the box's cells
    "heading_cos",  # cos(yaw) in the box's cells (0 outside boxes, so unoccupied cells read (0, 0))
    "height",  # (centre z + height / 2) / HEIGHT_SCALE_M in the box's cells
)
CHANNELS = MAP_CHANNELS + OCCUPANCY_CHANNELS + ATTRIBUTE_CHANNELS  # 7 + 10 + 5 = 22 channels
CHANNEL_INDEX = {name: i for i, name in enumerate(CHANNELS)}  # the current frame's channels (also with history)

# --- History channels (`BEVHistoryConfig`) --------------------------------------------------------
# Channel groups a history config may name instead of single channels.
HISTORY_GROUPS = {"map": MAP_CHANNELS, "occupancy": OCCUPANCY_CHANNELS}
# Values that are vectors / angles in the rendering frame: a warp moves cells, not values, so a warped past
# vx / vy / heading would still be in the PAST ego frame. Not allowed in history (height is a scalar: allowed).
FRAME_DEPENDENT_CHANNELS = ("vx", "vy", "heading_sin", "heading_cos")
HISTORY_EGO_CHANNEL = "ego"  # name suffix of the ego-footprint channel of an offset: hist{h}_ego
# Name suffixes of the ego-motion planes of an offset (`BEVHistoryConfig.ego_motion`): hist{h}_ego_vx, ...
HISTORY_EGO_MOTION_CHANNELS = ("ego_vx", "ego_vy", "ego_yaw_rate")
YAW_RATE_SCALE_RPS = 1.0  # the ego_yaw_rate plane holds yaw rate / 1 (rad/s)
# Where the keyframe t - h does not exist (the first h keyframes of a scene):
#   "zeros":   every history channel of that offset is 0 (ego footprint included, so "no past" is unambiguous:
#              a present footprint always covers cells);
#   "current": BEVFormer's choice (its temporal self-attention attends to the current BEV queries when there is
#              no prev_bev): the current frame's channels stand in and the ego footprint is drawn at t (no motion).
HISTORY_MISSING = ("zeros", "current")

# Classes a false positive may take, with a typical (length, width, height) in metres.
FALSE_POSITIVE_SIZES = {
    "car": (4.6, 1.9, 1.7),
    "truck": (7.0, 2.5, 3.0),
    "bus": (11.0, 2.9, 3.5),
    "pedestrian": (0.7, 0.7, 1.75),
    "motorcycle": (2.1, 0.8, 1.5),
    "bicycle": (1.8, 0.6, 1.3),
}


@dataclass(frozen=True)
class BEVGridConfig:
    """The BEV grid in the ego frame (see the module docstring for the row/col convention).

    x_extent_m: half-extent along x (forward/back), metres; rows cover [-x_extent, +x_extent].
    y_extent_m: half-extent along y (left/right), metres; cols cover [-y_extent, +y_extent].
    resolution_m: cell size, metres. 2 * extent / resolution must be an integer.
    """

    x_extent_m: float = 51.2
    y_extent_m: float = 51.2
    resolution_m: float = 0.512

    def __post_init__(self) -> None:
        if not self.resolution_m > 0:
            raise ValueError(f"BEVGridConfig: {self.resolution_m=} must be > 0")
        for name, ext in (("x_extent_m", self.x_extent_m), ("y_extent_m", self.y_extent_m)):
            if not ext > 0:
                raise ValueError(f"BEVGridConfig: {name}={ext} must be > 0")
            cells = 2.0 * ext / self.resolution_m
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(
                    f"BEVGridConfig: 2 * {name}={ext} / {self.resolution_m=} = {cells} is not an integer"
                )

    @property
    def height(self) -> int:
        """H: number of rows (along x)."""
        return int(round(2.0 * self.x_extent_m / self.resolution_m))

    @property
    def width(self) -> int:
        """W: number of cols (along y)."""
        return int(round(2.0 * self.y_extent_m / self.resolution_m))

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width


def xy_to_cell(xy: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points (..., 2) (x forward, y left; m) -> continuous (row, col), each (...,) float64.

    Cell (i, j)'s centre is at (row, col) = (i, j); the integer cell is floor(row + 0.5), floor(col + 0.5).
    """
    xy = np.asarray(xy, dtype=np.float64)
    row = (grid.x_extent_m - xy[..., 0]) / grid.resolution_m - 0.5
    col = (grid.y_extent_m - xy[..., 1]) / grid.resolution_m - 0.5
    return row, col


def cell_to_xy(row: np.ndarray | float, col: np.ndarray | float, grid: BEVGridConfig) -> np.ndarray:
    """Continuous (row, col) (...,) -> ego-frame points (..., 2); the exact inverse of `xy_to_cell`."""
    row, col = np.broadcast_arrays(np.asarray(row, dtype=np.float64), np.asarray(col, dtype=np.float64))
    x = grid.x_extent_m - (row + 0.5) * grid.resolution_m
    y = grid.y_extent_m - (col + 0.5) * grid.resolution_m
    return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class BEVHistoryConfig:
    """Temporal BEV: past keyframes' BEVs, aligned by the ego motion, stacked after the current frame.

    enabled: False -> the BEV is the present frame alone (bit-identical to a source without history).
    offsets_keyframes: past offsets h >= 1, in keyframes (0.5 s each): (1, 2) = t - 0.5 s and t - 1 s.
    channels: channels of the base source to keep per offset, in this order: channel names (`CHANNELS`)
        and / or group names (`HISTORY_GROUPS`: "map", "occupancy"). Frame-dependent vector
        channels (`FRAME_DEPENDENT_CHANNELS`) are refused. Default "occupancy": the map is static in the
        global frame, so its aligned past copy repeats the current map (up to noise and the grid edges);
        the agents' past footprints are what carries motion.
    ego_footprint: add one channel per offset, the ego box at t - h in the current ego frame (from the ego
        poses only): it tells a model without ego status its own motion, as BEVFormer's CAN-bus aligned
        history does (ego speed ~ the footprint's displacement / (h * 0.5 s)).
    ego_motion: add three constant planes per offset (`HISTORY_EGO_MOTION_CHANNELS`), the ego's mean
        motion over [t - h, t] from the poses: hist{h}_ego_vx / _vy = the displacement (current ego frame,
        m) / (h * 0.5 s) / `VELOCITY_SCALE_MPS`, hist{h}_ego_yaw_rate = the yaw change / (h * 0.5 s) /
        `YAW_RATE_SCALE_RPS`. This is the CAN-bus signal BEVFormer adds to every BEV query (its `can_bus`
        MLP: the ego's translation / rotation since the previous frame, speed, acceleration, yaw rate), the
        way a BEVFormer-based planner "without ego status" knows its own speed (Li et al., "Is Ego Status
        All You Need for Open-Loop End-to-End Autonomous Driving?", CVPR 2024): a 1 m footprint cannot
        show the speed to better than ~1 m/s at h = 0.5 s. Where t - h does not exist the planes are 0
        ("zeros") or 0 motion ("current"), the same values.
    missing: what an offset reads where keyframe t - h does not exist (scene start): "zeros" or "current"
        (`HISTORY_MISSING`).
    """

    enabled: bool = False
    offsets_keyframes: tuple[int, ...] = (1, 2)
    channels: tuple[str, ...] = ("occupancy",)
    ego_footprint: bool = True
    ego_motion: bool = False
    missing: str = "zeros"

    def __post_init__(self) -> None:
        object.__setattr__(self, "offsets_keyframes", tuple(int(h) for h in self.offsets_keyframes))
        object.__setattr__(self, "channels", tuple(self.channels))
        offsets = self.offsets_keyframes
        if not offsets or min(offsets) < 1 or len(set(offsets)) != len(offsets):
            raise ValueError(f"BEVHistoryConfig: {offsets=} must be distinct past offsets >= 1 (keyframes)")
        if self.missing not in HISTORY_MISSING:
            raise ValueError(f"BEVHistoryConfig: {self.missing=} must be one of {HISTORY_MISSING}")
        unknown = [c for c in self.channels if c not in HISTORY_GROUPS and c not in CHANNELS]
        if unknown:
            raise ValueError(f"BEVHistoryConfig: channels {unknown} are neither channel names nor groups "
                             f"{tuple(HISTORY_GROUPS)}")
        names = self.base_channels
        vectors = [c for c in names if c in FRAME_DEPENDENT_CHANNELS]
        if vectors:
            raise ValueError(f"BEVHistoryConfig: channels {vectors} are vectors in the past ego frame; a warp "
                             "cannot align them (choose map / occupancy / height channels)")
        if not names or len(set(names)) != len(names):
            raise ValueError(f"BEVHistoryConfig: {self.channels=} must name each channel once (after groups)")

    @property
    def base_channels(self) -> tuple[str, ...]:
        """The base-source channel names kept per offset (groups expanded), in order."""
        return tuple(n for c in self.channels for n in HISTORY_GROUPS.get(c, (c,)))


def history_channel_names(base_names: tuple[str, ...], history: BEVHistoryConfig) -> tuple[str, ...]:
    """All channel names of a BEV with ``history``: ``base_names``, then per offset h ``hist{h}_<name>`` for
    `history.base_channels` (+ ``hist{h}_ego``, + ``hist{h}_ego_vx`` / ``_ego_vy`` / ``_ego_yaw_rate``).
    Without history (``enabled`` False): ``base_names``."""
    if not history.enabled:
        return tuple(base_names)
    missing = [c for c in history.base_channels if c not in base_names]
    if missing:
        raise ValueError(f"BEVHistoryConfig: channels {missing} are not channels of the BEV source")
    per_offset = (history.base_channels + ((HISTORY_EGO_CHANNEL,) if history.ego_footprint else ())
                  + (HISTORY_EGO_MOTION_CHANNELS if history.ego_motion else ()))
    return tuple(base_names) + tuple(f"hist{h}_{n}" for h in history.offsets_keyframes for n in per_offset)


def _pil_points(xy: np.ndarray, grid: BEVGridConfig) -> np.ndarray:
    """(..., 2) ego xy -> (..., 2) int64 PIL (col, row) vertices: the integer cells holding the points."""
    row, col = xy_to_cell(xy, grid)
    # keep far-away vertices within int32 for PIL; clipping far outside the image changes nothing visible
    lim = 4 * max(grid.height, grid.width)
    cr = np.stack([np.floor(col + 0.5), np.floor(row + 0.5)], axis=-1)
    return np.clip(cr, -lim, lim).astype(np.int64)


class BEVSource(abc.ABC):
    """A BEV feature source: present-frame map + boxes (ego frame) -> (C, H, W) float32 features."""

    @property
    @abc.abstractmethod
    def channel_names(self) -> tuple[str, ...]:
        """C names, in channel order."""

    @abc.abstractmethod
    def render(self, vector_map: VectorMap, boxes: Boxes, rng: np.random.Generator) -> np.ndarray:
        """BEV features of ONE frame.

        vector_map, boxes: the current frame, in the current ego frame.
        rng: the only source of randomness (perception noise).
        Returns (C, H, W) float32, C = len(channel_names).
        """


class KeyedBEVSource(abc.ABC):
    """A BEV source whose maps exist already, one per keyframe (e.g. BEVFormer features a user exported): the
    reader asks it by sample token instead of rendering (`bev_precomputed.PrecomputedBEVSource`)."""

    @property
    @abc.abstractmethod
    def channel_names(self) -> tuple[str, ...]:
        """C names, in channel order."""

    @abc.abstractmethod
    def load(self, token: str) -> np.ndarray:
        """(C, H, W) float32 B_t of the keyframe ``token``, in its ego frame (the grid convention above)."""


class SensorBEVSource(abc.ABC):
    """A BEV source that reads the keyframe's sensors, e.g. a learned camera encoder (`bev_camera.CameraBEVSource`):
    the reader hands it the keyframe's cameras and, for temporal fusion, the previous keyframe's."""

    @property
    @abc.abstractmethod
    def channel_names(self) -> tuple[str, ...]:
        """C names, in channel order."""

    @abc.abstractmethod
    def from_cameras(self, token: str, cameras: dict, previous_token: str | None = None, previous_cameras=None,
                     past_to_current: Pose | None = None) -> np.ndarray:
        """(C, H, W) float32 B_t in the ego frame at t. cameras: ``Sample.cameras`` of the keyframe; previous_cameras:
        a callable giving the previous keyframe's (in its own ego frame), None at a scene start; past_to_current:
        the previous ego frame in the current one."""


@dataclass(frozen=True)
class PerceptionNoiseConfig:
    """Perception-noise model of the raster BEV (on by default).

    Missed detections: box i is dropped with probability
        p_miss = clip(miss_prob_by_visibility[vis_i] + miss_prob_per_m * max(0, d_i - miss_free_range_m),
                      0, 1)
    with vis_i the nuScenes visibility level (0 = unknown, 1 = 0-40 %, ..., 4 = 80-100 %) and d_i the
    box centre's xy distance from the ego origin (m).

    enabled: False -> the raster is the exact GT (and ignores the rng).
    miss_prob_by_visibility: base miss probability for visibility levels 0..4.
    miss_prob_per_m: extra miss probability per metre beyond miss_free_range_m.
    miss_free_range_m: distance (m) up to which only the visibility term applies.
    false_positive_rate: Poisson mean of spurious boxes per frame; placed in random drivable-area cells
        (anywhere in the grid when the crop has none), class uniform over FALSE_POSITIVE_SIZES, random yaw.
    position_std_m: Gaussian jitter of box centre x, y (m).
    heading_std_rad: Gaussian jitter of yaw (rad).
    velocity_std_mps: Gaussian jitter of vx, vy (m/s).
    size_rel_std: relative Gaussian jitter of (length, width, height) (factor clipped to >= 0.5).
    feature_noise_std: std of Gaussian noise added to every channel of every cell.
    lane_divider_dropout_prob: probability of erasing each lane-divider segment (between two points).
    """

    enabled: bool = True
    miss_prob_by_visibility: tuple[float, float, float, float, float] = (0.10, 0.40, 0.20, 0.08, 0.03)
    miss_prob_per_m: float = 0.006
    miss_free_range_m: float = 30.0
    false_positive_rate: float = 1.0
    position_std_m: float = 0.25
    heading_std_rad: float = 0.05
    velocity_std_mps: float = 0.3
    size_rel_std: float = 0.05
    feature_noise_std: float = 0.02
    lane_divider_dropout_prob: float = 0.05

    def __post_init__(self) -> None:
        if len(self.miss_prob_by_visibility) != 1 + len(VISIBILITY_LEVELS):
            raise ValueError(
                f"PerceptionNoiseConfig: {self.miss_prob_by_visibility=} needs one value per visibility level 0..4"
            )
        for p in (*self.miss_prob_by_visibility, self.lane_divider_dropout_prob):
            if not 0.0 <= p <= 1.0:
                raise ValueError(
                    f"PerceptionNoiseConfig: probability {p} not in [0, 1] "
                    f"({self.miss_prob_by_visibility=}, {self.lane_divider_dropout_prob=})"
                )
        for name in (
            "miss_prob_per_m", "miss_free_range_m", "false_positive_rate", "position_std_m", "heading_std_rad",
            "velocity_std_mps", "size_rel_std", "feature_noise_std",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"PerceptionNoiseConfig: {name}={getattr(self, name)} must be >= 0")

    def miss_probability(self, boxes: Boxes) -> np.ndarray:
        """(M,) miss probability of each box (formula in the class docstring)."""
        base = np.asarray(self.miss_prob_by_visibility, dtype=np.float64)
        vis = np.clip(boxes.visibility.astype(np.int64), 0, len(base) - 1)
        dist = np.linalg.norm(boxes.center[:, :2], axis=1)
        p = base[vis] + self.miss_prob_per_m * np.maximum(0.0, dist - self.miss_free_range_m)
        return np.clip(p, 0.0, 1.0)


def simulate_detections(
    boxes: Boxes, noise: PerceptionNoiseConfig, rng: np.random.Generator, fp_anchor_xy: np.ndarray | None = None,
    fp_anchor_cell_m: float = 0.0,
) -> Boxes:
    """The boxes a noisy perception stack would report: misses, jitter, false positives.

    boxes: GT boxes, ego frame. fp_anchor_xy: (K, 2) ego-frame candidate centres for false positives
    (e.g. drivable-area cell centres), each jittered uniformly by ±fp_anchor_cell_m / 2; None or
    empty -> no false positives. Returns new Boxes (ego frame); false positives have instance token
    'false_positive' and visibility 0. With ``noise.enabled`` False, returns ``boxes`` unchanged.
    """
    if not noise.enabled:
        return boxes
    kept = boxes.select(rng.random(len(boxes)) >= noise.miss_probability(boxes))
    m = len(kept)
    center = kept.center.copy()
    center[:, :2] += rng.normal(0.0, noise.position_std_m, (m, 2))
    size = kept.size * np.clip(1.0 + rng.normal(0.0, noise.size_rel_std, (m, 3)), 0.5, None)
    yaw = np.asarray(wrap_angle(kept.yaw + rng.normal(0.0, noise.heading_std_rad, m)), dtype=np.float64)
    velocity = kept.velocity + rng.normal(0.0, noise.velocity_std_mps, (m, 2))
    out = Boxes(
        center, size, yaw, velocity, kept.class_index, kept.visibility, kept.num_lidar_pts,
        list(kept.instance_tokens), list(kept.attributes),
    )
    n_fp = int(rng.poisson(noise.false_positive_rate)) if noise.false_positive_rate > 0 else 0
    if n_fp == 0 or fp_anchor_xy is None or len(fp_anchor_xy) == 0:
        return out
    names = list(FALSE_POSITIVE_SIZES)
    cls_names = [names[i] for i in rng.integers(0, len(names), n_fp)]
    fp_size = np.array([FALSE_POSITIVE_SIZES[n] for n in cls_names], dtype=np.float64)
    fp_xy = np.asarray(fp_anchor_xy, dtype=np.float64)[rng.integers(0, len(fp_anchor_xy), n_fp)]
    fp_xy = fp_xy + rng.uniform(-0.5, 0.5, (n_fp, 2)) * fp_anchor_cell_m
    fp = Boxes(
        np.column_stack([fp_xy, fp_size[:, 2] / 2.0]),
        fp_size,
        rng.uniform(-np.pi, np.pi, n_fp),
        rng.normal(0.0, 1.0, (n_fp, 2)),
        np.array([DETECTION_CLASSES.index(n) for n in cls_names], dtype=np.int64),
        np.zeros(n_fp, dtype=np.int64),
        np.zeros(n_fp, dtype=np.int64),
        ["false_positive"] * n_fp,
        [""] * n_fp,
    )
    return _concat_boxes(out, fp)


def _concat_boxes(a: Boxes, b: Boxes) -> Boxes:
    return Boxes(
        np.concatenate([a.center, b.center]), np.concatenate([a.size, b.size]), np.concatenate([a.yaw, b.yaw]),
        np.concatenate([a.velocity, b.velocity]),
        np.concatenate([a.class_index, b.class_index]).astype(np.int64),
        np.concatenate([a.visibility, b.visibility]).astype(np.int64),
        np.concatenate([a.num_lidar_pts, b.num_lidar_pts]).astype(np.int64),
        a.instance_tokens + b.instance_tokens, a.attributes + b.attributes,
    )


@dataclass
class RasterBEVSource(BEVSource):
    """Privileged raster BEV (simulated perception): GT map + GT boxes of the present frame + noise.

    Channel layout: `CHANNELS` (map layers, per-class occupancy, vx, vy, heading sin/cos, height).
    Map layers and occupancy are {0, 1} before feature noise; attribute channels hold the value of
    the last-drawn box covering the cell (boxes rarely overlap) and 0 elsewhere.
    """

    grid: BEVGridConfig = field(default_factory=BEVGridConfig)
    noise: PerceptionNoiseConfig = field(default_factory=PerceptionNoiseConfig)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return CHANNELS

    def render(self, vector_map: VectorMap, boxes: Boxes, rng: np.random.Generator) -> np.ndarray:
        """(C=22, H, W) float32 raster of the present frame; inputs in the current ego frame."""
        grid, noise = self.grid, self.noise
        h, w = grid.shape
        out = np.zeros((len(CHANNELS), h, w), dtype=np.float32)  # (C, H, W)

        # --- static map layers ---
        for name in MAP_CHANNELS:
            if name == "lane":
                elements = [MapElement(e.token, e.points[:, :2]) for e in vector_map.lanes]
            else:
                elements = getattr(vector_map, name)
            drop = noise.lane_divider_dropout_prob if (noise.enabled and name == "lane_divider") else 0.0
            filled = name in VectorMap.POLYGON_LAYERS
            out[CHANNEL_INDEX[name]] = self._draw_layer(elements, filled, drop, rng)

        # --- dynamic agents (after the noise model) ---
        fp_anchor = None
        if noise.enabled and noise.false_positive_rate > 0:
            rows, cols = np.nonzero(out[CHANNEL_INDEX["drivable_area"]])
            if len(rows) == 0:
                rows, cols = np.divmod(np.arange(h * w), w)
            fp_anchor = cell_to_xy(rows, cols, grid)  # (K, 2) ego frame
        seen = simulate_detections(boxes, noise, rng, fp_anchor, grid.resolution_m)
        self._draw_boxes(seen, out)

        if noise.enabled and noise.feature_noise_std > 0:
            out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise.feature_noise_std)
        return out

    def _draw_layer(
        self, elements: list[MapElement], filled: bool, drop_prob: float, rng: np.random.Generator
    ) -> np.ndarray:
        """One map layer (H, W) float32 in {0, 1}: polygons filled or polylines 1 px wide."""
        h, w = self.grid.shape
        img = Image.new("L", (w, h), 0)
        draw = ImageDraw.Draw(img)
        for el in elements:
            pts = np.asarray(el.points, dtype=np.float64)[:, :2]
            if len(pts) == 0:
                continue
            if filled:
                if len(pts) >= 3:
                    draw.polygon(_pil_points(pts, self.grid).ravel().tolist(), fill=1)
                continue
            if drop_prob > 0 and len(pts) >= 2:
                keep = rng.random(len(pts) - 1) >= drop_prob  # per segment i: pts[i] -> pts[i + 1]
                flat = _pil_points(pts, self.grid).ravel().tolist()
                for start, stop in _runs(keep):
                    draw.line(flat[2 * start : 2 * stop + 2], fill=1, width=1)
            elif len(pts) >= 2:
                draw.line(_pil_points(pts, self.grid).ravel().tolist(), fill=1, width=1)
        return np.asarray(img, dtype=np.float32)

    def _draw_boxes(self, boxes: Boxes, out: np.ndarray) -> None:
        """Fill per-class occupancy and attribute channels of ``out`` (C, H, W) in place."""
        m = len(boxes)
        if m == 0:
            return
        h, w = self.grid.shape
        corners = box_corners_2d(
            boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0], boxes.size[:, 1], boxes.yaw
        )  # (M, 4, 2)
        # cull boxes entirely outside the grid
        rows, cols = xy_to_cell(corners, self.grid)  # (M, 4) each
        inside = (rows.max(1) >= -0.5) & (rows.min(1) < h - 0.5) & (cols.max(1) >= -0.5) & (cols.min(1) < w - 0.5)
        flat = _pil_points(corners, self.grid).reshape(m, 8).tolist()  # per box: c0, r0, ..., c3, r3
        ids = Image.new("I", (w, h), 0)  # box index + 1 per cell, 0 = empty
        id_draw = ImageDraw.Draw(ids)
        class_imgs: dict[int, tuple[Image.Image, ImageDraw.ImageDraw]] = {}
        for i in np.flatnonzero(inside):
            pts = flat[i]
            k = int(boxes.class_index[i])
            if k not in class_imgs:
                im = Image.new("L", (w, h), 0)
                class_imgs[k] = (im, ImageDraw.Draw(im))
            class_imgs[k][1].polygon(pts, fill=1)
            id_draw.polygon(pts, fill=int(i) + 1)
        for k, (im, _) in class_imgs.items():
            out[len(MAP_CHANNELS) + k] = np.asarray(im, dtype=np.float32)
        id_map = np.asarray(ids)  # (H, W) int32
        table = np.zeros((len(ATTRIBUTE_CHANNELS), m + 1), dtype=np.float32)  # column 0 = empty cell
        table[0, 1:] = boxes.velocity[:, 0] / VELOCITY_SCALE_MPS
        table[1, 1:] = boxes.velocity[:, 1] / VELOCITY_SCALE_MPS
        table[2, 1:] = np.sin(boxes.yaw)
        table[3, 1:] = np.cos(boxes.yaw)
        table[4, 1:] = (boxes.center[:, 2] + boxes.size[:, 2] / 2.0) / HEIGHT_SCALE_M
        out[len(MAP_CHANNELS) + len(OCCUPANCY_CHANNELS) :] = table[:, id_map]


def warp_to_current(past: np.ndarray, past_to_current: Pose, grid: BEVGridConfig) -> np.ndarray:
    """A raster of a past ego frame, resampled (nearest cell) onto the current ego frame's grid.

    past: (C, H, W) in the ego frame at t - h. past_to_current: pose ego(t - h) -> ego(t)
    (``ego_t.inverse().compose(ego_past)``). Each current cell centre (`cell_to_xy`, on the ground plane
    z = 0) is mapped into the past frame and reads the past cell holding it (`xy_to_cell`'s integer cell);
    current cells outside the past grid read 0. Returns (C, H, W), dtype of ``past``. Exact (cell to cell)
    for translations by whole cells and rotations by multiples of 90 degrees; otherwise a cell's content
    moves by at most half a cell diagonal.
    """
    h, w = grid.shape
    if past.ndim != 3 or tuple(past.shape[1:]) != (h, w):
        raise ValueError(f"warp_to_current: past has shape {past.shape}, expected (C, {h}, {w})")
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xy_past = past_to_current.inverse().apply(cell_to_xy(rows, cols, grid))  # (H, W, 2) past ego frame
    r, c = xy_to_cell(xy_past, grid)
    ri, ci = np.floor(r + 0.5).astype(np.int64), np.floor(c + 0.5).astype(np.int64)  # (H, W) past cells
    inside = (ri >= 0) & (ri < h) & (ci >= 0) & (ci < w)
    out = np.zeros_like(past)
    out[:, inside] = past[:, ri[inside], ci[inside]]
    return out


def ego_motion_planes(past_to_current: Pose, offset_keyframes: int, grid: BEVGridConfig) -> np.ndarray:
    """(3, H, W) float32 constant planes: the ego's mean (vx, vy, yaw rate) over the last ``offset_keyframes``
    keyframes (`BEVHistoryConfig.ego_motion`), from the pose ego(t - h) -> ego(t).

    The past ego origin sits at ``past_to_current.translation[:2]`` in the current frame, so the ego moved by
    minus that: v = -translation / (h * 0.5 s) (current ego frame), yaw rate = -yaw / (h * 0.5 s)."""
    values = ego_motion(past_to_current, offset_keyframes * KEYFRAME_DT_S)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"ego_motion_planes: non-finite ego motion {values} (pose ego(t - h) -> ego(t) has NaN)")
    return np.broadcast_to(values[:, None, None], (3, *grid.shape)).copy()


def ego_motion(past_to_current: Pose, dt_s: float) -> np.ndarray:
    """(3,) float32 the ego's mean (vx / VELOCITY_SCALE_MPS, vy / VELOCITY_SCALE_MPS, yaw rate / YAW_RATE_SCALE_RPS)
    over the last ``dt_s`` seconds, in the current ego frame, from the pose ego(t - dt) -> ego(t) (the past origin
    sits at its translation, so the ego moved by minus that)."""
    return np.array([-past_to_current.translation[0] / dt_s / VELOCITY_SCALE_MPS,
                     -past_to_current.translation[1] / dt_s / VELOCITY_SCALE_MPS,
                     -wrap_angle(past_to_current.yaw) / dt_s / YAW_RATE_SCALE_RPS], dtype=np.float32)


def ego_motion_channels(channel_names: tuple[str, ...]) -> list[int]:
    """Indices of a BEV's ego-motion planes (``hist{h}_ego_vx`` / ``_vy`` / ``_yaw_rate`` per offset, in channel
    order; `BEVHistoryConfig.ego_motion`), [] when it has none."""
    suffixes = tuple(f"_{n}" for n in HISTORY_EGO_MOTION_CHANNELS)
    return [i for i, n in enumerate(channel_names) if n.startswith("hist") and n.endswith(suffixes)]


def ego_motion_values(bev: np.ndarray, channels: list[int]) -> np.ndarray:
    """(len(channels),) float32: the values of a (C, H, W) BEV's constant ego-motion planes (their means)."""
    return np.asarray(bev, dtype=np.float32)[channels].mean(axis=(1, 2)) if channels else np.zeros(0, np.float32)


def ego_footprint_raster(past_to_current: Pose, grid: BEVGridConfig) -> np.ndarray:
    """(H, W) float32 in {0, 1}: the ego box (`frames.ego_footprint`) at a past pose, drawn in the current ego frame.

    past_to_current: pose ego(t - h) -> ego(t). Same rasterisation rule as the boxes (module docstring).
    """
    h, w = grid.shape
    corners = ego_footprint(past_to_current.translation[0], past_to_current.translation[1], past_to_current.yaw)
    img = Image.new("L", (w, h), 0)
    ImageDraw.Draw(img).polygon(_pil_points(corners, grid).ravel().tolist(), fill=1)
    return np.asarray(img, dtype=np.float32)


@dataclass
class TemporalBEVSource(BEVSource):
    """A BEV source with history (`BEVHistoryConfig`): base channels at t, then aligned past channels.

    base: the per-frame source (any `BEVSource` rendering on ``grid``). Its BEV at t - h is rendered in
    the ego frame at t - h from that keyframe's own inputs and rng and then warped (`warp_to_current`)
    rather than re-rendered from the past map / boxes moved into the current frame: a camera-based or
    precomputed source only has its output in the frame it was computed in, and the raster's own
    perception noise (range-dependent misses, false positives on the crop's drivable cells, dropout) is
    defined in that frame; so the history is exactly what the source saw at t - h, moved by the ego motion
    as BEVFormer moves prev_bev. The ego footprint is drawn from the poses (exact).
    history: which offsets / channels (must be enabled). grid: the BEV grid (default: ``base.grid``).

    The reader calls `stack`; `render` (one frame, no past) is the scene-start case of every offset.
    """

    base: BEVSource
    history: BEVHistoryConfig
    grid: BEVGridConfig | None = None

    def __post_init__(self) -> None:
        if not self.history.enabled:
            raise ValueError("TemporalBEVSource: history.enabled is False; use the base source itself")
        if self.grid is None:
            self.grid = getattr(self.base, "grid", None)
            if self.grid is None:
                raise ValueError(f"TemporalBEVSource: {type(self.base).__name__} has no .grid; pass grid=")
        self._names = history_channel_names(tuple(self.base.channel_names), self.history)  # checks the subset
        self._subset = [list(self.base.channel_names).index(n) for n in self.history.base_channels]

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def offsets_keyframes(self) -> tuple[int, ...]:
        return self.history.offsets_keyframes

    def render(self, vector_map: VectorMap, boxes: Boxes, rng: np.random.Generator) -> np.ndarray:
        """(C, H, W) of a frame with no past keyframe: the base render, history as `history.missing` says."""
        current = np.asarray(self.base.render(vector_map, boxes, rng), dtype=np.float32)
        return self.stack(current, [None] * len(self.offsets_keyframes))

    def stack(self, current: np.ndarray, past: list[tuple[np.ndarray, Pose] | None]) -> np.ndarray:
        """The temporal BEV at t from base renders.

        current: (C_base, H, W) base render at t (current ego frame).
        past: one entry per `offsets_keyframes` (same order): (base render at t - h, (C_base, H, W) in the
            ego frame at t - h; pose ego(t - h) -> ego(t)), or None where keyframe t - h does not exist.
        Returns (C, H, W) float32, C = len(channel_names): ``current``, then per offset the warped
        `history.base_channels` (+ the ego footprint, + the ego-motion planes).
        """
        if len(past) != len(self.offsets_keyframes):
            raise ValueError(f"TemporalBEVSource.stack: {len(past)} past frames for offsets {self.offsets_keyframes}")
        blocks = [np.asarray(current, dtype=np.float32)]  # (C_base, H, W)
        for h, entry in zip(self.offsets_keyframes, past):
            if entry is None and self.history.missing == "zeros":
                blocks.append(np.zeros((self._per_offset(), *self.grid.shape), dtype=np.float32))
                continue
            if entry is None:  # "current": the current frame stands in, the ego has not moved
                chans, to_current = blocks[0][self._subset], Pose(np.eye(3), np.zeros(3))
            else:
                bev_past, to_current = entry
                chans = warp_to_current(np.asarray(bev_past, dtype=np.float32)[self._subset], to_current, self.grid)
            blocks.append(chans)
            if self.history.ego_footprint:
                blocks.append(ego_footprint_raster(to_current, self.grid)[None])
            if self.history.ego_motion:
                blocks.append(ego_motion_planes(to_current, h, self.grid))
        return np.concatenate(blocks, axis=0)

    def _per_offset(self) -> int:
        return (len(self._subset) + int(self.history.ego_footprint)
                + len(HISTORY_EGO_MOTION_CHANNELS) * int(self.history.ego_motion))


def _runs(keep: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True in a 1D bool array as (first, last + 1) index pairs (segment -> point indices)."""
    if not keep.any():
        return []
    padded = np.concatenate([[False], keep, [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def occupancy_fraction(bev: np.ndarray, threshold: float = 0.5) -> tuple[float, float]:
    """(fraction of cells in any map layer, fraction of cells in any occupancy channel) of a (C, H, W) raster."""
    m = len(MAP_CHANNELS)
    map_any = (bev[:m] > threshold).any(axis=0)
    occ_any = (bev[m : m + len(OCCUPANCY_CHANNELS)] > threshold).any(axis=0)
    return float(map_any.mean()), float(occ_any.mean())


__all__ = [
    "ATTRIBUTE_CHANNELS", "BEVGridConfig", "BEVHistoryConfig", "BEVSource", "CHANNELS", "CHANNEL_INDEX",
    "FALSE_POSITIVE_SIZES", "FRAME_DEPENDENT_CHANNELS", "HEIGHT_SCALE_M", "HISTORY_EGO_CHANNEL",
    "HISTORY_EGO_MOTION_CHANNELS", "HISTORY_GROUPS",
    "HISTORY_MISSING", "MAP_CHANNELS", "OCCUPANCY_CHANNELS", "PerceptionNoiseConfig", "RasterBEVSource",
    "TemporalBEVSource", "VELOCITY_SCALE_MPS", "YAW_RATE_SCALE_RPS", "cell_to_xy",
    "ego_footprint_raster", "ego_motion_channels", "ego_motion_planes", "ego_motion_values", "history_channel_names",
    "occupancy_fraction", "simulate_detections", "warp_to_current", "xy_to_cell",
]
