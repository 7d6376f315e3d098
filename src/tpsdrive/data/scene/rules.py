"""The rule labeler of s_t: every field from what exists at t (the map, the boxes, the kinematics) and the command.

One concept over ~680 lines: `RuleLabeler` and the path / map geometry its rules share (the ego path, its
projections, the junction, lane, crosswalk, signal, lead and VRU rules below).

Rules (RuleLabeler; every threshold is a RuleConfig field)
-----------------------------------------------------------
Inputs (``LabelInputs``, built from a reader keyframe by ``LabelInputs.at``): only what exists at
t — the GT boxes at t (the "current sensors"), the vector map with the light states at t, the
ego kinematics at t, the scene labels (lighting, weather) and description — and the navigation
command. The command is the ONE future-derived input: the reader derives it from the future GT
trajectory as ST-P3 / UniAD / VAD do, standing in for a route planner, exactly as the planner
gets it. The GT future trajectory, future boxes and future token are not in ``LabelInputs``, so
no rule can read them (under teacher forcing the condition s_t must not carry the GT manoeuvre).
All in the ego frame at t (x forward, y left). Exact on the synthetic world, whose map, boxes
and light states are the simulator's own; on nuScenes the same rules read the map expansion,
the annotations, the CAN bus and the description (light states are then 'unknown': nuScenes
has none).

- Ego path P: from the ego origin (0, 0, heading 0) along the ego's current lane — the lane
  matched to the ego pose (nearest centre-line point within ``lane_match_max_m`` and
  ``lane_match_max_heading_deg`` of the ego heading; where several lanes overlap there, i.e.
  their matched points lie within ``lane_match_tie_m`` of the nearest one's, as connectors do at
  a shared start, the command picks among them as below), from that point on, the ego's lateral
  offset from its centre line fading out linearly over ``lane_join_m`` (10 m) — then successors
  (lanes starting within ``successor_gap_m`` of the end, heading within the same tolerance),
  choosing the one whose heading change best matches the command (straight: smallest |change|,
  left: largest, right: smallest signed) — and finally straight along the last heading, to arc
  length ``path_length_m``; resampled every ``path_step_m``. Where no lane matches (off the
  map's lanes, e.g. a car park), P is straight ahead along the current heading (the yaw rate is
  not used: at a lane-less keyframe it says little about the next 60 m). P is the route the
  lanes and the command imply, not the one the ego drives: where the ego later changes lane,
  or turns beyond the command's 3 s horizon, facts along P follow the lanes, not the driven
  route (scripts/label_agreement.py measures how often that changes a label). Objects are
  projected on P: s = arc length of the nearest sample plus the along-track offset, d = signed
  lateral offset (left +). "Ahead by g" means g = s - s_front in [0, lookahead_m], with
  s_front = EGO_ORIGIN_TO_BOX_CENTRE_M + EGO_LENGTH_M / 2 (the front bumper).
- area: a junction is where lane centre lines cross (conflict points: two lanes or lane
  connectors crossing at >= junction_crossing_deg (30°), undirected; merges and shared starts
  are not crossings). Conflict points with |d| <= junction_reach_m (15 m) and s in
  [-junction_behind_m, junction_lookahead_m] ([-10, 30] m from the ego origin) select the
  junction: the one of smallest s, and every conflict point within junction_cluster_m (30 m)
  of it. Its centre c is their mean; a circle around c of radius max(junction_ring_min_radius_m
  (15 m), their largest distance from c + junction_ring_margin_m (8 m)), sampled at
  junction_ring_points points, crosses the drivable area in runs; runs at least
  junction_min_arm_width_m (3 m) long are the arms: >= 4 'intersection', 3 't-junction'.
  Otherwise 'parking area' if the description names a parking lot / car park; otherwise 'curved
  road' if the heading of P changes by >= curve_min_heading_change_deg (10°) within
  curve_lookahead_m (40 m) of the origin, else 'straight road'.
- lanes: the lane centre lines that cross the ego's lateral axis (x = 0, interpolated between
  centre-line points) with heading within lane_same_direction_deg (20°) of the ego's give
  lateral offsets y; offsets closer than lane_duplicate_m (1 m) are one lane; the chain of
  offsets with gaps <= lane_adjacent_max_gap_m (4.5 m) that holds the ego lane (|y| <=
  ego_lane_max_offset_m, 2 m) is counted (4 or more: '4+'); no ego lane: 'unknown'.
- crosswalk: each ped_crossing polygon that P crosses gives [s_in, s_out] (exact polyline /
  polygon intersection);
  the nearest with s_out >= s_front and s_in - s_front <= lookahead_m is reported at
  max(0, s_in - s_front); none: 'none'.
- lighting / weather: ``LabelInputs.scene_labels`` (the reader derives them from the description).
- signal: traffic lights ahead by g >= -signal_behind_tolerance_m (1 m) and <= lookahead_m,
  with |d| <= signal_lateral_max_m (10 m) and facing the ego (the light's yaw within
  signal_facing_max_deg (45°) of the path heading at the light + 180°); the nearest one's state
  ('red' | 'yellow' | 'green' | 'unknown'); none: 'none'.
- lead (the vehicle ahead in the ego's current lane and the command's successors, i.e. along P):
  boxes of LEAD_CLASSES whose centre has |d| <= lead_half_width_m (1.75 m, half a lane),
  lies ahead of the front bumper (s > s_front), within lookahead_m of it, and whose yaw is
  within lead_max_heading_deg (45°) of the path heading there; the smallest gap g = s -
  s_front - length / 2 (clipped at 0) wins. Relation from its speed along P, v_l, and the ego
  speed v_e: v_l < stopped_speed_mps (0.5) 'stopped'; v_l < v_e - same_speed_band_mps (1 m/s)
  'slower'; v_l > v_e + same_speed_band_mps 'faster'; else 'same'.
- vru (pedestrians, and bicycles not marked 'cycle.without_rider'): 'crossing' = a pedestrian
  whose centre lies in a crosswalk of the crosswalk rule (distance = that crosswalk's), or any
  VRU with |d| <= vru_half_width_m (3 m), ahead, moving across P at >= vru_crossing_speed_mps
  (0.5 m/s) (distance = its g); else 'present' = any VRU with |d| <= vru_half_width_m ahead
  (distance g); the nearest of the highest status wins; none: 'none'.
- speed: |v| of ``LabelInputs.kinematics`` (CAN bus where the dataset has it), edges 0.5/5/10/15 m/s.
- braking: stopping distance d = v t_r + v² / (2 μ g): reaction distance at speed v over the
  reaction time t_r (1 s) plus braking distance at the constant tyre-limited deceleration μ g
  — the classic stopping-distance model (e.g. the AASHTO "Green Book" stopping sight distance,
  written there with a deceleration a instead of μ g). μ = 0.7 dry, 0.4 wet; the surface is
  'wet' when weather is 'rain'. Edges 5/10/20/30 m.
- command: ``LabelInputs.command`` (``Sample.command``: the ST-P3 / UniAD rule of the reader).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from ...constants import DETECTION_CLASSES, EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M
from ...frames import wrap_angle
from ...types import Boxes, EgoKinematics, Sample, Targets, VectorMap
from .template import (
    COMMAND_NAMES,
    DISTANCE_BINS,
    DISTANCE_EDGES_M,
    DRY,
    GRAVITY_MPS2,
    LANE_COUNTS,
    LEAD_CLASSES,
    LIGHTINGS,
    LIGHTING_KEY,
    NONE,
    PARKING_WORDS,
    PEDESTRIAN,
    POINT_TYPE_IDS,
    RAIN,
    RIDERLESS_ATTRIBUTE,
    SPEED_BINS,
    SPEED_EDGES_MPS,
    STOPPING_BINS,
    STOPPING_EDGES_M,
    SceneParseError,
    SceneStruct,
    SceneTemplate,
    VRU_CLASSES,
    WEATHERS,
    WEATHER_KEY,
    WET,
    bin_index,
)

# ---------------------------------------------------------------------------------------------
# The rule labeler
# ---------------------------------------------------------------------------------------------
EGO_FRONT_S_M = EGO_ORIGIN_TO_BOX_CENTRE_M + EGO_LENGTH_M / 2  # ego origin -> front bumper, along the path
# Which rule set produced a label; caches of labels (the SFT cache key) include it. 2: P from the
# present only (the ego's current lane by the command); 1 (unnamed before): P through the GT future.
RULES_VERSION = 2


@dataclass(frozen=True)
class RuleConfig:
    """Thresholds of the rules (module docstring). Metres, m/s, degrees, seconds."""

    # Horizon and the ego path P.
    lookahead_m: float = 50.0  # lead / vru / crosswalk / signal horizon, from the front bumper
    path_length_m: float = 60.0  # P is built to this arc length from the ego origin
    path_step_m: float = 0.5  # spacing of P's samples
    lane_match_max_m: float = 2.5  # the ego pose matches a lane centre line within this distance ...
    lane_match_max_heading_deg: float = 30.0  # ... and heading difference (also for successors)
    lane_match_tie_m: float = 0.5  # lanes whose matched points lie this close to the nearest one's overlap there: the command picks
    lane_join_m: float = 10.0  # the ego's lateral offset from its lane fades out over this arc length of P
    successor_gap_m: float = 1.0  # a successor lane starts within this of the current lane's end
    # area: junctions from crossing lanes, arms from the drivable area on a circle.
    junction_lookahead_m: float = 30.0  # conflict points up to this far ahead of the ego origin ...
    junction_behind_m: float = 10.0  # ... or this far behind it ...
    junction_reach_m: float = 15.0  # ... and this far to the side of P select a junction
    junction_crossing_deg: float = 30.0  # lanes crossing at a smaller (undirected) angle are merges, not conflicts
    junction_cluster_m: float = 30.0  # conflict points within this of the nearest one belong to its junction
    junction_ring_min_radius_m: float = 15.0  # the arm-counting circle: at least this radius ...
    junction_ring_margin_m: float = 8.0  # ... and this beyond the junction's farthest conflict point
    junction_ring_points: int = 360  # samples on that circle
    junction_min_arm_width_m: float = 3.0  # drivable runs shorter than this along the circle are not arms
    curve_lookahead_m: float = 40.0  # curvature window along P from the origin ...
    curve_min_heading_change_deg: float = 10.0  # ... and the heading change that makes a road curved
    # lanes per direction.
    lane_same_direction_deg: float = 20.0  # a lane at x = 0 within this of the ego heading runs the ego's way
    lane_duplicate_m: float = 1.0  # lateral offsets closer than this are one lane (overlapping connectors)
    lane_adjacent_max_gap_m: float = 4.5  # neighbouring lanes of one carriageway are at most this apart
    ego_lane_max_offset_m: float = 2.0  # the ego lane passes within this of the ego origin
    # signal.
    signal_lateral_max_m: float = 10.0  # a governing light stands within this of P, sideways
    signal_facing_max_deg: float = 45.0  # and faces the ego within this
    signal_behind_tolerance_m: float = 1.0  # a light this far behind the front bumper still governs (stop overshoot)
    # lead vehicle.
    lead_half_width_m: float = 1.75  # half a 3.5 m lane around P
    lead_max_heading_deg: float = 45.0  # a lead drives the ego's way within this
    stopped_speed_mps: float = 0.5  # a lead slower than this is 'stopped'
    same_speed_band_mps: float = 1.0  # |v_lead - v_ego| within this is 'same'
    # vulnerable road users.
    vru_half_width_m: float = 3.0  # 'near the path': within this of P, sideways
    vru_crossing_speed_mps: float = 0.5  # moving across P at least this fast is 'crossing'
    # braking: d = v t_r + v^2 / (2 mu g).
    friction_dry: float = 0.7  # tyre-road friction coefficient mu, dry asphalt
    friction_wet: float = 0.4  # mu, wet asphalt
    reaction_time_s: float = 1.0  # t_r

    def __post_init__(self) -> None:
        if self.path_length_m < self.lookahead_m + EGO_FRONT_S_M:
            raise ValueError(f"{self.path_length_m=} must cover lookahead_m + the ego front ({self.lookahead_m + EGO_FRONT_S_M:.2f} m)")
        if self.lookahead_m <= DISTANCE_EDGES_M[-1]:
            raise ValueError(f"{self.lookahead_m=} must exceed the last distance edge {DISTANCE_EDGES_M[-1]} m")
        for name in ("path_step_m", "lane_join_m", "junction_ring_min_radius_m", "friction_dry", "friction_wet"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0")
        if self.junction_ring_points < 16:
            raise ValueError(f"{self.junction_ring_points=} must be >= 16")


def stopping_distance_m(speed_mps: float, friction: float, reaction_time_s: float) -> float:
    """d = v t_r + v² / (2 μ g) (reaction distance + braking distance at deceleration μ g), metres."""
    v = max(float(speed_mps), 0.0)
    return v * reaction_time_s + v * v / (2.0 * friction * GRAVITY_MPS2)


@dataclass
class EgoPath:
    """The ego path P (ego frame at t): xy (M, 2), heading (M,) rad, s (M,) arc length from the ego origin."""

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K, 2) points -> s (K,) arc length, d (K,) signed lateral offset (left +), heading (K,) of P there."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if not len(points):
            return np.zeros(0), np.zeros(0), np.zeros(0)
        i = np.argmin(((points[:, None, :] - self.xy[None]) ** 2).sum(-1), axis=1)  # (K,)
        h = self.heading[i]
        off = points - self.xy[i]
        along = off[:, 0] * np.cos(h) + off[:, 1] * np.sin(h)
        lateral = -off[:, 0] * np.sin(h) + off[:, 1] * np.cos(h)
        return self.s[i] + along, lateral, h

    def interval_inside(self, polygon: np.ndarray) -> tuple[float, float] | None:
        """[s_in, s_out]: first and last arc length of P inside a (N, 2) polygon (exact), None if P misses it."""
        line = shapely.linestrings(self.xy)
        inter = shapely.intersection(line, Polygon(polygon))
        if inter.is_empty:
            return None
        s = shapely.line_locate_point(line, shapely.points(shapely.get_coordinates(inter)))
        return float(s.min()), float(s.max())


@dataclass
class SceneFacts:
    """The measurements behind one rule label (before binning); distances are gaps g from the front bumper.

    Indices refer to ``LabelInputs.boxes`` / ``LabelInputs.vector_map.traffic_lights``; None = nothing found.
    """

    path: EgoPath
    junction_arms: int
    heading_change_deg: float
    parking: bool
    lanes: int | None
    crosswalk_m: float | None
    signal_index: int | None
    signal_m: float | None
    signal_state: str
    lead_index: int | None
    lead_m: float | None
    lead_speed_mps: float | None
    vru_index: int | None
    vru_crossing: bool
    vru_m: float | None
    ego_speed_mps: float
    surface: str
    stopping_distance_m: float


@dataclass(frozen=True)
class LabelInputs:
    """What s_t is computed from: the keyframe's present (time t) and its navigation command, nothing later.

    boxes: GT boxes at t, ego frame at t (the "current sensors").
    vector_map: the map crop, ego frame at t (x forward, y left), light states at t.
    kinematics: the ego's motion at t (speed |v|, m/s).
    scene_labels: 'lighting' / 'weather' (``Targets.scene_labels``, from the scene description).
    command: one of COMMANDS; the reader derives it from the future route (ST-P3 / UniAD), the
        one future-derived input, as for the planner itself.
    description: the scene description ('' if none), for 'parking area'.

    There is no trajectory, future box or future token here, so a rule cannot read them.
    """

    boxes: Boxes
    vector_map: VectorMap
    kinematics: EgoKinematics
    scene_labels: Mapping[str, str]
    command: str
    description: str = ""

    def __post_init__(self) -> None:
        for name, kind in (("boxes", Boxes), ("vector_map", VectorMap), ("kinematics", EgoKinematics)):
            if not isinstance(getattr(self, name), kind):
                raise TypeError(f"LabelInputs.{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        if self.command not in COMMAND_NAMES:
            raise ValueError(f"LabelInputs.command={self.command!r}; expected one of {', '.join(COMMAND_NAMES)}")
        if not isinstance(self.description, str):
            raise TypeError(f"LabelInputs.description must be a str, got {type(self.description).__name__}")

    @classmethod
    def at(cls, sample: Sample, targets: Targets, description: str | None = None) -> LabelInputs:
        """The present-time pieces of a reader keyframe: ``targets``' trajectory and future fields are not read."""
        return cls(boxes=targets.boxes, vector_map=targets.vector_map, kinematics=sample.kinematics,
                   scene_labels=dict(targets.scene_labels), command=sample.command_name, description=description or "")


