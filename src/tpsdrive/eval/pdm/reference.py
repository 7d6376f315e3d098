"""PDM-Closed reference proposals: the trajectories that normalise EP (docs/metrics.md §3).

NAVSIM divides the ego progress (EP) of a plan by the best progress among {the plan, the
PDM-Closed reference}. PDM-Closed (Dauner et al., "Parting with Misconceptions about
Learning-based Vehicle Motion Planning", CoRL 2023; code: autonomousvision/tuplan_garage,
reused by autonomousvision/navsim for its metric cache) makes a small grid of proposals, tracks
each with the scorer's controller, scores them all with the PDM scorer and keeps the best. This
module makes the proposals; tracking, scoring and picking the best are the scorer's business.

Frames, units, time: everything is in the scene's frame (``scene.py``): the ego rear-axle frame
at the keyframe t, x forward, y left, metres, radians, m/s. Time steps of ``cfg.dt_s`` (0.1 s),
k = 0 .. ``cfg.steps`` (40): T + 1 = 41 states, row k meaning t + k * 0.1 s.

Method, for each of the P = len(lateral_offsets) * len(speed_fractions) proposals:

1. Path. The route centreline ``scene.route_centerline`` (N, 3) is used through its (x, y) only,
   as a polyline extended by straight rays at both ends; the tangent heading at a vertex comes
   from central differences of the geometry and is interpolated linearly in arc length. The
   ego origin (0, 0) projects onto it at arc length s0 with signed lateral offset e0 (left > 0)
   and heading error psi0 = 0 - heading(s0). Along u = s - s0 >= 0 the path of lateral offset d
   is the Frenet curve c(u) + l(u) n(u) (c: centreline point, n: its left normal) with the
   lateral profile l a cubic Hermite blend over the blend length
   ``Lb = max(blend_min_m, blend_time_s * v0)``: l(0) = e0, dl/du(0) = tan(psi0) (1 - kappa e0)
   (so the path leaves the ego with the ego's heading), l(Lb) = d, dl/du(Lb) = 0, and l = d
   beyond Lb. The path heading is heading_c(u) + atan2(dl/du, 1 - kappa l) (exact for a Frenet
   curve). The tiny residual between the ego and c(0) + e0 n(0) (the interpolated normal need
   not be the segment normal exactly) is blended out with the same Hermite weight, so every path
   starts exactly at the ego pose (0, 0, 0); row 0 of every proposal is the ego pose (its heading
   up to float rounding; psi0 is clipped to +-60 deg for the slope, the only case where it is
   not). Each path is sampled every ``path_spacing_m`` along u and parameterised by its own arc
   length ("progress"), which is what IDM integrates.
2. Speed. IDM (Treiber, Hennecke & Helbing 2000) along the path, vectorised over proposals,
   explicit Euler as PDM-Closed: x_k = x_{k-1} + dt v_{k-1}, v_k = max(0, v_{k-1} + dt a),
   a = clip(a_max (1 - (v / v0)^delta - (s* / max(gap, s_min))^2), -decel_max, a_max),
   s* = s_min + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b))). Start speed: the ego's
   longitudinal velocity (negative = 0). Target v0 = fraction * the speed limit of the lane
   containing the ego's rear axle (on-route lanes first, then the smallest heading error; no lane
   contains it: the largest on-route speed limit; no on-route lane: ``fallback_speed_limit``),
   constant over the horizon as in PDM-Closed. At standstill the equilibrium gap is s_min.
3. Leading obstacle, chosen afresh at every step k from the obstacles at time k and the ego at
   step k-1 (the nearest gap wins; gaps are bumper to near edge, measured in path progress):
   - objects: present at k = 0, within ``map_radius_m`` of the ego box centre, not already
     overlapping the ego box at k = 0 (PDM-Closed's "collided" objects), forecast at constant
     velocity from their k = 0 state with the box orientation kept (category "static": not
     moved), as PDM-Closed does; the ground-truth future rows are never read. An object blocks a
     path at step k when its centre projects onto the corridor 0 <= u <= max target speed *
     ``corridor_time_s`` ahead of the ego and its lateral distance to the path is at most the
     ego half width + the box's half extent across the path (an oriented-box bound of
     PDM-Closed's corridor-polygon intersection), and when its centre is ahead of the ego's rear
     axle. Its near edge is its centre's progress minus the box's half extent along the path;
     its speed is its velocity projected onto the path tangent there. (Centres are projected
     with ``project_onto_polyline``'s windowed search: exact unless the centreline bends back
     on itself within a few metres.)
   - red lights: a lane with a ``light`` whose centre line the route follows (its entry and exit
     points within ``light_match_tolerance_m`` of the route centreline, exit after entry, entry
     direction within 45 deg of the route's) is, while its light is "red", a stopped obstacle at
     its entry (the start of its centre line), on every offset path, if the entry is inside the
     corridor and ahead of the ego's front bumper (a light that turns red after the bumper has
     passed the entry is ignored). Yellow and unknown mean go: only red stops, as in
     PDM-Closed, and TLC only fails red. The state is read at step k (``lights_at_step``;
     False holds the k = 0 state over the horizon, which is all PDM-Closed sees).
   - the route end (``stop_at_route_end``): a stopped obstacle at the route centreline's last
     point, as PDM-Closed stops at the end of its centreline when nothing else leads. Through
     IDM's s* term even a distant end slows the reference: starting at 15 m/s on a straight
     road, a route ending 100 / 200 / 300 m ahead costs the 1.0 proposal 8 / 1.5 / 0.6 % of its
     4 s progress. PDM-Closed's centreline runs up to 30 roadblocks ahead, so scenes should carry
     a route of a few hundred metres (or set ``stop_at_route_end=False`` where they cannot).
4. Poses: (x, y, heading) interpolated on each path at the IDM progress (clamped to the sampled
   path), heading wrapped to [-pi, pi).

PDM-Closed's values (navsim metric caching, tuplan_garage ``pdm_closed_planner.yaml``): speed
fractions 0.2 .. 1.0 of the speed limit, fallback 15 m/s, minimum gap 1.0 m, time headway 1.5 s,
a_max 1.5 m/s^2, decel_max 3.0 m/s^2 (used both as IDM's comfortable deceleration b and as the
clip), lateral offsets [-1, +1] m beside the centreline (0, listed first: ties go to it), map
radius 100 m, corridor = max target speed * 5 s, 0.1 s steps over 4 s. The IDM acceleration
exponent is hard-coded to 10 in PDM-Closed's ``BatchIDMPolicy`` (the IDM literature's usual value
is 4); the default here is PDM-Closed's.

Deliberate differences from PDM-Closed (for a reproducible, self-contained reference):
the leading obstacle is refreshed every 0.1 s step (PDM-Closed every 0.2 s, and at step 1 it
reads an all-zero leading-agent row, i.e. brakes at decel_max for the first 0.1 s: not copied);
obstacle gaps are along-path oriented-box bounds rather than shapely polygon distances; s* is
clamped at s_min from below (Treiber's form), which only matters behind a much faster leader;
speed never goes negative; the proposals start on the ego pose and blend onto their offset path
instead of starting on the path at the ego's projection; light states may vary over the horizon;
a red light stops at the connector's entry, not at the nearest point of its polygon.

Shapes: P proposals (offset-major: proposal p has lateral offset ``lateral_offsets[p // S]`` and
speed fraction ``speed_fractions[p % S]``, S = len(speed_fractions); ``cfg.proposal_table``),
T = ``cfg.steps``, M samples per path, L = len(lateral_offsets), Q obstacles.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import shapely

from ...frames import box_corners_2d, wrap_angle
from .scene import PDM_DT_S, PDM_STEPS, PDMScene

_MAX_BLEND_HEADING_RAD = math.pi / 3  # heading error the start of the blend follows at most
_LIGHT_MAX_HEADING_RAD = math.pi / 4  # a lit lane the route enters runs along the route
_MIN_FRENET_STRETCH = 0.1  # 1 - kappa l kept above this (an offset beyond a bend's centre)
_PATH_MARGIN_M = 10.0  # sampled path length beyond what the ego or the corridor can reach
_PROJECTION_WINDOW_M = 4.0  # objects: search the +-4 m of path around the nearest of anchors 4 m apart


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


@dataclass(frozen=True)
class PDMClosedConfig:
    """Proposal grid, IDM parameters and horizon. Defaults: PDM-Closed's (module docstring)."""

    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the speed limit
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)  # m, left > 0; ties go to the first
    min_gap_m: float = 1.0  # IDM s_min: standstill gap to the leader
    headway_s: float = 1.5  # IDM T
    accel_max: float = 1.5  # IDM a_max, m/s^2
    decel_comfortable: float = 3.0  # IDM b in s*, m/s^2
    decel_max: float = 3.0  # acceleration clipped at -decel_max, m/s^2
    exponent: float = 10.0  # IDM delta (PDM-Closed hard-codes 10; textbook IDM uses 4)
    fallback_speed_limit: float = 15.0  # m/s, when the scene has no lane to read it from
    corridor_time_s: float = 5.0  # corridor length = max target speed * this
    map_radius_m: float = 100.0  # objects farther from the ego box centre are ignored
    stop_at_route_end: bool = True
    lights_at_step: bool = True  # False: hold the k = 0 light states (PDM-Closed)
    light_match_tolerance_m: float = 1.0
    blend_time_s: float = 2.0  # blend length = max(blend_min_m, this * ego speed)
    blend_min_m: float = 5.0
    path_spacing_m: float = 0.5
    dt_s: float = PDM_DT_S
    steps: int = PDM_STEPS

    def __post_init__(self) -> None:
        for name in ("speed_fractions", "lateral_offsets"):
            raw = getattr(self, name)
            try:
                vals = tuple(float(v) for v in raw)
            except (TypeError, ValueError):
                raise ValueError(f"PDMClosedConfig.{name}={raw!r}: expected a sequence of numbers") from None
            if not vals or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"PDMClosedConfig.{name}={raw!r}: expected a non-empty sequence of finite numbers")
            if len(set(vals)) != len(vals):
                raise ValueError(f"PDMClosedConfig.{name}={raw!r}: values repeat")
            object.__setattr__(self, name, vals)
        if any(f <= 0 for f in self.speed_fractions):
            raise ValueError(f"PDMClosedConfig.speed_fractions={self.speed_fractions}: every fraction must be > 0")
        positive = ("min_gap_m", "accel_max", "decel_comfortable", "decel_max", "exponent", "fallback_speed_limit",
                    "corridor_time_s", "map_radius_m", "light_match_tolerance_m", "blend_min_m", "path_spacing_m",
                    "dt_s")
        for name in positive:
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ValueError(f"PDMClosedConfig.{name}={v!r}: expected a finite number > 0")
        for name in ("headway_s", "blend_time_s"):
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PDMClosedConfig.{name}={v!r}: expected a finite number >= 0")
        for name in ("stop_at_route_end", "lights_at_step"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"PDMClosedConfig.{name}={getattr(self, name)!r}: expected True or False")
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise ValueError(f"PDMClosedConfig.steps={self.steps!r}: expected an integer >= 1")

    @property
    def num_proposals(self) -> int:
        return len(self.speed_fractions) * len(self.lateral_offsets)

    @property
    def proposal_table(self) -> np.ndarray:
        """(P, 2) [speed fraction, lateral offset m] of each proposal, offset-major."""
        off, frac = np.meshgrid(self.lateral_offsets, self.speed_fractions, indexing="ij")
        return np.stack([frac.ravel(), off.ravel()], axis=1)


