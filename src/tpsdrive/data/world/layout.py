"""Procedural road layouts: 4-way and T intersections with timed traffic lights, and corridors.

A layout is a road centre ("reference line") per arm plus everything derived from it:
lanes (right-hand traffic), connector lanes through the intersection (exact quarter arcs,
so every lane is an analytic `geometry.Path`), crosswalks, stop lines, dividers,
sidewalks, parking / construction shoulder strips, the drivable area and the lights.

Frame: the global map frame, metres. Offsets are lateral, left of the reference line
positive. The intersection centre sits at `LAYOUT_CENTRE`, the whole layout rotated by a
random angle so that nothing is axis-aligned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from ...frames import wrap_angle
from .geometry import Path, Segment

LAYOUT_CENTRE = (260.0, 260.0)  # keeps every coordinate positive, as in nuScenes maps
LAYOUT_KINDS = ("4way", "T", "corridor")

# Cross-section (metres, lateral from the road centre line): lanes, then an optional
# 2.5 m shoulder strip (parking / construction; drivable), then a 3 m sidewalk.
SHOULDER_WIDTH_M = 2.5
SIDEWALK_WIDTH_M = 3.0
# Along each arm, measured outward from the intersection box edge:
CROSSWALK_RANGE_M = (0.5, 3.5)
STOP_LINE_RANGE_M = (4.0, 4.5)
BOX_MARGIN_M = 5.0  # intersection half-size = road half-width + this


@dataclass(frozen=True)
class LayoutConfig:
    """Sizes of the procedural layouts. Probabilities over LAYOUT_KINDS."""

    kind_probs: tuple[float, float, float] = (0.5, 0.3, 0.2)
    lanes_per_direction: tuple[int, ...] = (1, 2)
    lane_width_m: float = 3.5
    arm_length_m: float = 170.0
    curve_prob: float = 0.4
    speed_limit_mps: float = 13.9  # 50 km/h

    def __post_init__(self) -> None:
        if len(self.kind_probs) != len(LAYOUT_KINDS) or abs(sum(self.kind_probs) - 1.0) > 1e-6:
            raise ValueError(f"{self.kind_probs=} must be {len(LAYOUT_KINDS)} probabilities summing to 1")
        if self.lane_width_m < 2.5 or self.lane_width_m > 5.0:
            raise ValueError(f"{self.lane_width_m=} outside [2.5, 5.0] m")
        if min(self.lanes_per_direction) < 1 or max(self.lanes_per_direction) > 3:
            raise ValueError(f"{self.lanes_per_direction=} must lie in 1..3")


@dataclass
class Lane:
    """A lane or an intersection connector. `stop_s`: arc length of the stop line's near edge."""

    token: str
    path: Path
    width: float
    is_connector: bool
    arm: int | None = None  # arm (or corridor direction) index for road lanes
    inbound: bool = False  # drives toward the intersection
    index: int = 0  # 0 = next to the road centre line
    successors: list[str] = field(default_factory=list)
    turn: str | None = None  # connectors: 'left' | 'straight' | 'right'
    from_arm: int | None = None  # connectors: entry arm
    to_arm: int | None = None
    stop_s: float | None = None
    speed_limit: float = 13.9


@dataclass
class TrafficLight:
    token: str
    arm: int
    group: int  # signal phase group
    position: tuple[float, float, float]
    yaw: float  # the direction the light faces (toward approaching traffic)


@dataclass
class SignalPlan:
    """Fixed-time plan: groups take turns: green, yellow, all-red. Offset in seconds."""

    green_s: tuple[float, ...]
    yellow_s: float = 3.0
    all_red_s: float = 2.0
    offset_s: float = 0.0

    @property
    def cycle_s(self) -> float:
        return float(sum(g + self.yellow_s + self.all_red_s for g in self.green_s))

    def state(self, group: int, t: np.ndarray | float) -> np.ndarray:
        """'green' | 'yellow' | 'red' of a group at times t (s)."""
        tt = (np.asarray(t, dtype=np.float64) + self.offset_s) % self.cycle_s
        start = sum(g + self.yellow_s + self.all_red_s for g in self.green_s[:group])
        rel = tt - start
        out = np.full(tt.shape, "red", dtype=object)
        out[(rel >= 0) & (rel < self.green_s[group])] = "green"
        out[(rel >= self.green_s[group]) & (rel < self.green_s[group] + self.yellow_s)] = "yellow"
        return out

    def red_remaining(self, group: int, t: float) -> float:
        """Seconds the group stays red from time t (0 if it is not red now)."""
        ts = t + np.arange(0.0, self.cycle_s, 0.1)
        states = self.state(group, ts)
        not_red = np.flatnonzero(states != "red")
        return 0.0 if states[0] != "red" else float(ts[not_red[0]] - t) if len(not_red) else self.cycle_s


