"""nuScenes open-loop planning metrics: L2 and collision rate (CR), docs/metrics.md §1.

Three named protocols, each at 1 s / 2 s / 3 s (steps 2, 4, 6 of 6 waypoints at 0.5 s) and Avg
(arithmetic mean of the three):

- ``stp3``  (ST-P3, "average up to time"): L2@Ns / CR@Ns = mean over steps 1..2N of the per-step
  value. Agents: vehicles (``VEHICLE_CLASSES``) whose instance is visible (visibility > 40 %)
  and pedestrians whatever their visibility; cones and barriers never.
- ``uniad`` (UniAD, "value at time"): the per-step value at step 2N. Agents: ``VEHICLE_CLASSES``,
  no visibility filter.
- ``heading`` (OmniDrive / BEV-Planner style): 0.1 m grid over [-50, 50) m, the ego box rotated
  by the heading of consecutive waypoints, CR@Ns = max over steps 1..2N of the per-step rate,
  L2 as ``stp3``, agents as ``stp3``.

Grid protocols (stp3, uniad): 200 x 200 cells of 0.5 m over [-50, 50) m; the centre of cell
(i, j) is at x = (i + 0.5) * 0.5 - 50 = i * 0.5 - 49.75 (same for y, j). A cell is occupied at a
step when its centre lies inside (boundary included) a selected GT box at that step. The ego
origin footprint F0 is the set of cells whose centres lie inside the axis-aligned ego rectangle
(EGO_LENGTH_M x EGO_WIDTH_M, centre EGO_ORIGIN_TO_BOX_CENTRE_M ahead of the origin): i 97..104,
j 98..101, 32 cells. At a waypoint (x, y) the footprint is {(trunc(i + x / 0.5),
trunc(j + y / 0.5)) : (i, j) in F0}, each index clamped to [0, 199] (the official code's quirk).
A step collides when any footprint cell is occupied.

Heading protocol: the ego yaw at step k is atan2 of the displacement from waypoint k-1 to
waypoint k (waypoint 0 = the origin), and 0 when that displacement is below
HEADING_MIN_DISPLACEMENT_M. The ego box (centre EGO_ORIGIN_TO_BOX_CENTRE_M ahead of the waypoint
along that yaw) and the GT boxes are rasterised by the same centre rule on the 0.1 m grid; a
step collides when some grid cell centre lies inside both the ego box and a selected GT box.
There is no clamp (cells off the grid are never occupied).

Common rules: a step where the GT trajectory's own footprint collides is not counted as a
collision of the prediction but stays in the denominator; CR is in percent; only samples with
all 6 future steps valid (``valid``) are evaluated, and their number is reported as ``n``. The
official UniAD code counts every sample and scores missing steps as L2 = 0 (a known bias); that
is not copied.

Two stages, so the GT-only part can be cached: ``build_occupancy(inputs, protocol)`` (depends
only on the GT boxes) and ``score(inputs, protocol, occupancy)``. Both are vectorised over
samples and steps.

File contract (``tpsdrive eval planning FILE.npz --protocol P --out RESULT.json``), an .npz with
    pred (N, 6, 2) float, gt (N, 6, 2) float          waypoints, current ego frame, metres
    boxes (N, 6, M, 5) float [x, y, length, width, yaw] GT boxes per future step, same frame
    box_valid (N, 6, M) bool; box_class (N, M) int (index into DETECTION_CLASSES)
    box_visible (N, M) bool (False = visibility 0-40 %); valid (N,) bool, optional (all True)
``build_planning_npz`` writes that file from a NuScenesReader.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..constants import (
    DETECTION_CLASSES,
    EGO_LENGTH_M,
    EGO_ORIGIN_TO_BOX_CENTRE_M,
    EGO_WIDTH_M,
    NUSCENES_FUTURE_STEPS,
    VEHICLE_CLASSES,
)
from ..fileio import FileFormatError, atomic_text, read_npz

PROTOCOLS = ("stp3", "uniad", "heading")
HORIZONS = ("1s", "2s", "3s")  # step 2N (1-based) for horizon N s
HORIZON_STEPS = (2, 4, 6)
GRID_HALF_EXTENT_M = 50.0  # both grids cover [-50, 50) m in x and y
GRID_CELL_M = 0.5  # stp3 / uniad
HEADING_GRID_CELL_M = 0.1  # heading protocol
HEADING_MIN_DISPLACEMENT_M = 1.0  # below this step displacement the ego yaw is 0
VISIBLE_MIN_LEVEL = 2  # nuScenes visibility level > 1 (above 40 %) counts as visible

_VEHICLE = np.array([c in VEHICLE_CLASSES for c in DETECTION_CLASSES])
_PEDESTRIAN = np.array([c == "pedestrian" for c in DETECTION_CLASSES])
_BOX_CHUNK_POINTS = 1 << 22  # rasterisation works on at most this many candidate cell centres at a time


class PlanningInputError(ValueError):
    """Bad planning-metric input; the message is one line naming the key and what was expected."""


# --- inputs ---


@dataclass
class PlanningInputs:
    """One planning evaluation's arrays (the .npz contract; shapes in the module docstring)."""

    pred: np.ndarray  # (N, 6, 2)
    gt: np.ndarray  # (N, 6, 2)
    boxes: np.ndarray  # (N, 6, M, 5) [x, y, length, width, yaw]
    box_valid: np.ndarray  # (N, 6, M) bool
    box_class: np.ndarray  # (N, M) int
    box_visible: np.ndarray  # (N, M) bool
    valid: np.ndarray | None = None  # (N,) bool; None = all samples valid
    extra: dict = field(default_factory=dict)  # other arrays of the file (e.g. sample tokens), untouched

    def __post_init__(self) -> None:
        t = NUSCENES_FUTURE_STEPS
        self.pred = _array("pred", self.pred, (None, t, 2), "fiu")
        n = self.pred.shape[0]
        self.gt = _array("gt", self.gt, (n, t, 2), "fiu")
        self.boxes = _array("boxes", self.boxes, (n, t, None, 5), "fiu", finite=False)
        m = self.boxes.shape[2]
        self.box_valid = _array("box_valid", self.box_valid, (n, t, m), "b")
        self.box_class = _array("box_class", self.box_class, (n, m), "iu")
        self.box_visible = _array("box_visible", self.box_visible, (n, m), "b")
        self.valid = np.ones(n, bool) if self.valid is None else _array("valid", self.valid, (n,), "b")
        bad = self.box_valid & ~np.isfinite(self.boxes).all(-1)
        if bad.any():
            s, k, j = np.argwhere(bad)[0]
            raise PlanningInputError(f"boxes holds NaN/inf in a valid box (sample {s}, step {k}, box {j}); expected finite numbers")
        if m and (self.box_class.min() < 0 or self.box_class.max() >= len(DETECTION_CLASSES)):
            raise PlanningInputError(
                f"box_class holds {int(self.box_class.min())}..{int(self.box_class.max())}, expected indices into "
                f"the {len(DETECTION_CLASSES)} DETECTION_CLASSES"
            )
        if not self.valid.any():
            raise PlanningInputError(f"valid is False for all {n} samples; expected at least one sample with all {t} future steps")

    @property
    def n(self) -> int:
        return self.pred.shape[0]

    @staticmethod
    def load(path: str | Path) -> "PlanningInputs":
        """Read and check an .npz of the file contract (PlanningInputError naming the key on bad input)."""
        try:
            arrays = read_npz(path)  # every member read here: a truncated member fails now, naming the file
        except (OSError, FileFormatError) as e:
            raise PlanningInputError(f"{path}: cannot read as .npz ({' '.join(str(e).split())})") from None
        required = ("pred", "gt", "boxes", "box_valid", "box_class", "box_visible")
        missing = [k for k in required if k not in arrays]
        if missing:
            raise PlanningInputError(f"{path}: missing key {missing[0]!r} (expected keys {', '.join(required)}, optional valid)")
        extra = {k: v for k, v in arrays.items() if k not in required + ("valid",)}
        try:
            return PlanningInputs(*(arrays[k] for k in required), valid=arrays.get("valid"), extra=extra)
        except PlanningInputError as e:
            raise PlanningInputError(f"{path}: {e}") from None

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path, pred=self.pred, gt=self.gt, boxes=self.boxes, box_valid=self.box_valid, box_class=self.box_class,
            box_visible=self.box_visible, valid=self.valid, **self.extra,
        )