@dataclass
class PDMClosedRollout:
    """The proposals and their longitudinal states (shapes: module docstring)."""

    poses: np.ndarray  # (P, T + 1, 3) x, y, heading
    progress: np.ndarray  # (P, T + 1) m along each proposal's own path, 0 at the ego
    speed: np.ndarray  # (P, T + 1) m/s
    speed_fraction: np.ndarray  # (P,)
    lateral_offset: np.ndarray  # (P,) m
    target_speed: np.ndarray  # (P,) m/s
    speed_limit: float  # m/s, the one the targets are fractions of


# --- polyline geometry (vectorised; candidates for a shared geometry module) ---
def clean_polyline(xy: np.ndarray, min_step_m: float = 1e-6) -> np.ndarray:
    """(N, 2) -> (N', 2): drops each vertex closer than ``min_step_m`` to its predecessor."""
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) >= min_step_m
    out = xy[keep]
    if len(out) < 2:
        raise ValueError(f"polyline has {len(out)} distinct vertices, expected at least 2")
    return out


def polyline_arclength(xy: np.ndarray) -> np.ndarray:
    """(..., N, 2) -> (..., N): cumulative arc length, 0 at the first vertex."""
    seg = np.linalg.norm(np.diff(xy, axis=-2), axis=-1)
    return np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, axis=-1)], axis=-1)