class RuleLabeler:
    """Fills s_t from the present-time ground truth (``LabelInputs``) by the rules of the module docstring."""

    def __init__(self, config: RuleConfig | None = None, template: SceneTemplate | None = None) -> None:
        self.config = config or RuleConfig()
        self.template = template or SceneTemplate()
        cfg = self.config
        a = np.linspace(0.0, 2 * np.pi, cfg.junction_ring_points, endpoint=False)
        self._unit_ring = np.stack([np.cos(a), np.sin(a)], axis=1)  # (R, 2)
        self._lead_classes = np.array([DETECTION_CLASSES.index(c) for c in LEAD_CLASSES])
        self._vru_classes = np.array([DETECTION_CLASSES.index(c) for c in VRU_CLASSES])

    def label(self, inputs: LabelInputs) -> SceneStruct:
        """s_t of one keyframe from its present-time inputs (``LabelInputs.at(sample, targets, description)``)."""
        return self.to_struct(self.measure(inputs), inputs)

    def label_text(self, inputs: LabelInputs) -> str:
        """The canonical template text of ``label(inputs)``."""
        return self.template.render(self.label(inputs))

    # --- measurement ---
    def measure(self, inputs: LabelInputs) -> SceneFacts:
        """The facts behind s_t, measured along P (``ego_path``: the ego's current lane by the command)."""
        if not isinstance(inputs, LabelInputs):
            raise TypeError(f"RuleLabeler takes LabelInputs (LabelInputs.at(sample, targets, description)), "
                            f"got {type(inputs).__name__}")
        return self.measure_along(inputs, self.ego_path(inputs))

    def measure_along(self, inputs: LabelInputs, path: EgoPath) -> SceneFacts:
        """The facts of the rules measured along a given ``path`` (ego frame at t).

        ``measure`` passes P; analysis code may pass another path (e.g. the driven one, in
        scripts/label_agreement.py) to see what the labels would have been along it.
        """
        cfg = self.config
        vmap = inputs.vector_map
        lanes = _lane_points(vmap)
        weather = _scene_label(inputs.scene_labels, WEATHER_KEY, WEATHERS)
        surface = WET if weather == RAIN else DRY
        v = inputs.kinematics.speed
        friction = cfg.friction_wet if surface == WET else cfg.friction_dry
        crosswalks = self._crosswalk_intervals(path, vmap.ped_crossing)
        crosswalk_m = min((max(0.0, s_in - EGO_FRONT_S_M) for s_in, _ in crosswalks.values()), default=None)
        sig_i, sig_m = self._signal(path, vmap.traffic_lights)
        lead_i, lead_m, lead_v = self._lead(path, inputs.boxes)
        vru_i, vru_crossing, vru_m = self._vru(path, inputs.boxes, vmap.ped_crossing, crosswalks)
        return SceneFacts(
            path=path, junction_arms=self._junction_arms(path, lanes, vmap.drivable_area),
            heading_change_deg=self._heading_change_deg(path), parking=bool(PARKING_WORDS.search(inputs.description)),
            lanes=self._lane_count(lanes), crosswalk_m=crosswalk_m, signal_index=sig_i, signal_m=sig_m,
            signal_state=NONE if sig_i is None else vmap.light_states[sig_i],
            lead_index=lead_i, lead_m=lead_m, lead_speed_mps=lead_v, vru_index=vru_i, vru_crossing=vru_crossing,
            vru_m=vru_m, ego_speed_mps=v, surface=surface,
            stopping_distance_m=stopping_distance_m(v, friction, cfg.reaction_time_s),
        )

    def to_struct(self, facts: SceneFacts, inputs: LabelInputs) -> SceneStruct:
        """Bin the measurements into the vocabulary."""
        cfg = self.config
        if facts.junction_arms >= 4:
            area = "intersection"
        elif facts.junction_arms == 3:
            area = "t-junction"
        elif facts.parking:
            area = "parking area"
        elif facts.heading_change_deg >= cfg.curve_min_heading_change_deg:
            area = "curved road"
        else:
            area = "straight road"
        lanes = "unknown" if facts.lanes is None else LANE_COUNTS[min(facts.lanes, 4) - 1]
        v = facts.ego_speed_mps
        if facts.lead_index is None:
            lead, lead_d = NONE, None
        else:
            vl = facts.lead_speed_mps
            if vl < cfg.stopped_speed_mps:
                lead = "stopped"
            elif vl < v - cfg.same_speed_band_mps:
                lead = "slower"
            elif vl > v + cfg.same_speed_band_mps:
                lead = "faster"
            else:
                lead = "same"
            lead_d = _distance_bin(facts.lead_m)
        if facts.vru_index is None:
            vru, vru_d = NONE, None
        else:
            vru, vru_d = ("crossing" if facts.vru_crossing else "present"), _distance_bin(facts.vru_m)
        return SceneStruct(
            area=area, lanes=lanes, crosswalk=NONE if facts.crosswalk_m is None else _distance_bin(facts.crosswalk_m),
            lighting=_scene_label(inputs.scene_labels, LIGHTING_KEY, LIGHTINGS),
            weather=_scene_label(inputs.scene_labels, WEATHER_KEY, WEATHERS),
            signal=facts.signal_state, lead=lead, lead_distance=lead_d, vru=vru, vru_distance=vru_d,
            speed=SPEED_BINS[bin_index(v, SPEED_EDGES_MPS)],
            stopping_distance=STOPPING_BINS[bin_index(facts.stopping_distance_m, STOPPING_EDGES_M)],
            surface=facts.surface, command=inputs.command,
        )

    # --- the ego path ---
    def ego_path(self, inputs: LabelInputs) -> EgoPath:
        """P of the module docstring (ego frame at t): from the ego origin along the ego's current lane."""
        return self.path_through(np.zeros((1, 3)), inputs.vector_map, inputs.command)

    def path_through(self, poses: np.ndarray, vector_map: VectorMap, command: str) -> EgoPath:
        """A path through ``poses`` (K, 3) (x, y, heading; m, rad; ego frame at t), continued along lanes.

        After the last pose: the lane matched there and command-chosen successors (module
        docstring), the pose's lateral offset from that lane faded out over ``lane_join_m``;
        then straight along the last heading, to arc length ``path_length_m``; resampled every
        ``path_step_m``. The labeler passes the ego origin alone (``ego_path``); analysis code
        (scripts/label_agreement.py) may pass a driven track to measure along it.
        """
        cfg = self.config
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3 or not len(poses) or not np.isfinite(poses).all():
            raise ValueError(f"path_through: poses must be a finite (K >= 1, 3) array, got shape {poses.shape}")
        if command not in COMMAND_NAMES:
            raise ValueError(f"path_through: command={command!r}; expected one of {', '.join(COMMAND_NAMES)}")
        length = float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum())
        tail = self._lane_continuation(poses[-1], _lane_points(vector_map), command, cfg.path_length_m - length)
        xy = np.concatenate([poses[:, :2], tail[:, :2]])
        keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-6])
        xy = xy[keep]
        s_knots = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        last_heading = poses[-1, 2] if len(xy) < 2 else math.atan2(*(xy[-1] - xy[-2])[::-1])
        missing = cfg.path_length_m + cfg.path_step_m - s_knots[-1]
        if missing > 0:  # straight on along the last heading
            end = xy[-1] + missing * np.array([math.cos(last_heading), math.sin(last_heading)])
            xy = np.vstack([xy, end])
            s_knots = np.append(s_knots, s_knots[-1] + missing)
        s = np.arange(0.0, cfg.path_length_m + cfg.path_step_m / 2, cfg.path_step_m)
        rx, ry = np.interp(s, s_knots, xy[:, 0]), np.interp(s, s_knots, xy[:, 1])
        dx, dy = np.gradient(rx), np.gradient(ry)
        return EgoPath(np.stack([rx, ry], axis=1), np.arctan2(dy, dx), s)

    def _lane_continuation(self, pose: np.ndarray, lanes: list[np.ndarray], command: str, length: float) -> np.ndarray:
        """(N, 3) centre-line points after ``pose`` along the matched lane and command-chosen successors, ~``length`` m.

        The first lane's points are shifted sideways by the pose's lateral offset from it, fading
        linearly to 0 over ``lane_join_m`` of arc length (P leaves the ego origin along the lane's
        direction instead of cutting across to its centre line).
        """
        cfg = self.config
        tol = math.radians(cfg.lane_match_max_heading_deg)
        if length <= 0 or not lanes:
            return np.zeros((0, 3))
        matches = []  # (distance, lane, nearest point) of every lane the pose matches
        for li, pts in enumerate(lanes):
            d = np.hypot(pts[:, 0] - pose[0], pts[:, 1] - pose[1])
            ok = (np.abs(wrap_angle(pts[:, 2] - pose[2])) <= tol) & (d <= cfg.lane_match_max_m)
            if ok.any():
                j = int(np.flatnonzero(ok)[np.argmin(d[ok])])
                matches.append((float(d[j]), li, j))
        if not matches:
            return np.zeros((0, 3))
        _, li0, j0 = min(matches)
        # Lanes overlapping the nearest one at the pose (connectors sharing a start): the command picks.
        tied = [(float(wrap_angle(lanes[li][-1, 2] - lanes[li][j, 2])), li) for _, li, j in matches
                if np.hypot(*(lanes[li][j, :2] - lanes[li0][j0, :2])) <= cfg.lane_match_tie_m]
        li = _by_command(tied, command)
        j = next(j for _, lj, j in matches if lj == li)
        first = lanes[li][j:].copy()
        normal = np.stack([-np.sin(first[:, 2]), np.cos(first[:, 2])], axis=1)  # (N, 2) left normals
        offset = float((pose[:2] - first[0, :2]) @ normal[0])  # m, left +
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(first[:, :2], axis=0).T))])
        first[:, :2] += offset * np.clip(1.0 - arc / cfg.lane_join_m, 0.0, 1.0)[:, None] * normal
        out = [first[1:]]
        total = float(arc[-1])
        used = {li}
        while total < length and len(used) < len(lanes):
            end = lanes[li][-1]
            cands = []
            for k, pts in enumerate(lanes):
                if k in used or np.hypot(*(pts[0, :2] - end[:2])) > cfg.successor_gap_m:
                    continue
                if abs(wrap_angle(pts[0, 2] - end[2])) > tol:
                    continue
                cands.append((float(wrap_angle(pts[-1, 2] - pts[0, 2])), k))
            if not cands:
                break
            li = _by_command(cands, command)
            used.add(li)
            out.append(lanes[li])
            total += float(np.hypot(*np.diff(lanes[li][:, :2], axis=0).T).sum())
        return np.concatenate(out)

    # --- one measurement per rule ---
    def _junction_arms(self, path: EgoPath, lanes: list[np.ndarray], drivable: Sequence) -> int:
        """Arms of the junction near the path (module docstring); 0 when there is none."""
        cfg = self.config
        conflicts = self._conflict_points(lanes)
        if not len(conflicts):
            return 0
        s, d, _ = path.project(conflicts)
        near = (np.abs(d) <= cfg.junction_reach_m) & (s >= -cfg.junction_behind_m) & (s <= cfg.junction_lookahead_m)
        if not near.any():
            return 0
        first = conflicts[near][np.argmin(s[near])]
        cluster = conflicts[np.hypot(*(conflicts - first).T) <= cfg.junction_cluster_m]
        centre = cluster.mean(axis=0)
        radius = max(cfg.junction_ring_min_radius_m, float(np.hypot(*(cluster - centre).T).max()) + cfg.junction_ring_margin_m)
        polys = [Polygon(e.points) for e in drivable if len(e.points) >= 3]
        if not polys:
            return 0
        area = shapely.union_all([p if p.is_valid else shapely.make_valid(p) for p in polys])
        ring = centre + radius * self._unit_ring  # (R, 2)
        inside = shapely.contains_xy(area, ring[:, 0], ring[:, 1])
        if inside.all() or not inside.any():
            return 0
        start = int(np.flatnonzero(~inside)[0])  # rotate so that the ring starts outside: runs do not wrap
        inside = np.roll(inside, -start)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
        lengths = (edges[1::2] - edges[0::2]) * (2 * np.pi * radius / len(ring))  # arc length of each run, m
        return int((lengths >= cfg.junction_min_arm_width_m).sum())

    def _conflict_points(self, lanes: list[np.ndarray]) -> np.ndarray:
        """(K, 2) points where two lane centre lines cross at >= junction_crossing_deg (undirected).

        Only lane points within the reach of the junction search are used (speed: the map crop
        holds whole lanes).
        """
        cfg = self.config
        reach = cfg.junction_lookahead_m + cfg.junction_reach_m + cfg.junction_cluster_m
        near = [pts[np.hypot(pts[:, 0], pts[:, 1]) <= reach] for pts in lanes]
        near = [pts for pts in near if len(pts) >= 2]
        if len(near) < 2:
            return np.zeros((0, 2))
        lines = np.array([LineString(pts[:, :2]) for pts in near], dtype=object)
        tree = shapely.STRtree(lines)
        a, b = tree.query(lines, predicate="intersects")
        keep = a < b
        a, b = a[keep], b[keep]
        if not len(a):
            return np.zeros((0, 2))
        out = []
        min_angle = math.radians(cfg.junction_crossing_deg)
        for i, j, geom in zip(a, b, shapely.intersection(lines[a], lines[b])):
            if shapely.get_type_id(geom) not in POINT_TYPE_IDS:  # overlapping pieces (shared starts) are no crossing
                continue
            for p in shapely.get_coordinates(geom):
                hi = near[i][np.argmin(np.hypot(*(near[i][:, :2] - p).T)), 2]
                hj = near[j][np.argmin(np.hypot(*(near[j][:, :2] - p).T)), 2]
                diff = abs(float(wrap_angle(hi - hj)))
                if min(diff, np.pi - diff) >= min_angle:
                    out.append(p)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def _heading_change_deg(self, path: EgoPath) -> float:
        """Largest |heading - heading at the origin| of P within curve_lookahead_m, degrees."""
        n = int(np.searchsorted(path.s, self.config.curve_lookahead_m, side="right"))
        return float(np.degrees(np.abs(wrap_angle(path.heading[:n] - path.heading[0])).max()))

    def _lane_count(self, lanes: list[np.ndarray]) -> int | None:
        """Lanes in the ego's direction across the ego's lateral axis (module docstring); None without an ego lane."""
        cfg = self.config
        offsets = []
        for pts in lanes:
            x = pts[:, 0]
            cross = np.flatnonzero((x[:-1] <= 0.0) & (x[1:] > 0.0) | (x[:-1] > 0.0) & (x[1:] <= 0.0))
            for i in cross:
                f = -x[i] / (x[i + 1] - x[i]) if x[i + 1] != x[i] else 0.0
                heading = pts[i, 2] + f * wrap_angle(pts[i + 1, 2] - pts[i, 2])
                if abs(wrap_angle(heading)) <= math.radians(cfg.lane_same_direction_deg):
                    offsets.append(pts[i, 1] + f * (pts[i + 1, 1] - pts[i, 1]))
        if not offsets:
            return None
        ys = np.sort(np.asarray(offsets))
        merged = [ys[0]]
        for y in ys[1:]:
            if y - merged[-1] >= cfg.lane_duplicate_m:
                merged.append(y)
        merged = np.asarray(merged)
        ego = int(np.argmin(np.abs(merged)))
        if abs(merged[ego]) > cfg.ego_lane_max_offset_m:
            return None
        gaps = np.diff(merged) > cfg.lane_adjacent_max_gap_m  # gaps[i]: break between i and i+1
        lo = ego
        while lo > 0 and not gaps[lo - 1]:
            lo -= 1
        hi = ego
        while hi < len(merged) - 1 and not gaps[hi]:
            hi += 1
        return hi - lo + 1

    def _crosswalk_intervals(self, path: EgoPath, crossings: Sequence) -> dict[int, tuple[float, float]]:
        """Crosswalk index -> [s_in, s_out] of those the crosswalk rule keeps (ahead or under the ego)."""
        out = {}
        for k, e in enumerate(crossings):
            if len(e.points) < 3:
                continue
            span = path.interval_inside(e.points)
            if span is not None and span[1] >= EGO_FRONT_S_M and span[0] - EGO_FRONT_S_M <= self.config.lookahead_m:
                out[k] = span
        return out

    def _signal(self, path: EgoPath, lights: np.ndarray) -> tuple[int | None, float | None]:
        """(index into lights (K, 3), its gap g clipped at 0) of the governing light, or (None, None)."""
        cfg = self.config
        if not len(lights):
            return None, None
        s, d, h = path.project(lights[:, :2])
        g = s - EGO_FRONT_S_M
        facing = np.abs(wrap_angle(lights[:, 2] - (h + np.pi))) <= math.radians(cfg.signal_facing_max_deg)
        ok = facing & (np.abs(d) <= cfg.signal_lateral_max_m) & (g >= -cfg.signal_behind_tolerance_m) & (g <= cfg.lookahead_m)
        if not ok.any():
            return None, None
        k = int(np.flatnonzero(ok)[np.argmin(g[ok])])
        return k, float(max(g[k], 0.0))

    def _lead(self, path: EgoPath, boxes: Boxes) -> tuple[int | None, float | None, float | None]:
        """(box index, gap g, speed along P) of the lead vehicle, or Nones."""
        cfg = self.config
        if not len(boxes):
            return None, None, None
        s, d, h = path.project(boxes.center[:, :2])
        gap = s - EGO_FRONT_S_M - boxes.size[:, 0] / 2
        ok = (np.isin(boxes.class_index, self._lead_classes) & (np.abs(d) <= cfg.lead_half_width_m)
              & (s > EGO_FRONT_S_M) & (gap <= cfg.lookahead_m)
              & (np.abs(wrap_angle(boxes.yaw - h)) <= math.radians(cfg.lead_max_heading_deg)))
        if not ok.any():
            return None, None, None
        k = int(np.flatnonzero(ok)[np.argmin(gap[ok])])
        v_along = float(boxes.velocity[k, 0] * math.cos(h[k]) + boxes.velocity[k, 1] * math.sin(h[k]))
        return k, float(max(gap[k], 0.0)), v_along

    def _vru(self, path: EgoPath, boxes: Boxes, crossings: Sequence,
             kept: dict[int, tuple[float, float]]) -> tuple[int | None, bool, float | None]:
        """(box index, crossing?, distance) of the VRU the rule reports, or (None, False, None)."""
        cfg = self.config
        if not len(boxes):
            return None, False, None
        riders = np.array([a != RIDERLESS_ATTRIBUTE for a in boxes.attributes], dtype=bool)
        is_vru = np.isin(boxes.class_index, self._vru_classes) & riders
        if not is_vru.any():
            return None, False, None
        s, d, h = path.project(boxes.center[:, :2])
        g = s - EGO_FRONT_S_M
        near = is_vru & (np.abs(d) <= cfg.vru_half_width_m) & (g >= 0.0) & (g <= cfg.lookahead_m)
        v_across = np.abs(-boxes.velocity[:, 0] * np.sin(h) + boxes.velocity[:, 1] * np.cos(h))
        crossing_m = np.full(len(boxes), np.inf)  # distance of each VRU that is crossing, inf if it is not
        across = near & (v_across >= cfg.vru_crossing_speed_mps)
        crossing_m[across] = g[across]
        pedestrian = boxes.class_index == DETECTION_CLASSES.index(PEDESTRIAN)
        for k, (s_in, _) in kept.items():
            inside = shapely.contains_xy(Polygon(crossings[k].points), boxes.center[:, 0], boxes.center[:, 1])
            on = inside & pedestrian
            crossing_m[on] = np.minimum(crossing_m[on], max(0.0, s_in - EGO_FRONT_S_M))
        if np.isfinite(crossing_m).any():
            k = int(np.argmin(crossing_m))
            return k, True, float(crossing_m[k])
        if near.any():
            k = int(np.flatnonzero(near)[np.argmin(g[near])])
            return k, False, float(g[k])
        return None, False, None