def _array(name: str, value, shape: tuple, kinds: str, finite: bool = True) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise PlanningInputError(f"{name} has shape {arr.shape}, expected {want}")
    if arr.dtype.kind not in kinds:
        raise PlanningInputError(f"{name} has dtype {arr.dtype}, expected {'bool' if kinds == 'b' else 'int' if kinds == 'iu' else 'float'}")
    if "f" in kinds:
        arr = arr.astype(np.float64, copy=False)
        if finite and not np.isfinite(arr).all():
            raise PlanningInputError(f"{name} holds NaN/inf (first at index {tuple(int(v) for v in np.argwhere(~np.isfinite(arr))[0])}); expected finite numbers")
    return arr


# --- geometry shared by the two rasterisations ---


def _cell_centre(index: np.ndarray, cell_m: float) -> np.ndarray:
    """Metric coordinate of the centre of cell ``index`` on a grid of ``cell_m`` cells over [-50, 50)."""
    return (index + 0.5) * cell_m - GRID_HALF_EXTENT_M


def _inside(px, py, cx, cy, cos, sin, half_l, half_w) -> np.ndarray:
    """Points (px, py) inside the oriented box (centre, heading cos/sin, half sizes), boundary included."""
    dx, dy = px - cx, py - cy
    return (np.abs(dx * cos + dy * sin) <= half_l) & (np.abs(dy * cos - dx * sin) <= half_w)