def polyline_headings(xy: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N,): tangent heading at each vertex (central differences, one-sided at the
    ends), unwrapped so that it can be interpolated linearly."""
    d = np.gradient(xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def project_onto_polyline(points: np.ndarray, xy: np.ndarray, s: np.ndarray, extend: bool = True,
                          window: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closest-point projection of points (..., 2) onto the polyline xy (N, 2) with arc lengths
    s (N,). Returns (station (...), lateral (...)): the arc length of the foot point and the signed
    distance to it (left of the direction of travel > 0). ``extend``: the first and last segments
    continue as rays, so stations may be < 0 or > s[-1].

    ``window`` (for many points on a dense polyline): instead of all N - 1 segments, search only
    the 2 * window segments around the nearest of every window-th vertex. Exact whenever the true
    foot point lies within that stretch, i.e. for points within about window vertex spacings of
    a polyline that does not fold back on itself more tightly than that."""
    pts = np.asarray(points, dtype=np.float64)
    q = pts.reshape(-1, 2)
    n_seg = len(xy) - 1
    lo, hi = np.zeros(n_seg), np.ones(n_seg)
    if extend:
        lo[0], hi[-1] = -np.inf, np.inf
    if window is None or 2 * window >= n_seg:
        seg = np.broadcast_to(np.arange(n_seg), (len(q), n_seg))  # (Q, W): every segment
    else:
        anchors = xy[::window]
        d2 = np.einsum("ij,ij->i", q, q)[:, None] - 2.0 * (q @ anchors.T) + np.einsum("ij,ij->i", anchors, anchors)
        first = np.argmin(d2, axis=1) * window - window  # (Q,)
        seg = np.clip(first[:, None] + np.arange(2 * window), 0, n_seg - 1)
    a, d = xy[seg], xy[seg + 1] - xy[seg]  # (Q, W, 2)
    w = q[:, None, :] - a
    seg2 = np.einsum("qwi,qwi->qw", d, d)
    t = np.clip(np.einsum("qwi,qwi->qw", w, d) / seg2, lo[seg], hi[seg])
    r = w - t[..., None] * d
    j = np.argmin(np.einsum("qwi,qwi->qw", r, r), axis=1)
    rows = np.arange(len(q))
    rj, dj = r[rows, j], d[rows, j]
    station = s[seg[rows, j]] + t[rows, j] * np.sqrt(seg2[rows, j])
    lateral = np.copysign(np.hypot(rj[:, 0], rj[:, 1]), dj[:, 0] * rj[:, 1] - dj[:, 1] * rj[:, 0])
    return station.reshape(pts.shape[:-1]), lateral.reshape(pts.shape[:-1])


