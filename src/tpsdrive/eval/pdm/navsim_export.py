"""PDM scenes (``scene.PDMScene``) of NAVSIM scenes: the data a NAVSIM user has, scored by the project's scorer.

    reader = NavsimReader(root, "test", scene_filter=load_scene_filter("navtest.yaml"), images=False)
    scenes = export_navsim_scenes(reader, NuPlanMaps("/data/maps"))

Frames as in ``scene``: the ego (rear-axle) frame of the scene's current frame (index num_history_frames - 1),
time index k = 0 .. 40 meaning t + k * 0.1 s. The frames are 0.5 s apart, so every 0.1-s row between two frames
is interpolated (the same approximation the real-nuScenes export makes of its 2 Hz annotations):

- ``ego``: nuPlan's Pacifica (tpsdrive/vehicle.py); velocity and acceleration at t are the frame's
  ego_dynamic_state (ego frame), the yaw rate the reader's (CAN bus, else the last heading change); ``past``
  rows every 0.1 s back to the window's first frame (t - 1.5 s), poses interpolated linearly (headings along the
  shorter arc), velocity / acceleration interpolated from the frames' ego_dynamic_state (each in its own frame).
- ``agents``: every annotated track of the current and the 8 future frames within radius_m, positions and
  headings interpolated between consecutive frames where the track is in both (absent otherwise), the velocity
  the annotated gt_velocity_3d interpolated the same way (navsim's tracks carry it, rotated by the ego heading); category vehicle / pedestrian / bicycle as named, traffic_cone, barrier,
  czone_sign and generic_object 'static' (navsim's classes). Token: the track token.
- ``map`` (nuPlan's GeoPackage, data/nuplan_map.py): the drivable area as navsim's scorer has it (roadblocks =
  lane groups, intersections, car parks: `PDM_DRIVABLE_LAYERS`) within the disc, the lanes and lane connectors whose polygon meets it (centre line =
  the baseline path, speed limit = the lane's, else ``speed_limit_mps``), the intersections.
- route: ``on_route`` = lanes whose lane group, and connectors whose lane-group connector, is one of the frame's
  roadblock_ids (NAVSIM's route is its roadblocks); ``route_centerline`` = from the on-route lane under the ego
  (else the nearest), on along on-route successors, the centre lines joined.
- ``lights``: each ON-ROUTE lane connector of the frames' traffic_lights (navsim makes red-light obstacles of those
  only) gets the light 'lane_connector/<id>': at step k
  the state of the frame k // 5 steps on ('red' if is_red else 'green': NAVSIM's scenario keeps red / not red).
- ``human``: the reader's trajectory (8 poses at 0.5 s). ``previous``: the frame 0.5 s earlier (its token and
  pose in the frame at t).
"""

from __future__ import annotations

import numpy as np
import shapely

from ...data.navsim import NavsimReader, ego_pose
from ...data.nuplan_map import MapLane, NuPlanMaps
from ...errors import DatasetError
from ...frames import Pose, wrap_angle
from ...vehicle import PACIFICA
from .export import DEFAULT_RADIUS_M, DEFAULT_SPEED_LIMIT_MPS, _ring_to_frame, _rotate_to_frame, _to_frame
from .scene import PDM_DT_S, PDM_STEPS, PDMAgent, PDMEgo, PDMLane, PDMScene

__all__ = ["CATEGORY_OF_NAME", "export_navsim_scenes", "navsim_pdm_scene"]

CATEGORY_OF_NAME = {"vehicle": "vehicle", "pedestrian": "pedestrian", "bicycle": "bicycle", "traffic_cone": "static",
                    "barrier": "static", "czone_sign": "static", "generic_object": "static"}
STEPS_PER_FRAME = 5  # 0.5 s frames at the scorer's 0.1 s
# what navsim's PDMDrivableMap counts as drivable: roadblocks (lane groups), intersections, car parks (not the
# devkit's road_segments / generic_drivable_areas union, which the vector map and BEV use)
PDM_DRIVABLE_LAYERS = ("lane_groups_polygons", "intersections", "carpark_areas")


