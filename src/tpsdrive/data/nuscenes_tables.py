"""The nuScenes tables of a dataroot, parsed and checked before the devkit indexes them (`check_tables`).

    tables = check_tables(dataroot, version)       # the 13 tables; DatasetError (one line) on a missing / bad one
    nusc = make_nuscenes(dataroot, version, tables) # the devkit's NuScenes fed from memory (nothing parsed twice)

The record helpers (`record_field`, `check_finite`, ...) serve the reader (nuscenes.py) too: every bad value
is named with its file, its record and what was expected.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence

import numpy as np

from ..constants import NUSCENES_TABLES
from ..errors import DatasetError
from ..fileio import FileFormatError, read_json

# Numeric record fields the reader checks, with their shapes; quaternions must also have non-zero norm.
_FIELD_SHAPES = {
    "translation": (3,), "rotation": (4,), "size": (3,), "camera_intrinsic": (3, 3), "timestamp": (),
    "utime": (), "vel": (3,), "accel": (3,), "rotation_rate": (3,),
}
_QUATERNION_FIELDS = ("rotation",)


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def read_table(path: str, kind: type, expected: str):
    """A JSON file that must hold a `kind` (list / dict) (fileio.read_json); DatasetError naming the file and
    `expected` otherwise."""
    try:
        data = read_json(path)
    except FileFormatError as e:
        raise DatasetError(one_line(f"{e}; expected {expected}")) from None
    if not isinstance(data, kind):
        raise DatasetError(f"{path}: expected {expected}, got a JSON {type(data).__name__}")
    return data


def short_repr(value, limit: int = 120) -> str:
    text = one_line(repr(value))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def record_label(record, label: str | None) -> str:
    if label is not None:
        return label
    return f"record {record.get('token')!r}" if isinstance(record, dict) else f"record {short_repr(record)}"


def record_field(path: str, record, name: str, label: str | None = None):
    """``record[name]``, or DatasetError naming the file, the record and the missing field."""
    if not isinstance(record, dict) or name not in record:
        raise DatasetError(f"{path}: {record_label(record, label)}: required field {name!r} is missing")
    return record[name]


def check_finite(path: str, record, fields: Iterable[str], label: str | None = None) -> None:
    """Check numeric fields of one record: present, of the shape in ``_FIELD_SHAPES``, finite, quaternions non-zero.

    Raises DatasetError with one line naming ``path`` (the table file), the record (its token, or
    ``label``), the field and the bad value.
    """
    for name in fields:
        value = record_field(path, record, name, label)
        shape = _FIELD_SHAPES[name]
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != shape:
            raise DatasetError(f"{path}: {record_label(record, label)}: field {name!r} = {short_repr(value)}, expected {shape or 'a'} number(s)")
        if not np.all(np.isfinite(arr)):
            raise DatasetError(f"{path}: {record_label(record, label)}: field {name!r} = {short_repr(value)} holds NaN/inf, expected finite numbers")
        if name in _QUATERNION_FIELDS and not np.linalg.norm(arr) > 1e-9:
            raise DatasetError(f"{path}: {record_label(record, label)}: field {name!r} = {short_repr(value)} is a zero-norm quaternion, expected a unit (w, x, y, z)")


def check_finite_table(path: str, records: Sequence, fields: Sequence[str], labels=None) -> None:
    """``check_finite`` over a whole table: one vectorised pass; on any problem, a per-record pass names the first bad record."""
    try:
        ok = True
        for name in fields:
            arr = np.array([r[name] for r in records], dtype=np.float64).reshape((len(records), *_FIELD_SHAPES[name]))
            ok = ok and bool(np.all(np.isfinite(arr)))
            if name in _QUATERNION_FIELDS and len(records):
                ok = ok and bool(np.all(np.linalg.norm(arr, axis=1) > 1e-9))
        if ok:
            return
    except (TypeError, ValueError, KeyError, IndexError):
        pass
    for i, record in enumerate(records):
        check_finite(path, record, fields, None if labels is None else labels(i, record))
    raise DatasetError(f"{path}: malformed {'/'.join(fields)} values (expected numbers of shapes {[_FIELD_SHAPES[f] for f in fields]})")


def check_tables(dataroot: str, version: str) -> dict[str, list]:
    """Parse the 13 nuScenes tables of ``<dataroot>/<version>/``; raise DatasetError on a missing / bad one.

    Also checks the numeric fields of calibrated_sensor, ego_pose and sample_annotation records
    (module docstring). Returns table name -> parsed list (handed to the devkit so nothing is
    parsed twice).
    """
    if not os.path.isdir(dataroot):
        raise DatasetError(f"{dataroot}: dataroot folder not found (expected a nuScenes dataroot)")
    table_root = os.path.join(dataroot, version)
    if not os.path.isdir(table_root):
        raise DatasetError(f"{table_root}: version folder not found (expected <dataroot>/{version}/ holding the 13 nuScenes tables)")
    tables = {}
    for name in NUSCENES_TABLES:
        path = os.path.join(table_root, f"{name}.json")
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: missing nuScenes table (expected a JSON list of {name} records)")
        tables[name] = read_table(path, list, f"a JSON list of {name} records")
    if not tables["map"]:
        raise DatasetError(f"{os.path.join(table_root, 'map.json')}: expected at least one map record (with log_tokens)")

    def path_of(name: str) -> str:
        return os.path.join(table_root, f"{name}.json")

    calibrated = tables["calibrated_sensor"]
    check_finite_table(path_of("calibrated_sensor"), calibrated, ("translation", "rotation"))
    modality = {s.get("token"): s.get("modality") for s in tables["sensor"] if isinstance(s, dict)}
    cameras = [cs for cs in calibrated if modality.get(cs.get("sensor_token")) == "camera"]
    check_finite_table(path_of("calibrated_sensor"), cameras, ("camera_intrinsic",))
    check_finite_table(path_of("ego_pose"), tables["ego_pose"], ("translation", "rotation"))
    check_finite_table(path_of("sample_annotation"), tables["sample_annotation"], ("translation", "size", "rotation"))
    return tables


def make_nuscenes(dataroot: str, version: str, tables: dict[str, list]):
    """A devkit NuScenes over already-parsed tables (the devkit's own loader, fed from memory)."""
    from nuscenes.nuscenes import NuScenes

    class _Preloaded(NuScenes):
        def __load_table__(self, table_name):  # noqa: N802 - devkit hook name (not name-mangled: ends with __)
            if table_name in tables:
                return tables.pop(table_name)
            return super().__load_table__(table_name)

    try:
        return _Preloaded(version=version, dataroot=dataroot, verbose=False)
    except Exception as e:  # the devkit raises bare asserts / KeyErrors on broken links
        raise DatasetError(one_line(f"{os.path.join(dataroot, version)}: the devkit could not index the tables ({type(e).__name__}: {e})")) from None