def _by_command(candidates: list[tuple[float, int]], command: str) -> int:
    """The lane of (heading change over the lane (rad, left +), lane index) candidates the command picks.

    straight: smallest |change|; left: largest change; right: smallest signed change; ties: lowest index.
    """
    if command == "left":
        return min(candidates, key=lambda c: (-c[0], c[1]))[1]
    if command == "right":
        return min(candidates)[1]
    return min(candidates, key=lambda c: (abs(c[0]), c[1]))[1]


def _distance_bin(gap_m: float) -> str:
    return DISTANCE_BINS[bin_index(gap_m, DISTANCE_EDGES_M)]


def _scene_label(scene_labels: Mapping[str, str], key: str, legal: tuple[str, ...]) -> str:
    value = scene_labels.get(key)
    if value not in legal:
        raise SceneParseError(f"scene_labels[{key!r}]={value!r}; expected one of {', '.join(legal)}")
    return value


def _lane_points(vmap: VectorMap) -> list[np.ndarray]:
    """(N, 3) centre-line points (x, y, heading) of every lane with >= 2 points."""
    return [np.asarray(e.points, dtype=np.float64) for e in vmap.lanes if len(e.points) >= 2]


def scene_description(reader, sample: Sample) -> str:
    """The scene description of ``sample`` from a NuScenesReader's devkit tables ('' if none; a reader without
    devkit tables, such as NavsimReader, has none: NAVSIM's logs carry no scene descriptions)."""
    nusc = getattr(reader, "nusc", None)
    if nusc is None:
        return ""
    return str(nusc.get("scene", sample.scene_token).get("description", "") or "")


