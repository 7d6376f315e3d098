"""Reader of the nuScenes map-expansion JSON (schema v1.3), for real and synthetic maps alike.

Why not the devkit's ``NuScenesMap``: it accepts only the four real location names
(``constants.NUSCENES_LOCATIONS``) and derives the file path from them, so it cannot open the
maps our synthetic world writes (``maps/expansion/<any-location>.json``). This module reads the
same JSON schema directly, so real nuScenes and synthetic maps go through ONE code path. The
only devkit piece used is ``arcline_path_utils.discretize_lane`` (it works on plain dicts), so
lane centre lines are discretised exactly as the devkit does.

Layers read (all optional except ``node``; a missing layer is empty):

- polygons: ``drivable_area`` (``polygon_tokens``: several polygons per record), ``ped_crossing``,
  ``walkway``, ``stop_line`` (``polygon_token``); polygons keep their holes in shapely, but a
  ``MapElement`` holds only an exterior ring, so holes are dropped in ``crop`` output.
- polylines: ``road_divider``, ``lane_divider`` (``line_token``).
- lanes: ``lane`` + ``lane_connector``, centre lines from ``arcline_path_3[token]``; a lane with no
  arcline entry has no centre line and is skipped.
- ``traffic_light``: position (``pose.tx``, ``pose.ty``) and yaw ``pose.rz``.

All geometry is in the GLOBAL (map) frame, metres. Shapely geometries and one STRtree per layer
are built once at load; ``load_expansion_map`` caches one ``ExpansionMap`` per file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from nuscenes.map_expansion.arcline_path_utils import discretize_lane
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box
from shapely.strtree import STRtree

from ..types import MapElement, VectorMap

POLYGON_LAYERS = ("drivable_area", "ped_crossing", "walkway", "stop_line")
LINE_LAYERS = ("road_divider", "lane_divider")
LANE_LAYERS = ("lane", "lane_connector")
LIGHT_STATES = ("red", "yellow", "green", "unknown")


class MapFormatError(ValueError):
    """The map-expansion JSON is missing a record or field the reader needs (one-line message)."""


@dataclass
class _Layer:
    """Elements of one layer: tokens[i] owns geoms[i] (global frame) and points[i] (crop output)."""

    tokens: list[str]
    geoms: list  # shapely geometries
    points: list[np.ndarray]
    tree: STRtree | None

    @staticmethod
    def build(tokens: list[str], geoms: list, points: list[np.ndarray]) -> "_Layer":
        return _Layer(tokens, geoms, points, STRtree(geoms) if geoms else None)

    def query(self, region) -> np.ndarray:
        """Indices (sorted, i.e. file order) of elements whose geometry intersects ``region``."""
        if self.tree is None:
            return np.zeros(0, dtype=int)
        return np.sort(self.tree.query(region, predicate="intersects"))


class ExpansionMap:
    """One map-expansion file (v1.3 schema), geometry in the global frame.

    path: the JSON file; lane_resolution_m: spacing of discretised lane centre lines (m).
    """

    def __init__(self, path: str, lane_resolution_m: float = 0.5) -> None:
        self.path = str(path)
        self.lane_resolution_m = float(lane_resolution_m)
        try:
            with open(self.path) as f:
                data = json.load(f)
        except json.JSONDecodeError as e:
            raise MapFormatError(f"{self.path}: not valid JSON ({e.msg}, line {e.lineno}); expected a map-expansion v1.3 file") from None
        if not isinstance(data, dict) or "node" not in data:
            raise MapFormatError(f"{self.path}: expected a JSON object with a 'node' list (map-expansion v1.3)")
        self.version = str(data.get("version", ""))
        self.location = os.path.splitext(os.path.basename(self.path))[0]
        self._nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in data["node"]}
        self._polygons = {p["token"]: p for p in data.get("polygon", [])}
        self._lines = {ln["token"]: ln for ln in data.get("line", [])}

        self.layers: dict[str, _Layer] = {}
        # drivable_area: one record may own several polygons; each becomes an element with the record token.
        tokens, geoms, pts = [], [], []
        for rec in data.get("drivable_area", []):
            for ptok in rec.get("polygon_tokens", []):
                poly = self._polygon(ptok, "drivable_area", rec["token"])
                if poly is not None:
                    tokens.append(rec["token"])
                    geoms.append(poly)
                    pts.append(np.asarray(poly.exterior.coords)[:-1, :2])
        self.layers["drivable_area"] = _Layer.build(tokens, geoms, pts)
        for name in ("ped_crossing", "walkway", "stop_line"):
            tokens, geoms, pts = [], [], []
            for rec in data.get(name, []):
                poly = self._polygon(rec["polygon_token"], name, rec["token"])
                if poly is not None:
                    tokens.append(rec["token"])
                    geoms.append(poly)
                    pts.append(np.asarray(poly.exterior.coords)[:-1, :2])
            self.layers[name] = _Layer.build(tokens, geoms, pts)
        for name in LINE_LAYERS:
            tokens, geoms, pts = [], [], []
            for rec in data.get(name, []):
                xy = self._line(rec["line_token"], name, rec["token"])
                if len(xy) >= 2:
                    tokens.append(rec["token"])
                    geoms.append(LineString(xy))
                    pts.append(xy)
            self.layers[name] = _Layer.build(tokens, geoms, pts)
        # Lanes and lane connectors, centre lines (N, 3) x, y, heading from arcline_path_3.
        arclines = data.get("arcline_path_3", {})
        tokens, geoms, pts = [], [], []
        for name in LANE_LAYERS:
            for rec in data.get(name, []):
                paths = arclines.get(rec["token"])
                if not paths:
                    continue
                poses = np.asarray(discretize_lane(paths, self.lane_resolution_m), dtype=np.float64)  # (N, 3)
                if len(poses) < 2:
                    continue
                tokens.append(rec["token"])
                geoms.append(LineString(poses[:, :2]))
                pts.append(poses)
        self.layers["lanes"] = _Layer.build(tokens, geoms, pts)
        # Traffic lights: (x, y, yaw) from the light's pose.
        tokens, geoms, pts = [], [], []
        for rec in data.get("traffic_light", []):
            pose = rec.get("pose")
            if pose is None:
                raise MapFormatError(f"{self.path}: traffic_light {rec.get('token')!r} has no 'pose' {{tx, ty, tz, rx, ry, rz}}")
            xyy = np.array([float(pose["tx"]), float(pose["ty"]), float(pose["rz"])])
            tokens.append(rec["token"])
            geoms.append(Point(xyy[:2]))
            pts.append(xyy)
        self.layers["traffic_light"] = _Layer.build(tokens, geoms, pts)

    # --- construction helpers ---
    def _xy(self, node_tokens: list[str], layer: str, token: str) -> np.ndarray:
        try:
            return np.array([self._nodes[t] for t in node_tokens], dtype=np.float64).reshape(-1, 2)
        except KeyError as e:
            raise MapFormatError(f"{self.path}: {layer} {token!r} references missing node {e.args[0]!r}") from None

    def _polygon(self, polygon_token: str, layer: str, token: str) -> Polygon | None:
        rec = self._polygons.get(polygon_token)
        if rec is None:
            raise MapFormatError(f"{self.path}: {layer} {token!r} references missing polygon {polygon_token!r}")
        shell = self._xy(rec["exterior_node_tokens"], layer, token)
        if len(shell) < 3:
            return None
        holes = [self._xy(h["node_tokens"], layer, token) for h in rec.get("holes", [])]
        poly = Polygon(shell, [h for h in holes if len(h) >= 3])
        if not poly.is_valid:
            fixed = shapely.make_valid(poly)
            polys = [g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, Polygon)]
            if not polys:
                return None
            poly = max(polys, key=lambda g: g.area)
        return poly

    def _line(self, line_token: str, layer: str, token: str) -> np.ndarray:
        rec = self._lines.get(line_token)
        if rec is None:
            raise MapFormatError(f"{self.path}: {layer} {token!r} references missing line {line_token!r}")
        return self._xy(rec["node_tokens"], layer, token)

    # --- queries ---
    @cached_property
    def drivable_union(self):
        """Union of all drivable_area polygons (shapely geometry, global frame, holes kept); built on first use."""
        geoms = self.layers["drivable_area"].geoms
        return shapely.unary_union(geoms) if geoms else MultiPolygon()

    @property
    def lane_centerlines(self) -> dict[str, np.ndarray]:
        """Lane / lane-connector token -> (N, 3) centre line (x, y, heading), global frame."""
        layer = self.layers["lanes"]
        return dict(zip(layer.tokens, layer.points))

    @property
    def traffic_light_tokens(self) -> list[str]:
        """All traffic-light tokens, file order."""
        return list(self.layers["traffic_light"].tokens)

    def crop_light_tokens(self, center_xy, radius: float) -> list[str]:
        """Tokens of the lights ``crop(center_xy, radius)`` returns, in the same order as its ``traffic_lights`` rows."""
        layer = self.layers["traffic_light"]
        return [layer.tokens[i] for i in layer.query(self._region(center_xy, radius))]

    @staticmethod
    def _region(center_xy, radius: float):
        cx, cy = float(center_xy[0]), float(center_xy[1])
        return box(cx - radius, cy - radius, cx + radius, cy + radius)

    def crop(self, center_xy, radius: float, light_states: Mapping[str, str] | None = None) -> VectorMap:
        """The map around ``center_xy`` (global (x, y)), as a VectorMap in the GLOBAL frame.

        The crop region is the axis-aligned square of half-side ``radius`` (m) around the centre.
        Polygons (drivable_area, ped_crossing, walkway, stop_line) are clipped to the square and
        returned as exterior rings (N, 2) (holes dropped); polylines (dividers) and lanes
        ((N, 3) x, y, heading; lanes + lane connectors) that intersect the square are returned
        whole. traffic_lights: (K, 3) (x, y, yaw) of the lights inside the square, in file
        order; light_states[k] = light_states.get(token_k, 'unknown') (tokens via
        ``crop_light_tokens``).
        """
        region = self._region(center_xy, radius)
        out: dict[str, list[MapElement]] = {}
        for name in POLYGON_LAYERS:
            layer = self.layers[name]
            elements = []
            for i in layer.query(region):
                geom = layer.geoms[i]
                if not region.contains(geom):
                    geom = shapely.clip_by_rect(geom, *region.bounds)  # fast rectangle clip (output rings only)
                for part in getattr(geom, "geoms", [geom]):
                    if isinstance(part, Polygon) and not part.is_empty and part.area > 0:
                        elements.append(MapElement(layer.tokens[i], np.asarray(part.exterior.coords)[:-1, :2].copy()))
            out[name] = elements
        for name in (*LINE_LAYERS, "lanes"):
            layer = self.layers[name]
            out[name] = [MapElement(layer.tokens[i], layer.points[i].copy()) for i in layer.query(region)]
        lights_layer = self.layers["traffic_light"]
        idx = lights_layer.query(region)
        lights = np.array([lights_layer.points[i] for i in idx], dtype=np.float64).reshape(-1, 3)
        states = []
        for i in idx:
            state = (light_states or {}).get(lights_layer.tokens[i], "unknown")
            if state not in LIGHT_STATES:
                raise ValueError(f"light state {state!r} for {lights_layer.tokens[i]!r}, expected one of {LIGHT_STATES}")
            states.append(state)
        return VectorMap(traffic_lights=lights, light_states=states, **out)


_CACHE: dict[tuple, ExpansionMap] = {}


def load_expansion_map(path: str, lane_resolution_m: float = 0.5) -> ExpansionMap:
    """The ExpansionMap of ``path``, loaded once per (real path, file mtime/size, resolution) and cached."""
    real = os.path.realpath(path)
    st = os.stat(real)
    key = (real, st.st_mtime_ns, st.st_size, float(lane_resolution_m))
    if key not in _CACHE:
        _CACHE[key] = ExpansionMap(real, lane_resolution_m)
    return _CACHE[key]