def _cell_range(lo: np.ndarray, hi: np.ndarray, cell_m: float, size: int) -> tuple[np.ndarray, np.ndarray]:
    """First / last cell index (clipped to the grid) whose centre may lie in [lo, hi] metres."""
    first = np.ceil((lo + GRID_HALF_EXTENT_M) / cell_m - 0.5) - 1  # one cell of slack against rounding
    last = np.floor((hi + GRID_HALF_EXTENT_M) / cell_m - 0.5) + 1
    return np.clip(first, 0, size - 1).astype(np.int64), np.clip(last, -1, size - 1).astype(np.int64)


def _half_extents(half_l, half_w, cos, sin) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (x, y) of the axis-aligned bounding box of oriented boxes."""
    return np.abs(cos) * half_l + np.abs(sin) * half_w, np.abs(sin) * half_l + np.abs(cos) * half_w


def _origin_footprint() -> tuple[np.ndarray, np.ndarray]:
    """F0: cells of the 0.5 m grid whose centres lie inside the axis-aligned ego rectangle at the origin."""
    size = int(round(2 * GRID_HALF_EXTENT_M / GRID_CELL_M))
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    inside = _inside(_cell_centre(i, GRID_CELL_M), _cell_centre(j, GRID_CELL_M), EGO_ORIGIN_TO_BOX_CENTRE_M, 0.0,
                     1.0, 0.0, EGO_LENGTH_M / 2, EGO_WIDTH_M / 2)
    fi, fj = np.nonzero(inside)
    return fi, fj


ORIGIN_FOOTPRINT_I, ORIGIN_FOOTPRINT_J = _origin_footprint()  # (32,) each: i 97..104 x j 98..101


def agent_mask(inputs: PlanningInputs, protocol: str) -> np.ndarray:
    """(N, 6, M) bool: the GT boxes that occupy the grid under ``protocol`` (module docstring)."""
    _check_protocol(protocol)
    vehicle = _VEHICLE[inputs.box_class]  # (N, M)
    if protocol == "uniad":
        keep = vehicle
    else:  # stp3 and heading: visible vehicles, all pedestrians
        keep = (vehicle & inputs.box_visible) | _PEDESTRIAN[inputs.box_class]
    return inputs.box_valid & keep[:, None, :]


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise PlanningInputError(f"protocol {protocol!r} is not one of {', '.join(PROTOCOLS)}")


# --- occupancy (GT only: cacheable) ---


@dataclass(frozen=True)
class GridOccupancy:
    """Occupied cells of the 0.5 m grid at every (sample, step): sorted unique keys
    ``((n * 6 + t) * 200 + i) * 200 + j`` (int32 when they fit, else int64)."""

    n: int
    cells: np.ndarray  # (K,) sorted

    @property
    def size(self) -> int:
        return int(round(2 * GRID_HALF_EXTENT_M / GRID_CELL_M))

    def collides(self, waypoints: np.ndarray) -> np.ndarray:
        """(N, 6, 2) waypoints -> (N, 6) bool: the clamped F0 footprint touches an occupied cell."""
        n, t, _ = waypoints.shape
        g = self.size
        fi = np.trunc(ORIGIN_FOOTPRINT_I + waypoints[..., 0, None] / GRID_CELL_M)  # (N, 6, 32)
        fj = np.trunc(ORIGIN_FOOTPRINT_J + waypoints[..., 1, None] / GRID_CELL_M)
        fi = np.clip(fi, 0, g - 1).astype(self.cells.dtype)
        fj = np.clip(fj, 0, g - 1).astype(self.cells.dtype)
        seg = np.arange(n * t, dtype=self.cells.dtype).reshape(n, t, 1)
        keys = (seg * g + fi) * g + fj
        if len(self.cells) == 0:
            return np.zeros((n, t), bool)
        pos = np.minimum(np.searchsorted(self.cells, keys), len(self.cells) - 1)
        return (self.cells[pos] == keys).any(-1)


@dataclass(frozen=True)
class BoxOccupancy:
    """Selected GT boxes per (sample, step) for the heading protocol, rasterised lazily on the 0.1 m grid."""

    n: int
    boxes: np.ndarray  # (N, 6, M, 5)
    mask: np.ndarray  # (N, 6, M) bool

    def collides(self, waypoints: np.ndarray) -> np.ndarray:
        """(N, 6, 2) waypoints -> (N, 6) bool: a 0.1 m cell centre lies in both the rotated ego box and a GT box."""
        n, t, _ = waypoints.shape
        cell = HEADING_GRID_CELL_M
        size = int(round(2 * GRID_HALF_EXTENT_M / cell))
        yaw = heading_from_waypoints(waypoints)  # (N, 6)
        ec, es = np.cos(yaw), np.sin(yaw)
        ex = waypoints[..., 0] + EGO_ORIGIN_TO_BOX_CENTRE_M * ec
        ey = waypoints[..., 1] + EGO_ORIGIN_TO_BOX_CENTRE_M * es
        ehl, ehw = EGO_LENGTH_M / 2, EGO_WIDTH_M / 2
        b = self.boxes
        radius_ego, radius = math.hypot(ehl, ehw), np.hypot(b[..., 2], b[..., 3]) / 2
        near = self.mask & (np.hypot(b[..., 0] - ex[..., None], b[..., 1] - ey[..., None]) <= radius_ego + radius)
        out = np.zeros((n, t), bool)
        s, k, m = np.nonzero(near)  # candidate (sample, step, box) pairs
        if len(s) == 0:
            return out
        window = int(math.ceil(2 * radius_ego / cell)) + 3  # cells per side covering the ego box's bounding box
        pe = (ex[s, k], ey[s, k], ec[s, k], es[s, k])
        bx, by, bl, bw, byaw = (b[s, k, m, c] for c in range(5))
        bc, bs = np.cos(byaw), np.sin(byaw)
        axe, aye = _half_extents(ehl, ehw, pe[2], pe[3])
        axb, ayb = _half_extents(bl / 2, bw / 2, bc, bs)
        i0, i1 = _cell_range(np.maximum(pe[0] - axe, bx - axb), np.minimum(pe[0] + axe, bx + axb), cell, size)
        j0, j1 = _cell_range(np.maximum(pe[1] - aye, by - ayb), np.minimum(pe[1] + aye, by + ayb), cell, size)
        offsets = np.arange(window)
        hit = np.zeros(len(s), bool)
        chunk = max(1, _BOX_CHUNK_POINTS // (window * window))
        for a in range(0, len(s), chunk):  # chunks bound memory only; each is one vectorised pass
            sl = slice(a, a + chunk)
            ii = i0[sl, None] + offsets  # (P, W)
            jj = j0[sl, None] + offsets
            px = _cell_centre(ii, cell)[:, :, None]  # (P, W, 1)
            py = _cell_centre(jj, cell)[:, None, :]  # (P, 1, W)
            ok = ((ii <= i1[sl, None])[:, :, None] & (jj <= j1[sl, None])[:, None, :])
            col = lambda v: v[sl, None, None]  # noqa: E731
            ok &= _inside(px, py, col(pe[0]), col(pe[1]), col(pe[2]), col(pe[3]), ehl, ehw)
            ok &= _inside(px, py, col(bx), col(by), col(bc), col(bs), col(bl) / 2, col(bw) / 2)
            hit[sl] = ok.any((1, 2))
        np.logical_or.at(out, (s, k), hit)
        return out


def heading_from_waypoints(waypoints: np.ndarray) -> np.ndarray:
    """(N, 6, 2) -> (N, 6) ego yaw: direction from the previous waypoint (origin first), 0 below HEADING_MIN_DISPLACEMENT_M."""
    prev = np.concatenate([np.zeros_like(waypoints[:, :1]), waypoints[:, :-1]], axis=1)
    d = waypoints - prev
    yaw = np.arctan2(d[..., 1], d[..., 0])
    return np.where(np.hypot(d[..., 0], d[..., 1]) >= HEADING_MIN_DISPLACEMENT_M, yaw, 0.0)


def _rasterise(boxes: np.ndarray, mask: np.ndarray) -> GridOccupancy:
    """Centre-rule rasterisation of the selected boxes (N, 6, M, 5) on the 0.5 m grid."""
    n, t, _, _ = boxes.shape
    g = int(round(2 * GRID_HALF_EXTENT_M / GRID_CELL_M))
    dtype = np.int32 if n * t * g * g < np.iinfo(np.int32).max else np.int64
    s, k, m = np.nonzero(mask)
    bx, by, bl, bw, byaw = (boxes[s, k, m, c] for c in range(5))
    bc, bs = np.cos(byaw), np.sin(byaw)
    hl, hw = bl / 2, bw / 2
    ax, ay = _half_extents(hl, hw, bc, bs)
    i0, i1 = _cell_range(bx - ax, bx + ax, GRID_CELL_M, g)
    j0, j1 = _cell_range(by - ay, by + ay, GRID_CELL_M, g)
    ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    seg = (s * t + k).astype(dtype)
    # Group boxes by window size (rounded up to a multiple of 4 cells) so each group is one array pass.
    wi, wj = -(-ni // 4) * 4, -(-nj // 4) * 4
    keys = []
    groups = np.unique(np.stack([wi, wj], 1), axis=0) if len(s) else np.zeros((0, 2), np.int64)
    for gi, gj in groups:
        if gi == 0 or gj == 0:
            continue
        sel = np.flatnonzero((wi == gi) & (wj == gj))
        chunk = max(1, _BOX_CHUNK_POINTS // int(gi * gj))
        di, dj = np.arange(gi), np.arange(gj)
        for a in range(0, len(sel), chunk):  # chunks bound memory only
            q = sel[a:a + chunk]
            ii = i0[q, None] + di  # (B, gi)
            jj = j0[q, None] + dj  # (B, gj)
            col = lambda v: v[q, None, None]  # noqa: E731
            ok = (ii <= i1[q, None])[:, :, None] & (jj <= j1[q, None])[:, None, :]
            ok &= _inside(_cell_centre(ii, GRID_CELL_M)[:, :, None], _cell_centre(jj, GRID_CELL_M)[:, None, :],
                          col(bx), col(by), col(bc), col(bs), col(hl), col(hw))
            b, r, c = np.nonzero(ok)
            keys.append((seg[q[b]] * g + ii[b, r].astype(dtype)) * g + jj[b, c].astype(dtype))
    cells = np.unique(np.concatenate(keys)) if keys else np.zeros(0, dtype)
    return GridOccupancy(n, cells.astype(dtype, copy=False))


def build_occupancy(inputs: PlanningInputs, protocol: str) -> GridOccupancy | BoxOccupancy:
    """The GT occupancy of ``protocol`` (depends only on the GT boxes; build once, score many predictions).

    stp3 / uniad: a GridOccupancy (0.5 m grid, built now); heading: a BoxOccupancy (0.1 m grid,
    rasterised pairwise at scoring). Both answer ``collides(waypoints (N, 6, 2)) -> (N, 6)``.
    """
    mask = agent_mask(inputs, protocol) & inputs.valid[:, None, None]  # unevaluated samples need no occupancy
    if protocol == "heading":
        return BoxOccupancy(inputs.n, inputs.boxes, mask)
    return _rasterise(inputs.boxes, mask)


# --- scoring ---


def score(inputs: PlanningInputs, protocol: str, occupancy: GridOccupancy | BoxOccupancy | None = None) -> dict:
    """L2 (m) and CR (%) at 1 s / 2 s / 3 s and Avg under ``protocol``; the result-JSON dict.

    ``occupancy``: from ``build_occupancy(inputs, protocol)`` (built here when None).
    """
    _check_protocol(protocol)
    if occupancy is None:
        occupancy = build_occupancy(inputs, protocol)
    if occupancy.n != inputs.n:
        raise PlanningInputError(f"occupancy was built for {occupancy.n} samples, the inputs hold {inputs.n}")
    v = inputs.valid
    pred, gt = inputs.pred[v], inputs.gt[v]  # (n, 6, 2)
    l2_step = np.linalg.norm(pred - gt, axis=-1).mean(0)  # (6,)
    hit_pred = occupancy.collides(inputs.pred)[v]  # (n, 6)
    hit_gt = occupancy.collides(inputs.gt)[v]
    cr_step = 100.0 * (hit_pred & ~hit_gt).mean(0)  # (6,): GT-colliding steps stay in the denominator
    upto = np.arange(1, NUSCENES_FUTURE_STEPS + 1)
    if protocol == "uniad":
        l2_h, cr_h = l2_step, cr_step
    else:
        l2_h = np.cumsum(l2_step) / upto  # mean over steps 1..k
        cr_h = np.cumsum(cr_step) / upto if protocol == "stp3" else np.maximum.accumulate(cr_step)
    idx = np.array(HORIZON_STEPS) - 1

    def table(values: np.ndarray) -> dict:
        out = {h: float(values[i]) for h, i in zip(HORIZONS, idx)}
        out["avg"] = float(np.mean(values[idx]))
        return out

    return {
        "protocol": protocol, "n": int(v.sum()), "L2": table(l2_h), "CR": table(cr_h),
        "n_total": inputs.n,
        "note": "only samples with all 6 future steps valid are scored (the official UniAD code counts all "
                "samples with L2 = 0 at missing steps; not copied)",
    }


def evaluate_planning(inputs: PlanningInputs, protocol: str) -> dict:
    """``score`` with a freshly built occupancy."""
    return score(inputs, protocol, build_occupancy(inputs, protocol))


def run_eval_planning(npz_path: str, protocol: str, out_path: str | None) -> int:
    """`tpsdrive eval planning`: score an .npz, print the table, write the JSON; one-line error and 2 on bad input."""
    try:
        _check_protocol(protocol)
        result = evaluate_planning(PlanningInputs.load(npz_path), protocol)
    except PlanningInputError as e:
        print(f"tpsdrive: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(f"protocol {protocol}, n = {result['n']} of {result['n_total']}")
    for name, unit in (("L2", "m"), ("CR", "%")):
        print(f"  {name} ({unit}): " + "  ".join(f"{h} {result[name][h]:.4f}" for h in (*HORIZONS, "avg")))
    if out_path:
        atomic_text(out_path, json.dumps(result, indent=2) + "\n")  # a killed write leaves the previous file
        print(f"wrote {out_path}")
    return 0


# --- building the file from the dataset ---


def build_planning_npz(reader, out_path: str | Path | None, predictions=None) -> PlanningInputs:
    """The planning .npz of every keyframe of ``reader`` (a NuScenesReader, or a NavsimReader: its scenes' future
    frames and no visibility levels, so every box counts as visible), in reader order.

    gt: ``Targets.trajectory`` xy of the first 6 poses; valid: all 6 of them valid (same scene).
    boxes: for future step k (1..6) the GT boxes of keyframe t+k (``Targets.boxes`` of that
    keyframe, moved from its ego frame into the ego frame at t with ``Boxes.transformed``),
    one slot per instance seen in steps 1..6; box_class its class; box_visible True when some
    annotation of the instance in keyframes t..t+6 has visibility level > 1 (the contract has
    one flag per instance). Instances that cannot reach the [-50, 50) m grid at any step are
    left out (they never change a metric).
    predictions: None (pred = gt, the GT-trajectory baseline), an array (len(reader), 6, 2) in
    reader order, or a dict sample token -> (6, 2). Returns the inputs; writes ``out_path``
    (an .npz, with the sample tokens under 'tokens') unless it is None.
    Each keyframe is read once (``reader[i]``; a window of the last 7 is kept).
    """
    t_steps = NUSCENES_FUTURE_STEPS
    n = len(reader)
    cache: dict[int, tuple] = {}

    def item(i: int):
        if i not in cache:
            sample, targets = reader[i]
            cache[i] = (sample.ego_pose, targets.boxes, targets.trajectory)
            for old in [j for j in cache if j < i - t_steps]:
                del cache[old]
        return cache[i]

    tokens = list(reader.sample_tokens)
    per_sample, m_max = [], 0
    gt = np.zeros((n, t_steps, 2))
    valid = np.zeros(n, bool)
    visibility_known = getattr(reader, "has_visibility", True)

    def future(i: int, traj) -> list[tuple]:
        """(ego pose, boxes) of keyframes t+1 .. t+6 while the trajectory is valid: the reader's own future frames
        (NavsimReader: its scene window), else the nuScenes sample chain."""
        out = []
        if hasattr(reader, "future_frames"):
            for k, frame in enumerate(reader.future_frames(i, t_steps)):
                if not traj.valid[k]:
                    break
                out.append(frame)
            return out
        tok = tokens[i]
        for k in range(1, t_steps + 1):
            tok = reader.nusc.get("sample", tok)["next"] if tok else ""
            if not tok or not traj.valid[k - 1]:
                break
            ego_k, boxes_k, _ = item(reader.index_of(tok))
            out.append((ego_k, boxes_k))
        return out

    for i in range(n):
        ego, boxes_t, traj = item(i)
        gt[i] = traj.xy[:t_steps]
        valid[i] = bool(traj.valid[:t_steps].all())
        to_current = ego.inverse()
        slots: dict[str, int] = {}
        rows = []  # (step, slot, x, y, l, w, yaw)
        cls, vis = [], []
        for k, (ego_k, boxes_k) in enumerate(future(i, traj), start=1):
            moved = boxes_k.transformed(to_current.compose(ego_k))  # ego at t+k -> global -> ego at t
            for b in range(len(moved)):
                inst = moved.instance_tokens[b]
                if inst not in slots:
                    slots[inst] = len(slots)
                    cls.append(int(moved.class_index[b]))
                    vis.append(False)
                vis[slots[inst]] |= int(moved.visibility[b]) >= VISIBLE_MIN_LEVEL or not visibility_known
                rows.append((k - 1, slots[inst], *moved.center[b, :2], *moved.size[b, :2], float(moved.yaw[b])))
        for b in range(len(boxes_t)):  # visibility at t also counts for instances seen later
            inst = boxes_t.instance_tokens[b]
            if inst in slots:
                vis[slots[inst]] |= int(boxes_t.visibility[b]) >= VISIBLE_MIN_LEVEL
        rows_a = np.array(rows, dtype=np.float64).reshape(-1, 7)
        # keep instances whose box can touch the grid at some step
        reach = GRID_HALF_EXTENT_M + np.hypot(rows_a[:, 4], rows_a[:, 5]) / 2
        near = (np.abs(rows_a[:, 2]) <= reach) & (np.abs(rows_a[:, 3]) <= reach)
        keep = np.zeros(len(slots), bool)
        keep[rows_a[near, 1].astype(int)] = True
        remap = np.cumsum(keep) - 1
        rows_a = rows_a[keep[rows_a[:, 1].astype(int)]]
        rows_a[:, 1] = remap[rows_a[:, 1].astype(int)]
        per_sample.append((rows_a, np.array(cls, np.int64)[keep], np.array(vis, bool)[keep]))
        m_max = max(m_max, int(keep.sum()))

    boxes = np.zeros((n, t_steps, m_max, 5))
    box_valid = np.zeros((n, t_steps, m_max), bool)
    box_class = np.zeros((n, m_max), np.int64)
    box_visible = np.zeros((n, m_max), bool)
    for i, (rows_a, cls_i, vis_i) in enumerate(per_sample):  # scatter into the padded arrays
        step, slot = rows_a[:, 0].astype(int), rows_a[:, 1].astype(int)
        boxes[i, step, slot] = rows_a[:, 2:]
        box_valid[i, step, slot] = True
        box_class[i, :len(cls_i)] = cls_i
        box_visible[i, :len(vis_i)] = vis_i

    if predictions is None:
        pred = gt.copy()
    elif isinstance(predictions, dict):
        missing = [t for t in tokens if t not in predictions]
        if missing:
            raise PlanningInputError(f"predictions lack sample token {missing[0]!r} ({len(missing)} of {n} missing)")
        pred = np.stack([np.asarray(predictions[t], dtype=np.float64) for t in tokens])
    else:
        pred = np.asarray(predictions, dtype=np.float64)
    inputs = PlanningInputs(pred, gt, boxes, box_valid, box_class, box_visible, valid=valid,
                            extra={"tokens": np.array(tokens)})
    if out_path is not None:
        inputs.save(out_path)
    return inputs
