"""Export keyframes of a dataset ON DISK into PDM scenes (``scene.PDMScene``): the synthetic world, or real nuScenes.

Frames and units (as in ``scene``): every output array is in the ego (rear-axle) frame of the
keyframe t, x forward, y left, metres / radians / m/s / m/s^2; time index k = 0 .. 40 means
t + k * 0.1 s. The frame at t is the keyframe's LIDAR_TOP ego pose as the reader returns it
(``NuScenesReader``: the same pose its ``Targets`` use); global -> ego goes through
``frames.global_to_ego`` (points), ``Pose.inverse().apply_yaw`` (headings) and the pose's
rotation alone (vectors).

Which keyframes: those with a full 4 s future in the 10 Hz world states (keyframe step + 40 <= last
step) AND 8 future keyframes (k + 8 <= K - 1). With the generator's 20 s scenes (40 keyframes, 200
steps, keyframe k at step 5 k) this exports keyframes 0 .. 31 and skips the last 8 of every scene:
their 4 s expert trajectory (the EP / human-filter reference) does not exist.

Data source of each field:

- ``token``: the sample token. ``previous``: the sample 0.5 s earlier in the scene (``sample.prev``,
  i.e. keyframe k - 1; None at k = 0), its ego pose expressed in the frame at t.
- ``agents``: the scene's 10 Hz world states (``scene_world_states``): the world-state sidecar
  ``<dataroot>/<version>/world_states/<scene>.npz`` when it exists (the synthetic world:
  ``data.world.writer.write_world_states``; read by ``data.world.world_states``), else states built
  from the 2 Hz annotations and ego poses (real nuScenes: ``data.annotation_states``, agents
  interpolated linearly between keyframes, 5 steps per keyframe interval; its docstring lists the
  approximations). Objects 1 .. A-1 (0 is the ego) at steps
  s .. s + 40 (s = the keyframe's step, found by its timestamp). x, y = box centre, yaw, and
  (vx, vy) = speed * (cos, sin)(yaw), all moved into the frame at t; NaN rows where ``present`` is
  False. Kept: objects within ``radius_m`` of the ego (same step) at any present step of the
  horizon. Token: the ``instance`` token for annotated objects, else ``<scene>/object-<i>``.
  Length / width: ``size[:, :2]``. Category (``CATEGORY_OF_CLASS``): car, truck, bus, trailer,
  construction_vehicle and motorcycle -> 'vehicle' (motorcycles drive in lanes as IDM vehicles in
  the simulator; NAVSIM's 'bicycle' is cyclists), bicycle -> 'bicycle', pedestrian ->
  'pedestrian', traffic_cone and barrier -> 'static'. Another class name is a DatasetError.
- ``human`` (8, 3): the ego's own world-state rows (object 0) at steps s + 5, s + 10, .. s + 40;
  this equals the reader's ``Targets.trajectory`` (keyframe ego poses) on generated data.
- ``ego``: world-state ego series only (never the CAN bus), one rule for t and for ``past``:
  v = speed; a = backward difference of speed; yaw rate w = backward difference of the unwrapped
  yaw (both 0 at step 0; they read nothing after the step, like the reader's ego-pose rule; the
  simulator's acceleration IS this backward difference). Velocity vector v * (cos, sin)(yaw);
  acceleration vector (a, v * w) in the ego's own frame at that step, rotated to global. Both are
  then rotated into the frame at t: ``velocity`` / ``acceleration`` are the step-s values (so
  ``velocity`` ~ (v, 0)), ``past`` (P, 8) = [t_s, x, y, yaw, vx, vy, ax, ay] for the previous 2 s
  (steps s - 20 .. s - 1; fewer at the scene start; t_s = -2.0 .. -0.1): the pose (x, y, yaw) in
  the frame at t, the vectors (vx, vy), (ax, ay) in that row's OWN frame (longitudinal, lateral),
  as ``PDMEgo`` defines them (HC reads them as the tracker's AX, AY; EC re-simulates from them).
- ``map``: the map-expansion JSON ``<dataroot>/maps/expansion/<log location>.json``, read through
  ``ExpansionMap`` (lane centre lines discretised by the devkit at 0.5 m) plus the JSON's own lane
  records (``polygon_token``, ``connectivity``) and stop-line records (``traffic_light_tokens``).
  Crop: the disc of ``radius_m`` around the ego at t. ``drivable_area``: the union of the
  drivable_area polygons intersected with the disc (holes kept). ``lanes``: lanes and lane
  connectors whose polygon meets the disc; centre line (N, 3) = the contiguous piece from the first
  to the last discretised pose inside the disc plus one pose on each side (``_clip_to_disc``; it
  keeps the JSON about 30 % smaller); polygon = the record's polygon exterior, whole (a lane
  without a valid polygon or centre line is left out);
  ``is_connector`` = record of layer lane_connector; ``speed_limit`` = ``speed_limit_mps`` (the
  map has none). ``light`` (connectors only): the first traffic-light token of the
  TRAFFIC-LIGHT stop line (non-empty ``traffic_light_tokens``) that crosses the connector's entry
  zone = the last ``LIGHT_ENTRY_BACK_M`` of each incoming lane's centre line (connectivity
  'incoming') plus the first ``LIGHT_ENTRY_FWD_M`` of the connector's own; of several, the one
  nearest the connector's start. No lane gets a light otherwise. Pure map-JSON geometry and
  topology, so real nuScenes maps take the same path.
  ``intersections``: the generator writes no road_segment.is_intersection, so they are derived:
  the lane-connector polygons of the whole map are unioned, each connected part becomes its convex
  hull; the hulls meeting the disc are returned whole.
- ``on_route`` / ``route_centerline``: from the ego's WHOLE logged scene (all 10 Hz ego states),
  see ``data.map_matching.route_lanes`` (the lane sequence, map matching by a Viterbi pass over the lane graph),
  ``route_neighbourhood`` (on_route = route lanes plus, transitively, same-direction parallel
  neighbours: NAVSIM's route is all lanes of the route's roadblocks) and ``route_polyline``. The
  route centre line is cut to arc lengths within ``radius_m`` of the ego's projection at t.
- ``lights``: every light named by an output lane or lying in the disc; 41 states at
  t + k * 0.1 s from the traffic-light sidecar as the reader parses it: the state at tau = the last
  change with t_us <= tau, 'unknown' when there is none or the light is not in the sidecar (real
  nuScenes has no light states: every light is 'unknown', which TLC never fails).

Scenes, keyframe tokens / timestamps / ego poses and the parsed light sidecar come from the
reader's scene index (``NuScenesReader._scenes``, ``_light_states``; no public accessor yet), so
split selection and sample-chain checks are the reader's. The world-state ego at each exported
keyframe must lie within 0.1 m of the keyframe's ego pose (else the sidecar and tables disagree).

Bad input raises ``DatasetError`` (``data.nuscenes``) with a one-line message naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from ...constants import NAVSIM_FUTURE_STEPS, STEPS_PER_KEYFRAME
from ...data.annotation_states import annotation_world_states
from ...data.map_matching import MapInfo, locate, map_info, route_lanes, route_neighbourhood, route_polyline
from ...data.nuscenes import NuScenesReader
from ...data.world.world_states import WorldStates, ego_series, load_world_states, world_states_path
from ...errors import DatasetError
from ...frames import Pose, global_to_ego
from .scene import PDM_DT_S, PDM_STEPS, PDMAgent, PDMEgo, PDMLane, PDMScene, save_scenes

VERSION = "v1.0-synthetic"  # the generator's version folder (data.world.writer.VERSION)
DEFAULT_SPEED_LIMIT_MPS = 13.9
DEFAULT_RADIUS_M = 100.0
PAST_STEPS = 20  # 2 s of ego history at 0.1 s
CATEGORY_OF_CLASS = {
    "car": "vehicle", "truck": "vehicle", "bus": "vehicle", "trailer": "vehicle", "construction_vehicle": "vehicle",
    "motorcycle": "vehicle", "bicycle": "bicycle", "pedestrian": "pedestrian", "traffic_cone": "static", "barrier": "static",
}


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
def _to_frame(xy: np.ndarray, yaw: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Global (..., 2) points and (...) headings -> the frame of ``pose``."""
    return global_to_ego(np.asarray(xy, dtype=np.float64), pose), pose.inverse().apply_yaw(yaw)


