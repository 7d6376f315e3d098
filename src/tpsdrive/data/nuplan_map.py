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

__all__ = ["DRIVABLE_LAYERS", "MAP_VERSION", "GeoPackage", "NuPlanMap", "gpkg_geometry"]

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
        self._cache: dict[str, Layer] = {}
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
        if name in self._cache:
            return self._cache[name]
        if name not in self._geometry_columns:
            raise DatasetError(f"{self.path}: no feature layer {name!r} (has {sorted(self._geometry_columns)})")
        geom_col, srs_id = self._geometry_columns[name]
        present = {r[1] for r in self._db.execute(f'PRAGMA table_info("{name}")').fetchall()}
        wanted = [c for c in columns if c in present]
        sql = ", ".join([f'"{c}"' for c in ["fid", geom_col, *wanted]])
        rows = self._db.execute(f'SELECT {sql} FROM "{name}"').fetchall()
        geoms = np.array([gpkg_geometry(r[1]) for r in rows], dtype=object)
        keep = np.array([g is not None for g in geoms], dtype=bool)
        rows = [r for r, k in zip(rows, keep) if k]
        geoms = self._to_target(geoms[keep], srs_id)
        cols = {c: [r[2 + wanted.index(c)] if c in wanted else None for r in rows] for c in columns}
        layer = Layer([str(r[0]) for r in rows], geoms, cols)
        self._cache[name] = layer
        return layer

    def _to_target(self, geoms: np.ndarray, srs_id: int) -> np.ndarray:
        if self.target_crs is None or srs_id is None or srs_id <= 0 or not len(geoms):
            return geoms
        import pyproj

        source = pyproj.CRS.from_user_input(self._crs_of(srs_id))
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
            if c is not None and not (isinstance(c, float) and np.isnan(c)):
                by_connector[str(int(c))] = i
        out, states = [], []
        for connector, is_red in traffic_lights:
            i = by_connector.get(str(int(connector)))
            if i is None:
                continue
            xy = to_ego.apply(np.asarray(paths.geometries[i].coords)[:2, :2])
            if np.abs(xy[0]).max() > radius_m:
                continue
            heading = float(np.arctan2(*(xy[1] - xy[0])[::-1]))
            out.append([xy[0, 0], xy[0, 1], float(np.arctan2(np.sin(heading + np.pi), np.cos(heading + np.pi)))])
            states.append("red" if is_red else "green")
        return (np.array(out, dtype=np.float64) if out else np.zeros((0, 3))), states


def _headings(xy: np.ndarray) -> np.ndarray:
    """(N,) heading of each vertex toward the next (the last repeats the one before)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])
