"""nuPlan's vector maps from their GeoPackage files, cropped around an ego pose into the project's `VectorMap`.

    nuplan_map = NuPlanMap("/data/maps", "us-nv-las-vegas-strip")
    vmap = nuplan_map.crop(ego_pose, radius_m=75.0, traffic_lights=[(lane_connector_id, is_red), ...])

Files (nuplan-devkit `maps_db/gpkg_mapsdb.py`; NAVSIM's download renames the unpacked folder to `maps`):

    <maps_root>/nuplan-maps-v1.0.json                  {location: {"version": "9.15.1915", ...}, ...}
    <maps_root>/<location>/<version>/map.gpkg          one GeoPackage per location

A GeoPackage is an SQLite database (OGC 12-128r18): `gpkg_geometry_columns` names each feature table's geometry
column and spatial reference (`gpkg_spatial_ref_sys`), and a geometry is a small header ('GP', version, flags, srs
id, an optional envelope) followed by standard WKB. sqlite3 and shapely read that directly, so this module does
not depend on GDAL (pyogrio / fiona, ~30 MB of native libraries, for eight tables). Like the devkit, every layer is
brought into the projected system the map's `meta` table names (`projectedCoordSystem`, a UTM zone) with pyproj,
the frame of the NAVSIM / nuPlan ego poses; a layer already in it is used as it is.

Layers (the devkit's `nuplan_map.py` names) and what they become in the VectorMap (ego frame at the pose):

    drivable_area   road_segments, intersections, generic_drivable_areas, carpark_areas   (the devkit's virtual
                    drivable area: the union of these four; each polygon's exterior ring)
    lanes           baseline_paths: the centre line of every lane (lane_fid) and lane connector
                    (lane_connector_fid), headings from consecutive vertices (the last repeats)
    ped_crossing    crosswalks;  walkway: walkways;  stop_line: stop_polygons
    lane_divider    boundaries (nuPlan does not tell lane from road boundaries: road_divider stays empty)
    traffic_lights  the frame's (lane_connector_id, is_red): at the first vertex of that connector's baseline path
                    (where it leaves its stop line), facing the approaching traffic; 'red' or 'green' (NAVSIM keeps
                    red / not red only, as its scenario builder does)

An element is kept whole when it intersects the crop square (side 2 radius, axis-aligned in the ego frame).
A missing file, an unknown location or a missing layer is a one-line DatasetError naming the file.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from ..errors import DatasetError
from ..frames import Pose
from ..types import MapElement, VectorMap

__all__ = ["DRIVABLE_LAYERS", "MAP_VERSION", "GeoPackage", "MapLane", "NuPlanMap", "NuPlanMaps", "gpkg_geometry"]

MAP_VERSION = "nuplan-maps-v1.0"
DRIVABLE_LAYERS = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
# the envelope's size in bytes by the flags' envelope indicator (bits 1-3): none, xy, xyz, xym, xyzm
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


def gpkg_geometry(blob: bytes):
    """A GeoPackage geometry blob -> a shapely geometry (None for an empty one)."""
    if blob is None:
        return None
    blob = bytes(blob)
    if blob[:2] != b"GP":
        raise ValueError(f"not a GeoPackage geometry (starts {blob[:2]!r}, expected b'GP')")
    flags = blob[3]
    envelope = (flags >> 1) & 0b111
    if envelope not in _ENVELOPE_BYTES:
        raise ValueError(f"GeoPackage geometry: envelope indicator {envelope}, expected 0-4")
    if (flags >> 4) & 1:
        return None
    return shapely.from_wkb(blob[8 + _ENVELOPE_BYTES[envelope]:])


@dataclass
class MapLane:
    """A lane or lane connector with its topology (global frame): for the PDM scene of a NAVSIM frame.

    token: 'lane/<fid>' or 'lane_connector/<fid>'; centerline (N, 3) x, y, heading (its baseline path);
    polygon (M, 2) exterior; speed_limit m/s or None; roadblock: the lane group (lanes) or lane-group connector
    (connectors) it belongs to, the ids NAVSIM's route lists; successors: tokens of the lanes traffic enters next.
    """

    token: str
    centerline: np.ndarray
    polygon: np.ndarray
    speed_limit: float | None
    is_connector: bool
    roadblock: str | None
    successors: list[str]


@dataclass
class Layer:
    """One feature table: fids (N,) str, geometries (N,) shapely, columns {name: (N,) values}, in the map's CRS."""

    fids: list[str]
    geometries: np.ndarray
    columns: dict[str, list]