def poses_at_arclength(xy: np.ndarray, heading: np.ndarray, s: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses (..., 3) x, y, heading at arc lengths ``query`` (...) of the polyline xy (N, 2) with
    vertex headings (N,) (unwrapped) and arc lengths s (N,). Positions are linear on each segment
    and continue along the end segments beyond the ends; headings are linear in arc length and
    held beyond the ends."""
    qs = np.asarray(query, dtype=np.float64)
    i = np.clip(np.searchsorted(s, qs, side="right") - 1, 0, len(s) - 2)
    t = (qs - s[i]) / (s[i + 1] - s[i])
    pos = xy[i] + t[..., None] * (xy[i + 1] - xy[i])
    return np.concatenate([pos, np.interp(qs, s, heading)[..., None]], axis=-1)


def interp_rows(query: np.ndarray, s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Row-wise linear interpolation, clamped at the ends: query (R, Q) on rows with increasing
    s (R, M) and values (R, M, C) -> (R, Q, C)."""
    i = np.clip((s[:, None, :] <= query[:, :, None]).sum(-1) - 1, 0, s.shape[1] - 2)  # (R, Q)
    s_lo, s_hi = np.take_along_axis(s, i, 1), np.take_along_axis(s, i + 1, 1)
    t = np.clip((query - s_lo) / np.maximum(s_hi - s_lo, 1e-12), 0.0, 1.0)[..., None]
    v_lo = np.take_along_axis(values, i[..., None], 1)
    v_hi = np.take_along_axis(values, (i + 1)[..., None], 1)
    return v_lo + t * (v_hi - v_lo)


# --- IDM ---
def idm_acceleration(v: np.ndarray, v_target: np.ndarray, gap: np.ndarray, v_lead: np.ndarray,
                     cfg: PDMClosedConfig) -> np.ndarray:
    """IDM acceleration (P,) for speeds v, targets, bumper gaps (inf = free road) and leader
    speeds, all (P,); clipped to [-decel_max, accel_max]."""
    dyn = v * cfg.headway_s + v * (v - v_lead) / (2.0 * math.sqrt(cfg.accel_max * cfg.decel_comfortable))
    s_star = cfg.min_gap_m + np.maximum(dyn, 0.0)
    interaction = (s_star / np.maximum(gap, cfg.min_gap_m)) ** 2
    acc = cfg.accel_max * (1.0 - (v / v_target) ** cfg.exponent - interaction)
    return np.clip(acc, -cfg.decel_max, cfg.accel_max)


# --- scene readers ---
def ego_lane_speed_limit(scene: PDMScene, fallback: float) -> float:
    """Speed limit (m/s) of the lane whose polygon contains the ego rear axle (0, 0): on-route
    lanes first, then the smallest heading error of the lane centreline's nearest vertex. No lane
    contains it: the largest on-route limit; no on-route lane: ``fallback``."""
    lanes = [ln for ln in scene.lanes if (ln.polygon.min(0) <= 0).all() and (ln.polygon.max(0) >= 0).all()]
    lanes = [ln for ln in lanes if shapely.contains_xy(shapely.Polygon(ln.polygon), 0.0, 0.0)]
    if lanes:
        def rank(ln):
            nearest = np.argmin(np.einsum("ij,ij->i", ln.centerline[:, :2], ln.centerline[:, :2]))
            return (not ln.on_route, abs(float(wrap_angle(ln.centerline[nearest, 2]))))
        return float(min(lanes, key=rank).speed_limit)
    on_route = [ln.speed_limit for ln in scene.lanes if ln.on_route]
    return float(max(on_route)) if on_route else float(fallback)


@dataclass
class _Route:
    xy: np.ndarray  # (N, 2)
    s: np.ndarray  # (N,)
    heading: np.ndarray  # (N,) unwrapped


@dataclass
class _Paths:
    u: np.ndarray  # (M,) centreline arc length ahead of the ego's projection
    centre_heading: np.ndarray  # (M,) unwrapped
    centre_xy: np.ndarray  # (M, 2)
    lateral: np.ndarray  # (L, M) signed offset from the centreline
    poses: np.ndarray  # (L, M, 3) x, y, heading (unwrapped)
    length: np.ndarray  # (L, M) own arc length (progress), 0 at the ego

    def at_u(self, values: np.ndarray, uq: np.ndarray, extend_progress: bool = False) -> np.ndarray:
        """values (L, M) at centreline arc lengths uq (...) -> (L, ...), clamped at the ends
        (``extend_progress``: beyond the ends values continue with unit slope, as progress does
        along the straight rays)."""
        i = np.clip(np.searchsorted(self.u, uq, side="right") - 1, 0, len(self.u) - 2)
        uc = np.clip(uq, self.u[0], self.u[-1])
        t = (uc - self.u[i]) / (self.u[i + 1] - self.u[i])
        out = values[:, i] + t * (values[:, i + 1] - values[:, i])
        return out + (uq - uc) if extend_progress else out


@dataclass
class _Obstacles:
    """Q obstacle columns over time k = 0 .. T (row 0 unused by the rollout)."""

    centre: np.ndarray  # (L, T + 1, Q) path progress of the obstacle's reference point
    edge: np.ndarray  # (L, T + 1, Q) path progress of its near edge
    valid: np.ndarray  # (L, T + 1, Q) bool: blocks that path at that time
    speed: np.ndarray  # (T + 1, Q) m/s along the path


def _offset_paths(route: _Route, s0: float, e0: float, psi0: float, v0: float, length_m: float,
                  cfg: PDMClosedConfig) -> _Paths:
    """The L offset paths from the ego pose (method step 1), sampled over u in [0, length_m]."""
    m = max(2, math.ceil(length_m / cfg.path_spacing_m) + 1)
    u = np.linspace(0.0, length_m, m)
    c = poses_at_arclength(route.xy, route.heading, route.s, s0 + u)  # (M, 3)
    c_xy, c_th = c[:, :2], c[:, 2]
    kappa = np.gradient(c_th, u)
    normal = np.stack([-np.sin(c_th), np.cos(c_th)], axis=1)  # (M, 2) left
    blend = max(cfg.blend_min_m, cfg.blend_time_s * v0)
    tau = np.clip(u / blend, 0.0, 1.0)
    h00, h10, h01 = 2 * tau**3 - 3 * tau**2 + 1, tau**3 - 2 * tau**2 + tau, -2 * tau**3 + 3 * tau**2
    dh00, dh10, dh01 = 6 * tau**2 - 6 * tau, 3 * tau**2 - 4 * tau + 1, -6 * tau**2 + 6 * tau  # d/dtau
    stretch0 = max(1.0 - kappa[0] * e0, _MIN_FRENET_STRETCH)  # 1 - kappa l at the ego
    slope0 = math.tan(float(np.clip(psi0, -_MAX_BLEND_HEADING_RAD, _MAX_BLEND_HEADING_RAD))) * stretch0
    d = np.asarray(cfg.lateral_offsets)[:, None]  # (L, 1)
    lateral = h00 * e0 + h10 * blend * slope0 + h01 * d  # (L, M)
    dlateral = (dh00 * e0 + dh10 * blend * slope0 + dh01 * d) / blend
    residual = -(c_xy[0] + e0 * normal[0])  # ego (0, 0) minus the Frenet start point
    xy = c_xy + lateral[..., None] * normal + h00[:, None] * residual  # (L, M, 2)
    heading = c_th + np.arctan2(dlateral, np.maximum(1.0 - kappa * lateral, _MIN_FRENET_STRETCH))
    return _Paths(u=u, centre_heading=c_th, centre_xy=c_xy, lateral=lateral,
                  poses=np.concatenate([xy, heading[..., None]], axis=-1), length=polyline_arclength(xy))


def _object_obstacles(scene: PDMScene, paths: _Paths, corridor_m: float, cfg: PDMClosedConfig):
    """Constant-velocity forecast objects as obstacle columns (centre, edge, valid, speed)."""
    T, L = cfg.steps, len(cfg.lateral_offsets)
    present = [a for a in scene.agents if np.isfinite(a.states[0, 0])]
    st = np.array([a.states[0] for a in present]).reshape(-1, 5)  # (K, 5) at k = 0
    size = np.array([[a.length, a.width] for a in present]).reshape(-1, 2)  # (K, 2)
    static = np.array([a.category == "static" for a in present], dtype=bool)
    vehicle = scene.ego.vehicle  # the ego's box: its clearances below
    near = np.hypot(st[:, 0] - vehicle.rear_axle_to_centre, st[:, 1]) <= cfg.map_radius_m
    boxes = shapely.polygons(box_corners_2d(st[:, 0], st[:, 1], size[:, 0], size[:, 1], st[:, 2]))
    keep = near & ~shapely.intersects(shapely.Polygon(vehicle.footprint(0.0, 0.0, 0.0)), boxes)
    st, size, static = st[keep], size[keep], static[keep]
    if not len(st):
        none = np.zeros((L, T + 1, 0))
        return none, none, none.astype(bool), np.zeros((T + 1, 0))
    vel = np.where(static[:, None], 0.0, st[:, 3:5])  # (K, 2)
    t = np.arange(T + 1)[:, None, None] * cfg.dt_s
    centres = st[None, :, :2] + t * vel[None]  # (T + 1, K, 2)
    # Only centres inside the path's bounding box, grown by the widest possible lateral reach, can
    # block; the others keep u = -1 (behind the ego: never a leader) and are not projected.
    reach = np.abs(paths.lateral).max() + vehicle.width / 2 + np.hypot(*size.max(0)) / 2
    near_path = ((centres >= paths.centre_xy.min(0) - reach) & (centres <= paths.centre_xy.max(0) + reach)).all(-1)
    u, e = np.full((T + 1, len(st)), -1.0), np.zeros((T + 1, len(st)))
    window = max(1, round(_PROJECTION_WINDOW_M / cfg.path_spacing_m))
    u[near_path], e[near_path] = project_onto_polyline(centres[near_path], paths.centre_xy, paths.u, window=window)
    th = np.interp(u, paths.u, paths.centre_heading)
    phi = st[None, :, 2] - th
    half_l, half_w = size[:, 0] / 2, size[:, 1] / 2
    half_across = np.abs(half_l * np.sin(phi)) + np.abs(half_w * np.cos(phi))
    half_along = np.abs(half_l * np.cos(phi)) + np.abs(half_w * np.sin(phi))
    speed = vel[None, :, 0] * np.cos(th) + vel[None, :, 1] * np.sin(th)
    lateral_gap = np.abs(e[None] - paths.at_u(paths.lateral, u))  # (L, T + 1, K)
    valid = (lateral_gap <= vehicle.width / 2 + half_across) & ((u >= 0) & (u <= corridor_m))[None]
    centre = paths.at_u(paths.length, u, extend_progress=True)
    return centre, centre - half_along[None], valid, speed


def _light_obstacles(scene: PDMScene, route: _Route, s0: float, paths: _Paths, corridor_m: float,
                     cfg: PDMClosedConfig):
    """Red-light stop lines (entries of lit lanes the route follows) as obstacle columns."""
    T, L = cfg.steps, len(cfg.lateral_offsets)
    lit = [ln for ln in scene.lanes if ln.light is not None and ln.light in scene.lights]
    u, red = np.zeros(0), np.zeros((T + 1, 0), dtype=bool)  # (J,) entry stations, (T + 1, J) red
    if lit:
        ends = np.array([ln.centerline[[0, -1], :2] for ln in lit])  # (J, 2 = entry / exit, 2)
        entry_dir = np.array([ln.centerline[1, :2] - ln.centerline[0, :2] for ln in lit])
        s_ends, e_ends = project_onto_polyline(ends, route.xy, route.s, extend=False)  # (J, 2)
        route_dir = np.interp(s_ends[:, 0], route.s, route.heading)
        dir_err = wrap_angle(np.arctan2(entry_dir[:, 1], entry_dir[:, 0]) - route_dir)
        follows = ((np.abs(e_ends) <= cfg.light_match_tolerance_m).all(1) & (s_ends[:, 1] > s_ends[:, 0])
                   & (np.abs(dir_err) <= _LIGHT_MAX_HEADING_RAD))
        seqs = [scene.lights[ln.light] for ln, ok in zip(lit, follows, strict=True) if ok]
        ks = np.arange(T + 1) if cfg.lights_at_step else np.zeros(T + 1, dtype=int)
        red = np.array([[seq[min(k, len(seq) - 1)] == "red" for seq in seqs] for k in ks], dtype=bool)
        red = red.reshape(T + 1, len(seqs))
        u = s_ends[follows, 0] - s0
    at = paths.at_u(paths.length, u, extend_progress=True)  # (L, J)
    # The lead test "ahead of the rear axle" is made against `centre`; a stop line only counts
    # ahead of the front bumper, so its reference point is shifted back by the front overhang.
    centre = np.broadcast_to((at - scene.ego.vehicle.front)[:, None, :], (L, T + 1, len(u)))
    edge = np.broadcast_to(at[:, None, :], (L, T + 1, len(u)))
    valid = (red & ((u >= 0) & (u <= corridor_m)))[None].repeat(L, axis=0)
    return centre, edge, valid, np.zeros((T + 1, len(u)))


def _route_end_obstacle(route: _Route, s0: float, paths: _Paths, cfg: PDMClosedConfig):
    """The route's last point as one stopped obstacle column (valid iff ``stop_at_route_end``)."""
    T, L = cfg.steps, len(cfg.lateral_offsets)
    at = paths.at_u(paths.length, np.array([route.s[-1] - s0]), extend_progress=True)  # (L, 1)
    edge = np.broadcast_to(at[:, None, :], (L, T + 1, 1))
    return edge, edge, np.full((L, T + 1, 1), cfg.stop_at_route_end), np.zeros((T + 1, 1))


def rollout_pdm_closed(scene: PDMScene, cfg: PDMClosedConfig = PDMClosedConfig()) -> PDMClosedRollout:
    """All PDM-Closed proposals with their IDM states (method: module docstring)."""
    xy = clean_polyline(scene.route_centerline[:, :2])
    route = _Route(xy=xy, s=polyline_arclength(xy), heading=polyline_headings(xy))
    s0, e0 = (float(v) for v in project_onto_polyline(np.zeros(2), route.xy, route.s))
    psi0 = float(wrap_angle(-np.interp(s0, route.s, route.heading)))
    v0 = max(float(scene.ego.velocity[0]), 0.0)

    table = cfg.proposal_table
    limit = ego_lane_speed_limit(scene, cfg.fallback_speed_limit)
    target = table[:, 0] * limit  # (P,)
    horizon = cfg.steps * cfg.dt_s
    corridor = float(target.max()) * cfg.corridor_time_s
    reach = max(v0, float(target.max())) * horizon + 0.5 * cfg.accel_max * horizon**2
    paths = _offset_paths(route, s0, e0, psi0, v0, max(corridor, reach) + _PATH_MARGIN_M, cfg)

    parts = [_object_obstacles(scene, paths, corridor, cfg), _light_obstacles(scene, route, s0, paths, corridor, cfg),
             _route_end_obstacle(route, s0, paths, cfg)]
    obs = _Obstacles(*(np.concatenate([p[i] for p in parts], axis=-1) for i in range(4)))

    n_speeds = len(cfg.speed_fractions)
    path_of = np.repeat(np.arange(len(cfg.lateral_offsets)), n_speeds)  # (P,)
    P, rows = len(path_of), np.arange(len(path_of))
    valid, centre, edge = obs.valid[path_of], obs.centre[path_of], obs.edge[path_of]  # (P, T + 1, Q)
    x = np.zeros((P, cfg.steps + 1))
    v = np.zeros((P, cfg.steps + 1))
    v[:, 0] = v0
    for k in range(1, cfg.steps + 1):
        x_prev, v_prev = x[:, k - 1], v[:, k - 1]
        ahead = valid[:, k] & (centre[:, k] > x_prev[:, None])  # (P, Q)
        gaps = np.where(ahead, edge[:, k] - (x_prev + scene.ego.vehicle.front)[:, None], np.inf)
        lead = np.argmin(gaps, axis=1)
        gap = gaps[rows, lead]
        v_lead = np.where(np.isfinite(gap), obs.speed[k, lead], 0.0)
        acc = idm_acceleration(v_prev, target, gap, v_lead, cfg)
        x[:, k] = x_prev + cfg.dt_s * v_prev
        v[:, k] = np.maximum(v_prev + cfg.dt_s * acc, 0.0)

    poses = interp_rows(x, paths.length[path_of], paths.poses[path_of])  # (P, T + 1, 3)
    poses[..., 2] = wrap_angle(poses[..., 2])
    return PDMClosedRollout(poses=poses, progress=x, speed=v, speed_fraction=table[:, 0],
                            lateral_offset=table[:, 1], target_speed=target, speed_limit=limit)


def pdm_closed_proposals(scene: PDMScene, cfg: PDMClosedConfig = PDMClosedConfig()) -> np.ndarray:
    """(P, T + 1, 3) PDM-Closed proposal poses (x, y, heading) at ``cfg.dt_s``; row 0 = the ego
    pose (0, 0, 0). Proposal p: ``cfg.proposal_table[p]`` (offset-major). See the module docstring."""
    return rollout_pdm_closed(scene, cfg).poses