def _rotate_to_frame(vec: np.ndarray, pose: Pose) -> np.ndarray:
    """Global (..., 2) vectors -> the frame of ``pose`` (rotation only)."""
    return global_to_ego(vec, Pose(pose.rotation, np.zeros(3)))


def _ring_to_frame(coords, pose: Pose) -> np.ndarray:
    """(M, 2) ring (closing point dropped) in the frame of ``pose``."""
    return global_to_ego(np.asarray(coords, dtype=np.float64)[:-1, :2], pose)


def _ego_rows(series: np.ndarray, steps: np.ndarray, pose: Pose) -> np.ndarray:
    """(n, 7) x, y, yaw, vx, vy, ax, ay of ego steps ``steps`` in the frame of ``pose`` (module docstring rule)."""
    x, y, yaw, v, a, w = series[steps].T
    c, s = np.cos(yaw), np.sin(yaw)
    vel = np.stack([v * c, v * s], axis=-1)
    acc = np.stack([a * c - v * w * s, a * s + v * w * c], axis=-1)  # (a, v w) in the ego's own frame, rotated to global
    xy, yaw_t = _to_frame(np.stack([x, y], axis=-1), yaw, pose)
    return np.column_stack([xy, yaw_t, _rotate_to_frame(vel, pose), _rotate_to_frame(acc, pose)])