class GeoPackage:
    """The feature tables of one .gpkg file, each read once and brought into `target_crs` (module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: no such GeoPackage")
        try:
            self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
            rows = self._db.execute("SELECT table_name, column_name, srs_id FROM gpkg_geometry_columns").fetchall()
        except sqlite3.DatabaseError as e:
            raise DatasetError(f"{self.path}: not a GeoPackage ({e})") from None
        self._geometry_columns = {t: (c, s) for t, c, s in rows}
        self._cache: dict[tuple, Layer] = {}
        self.target_crs = self._meta().get("projectedCoordSystem")

    def _meta(self) -> dict[str, str]:
        try:
            return {str(k): str(v) for k, v in self._db.execute("SELECT key, value FROM meta").fetchall()}
        except sqlite3.DatabaseError:
            return {}

    def _crs_of(self, srs_id: int) -> str:
        row = self._db.execute("SELECT organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys "
                               "WHERE srs_id = ?", (srs_id,)).fetchone()
        if row is None:
            raise DatasetError(f"{self.path}: spatial reference {srs_id} is not in gpkg_spatial_ref_sys")
        org, code, definition = row
        return f"{org}:{code}" if org and str(org).lower() == "epsg" else str(definition)

    def layer(self, name: str, columns: tuple[str, ...] = ()) -> Layer:
        """A feature table with the named attribute columns (missing columns read as None)."""
        key = (name, tuple(columns))
        if key in self._cache:
            return self._cache[key]
        if name not in self._geometry_columns:
            raise DatasetError(f"{self.path}: no feature layer {name!r} (has {sorted(self._geometry_columns)})")
        geom_col, srs_id = self._geometry_columns[name]
        present = {r[1] for r in self._db.execute(f'PRAGMA table_info("{name}")').fetchall()}
        wanted = [c for c in columns if c in present]
        sql = ", ".join([f'"{c}"' for c in ["fid", geom_col, *wanted]])
        rows = self._db.execute(f'SELECT {sql} FROM "{name}"').fetchall()
        geoms = np.empty(len(rows), dtype=object)
        for i, r in enumerate(rows):
            try:
                geoms[i] = gpkg_geometry(r[1])
            except (ValueError, IndexError, shapely.errors.GEOSException) as e:
                raise DatasetError(f"{self.path}: layer {name!r}, fid {r[0]}: unreadable geometry ({e})") from None
        keep = np.array([g is not None for g in geoms], dtype=bool)
        rows = [r for r, k in zip(rows, keep) if k]
        geoms = self._to_target(geoms[keep], srs_id)
        cols = {c: [r[2 + wanted.index(c)] if c in wanted else None for r in rows] for c in columns}
        layer = Layer([str(r[0]) for r in rows], geoms, cols)
        self._cache[key] = layer
        return layer

    def _to_target(self, geoms: np.ndarray, srs_id: int) -> np.ndarray:
        if srs_id is None or srs_id <= 0 or not len(geoms):
            return geoms
        import pyproj

        source = pyproj.CRS.from_user_input(self._crs_of(srs_id))
        if self.target_crs is None:
            if source.is_geographic:
                raise DatasetError(f"{self.path}: layers in {source.name} (degrees) and no meta.projectedCoordSystem "
                                   "to bring them into metres")
            return geoms
        target = pyproj.CRS.from_user_input(self.target_crs)
        if source == target:
            return geoms
        transformer = pyproj.Transformer.from_crs(source, target, always_xy=True)
        return shapely.transform(geoms, lambda xy: np.stack(transformer.transform(xy[:, 0], xy[:, 1]), axis=1))


class NuPlanMap:
    """One location's nuPlan map (module docstring); layers are read on first use and kept."""

    def __init__(self, maps_root: str | Path, location: str, map_version: str = MAP_VERSION) -> None:
        root = Path(maps_root)
        index = root / f"{map_version}.json"
        try:
            meta = json.loads(index.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{index}: no such nuPlan map index (expected <maps_root>/{map_version}.json)") from None
        except json.JSONDecodeError as e:
            raise DatasetError(f"{index}: not JSON ({e})") from None
        if location not in meta or "version" not in meta[location]:
            raise DatasetError(f"{index}: no map version for location {location!r} (has {sorted(meta)})")
        self.location = location
        self.gpkg = GeoPackage(root / location / str(meta[location]["version"]) / "map.gpkg")
        self._trees: dict[str, shapely.STRtree] = {}
        self._lanes: list[MapLane] | None = None

    def lanes(self) -> list[MapLane]:
        """Every lane and lane connector that has a baseline path and a polygon (read once; the devkit's links:
        baseline_paths.lane_fid -> lanes_polygons, .lane_connector_fid -> lane_connectors and its polygon in
        gen_lane_connectors_scaled_width_polygons; traffic flows exit_lane -> connector -> entry_lane)."""
        if self._lanes is not None:
            return self._lanes
        paths = self.gpkg.layer("baseline_paths", ("lane_fid", "lane_connector_fid"))
        lanes = self.gpkg.layer("lanes_polygons", ("lane_group_fid", "speed_limit_mps"))
        conns = self.gpkg.layer("lane_connectors", ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid",
                                                    "speed_limit_mps"))
        conn_polys = self.gpkg.layer("gen_lane_connectors_scaled_width_polygons", ("lane_connector_fid",))
        lane_row = {f: i for i, f in enumerate(lanes.fids)}
        conn_row = {f: i for i, f in enumerate(conns.fids)}
        conn_poly = {_fid(c): i for i, c in enumerate(conn_polys.columns["lane_connector_fid"]) if _fid(c)}
        after_lane: dict[str, list[str]] = {}
        for i, f in enumerate(conns.fids):
            after_lane.setdefault(_fid(conns.columns["exit_lane_fid"][i]) or "", []).append(f"lane_connector/{f}")
        out = []
        for i, geom in enumerate(paths.geometries):
            xy = np.asarray(geom.coords)[:, :2]
            if len(xy) < 2:
                continue
            line = np.column_stack([xy, _headings(xy)])
            lane, conn = _fid(paths.columns["lane_fid"][i]), _fid(paths.columns["lane_connector_fid"][i])
            if lane is not None and lane in lane_row:
                r = lane_row[lane]
                out.append(MapLane(f"lane/{lane}", line, _exterior(lanes.geometries[r]),
                                   _speed(lanes.columns["speed_limit_mps"][r]), False,
                                   _fid(lanes.columns["lane_group_fid"][r]), after_lane.get(lane, [])))
            elif conn is not None and conn in conn_row and conn in conn_poly:
                r = conn_row[conn]
                entry = _fid(conns.columns["entry_lane_fid"][r])
                out.append(MapLane(f"lane_connector/{conn}", line, _exterior(conn_polys.geometries[conn_poly[conn]]),
                                   _speed(conns.columns["speed_limit_mps"][r]), True,
                                   _fid(conns.columns["lane_group_connector_fid"][r]),
                                   [f"lane/{entry}"] if entry is not None else []))
        self._lanes = out
        self._lane_tree = shapely.STRtree([shapely.Polygon(ln.polygon) for ln in out])
        return out

    def lanes_near(self, xy: np.ndarray, radius_m: float) -> list[MapLane]:
        """The lanes whose polygon meets the disc of radius_m around the global point xy."""
        lanes = self.lanes()
        idx = self._lane_tree.query(shapely.Point(*xy).buffer(radius_m, quad_segs=8), predicate="intersects")
        return [lanes[i] for i in np.sort(idx)]

    def polygons_near(self, names: tuple[str, ...], xy: np.ndarray, radius_m: float) -> list:
        """Shapely polygons of the layers that meet the disc around xy (global frame)."""
        disc = shapely.Point(*xy).buffer(radius_m, quad_segs=8)
        out = []
        for name in names:
            layer, idx = self._query(name, disc)
            out += [part for i in idx for part in shapely.get_parts(layer.geometries[i])]
        return out

    def _query(self, name: str, box, columns: tuple[str, ...] = ()) -> tuple[Layer, np.ndarray]:
        layer = self.gpkg.layer(name, columns)
        if name not in self._trees:
            self._trees[name] = shapely.STRtree(layer.geometries)
        idx = self._trees[name].query(box, predicate="intersects")
        return layer, np.sort(idx)

    def crop(self, pose: Pose, radius_m: float, traffic_lights=()) -> VectorMap:
        """The map around `pose` (ego -> map), in the ego frame (module docstring)."""
        corners = pose.apply(np.array([[-radius_m, -radius_m, 0.0], [radius_m, -radius_m, 0.0],
                                       [radius_m, radius_m, 0.0], [-radius_m, radius_m, 0.0]]))[:, :2]
        box = shapely.Polygon(corners)
        to_ego = pose.inverse()

        def polygons(names: tuple[str, ...]) -> list[MapElement]:
            out = []
            for name in names:
                layer, idx = self._query(name, box)
                for i in idx:
                    for k, part in enumerate(shapely.get_parts(layer.geometries[i])):
                        ring = np.asarray(part.exterior.coords)[:-1, :2]
                        out.append(MapElement(f"{name}/{layer.fids[i]}" + (f"/{k}" if k else ""), to_ego.apply(ring)))
            return out

        def lines(name: str) -> list[MapElement]:
            layer, idx = self._query(name, box)
            return [MapElement(f"{name}/{layer.fids[i]}/{k}" if k else f"{name}/{layer.fids[i]}",
                               to_ego.apply(np.asarray(part.coords)[:, :2]))
                    for i in idx for k, part in enumerate(shapely.get_parts(layer.geometries[i]))]

        lanes = []
        paths, idx = self._query("baseline_paths", box, ("lane_fid", "lane_connector_fid"))
        for i in idx:
            xy = to_ego.apply(np.asarray(paths.geometries[i].coords)[:, :2])
            lanes.append(MapElement(f"baseline_paths/{paths.fids[i]}", np.column_stack([xy, _headings(xy)])))
        lights, states = self._lights(to_ego, radius_m, traffic_lights)
        return VectorMap(drivable_area=polygons(DRIVABLE_LAYERS), lanes=lanes, ped_crossing=polygons(("crosswalks",)),
                         walkway=polygons(("walkways",)), stop_line=polygons(("stop_polygons",)), road_divider=[],
                         lane_divider=lines("boundaries"), traffic_lights=lights, light_states=states)

    def _lights(self, to_ego: Pose, radius_m: float, traffic_lights) -> tuple[np.ndarray, list[str]]:
        if not len(traffic_lights):
            return np.zeros((0, 3)), []
        paths = self.gpkg.layer("baseline_paths", ("lane_fid", "lane_connector_fid"))
        by_connector = {}
        for i, c in enumerate(paths.columns["lane_connector_fid"]):
            if _fid(c) is not None:
                by_connector[_fid(c)] = i
        out, states = [], []
        for connector, is_red in traffic_lights:
            i = by_connector.get(_fid(connector))
            if i is None:
                continue
            xy = to_ego.apply(np.asarray(paths.geometries[i].coords)[:2, :2])
            if np.abs(xy[0]).max() > radius_m:
                continue
            heading = float(np.arctan2(*(xy[1] - xy[0])[::-1]))
            out.append([xy[0, 0], xy[0, 1], float(np.arctan2(np.sin(heading + np.pi), np.cos(heading + np.pi)))])
            states.append("red" if is_red else "green")
        return (np.array(out, dtype=np.float64) if out else np.zeros((0, 3))), states


class NuPlanMaps:
    """The NuPlanMap of each location of one maps root, made on first use and kept."""

    def __init__(self, maps_root: str | Path) -> None:
        self.root = maps_root
        self._maps: dict[str, NuPlanMap] = {}

    def __getitem__(self, location: str) -> NuPlanMap:
        if location not in self._maps:
            self._maps[location] = NuPlanMap(self.root, location)
        return self._maps[location]


def _fid(value) -> str | None:
    """An id column's value as the string of its integer (None for NULL / NaN / empty)."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)) or value == "":
        return None
    return str(int(float(value)))


def _speed(value) -> float | None:
    return float(value) if value is not None and np.isfinite(float(value)) and float(value) > 0 else None


def _exterior(geom) -> np.ndarray:
    part = max(shapely.get_parts(geom), key=lambda g: g.area)
    return np.asarray(part.exterior.coords)[:-1, :2]


def _headings(xy: np.ndarray) -> np.ndarray:
    """(N,) heading of each vertex toward the next (the last repeats the one before)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])