@dataclass
class Crosswalk:
    token: str
    polygon: Polygon
    arm: int | None  # None for a mid-block crosswalk
    # The crossing line from one kerb to the other (pedestrians walk along it).
    line: tuple[tuple[float, float], tuple[float, float]]


@dataclass
class StopLine:
    token: str
    polygon: Polygon
    arm: int
    light: str


@dataclass
class Shoulder:
    """A drivable strip outside the outermost lane; `path` runs along its centre."""

    token: str
    polygon: Polygon
    path: Path
    use: str  # 'parking' | 'construction'


@dataclass
class RoadMap:
    kind: str
    n_lanes: int
    lane_width: float
    arm_refs: dict[int, Path]  # arm index -> outward reference line (road centre)
    lanes: dict[str, Lane]
    drivable: Polygon
    walkways: list[Polygon]
    crosswalks: list[Crosswalk]
    stop_lines: list[StopLine]
    road_dividers: list[LineString]
    lane_dividers: list[LineString]
    lights: list[TrafficLight]
    signal: SignalPlan | None
    shoulders: list[Shoulder]
    intersection: Polygon | None
    bounds: tuple[float, float, float, float]

    @property
    def half_width(self) -> float:
        return self.n_lanes * self.lane_width

    def light_state(self, light_token: str, t: float | np.ndarray) -> np.ndarray:
        light = next(lt for lt in self.lights if lt.token == light_token)
        return self.signal.state(light.group, t)

    def light_of_arm(self, arm: int) -> TrafficLight | None:
        return next((lt for lt in self.lights if lt.arm == arm), None)

    def entry_lanes(self) -> list[Lane]:
        """Lanes where routes start (the far ends of inbound lanes, corridor starts)."""
        preds = {s for lane in self.lanes.values() for s in lane.successors}
        return [lane for lane in self.lanes.values() if lane.token not in preds]


def _offset_points(ref: Path, s: np.ndarray, d: float) -> np.ndarray:
    """(N, 2) points at lateral offset d of ref at arc lengths s (exact offset curve)."""
    p = ref.sample(s)
    return p[:, :2] + d * np.stack([-np.sin(p[:, 2]), np.cos(p[:, 2])], axis=1)


def ribbon(ref: Path, d0: float, d1: float, s0: float = 0.0, s1: float | None = None, step: float = 1.0) -> Polygon:
    """The band between lateral offsets d0 < d1 of ref over s in [s0, s1]."""
    s1 = ref.length if s1 is None else s1
    s = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / step)) + 1))
    left = _offset_points(ref, s, d1)
    right = _offset_points(ref, s, d0)
    return Polygon(np.concatenate([right, left[::-1]]))


def offset_line(ref: Path, d: float, s0: float = 0.0, s1: float | None = None, step: float = 1.0) -> LineString:
    s1 = ref.length if s1 is None else s1
    s = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / step)) + 1))
    return LineString(_offset_points(ref, s, d))