# --------------------------------------------------------------------------------------------
# One scene (all keyframes share its world states, route and map)
# --------------------------------------------------------------------------------------------
@dataclass
class SceneContext:
    """What `scene_at` builds a scene's PDM scenes from: its keyframes (tokens, times, ego poses), its 10 Hz world
    states, the map, the ego's route and the lights' state changes. `export_scenes` makes one per dataset scene;
    the closed loop (closedloop/pdm.py) makes one from a rollout."""

    name: str
    sample_tokens: list[str]
    timestamps: np.ndarray  # (K,) µs
    ego_poses: list[Pose]
    ws: WorldStates
    series: np.ndarray  # (T, 6) ego_series
    info: MapInfo
    on_route: set[str]
    route: np.ndarray  # (N, 3) global route centre line
    light_changes: dict  # light token -> (times_us, states), the reader's parsed sidecar
    speed_limit_mps: float
    radius_m: float


def scene_world_states(reader: NuScenesReader, scene) -> WorldStates:
    """The scene's 10 Hz states: its world-state sidecar when the dataset has one (the synthetic world), else built
    from the 2 Hz annotations and ego poses (`data.annotation_states`: real nuScenes)."""
    path = world_states_path(reader, scene.name)
    return load_world_states(path) if os.path.exists(path) else annotation_world_states(reader, scene)


def _map_path(reader: NuScenesReader, location: str) -> str:
    return os.path.join(reader.dataroot, "maps", "expansion", f"{location}.json")


def missing_maps(reader: NuScenesReader) -> list[str]:
    """The map-expansion files of ``reader``'s scenes that do not exist (the PDM scenes cannot be built without)."""
    return list(dict.fromkeys(p for p in (_map_path(reader, s.location) for s in reader._scenes)
                              if not os.path.isfile(p)))


def _scene_context(reader: NuScenesReader, scene, speed_limit_mps: float, radius_m: float) -> SceneContext:
    ws = scene_world_states(reader, scene)
    info = map_info(_map_path(reader, scene.location))
    series = ego_series(ws)
    route = route_lanes(info, series[:, :3])
    return SceneContext(scene.name, list(scene.sample_tokens), np.asarray(scene.timestamps), list(scene.ego_poses), ws,
                         series, info, route_neighbourhood(info, [r.token for r in route]),
                         route_polyline(info, route, series[:, :3]), reader._light_states.get(scene.name, {}),
                         speed_limit_mps, radius_m)


def _exportable(ctx: SceneContext) -> list[tuple[int, int]]:
    """(keyframe index, world step) of the keyframes with a 4 s world-state future and 8 future keyframes."""
    out = []
    for k, t_us in enumerate(ctx.timestamps):
        step = ctx.ws.step_of(int(t_us))
        if step + PDM_STEPS < len(ctx.ws.timestamp_us) and k + NAVSIM_FUTURE_STEPS < len(ctx.sample_tokens):
            out.append((k, step))
    return out