def _tracks(frame: dict) -> dict[str, tuple[np.ndarray, float, np.ndarray, str, float, float]]:
    """track token -> (global xy, global yaw, global velocity (2,), category, length, width) of one frame."""
    pose = ego_pose(frame)
    anns = frame["anns"]
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
    vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)[:, :2] @ pose.rotation[:2, :2].T
    out = {}
    for b, v, name, tok in zip(boxes, vel, anns["gt_names"], anns["track_tokens"]):
        cat = CATEGORY_OF_NAME.get(str(name))
        if cat is None:
            continue
        out[str(tok)] = (pose.apply(b[None, :2])[0], float(pose.apply_yaw(b[6])), v, cat, float(b[3]), float(b[4]))
    return out


def _agents(frames: list[dict], pose: Pose, radius_m: float) -> list[PDMAgent]:
    """Tracks of frames[0] (now) .. frames[8] (+4 s) interpolated to the 41 steps, in the frame at t."""
    per_frame = [_tracks(fr) for fr in frames]
    centre = pose.translation[:2]
    out = []
    for tok in dict.fromkeys(t for tracks in per_frame for t in tracks):
        at = [tr.get(tok) for tr in per_frame]  # (xy, yaw, velocity, category, length, width) or None per frame
        states = np.full((PDM_STEPS + 1, 5), np.nan)
        for k in range(PDM_STEPS + 1):
            j, f = divmod(k, STEPS_PER_FRAME)
            if at[j] is None:
                continue
            if f == 0:
                states[k] = [*at[j][0], at[j][1], *at[j][2]]
            elif at[j + 1] is not None:
                w = f / STEPS_PER_FRAME
                a, b = at[j], at[j + 1]
                states[k] = [*(a[0] + w * (b[0] - a[0])), a[1] + w * float(wrap_angle(b[1] - a[1])),
                             *(a[2] + w * (b[2] - a[2]))]
        present = np.isfinite(states[:, 0])
        if not present.any() or np.hypot(*(states[present, :2] - centre).T).min() > radius_m:
            continue
        xy, yaw = _to_frame(states[present, :2], states[present, 2], pose)
        states[present] = np.column_stack([xy, yaw, _rotate_to_frame(states[present, 3:5], pose)])
        first = next(a for a in at if a is not None)
        out.append(PDMAgent(tok, first[3], first[4], first[5], states))
    return out


def _ego(window: list[dict], h: int, pose: Pose, yaw_rate: float) -> PDMEgo:
    """The Pacifica at t and its past every 0.1 s back to the window's first frame (module docstring)."""
    state = np.asarray(window[h - 1]["ego_dynamic_state"], dtype=np.float64).reshape(-1)
    rows = []
    for k in range(-(h - 1) * STEPS_PER_FRAME, 0):
        j, f = divmod(k + (h - 1) * STEPS_PER_FRAME, STEPS_PER_FRAME)
        a, b = window[j], window[j + 1]
        pa, pb = ego_pose(a), ego_pose(b)
        t = f / STEPS_PER_FRAME
        xy = pa.translation[:2] + t * (pb.translation[:2] - pa.translation[:2])
        yaw = pa.yaw + t * float(wrap_angle(pb.yaw - pa.yaw))
        da = np.asarray(a["ego_dynamic_state"], dtype=np.float64).reshape(-1)[:4]
        db = np.asarray(b["ego_dynamic_state"], dtype=np.float64).reshape(-1)[:4]
        p, heading = _to_frame(xy, yaw, pose)
        rows.append([k * PDM_DT_S, p[0], p[1], float(heading), *(da + t * (db - da))])
    past = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return PDMEgo(velocity=state[:2].copy(), acceleration=state[2:4].copy(), yaw_rate=float(yaw_rate), past=past,
                  vehicle=PACIFICA)


def _route(lanes: list[MapLane], on_route: set[str], ego_xy: np.ndarray) -> np.ndarray:
    """(N, 3) global: from the on-route lane under (else nearest to) the ego along on-route successors."""
    route = [ln for ln in lanes if ln.token in on_route]
    if not route:
        return np.zeros((0, 3))
    by_token = {ln.token: ln for ln in route}
    point = shapely.Point(*ego_xy)
    under = [ln for ln in route if shapely.Polygon(ln.polygon).covers(point)]
    current = min(under or route, key=lambda ln: shapely.LineString(ln.centerline[:, :2]).distance(point))
    pieces, seen = [current.centerline], {current.token}
    while True:
        nxt = next((by_token[t] for t in current.successors if t in by_token and t not in seen), None)
        if nxt is None:
            break
        pieces.append(nxt.centerline[1:] if np.allclose(nxt.centerline[0, :2], pieces[-1][-1, :2], atol=0.5)
                      else nxt.centerline)
        seen.add(nxt.token)
        current = nxt
    return np.concatenate(pieces)