class _Tokens:
    """Deterministic readable tokens, unique within a scene: '<scene>-<kind>-<n>'."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.counts: dict[str, int] = {}

    def __call__(self, kind: str) -> str:
        n = self.counts.get(kind, 0)
        self.counts[kind] = n + 1
        return f"{self.prefix}-{kind}-{n:03d}"


def generate_layout(rng: np.random.Generator, cfg: LayoutConfig, token_prefix: str, kind: str | None = None) -> RoadMap:
    """Draw one road layout. ``kind`` forces a layout type (else drawn from cfg.kind_probs)."""
    kind = kind or str(rng.choice(LAYOUT_KINDS, p=cfg.kind_probs))
    if kind not in LAYOUT_KINDS:
        raise ValueError(f"layout {kind=} not in {LAYOUT_KINDS}")
    n = int(rng.choice(cfg.lanes_per_direction))
    w = cfg.lane_width_m
    tok = _Tokens(token_prefix)
    phi = float(rng.uniform(-np.pi, np.pi))
    cx, cy = LAYOUT_CENTRE
    half = n * w
    box = half + BOX_MARGIN_M
    if kind == "corridor":
        return _corridor(rng, cfg, tok, n, w, phi)

    arms = [0, 1, 2, 3] if kind == "4way" else sorted(int(a) for a in rng.choice(4, size=3, replace=False))
    refs: dict[int, Path] = {}
    for a in arms:
        th = phi + a * np.pi / 2
        start = (cx + box * np.cos(th), cy + box * np.sin(th), float(wrap_angle(th)))
        first = float(rng.uniform(60.0, 100.0))
        ref = Path(start, [Segment(first)])
        if rng.random() < cfg.curve_prob:
            angle = float(rng.uniform(np.radians(15), np.radians(40))) * rng.choice([-1, 1])
            radius = float(rng.uniform(80.0, 140.0))
            ref = ref.then(Segment(abs(angle) * radius, np.sign(angle) / radius))
        ref = ref.then(Segment(max(10.0, cfg.arm_length_m - ref.length)))
        refs[a] = ref

    lanes: dict[str, Lane] = {}
    by_arm: dict[tuple[int, bool, int], Lane] = {}
    for a, ref in refs.items():
        for i in range(n):
            o = (i + 0.5) * w
            out = Lane(tok("lane"), ref.offset(-o), w, False, arm=a, inbound=False, index=i, speed_limit=cfg.speed_limit_mps)
            inb_path = ref.offset(o).reversed()
            inb = Lane(tok("lane"), inb_path, w, False, arm=a, inbound=True, index=i, speed_limit=cfg.speed_limit_mps,
                       stop_s=inb_path.length - STOP_LINE_RANGE_M[1])
            for lane in (out, inb):
                lanes[lane.token] = lane
            by_arm[(a, False, i)], by_arm[(a, True, i)] = out, inb

    # Connectors: exact quarter arcs / straights across the box, same lane index in and out.
    for a in arms:
        for b in arms:
            if a == b:
                continue
            diff = (b - a) % 4
            turn = {2: "straight", 1: "right", 3: "left"}[diff]
            indices = {"straight": range(n), "right": [n - 1], "left": [0]}[turn]
            for i in indices:
                src, dst = by_arm[(a, True, i)], by_arm[(b, False, i)]
                o = (i + 0.5) * w
                if turn == "straight":
                    seg = Segment(2 * box)
                elif turn == "right":
                    r = box - o
                    seg = Segment(np.pi / 2 * r, -1.0 / r)
                else:
                    r = box + o
                    seg = Segment(np.pi / 2 * r, 1.0 / r)
                path = Path(src.path.end, [seg])
                err = np.hypot(path.end[0] - dst.path.start[0], path.end[1] - dst.path.start[1])
                if err > 1e-6:
                    raise AssertionError(f"connector {a}->{b} lane {i} misses its exit by {err} m")
                conn = Lane(tok("connector"), path, w, True, turn=turn, from_arm=a, to_arm=b, index=i,
                            speed_limit=cfg.speed_limit_mps, successors=[dst.token])
                lanes[conn.token] = conn
                src.successors.append(conn.token)

    def local(xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(phi), np.sin(phi)
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([cx + c * xy[..., 0] - s * xy[..., 1], cy + s * xy[..., 0] + c * xy[..., 1]], axis=-1)

    # Drivable area: the arms' roads, the box's cross and the connectors' swept lanes.
    pieces = [ribbon(ref, -half, half) for ref in refs.values()]
    pieces.append(Polygon(local(np.array([[-half, -half], [half, -half], [half, half], [-half, half]]))))
    for a in arms:
        pieces.append(Polygon(local(_rot(np.array([[0, -half], [box + 0.1, -half], [box + 0.1, half], [0, half]]), a))))
    pieces += [LineString(lane.path.polyline(0.5)[:, :2]).buffer(w / 2, cap_style="flat") for lane in lanes.values() if lane.is_connector]
    shoulders = _shoulders(rng, refs, half, tok)
    pieces += [sh.polygon for sh in shoulders]
    drivable = unary_union(pieces).buffer(0.05).buffer(-0.05)

    walkways = [ribbon(ref, side * (half + SHOULDER_WIDTH_M), side * (half + SHOULDER_WIDTH_M + SIDEWALK_WIDTH_M)) if side > 0
                else ribbon(ref, -(half + SHOULDER_WIDTH_M + SIDEWALK_WIDTH_M), -(half + SHOULDER_WIDTH_M))
                for ref in refs.values() for side in (1, -1)]
    inner, outer = half + SHOULDER_WIDTH_M, box + SIDEWALK_WIDTH_M + 3.0
    for q in range(4):  # corner squares between neighbouring arm directions q and q+1
        sq = np.array([[inner, inner], [outer, inner], [outer, outer], [inner, outer]])
        walkways.append(Polygon(local(_rot(sq, q))))
    for a in set(range(4)) - set(arms):  # the closed side of a T: a sidewalk along the box
        band = np.array([[inner, -outer], [inner + SIDEWALK_WIDTH_M, -outer], [inner + SIDEWALK_WIDTH_M, outer], [inner, outer]])
        walkways.append(Polygon(local(_rot(band, a))))

    crosswalks, stop_lines, lights = [], [], []
    road_dividers, lane_dividers = [], []
    green = tuple(float(rng.uniform(9.0, 13.0)) for _ in range(2))
    signal = SignalPlan(green_s=green, offset_s=float(rng.uniform(0, 100)))
    for a, ref in refs.items():
        cw = ribbon(ref, -(half + SHOULDER_WIDTH_M), half + SHOULDER_WIDTH_M, *CROSSWALK_RANGE_M, step=0.5)
        mid = 0.5 * sum(CROSSWALK_RANGE_M)
        p_left = _offset_points(ref, np.array([mid]), half + SHOULDER_WIDTH_M + 1.5)[0]
        p_right = _offset_points(ref, np.array([mid]), -(half + SHOULDER_WIDTH_M + 1.5))[0]
        crosswalks.append(Crosswalk(tok("ped_crossing"), cw, a, (tuple(p_left), tuple(p_right))))
        # Phase groups: opposite arms share a green (the through road of a T is group 0).
        group = a % 2 if kind == "4way" else int((a + 2) % 4 not in arms)
        p = _offset_points(ref, np.array([STOP_LINE_RANGE_M[0]]), half + 1.5)[0]
        light = TrafficLight(tok("traffic_light"), a, group, (float(p[0]), float(p[1]), 5.0), float(ref.start[2]))
        lights.append(light)
        stop_lines.append(StopLine(tok("stop_line"), ribbon(ref, 0.0, half, *STOP_LINE_RANGE_M, step=0.5), a, light.token))
        road_dividers.append(offset_line(ref, 0.0, CROSSWALK_RANGE_M[1] + 0.5))
        for i in range(1, n):
            for side in (1, -1):
                lane_dividers.append(offset_line(ref, side * i * w, STOP_LINE_RANGE_M[1] + 0.5))
    for lane in lanes.values():
        if lane.inbound:
            lane.successors.sort()
    bounds = _bounds([drivable] + walkways)
    return RoadMap(kind, n, w, refs, lanes, drivable, walkways, crosswalks, stop_lines, road_dividers, lane_dividers,
                   lights, signal, shoulders, Polygon(local(np.array([[-box, -box], [box, -box], [box, box], [-box, box]]))),
                   bounds)


def _rot(xy: np.ndarray, quarter_turns: int) -> np.ndarray:
    a = quarter_turns * np.pi / 2
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], axis=1)


def _bounds(geoms) -> tuple[float, float, float, float]:
    b = shapely.bounds(shapely.union_all(geoms))
    return (float(b[0]) - 10, float(b[1]) - 10, float(b[2]) + 10, float(b[3]) + 10)


def _shoulders(rng: np.random.Generator, refs: dict[int, Path], half: float, tok: _Tokens) -> list[Shoulder]:
    """One parking strip and one construction strip, each beside the first straight of an arm."""
    out = []
    arms = list(refs)
    chosen = [arms[int(i)] for i in rng.choice(len(arms), size=2, replace=len(arms) < 2)]
    for use, a in zip(("parking", "construction"), chosen):
        ref = refs[a]
        side = -1 if use == "parking" else 1  # parking beside outbound lanes, construction beside inbound
        s0 = float(rng.uniform(12.0, 18.0))
        s1 = min(s0 + float(rng.uniform(35.0, 50.0)), ref.segments[0].length)
        d_mid = side * (half + SHOULDER_WIDTH_M / 2)
        poly = ribbon(ref, min(side * half, side * (half + SHOULDER_WIDTH_M)), max(side * half, side * (half + SHOULDER_WIDTH_M)), s0, s1)
        sp = ref.sample(np.array([s0]))[0]
        start = (float(sp[0] - d_mid * np.sin(sp[2])), float(sp[1] + d_mid * np.cos(sp[2])), float(sp[2]))
        out.append(Shoulder(tok("shoulder"), poly, Path(start, [Segment(s1 - s0)]), use))
    return out


def _corridor(rng: np.random.Generator, cfg: LayoutConfig, tok: _Tokens, n: int, w: float, phi: float) -> RoadMap:
    """A two-way road with a curve and a mid-block (unsignalised) crosswalk."""
    half = n * w
    cx, cy = LAYOUT_CENTRE
    length = 2 * cfg.arm_length_m
    first = float(rng.uniform(80.0, 120.0))
    start = (cx - first * np.cos(phi), cy - first * np.sin(phi), phi)
    angle = float(rng.uniform(np.radians(35), np.radians(80))) * rng.choice([-1, 1])
    radius = float(rng.uniform(35.0, 70.0))
    ref = Path(start, [Segment(first), Segment(abs(angle) * radius, np.sign(angle) / radius)])
    ref = ref.then(Segment(length - ref.length))
    lanes: dict[str, Lane] = {}
    for i in range(n):
        o = (i + 0.5) * w
        fwd = Lane(tok("lane"), ref.offset(-o), w, False, arm=0, index=i, speed_limit=cfg.speed_limit_mps)
        bwd = Lane(tok("lane"), ref.offset(o).reversed(), w, False, arm=1, index=i, speed_limit=cfg.speed_limit_mps)
        lanes[fwd.token], lanes[bwd.token] = fwd, bwd
    refs = {0: ref}
    shoulders = _shoulders(rng, refs, half, tok)
    drivable = unary_union([ribbon(ref, -half, half)] + [sh.polygon for sh in shoulders]).buffer(0.05).buffer(-0.05)
    walkways = [ribbon(ref, half + SHOULDER_WIDTH_M, half + SHOULDER_WIDTH_M + SIDEWALK_WIDTH_M),
                ribbon(ref, -(half + SHOULDER_WIDTH_M + SIDEWALK_WIDTH_M), -(half + SHOULDER_WIDTH_M))]
    s_cw = float(rng.uniform(60.0, first - 10.0))
    cw = ribbon(ref, -(half + SHOULDER_WIDTH_M), half + SHOULDER_WIDTH_M, s_cw - 1.5, s_cw + 1.5, step=0.5)
    p_left = _offset_points(ref, np.array([s_cw]), half + SHOULDER_WIDTH_M + 1.5)[0]
    p_right = _offset_points(ref, np.array([s_cw]), -(half + SHOULDER_WIDTH_M + 1.5))[0]
    crosswalks = [Crosswalk(tok("ped_crossing"), cw, None, (tuple(p_left), tuple(p_right)))]
    # Keep shoulders clear of the crosswalk.
    shoulders = [sh for sh in shoulders if not sh.polygon.buffer(3.0).intersects(cw)]
    drivable = unary_union([ribbon(ref, -half, half)] + [sh.polygon for sh in shoulders]).buffer(0.05).buffer(-0.05)
    road_dividers = [offset_line(ref, 0.0)]
    lane_dividers = [offset_line(ref, side * i * w) for i in range(1, n) for side in (1, -1)]
    bounds = _bounds([drivable] + walkways)
    return RoadMap("corridor", n, w, refs, lanes, drivable, walkways, crosswalks, [], road_dividers, lane_dividers,
                   [], None, shoulders, None, bounds)