def _agents(ctx: SceneContext, step: int, pose: Pose) -> list[PDMAgent]:
    ws, h = ctx.ws, slice(step, step + PDM_STEPS + 1)
    present = ws.present[h, 1:]
    dist = np.hypot(ws.x[h, 1:] - ws.x[h, :1], ws.y[h, 1:] - ws.y[h, :1])
    near = np.flatnonzero((present & (dist <= ctx.radius_m)).any(axis=0)) + 1
    xy, yaw = _to_frame(np.stack([ws.x[h, near], ws.y[h, near]], axis=-1), ws.yaw[h, near], pose)
    vel = _rotate_to_frame(ws.speed[h, near, None] * np.stack([np.cos(ws.yaw[h, near]), np.sin(ws.yaw[h, near])], axis=-1), pose)
    states = np.concatenate([xy, yaw[..., None], vel], axis=-1)  # (41, n, 5)
    states[~ws.present[h, near]] = np.nan
    return [PDMAgent(ws.instance_token[a] or f"{ctx.name}/object-{a}", CATEGORY_OF_CLASS[ws.class_name[a]],
                     float(ws.size[a, 0]), float(ws.size[a, 1]), states[:, i].copy()) for i, a in enumerate(near)]


def _ego(ctx: SceneContext, step: int, pose: Pose) -> PDMEgo:
    first = max(0, step - PAST_STEPS)
    rows = _ego_rows(ctx.series, np.arange(first, step + 1), pose)
    t_s = (np.arange(first, step) - step) * PDM_DT_S
    now, past = rows[-1], rows[:-1].copy()
    c, s = np.cos(past[:, 2]), np.sin(past[:, 2])  # past vectors: frame at t -> each row's own frame
    for i in (3, 5):
        past[:, i], past[:, i + 1] = c * past[:, i] + s * past[:, i + 1], -s * past[:, i] + c * past[:, i + 1]
    return PDMEgo(velocity=now[3:5].copy(), acceleration=now[5:7].copy(), yaw_rate=float(ctx.series[step, 5]),
                  past=np.column_stack([t_s, past]).reshape(-1, 8))


def _clip_to_disc(centerline: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """The poses of a (N, 3) centre line from the first to the last one inside the disc, plus one more on each side
    (a contiguous piece, >= 2 poses; the two nearest ones when none is inside)."""
    dist = np.hypot(*(centerline[:, :2] - centre).T)
    inside = np.flatnonzero(dist <= radius)
    if len(inside) == 0:
        inside = np.array([int(np.argmin(dist))])
    i0, i1 = max(inside[0] - 1, 0), min(inside[-1] + 1, len(centerline) - 1)
    return centerline[i0: max(i1, i0 + 1) + 1]


def _map_crop(ctx: SceneContext, pose: Pose) -> tuple[list, list[PDMLane], list[np.ndarray], list[str]]:
    """drivable_area, lanes, intersections in the frame at t, and the light tokens in the crop disc."""
    info = ctx.info
    disc = Point(pose.translation[:2]).buffer(ctx.radius_m, quad_segs=16)
    drivable = shapely.intersection(info.emap.drivable_union, disc)
    areas = [(_ring_to_frame(p.exterior.coords, pose), [_ring_to_frame(r.coords, pose) for r in p.interiors])
             for p in getattr(drivable, "geoms", [drivable]) if isinstance(p, Polygon) and p.area > 0]
    lanes = []
    for j in np.sort(info.polygon_tree.query(disc, predicate="intersects")):
        ln = info.lanes[j]
        cl = _clip_to_disc(ln.centerline, pose.translation[:2], ctx.radius_m)
        xy, heading = _to_frame(cl[:, :2], cl[:, 2], pose)
        lanes.append(PDMLane(ln.token, np.column_stack([xy, heading]), _ring_to_frame(ln.polygon.exterior.coords, pose),
                             ctx.speed_limit_mps, ln.token in ctx.on_route, ln.is_connector, info.light_of.get(ln.token)))
    crossings = [_ring_to_frame(p.exterior.coords, pose) for p in info.intersections if p.intersects(disc)]
    light_layer = info.emap.layers["traffic_light"]
    tokens = [ln.light for ln in lanes if ln.light] + [light_layer.tokens[i] for i in light_layer.query(disc)]
    return areas, lanes, crossings, list(dict.fromkeys(tokens))


def light_states_over_horizon(changes: dict, tokens: list[str], t_us: int) -> dict[str, list[str]]:
    """token -> 41 states at t_us + k * 0.1 s: the last change with time <= tau, 'unknown' if none.

    changes: light token -> (sorted times µs, states), as the reader parses the sidecar.
    """
    taus = t_us + np.rint(np.arange(PDM_STEPS + 1) * PDM_DT_S * 1e6).astype(np.int64)
    out = {}
    for tok in tokens:
        times, values = changes.get(tok, ([], []))
        idx = np.searchsorted(np.asarray(times, dtype=np.int64), taus, side="right") - 1
        out[tok] = [values[i] if i >= 0 else "unknown" for i in idx]
    return out


def _route_crop(ctx: SceneContext, pose: Pose) -> np.ndarray:
    """(N, 3) the route centre line within ``radius_m`` of arc length of the ego's projection, frame at t."""
    route = ctx.route
    if len(route) < 2:
        raise DatasetError(f"{ctx.ws.path}: the ego's states match no lane of the map, so the scene has no route")
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route[:, :2], axis=0).T))])
    s0 = float(locate(LineString(route[:, :2]), Point(pose.translation[:2])))
    piece = route[(cum >= s0 - ctx.radius_m) & (cum <= s0 + ctx.radius_m)]
    xy, heading = _to_frame(piece[:, :2], piece[:, 2], pose)
    return np.column_stack([xy, heading])


