"""The PDM scene: everything the NAVSIM-style scorer (docs/metrics.md §3) reads about one keyframe.

Frame and time, for every array in this module: the ego (rear-axle) frame at the scene's
keyframe t, x forward, y left, metres / radians; time steps of ``PDM_DT_S`` = 0.1 s,
index k = 0 .. ``PDM_STEPS`` (= 40) meaning t + k * 0.1 s (41 states, 4 s).

JSON scene file (``tpsdrive.pdm_scenes/1``), one object::

    {"format": "tpsdrive.pdm_scenes/1",
     "scenes": [
       {"token": "<sample token>",
        "ego": {"velocity": [vx, vy], "acceleration": [ax, ay], "yaw_rate": w,
                "vehicle": "pacifica",   # optional: a name of tpsdrive.vehicle.VEHICLES (default the nuScenes car)
                "past": [[t_s, x, y, yaw, vx, vy, ax, ay], ...]},   # t_s < 0, ascending (see PDMEgo)
        "map": {"drivable_area": [{"exterior": [[x, y], ...], "holes": [[[x, y], ...], ...]}, ...],
                "lanes": [{"token": str, "centerline": [[x, y, heading], ...],
                           "polygon": [[x, y], ...], "speed_limit": m/s, "on_route": bool,
                           "is_connector": bool, "light": "<traffic-light token>" | null}, ...],
                "intersections": [[[x, y], ...], ...]},
        "route_centerline": [[x, y, heading], ...],   # the ego's route, in driving order
        "lights": {"<traffic-light token>": ["red" | "yellow" | "green" | "unknown"] * 41},
        "agents": [{"token": str, "category": "vehicle" | "pedestrian" | "bicycle" | "static",
                    "length": m, "width": m,
                    "states": [[x, y, yaw, vx, vy] | null] * 41}, ...],   # box centre; null = absent
        "human": [[x, y, heading]] * 8,               # the logged (expert) trajectory, 0.5 s .. 4 s
        "previous": {"token": "<sample token 0.5 s earlier>", "pose": [x, y, yaw]} | null}
     ]}

``previous.pose`` is the ego pose at t - 0.5 s in the frame at t; the plan made there (looked up
by its token in the trajectory file) is what EC compares with. ``lanes[i].light`` is the light
that governs ENTRY into lane i (set on the lane connectors behind a stop line): TLC fails when
the ego polygon overlaps such a lane while its light is red. Agent categories follow NAVSIM's
collision weights: vehicle / pedestrian / bicycle collisions score 0, static objects 0.5.

JSON trajectory file (``tpsdrive.pdm_trajectories/1``)::

    {"format": "tpsdrive.pdm_trajectories/1", "trajectories": {"<sample token>": [[x, y, heading]] * 8}}

Loading validates everything and raises ``SceneFormatError`` with a one-line message naming the
scene, the field and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...fileio import FileFormatError, atomic_json, read_json
from ...vehicle import NUSCENES_CAR, VEHICLES, Vehicle

PDM_SCENES_FORMAT = "tpsdrive.pdm_scenes/1"
PDM_TRAJECTORIES_FORMAT = "tpsdrive.pdm_trajectories/1"
PDM_DT_S = 0.1
PDM_STEPS = 40  # 4 s at 0.1 s; arrays over time have PDM_STEPS + 1 rows (k = 0 is now)
PLAN_POSES = 8  # trajectory poses at 0.5 s
PLAN_DT_S = 0.5
AGENT_CATEGORIES = ("vehicle", "pedestrian", "bicycle", "static")
LIGHT_STATES = ("red", "yellow", "green", "unknown")
JSON_DECIMALS = 4  # 0.1 mm / 0.1 mrad: far below every threshold of the scorer


class SceneFormatError(ValueError):
    """A scene or trajectory file does not follow the documented format (one-line message)."""


@dataclass
class PDMLane:
    """A lane or lane connector. centerline (N, 3) x, y, heading; polygon (M, 2) exterior ring."""

    token: str
    centerline: np.ndarray
    polygon: np.ndarray
    speed_limit: float
    on_route: bool
    is_connector: bool
    light: str | None = None


@dataclass
class PDMAgent:
    """One object over the horizon. states (41, 5) x, y, yaw, vx, vy of the box centre; NaN rows = absent."""

    token: str
    category: str
    length: float
    width: float
    states: np.ndarray

    @property
    def present(self) -> np.ndarray:
        """(41,) bool: the object exists at step k."""
        return np.isfinite(self.states[:, 0])


@dataclass
class PDMEgo:
    """The ego at t: velocity (2,) and acceleration (2,) in the ego frame, yaw rate (rad/s).

    past (P, 8): t_s (< 0, ascending, 0.1 s apart), x, y, yaw (the pose, in the ego frame at t),
    vx, vy, ax, ay (velocity and acceleration in the ego's OWN frame at t_s: longitudinal,
    lateral), for HC and for re-simulating the plan made 0.5 s earlier (EC).
    vehicle: its box and wheelbase (the scorer's ego box, the tracker's bicycle, PDM-Closed's clearances).
    """

    velocity: np.ndarray
    acceleration: np.ndarray
    yaw_rate: float
    past: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))
    vehicle: Vehicle = NUSCENES_CAR


@dataclass
class PDMScene:
    """One keyframe to score (see the module docstring for frames and the JSON layout)."""

    token: str
    ego: PDMEgo
    drivable_area: list[tuple[np.ndarray, list[np.ndarray]]]  # (exterior (M, 2), holes)
    lanes: list[PDMLane]
    intersections: list[np.ndarray]  # exterior rings (M, 2)
    route_centerline: np.ndarray  # (N, 3)
    lights: dict[str, list[str]]  # token -> 41 states
    agents: list[PDMAgent]
    human: np.ndarray  # (8, 3)
    previous_token: str | None = None
    previous_pose: np.ndarray | None = None  # (3,) ego pose at t - 0.5 s in the frame at t

    # --- JSON ---
    def to_json(self) -> dict:
        def arr(a) -> list:
            return np.round(np.asarray(a, dtype=np.float64), JSON_DECIMALS).tolist()

        return {
            "token": self.token,
            "ego": {"velocity": arr(self.ego.velocity), "acceleration": arr(self.ego.acceleration),
                    "yaw_rate": float(self.ego.yaw_rate), "past": arr(self.ego.past),
                    **({} if self.ego.vehicle == NUSCENES_CAR else {"vehicle": self.ego.vehicle.name})},
            "map": {"drivable_area": [{"exterior": arr(ext), "holes": [arr(h) for h in holes]}
                                      for ext, holes in self.drivable_area],
                    "lanes": [{"token": ln.token, "centerline": arr(ln.centerline), "polygon": arr(ln.polygon),
                               "speed_limit": float(ln.speed_limit), "on_route": bool(ln.on_route),
                               "is_connector": bool(ln.is_connector), "light": ln.light} for ln in self.lanes],
                    "intersections": [arr(p) for p in self.intersections]},
            "route_centerline": arr(self.route_centerline),
            "lights": {k: list(v) for k, v in self.lights.items()},
            "agents": [{"token": a.token, "category": a.category, "length": float(a.length), "width": float(a.width),
                        "states": [None if math.isnan(r[0]) else r for r in arr(a.states)]}  # NaN row -> null
                       for a in self.agents],
            "human": arr(self.human),
            "previous": None if self.previous_token is None else {"token": self.previous_token,
                                                                  "pose": arr(self.previous_pose)},
        }

    @staticmethod
    def from_json(d: dict) -> "PDMScene":
        token = d.get("token") if isinstance(d, dict) else None
        if not isinstance(token, str):
            raise SceneFormatError(f"scene without a string 'token' (got {type(d).__name__} {str(d)[:60]!r})")
        p = _Parser(token)
        ego = p.obj(d, "ego")
        mp = p.obj(d, "map")
        past = np.asarray(ego.get("past", []), dtype=np.float64).reshape(-1, 8) if ego.get("past") else np.zeros((0, 8))
        p.finite("ego.past", past)
        lanes = [PDMLane(token=p.str_(ln, "token", f"map.lanes[{i}]"),
                         centerline=p.array(ln, "centerline", (None, 3), f"map.lanes[{i}]", min_rows=2),
                         polygon=p.array(ln, "polygon", (None, 2), f"map.lanes[{i}]", min_rows=3),
                         speed_limit=p.positive(ln, "speed_limit", f"map.lanes[{i}]"),
                         on_route=bool(ln.get("on_route", False)), is_connector=bool(ln.get("is_connector", False)),
                         light=ln.get("light"))
                 for i, ln in enumerate(p.list_(mp, "lanes"))]
        lights = {}
        for k, v in p.obj(d, "lights", default={}).items():
            if not isinstance(v, list) or len(v) != PDM_STEPS + 1 or any(s not in LIGHT_STATES for s in v):
                raise SceneFormatError(f"scene {token}: lights[{k!r}] must be {PDM_STEPS + 1} states from {LIGHT_STATES}")
            lights[k] = list(v)
        for ln in lanes:
            if ln.light is not None and ln.light not in lights:
                raise SceneFormatError(f"scene {token}: lane {ln.token!r} names light {ln.light!r}, which 'lights' lacks")
        agents = []
        for i, a in enumerate(p.list_(d, "agents")):
            where = f"agents[{i}]"
            cat = a.get("category")
            if cat not in AGENT_CATEGORIES:
                raise SceneFormatError(f"scene {token}: {where}.category={cat!r}, expected one of {AGENT_CATEGORIES}")
            rows = a.get("states")
            if not isinstance(rows, list) or len(rows) != PDM_STEPS + 1:
                raise SceneFormatError(f"scene {token}: {where}.states must be a list of {PDM_STEPS + 1} rows or nulls")
            states = np.array([[np.nan] * 5 if r is None else r for r in rows], dtype=np.float64)
            if states.shape != (PDM_STEPS + 1, 5) or not np.isfinite(states[np.isfinite(states[:, 0])]).all():
                raise SceneFormatError(f"scene {token}: {where}.states rows must be 5 finite numbers [x, y, yaw, vx, vy] or null")
            agents.append(PDMAgent(p.str_(a, "token", where), cat, p.positive(a, "length", where),
                                   p.positive(a, "width", where), states))
        prev = d.get("previous")
        return PDMScene(
            token=token,
            ego=PDMEgo(velocity=p.array(ego, "velocity", (2,), "ego"), acceleration=p.array(ego, "acceleration", (2,), "ego"),
                       yaw_rate=p.number(ego, "yaw_rate", "ego"), past=past, vehicle=p.vehicle(ego)),
            drivable_area=[(p.array(poly, "exterior", (None, 2), f"map.drivable_area[{i}]", min_rows=3),
                            [np.asarray(h, dtype=np.float64).reshape(-1, 2) for h in poly.get("holes", [])])
                           for i, poly in enumerate(p.list_(mp, "drivable_area"))],
            lanes=lanes,
            intersections=[p.as_array(poly, (None, 2), f"map.intersections[{i}]", min_rows=3)
                           for i, poly in enumerate(mp.get("intersections", []))],
            route_centerline=p.array(d, "route_centerline", (None, 3), "scene", min_rows=2),
            lights=lights, agents=agents,
            human=p.array(d, "human", (PLAN_POSES, 3), "scene"),
            previous_token=None if prev is None else p.str_(prev, "token", "previous"),
            previous_pose=None if prev is None else p.array(prev, "pose", (3,), "previous"),
        )


class _Parser:
    """Field readers that raise SceneFormatError naming the scene and the field."""

    def __init__(self, token: str) -> None:
        self.token = token

    def fail(self, msg: str):
        raise SceneFormatError(f"scene {self.token}: {msg}")

    def obj(self, d: dict, key: str, default=None) -> dict:
        v = d.get(key, default)
        if not isinstance(v, dict):
            self.fail(f"'{key}' must be an object, got {type(v).__name__}")
        return v

    def list_(self, d: dict, key: str) -> list:
        v = d.get(key, [])
        if not isinstance(v, list):
            self.fail(f"'{key}' must be a list, got {type(v).__name__}")
        return v

    def str_(self, d: dict, key: str, where: str) -> str:
        v = d.get(key)
        if not isinstance(v, str):
            self.fail(f"{where}.{key} must be a string, got {v!r}")
        return v

    def vehicle(self, ego: dict) -> Vehicle:
        name = ego.get("vehicle", NUSCENES_CAR.name)
        if name not in VEHICLES:
            self.fail(f"ego.vehicle={name!r}, expected one of {sorted(VEHICLES)}")
        return VEHICLES[name]

    def number(self, d: dict, key: str, where: str) -> float:
        v = d.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            self.fail(f"{where}.{key}={v!r}, expected a finite number")
        return float(v)

    def positive(self, d: dict, key: str, where: str) -> float:
        v = self.number(d, key, where)
        if v <= 0:
            self.fail(f"{where}.{key}={v}, expected > 0")
        return v

    def finite(self, where: str, a: np.ndarray) -> None:
        if not np.isfinite(a).all():
            self.fail(f"{where} has non-finite values")

    def as_array(self, v, shape: tuple, where: str, min_rows: int = 0) -> np.ndarray:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(f"{where} is not a numeric array")
        ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
        if not ok or (a.ndim and a.shape[0] < min_rows):
            want = "x".join("N" if s is None else str(s) for s in shape)
            self.fail(f"{where} has shape {a.shape}, expected ({want}) with at least {min_rows} rows")
        self.finite(where, a)
        return a

    def array(self, d: dict, key: str, shape: tuple, where: str, min_rows: int = 0) -> np.ndarray:
        if key not in d:
            self.fail(f"{where} lacks '{key}'")
        return self.as_array(d[key], shape, f"{where}.{key}", min_rows)


# --- files ---
def _read_json(path: str, what: str) -> dict:
    """The parsed JSON of a scene / trajectory file; SceneFormatError naming it and `what` it should be."""
    try:
        return read_json(path)
    except FileNotFoundError:
        raise SceneFormatError(f"{path}: no such file (expected {what})") from None
    except FileFormatError as e:
        raise SceneFormatError(f"{' '.join(str(e).split())}; expected {what}") from None


def load_scenes(path: str) -> list[PDMScene]:
    """Scenes of a ``tpsdrive.pdm_scenes/1`` file, validated."""
    data = _read_json(path, f"a {PDM_SCENES_FORMAT!r} file")
    if not isinstance(data, dict) or data.get("format") != PDM_SCENES_FORMAT or not isinstance(data.get("scenes"), list):
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise SceneFormatError(f"{path}: format {got!r}, expected {{'format': {PDM_SCENES_FORMAT!r}, 'scenes': [...]}}")
    scenes = [PDMScene.from_json(d) for d in data["scenes"]]
    tokens = [s.token for s in scenes]
    if len(set(tokens)) != len(tokens):
        dup = next(t for t in tokens if tokens.count(t) > 1)
        raise SceneFormatError(f"{path}: scene token {dup!r} appears more than once")
    return scenes


def save_scenes(scenes: list[PDMScene], path: str) -> None:
    """Write scenes atomically (a temp file, then rename: an existing file is never half-written)."""
    _atomic_json(path, {"format": PDM_SCENES_FORMAT, "scenes": [s.to_json() for s in scenes]})


def load_trajectories(path: str) -> dict[str, np.ndarray]:
    """token -> (8, 3) plan of a ``tpsdrive.pdm_trajectories/1`` file, validated (finite, right shape)."""
    data = _read_json(path, f"a {PDM_TRAJECTORIES_FORMAT!r} file")
    if not isinstance(data, dict) or data.get("format") != PDM_TRAJECTORIES_FORMAT or not isinstance(data.get("trajectories"), dict):
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise SceneFormatError(f"{path}: format {got!r}, expected {{'format': {PDM_TRAJECTORIES_FORMAT!r}, 'trajectories': {{token: 8x3}}}}")
    out = {}
    for tok, traj in data["trajectories"].items():
        try:
            a = np.asarray(traj, dtype=np.float64) if isinstance(traj, list) else np.zeros(0)
        except (ValueError, TypeError):  # ragged or non-numeric poses
            a = np.zeros(0)
        if a.shape != (PLAN_POSES, 3) or not np.isfinite(a).all():
            raise SceneFormatError(f"{path}: trajectory {tok!r} has shape {a.shape} or non-finite values, expected {PLAN_POSES}x3 finite [x, y, heading]")
        out[tok] = a
    return out


def save_trajectories(trajectories: dict[str, np.ndarray], path: str) -> None:
    _atomic_json(path, {"format": PDM_TRAJECTORIES_FORMAT,
                        "trajectories": {k: np.round(np.asarray(v, dtype=np.float64), 6).tolist() for k, v in trajectories.items()}})


def _atomic_json(path: str, obj: dict) -> None:
    atomic_json(path, obj)