def navsim_pdm_scene(reader: NavsimReader, index: int, maps: NuPlanMaps, radius_m: float = DEFAULT_RADIUS_M,
                     speed_limit_mps: float = DEFAULT_SPEED_LIMIT_MPS) -> PDMScene:
    """The PDM scene of reader's scene `index` (module docstring)."""
    token = reader.sample_tokens[index]
    window = reader.scenes[token]
    h = reader.scene_filter.num_history_frames
    if reader.scene_filter.num_future_frames < 8:
        raise ValueError(f"navsim PDM scenes need 8 future frames (4 s); the reader's filter has "
                         f"{reader.scene_filter.num_future_frames}")
    cur = window[h - 1]
    pose = ego_pose(cur)
    sample, targets = reader[index]
    nmap = maps[str(cur["map_location"])]
    centre = pose.translation[:2]
    disc = shapely.Point(*centre).buffer(radius_m, quad_segs=16)
    drivable = shapely.intersection(shapely.union_all(nmap.polygons_near(PDM_DRIVABLE_LAYERS, centre, radius_m)), disc)
    areas = []
    for p in shapely.get_parts(drivable):
        if isinstance(p, shapely.Polygon) and p.area > 0:
            areas.append((_ring_to_frame(p.exterior.coords, pose), [_ring_to_frame(r.coords, pose) for r in p.interiors]))
    roadblocks = {str(r) for r in cur["roadblock_ids"]}
    near = nmap.lanes_near(centre, radius_m)
    on_route = {ln.token for ln in near if ln.roadblock in roadblocks}
    future = window[h - 1:h + 8]
    light_of = {}
    for k in range(PDM_STEPS + 1):
        for conn, is_red in future[k // STEPS_PER_FRAME]["traffic_lights"]:
            light_of.setdefault(f"lane_connector/{int(conn)}", ["unknown"] * (PDM_STEPS + 1))[k] = \
                "red" if is_red else "green"
    lanes, lights = [], {}
    for ln in near:
        xy, heading = _to_frame(ln.centerline[:, :2], ln.centerline[:, 2], pose)
        # navsim's red-light obstacles are those of on-route connectors only (its PDMObservation)
        light = ln.token if ln.is_connector and ln.token in on_route and ln.token in light_of else None
        if light is not None:
            lights[light] = light_of[light]
        lanes.append(PDMLane(ln.token, np.column_stack([xy, heading]), _to_frame(ln.polygon, 0.0, pose)[0],
                             ln.speed_limit or speed_limit_mps, ln.token in on_route, ln.is_connector, light))
    route = _route(near, on_route, centre)
    if len(route) < 2:
        raise DatasetError(f"{reader.dataroot}: scene {token} (log {cur['log_name']}): none of its roadblocks "
                           f"{sorted(roadblocks)} has a lane within {radius_m} m on the {cur['map_location']} map")
    rxy, rheading = _to_frame(route[:, :2], route[:, 2], pose)
    crossings = [_ring_to_frame(p.exterior.coords, pose)
                 for p in nmap.polygons_near(("intersections",), centre, radius_m)]
    prev = window[h - 2] if h > 1 else None
    prev_pose = None
    if prev is not None:
        pxy, pyaw = _to_frame(ego_pose(prev).translation[:2], ego_pose(prev).yaw, pose)
        prev_pose = np.array([pxy[0], pxy[1], float(pyaw)])
    return PDMScene(token=token, ego=_ego(window, h, pose, sample.kinematics.yaw_rate), drivable_area=areas,
                    lanes=lanes, intersections=crossings, route_centerline=np.column_stack([rxy, rheading]),
                    lights=lights, agents=_agents(future, pose, radius_m), human=targets.trajectory.poses.copy(),
                    previous_token=None if prev is None else str(prev["token"]), previous_pose=prev_pose)


def export_navsim_scenes(reader: NavsimReader, maps: NuPlanMaps, radius_m: float = DEFAULT_RADIUS_M,
                         speed_limit_mps: float = DEFAULT_SPEED_LIMIT_MPS) -> list[PDMScene]:
    """The PDM scene of every scene of the reader, in its order."""
    return [navsim_pdm_scene(reader, i, maps, radius_m, speed_limit_mps) for i in range(len(reader))]