def _check_alignment(ctx: SceneContext, k: int, step: int) -> None:
    pose = ctx.ego_poses[k]
    gap = float(np.hypot(*(ctx.series[step, :2] - pose.translation[:2])))
    if gap > 0.1:
        raise DatasetError(f"{ctx.ws.path}: ego state at step {step} is {gap:.2f} m from keyframe {ctx.sample_tokens[k]}'s ego pose "
                           f"(sidecar and tables disagree)")


def scene_at(ctx: SceneContext, k: int, step: int) -> PDMScene:
    """The PDM scene of keyframe k (its 10 Hz step `step`; `_exportable` says which exist)."""
    _check_alignment(ctx, k, step)
    pose = ctx.ego_poses[k]
    future = step + STEPS_PER_KEYFRAME * np.arange(1, NAVSIM_FUTURE_STEPS + 1)
    xy, heading = _to_frame(ctx.series[future, :2], ctx.series[future, 2], pose)
    areas, lanes, crossings, light_tokens = _map_crop(ctx, pose)
    prev_pose = None
    if k > 0:
        pxy, pyaw = _to_frame(ctx.ego_poses[k - 1].translation[:2], ctx.ego_poses[k - 1].yaw, pose)
        prev_pose = np.array([pxy[0], pxy[1], float(pyaw)])
    return PDMScene(token=ctx.sample_tokens[k], ego=_ego(ctx, step, pose), drivable_area=areas, lanes=lanes,
                    intersections=crossings, route_centerline=_route_crop(ctx, pose),
                    lights=light_states_over_horizon(ctx.light_changes, light_tokens, int(ctx.timestamps[k])),
                    agents=_agents(ctx, step, pose), human=np.column_stack([xy, heading]),
                    previous_token=ctx.sample_tokens[k - 1] if k > 0 else None, previous_pose=prev_pose)


# --------------------------------------------------------------------------------------------
# API
# --------------------------------------------------------------------------------------------
def export_scenes(dataroot: str, split: str | None, version: str = VERSION, speed_limit_mps: float = DEFAULT_SPEED_LIMIT_MPS,
                  radius_m: float = DEFAULT_RADIUS_M, reader: NuScenesReader | None = None) -> list[PDMScene]:
    """PDM scenes of every exportable keyframe of ``split`` (reader order: scenes, then time).

    dataroot / version / split: as ``NuScenesReader`` takes them (e.g. split 'synthetic_val');
    ``reader``: an already built reader of that dataset and split (else one is built).
    speed_limit_mps: every lane's speed limit; radius_m: map crop disc, agent and route radius (m).
    """
    if not (speed_limit_mps > 0 and radius_m > 0):
        raise ValueError(f"{speed_limit_mps=} and {radius_m=} must be > 0")
    reader = reader if reader is not None else NuScenesReader(dataroot, version, split=split)
    scenes = []
    for scene in reader._scenes:
        ctx = _scene_context(reader, scene, speed_limit_mps, radius_m)
        scenes.extend(scene_at(ctx, k, step) for k, step in _exportable(ctx))
    return scenes


def export_scenes_file(dataroot: str, split: str | None, out_path: str, **kwargs) -> int:
    """Export (``export_scenes`` keyword arguments) and write ``out_path`` with ``save_scenes``; returns the scene count."""
    scenes = export_scenes(dataroot, split, **kwargs)
    save_scenes(scenes, out_path)
    return len(scenes)

