"""Planar reference paths made of straight and circular-arc segments.

Lanes of the synthetic world are such paths. They convert exactly to the nuScenes map
expansion's `arcline_path_3` records (one arcline per segment), which is why we keep
them analytic instead of as polylines. Frame: the global (map) frame, metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...frames import wrap_angle


@dataclass(frozen=True)
class Segment:
    """A straight (curvature 0) or constant-curvature arc. curvature > 0 turns left."""

    length: float
    curvature: float = 0.0


@dataclass
class Path:
    """A G1-continuous path: a start pose (x, y, yaw) followed by segments."""

    start: tuple[float, float, float]
    segments: list[Segment] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(sum(s.length for s in self.segments))

    def _segment_start_poses(self) -> list[tuple[float, float, float]]:
        poses = [self.start]
        for seg in self.segments:
            poses.append(_advance(poses[-1], seg, seg.length))
        return poses

    @property
    def end(self) -> tuple[float, float, float]:
        return self._segment_start_poses()[-1]

    def sample(self, s: np.ndarray) -> np.ndarray:
        """Poses (..., 3) = (x, y, yaw) at arc lengths ``s`` (clipped to [0, length])."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        out = np.zeros(s.shape + (3,))
        starts = self._segment_start_poses()
        edges = np.cumsum([0.0] + [seg.length for seg in self.segments])
        idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(self.segments) - 1)
        for i, seg in enumerate(self.segments):
            m = idx == i
            if np.any(m):
                out[m] = _advance_array(starts[i], seg, s[m] - edges[i])
        return out

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        edges = np.cumsum([0.0] + [seg.length for seg in self.segments])
        idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(self.segments) - 1)
        return np.array([seg.curvature for seg in self.segments])[idx]

    def polyline(self, step: float = 0.5) -> np.ndarray:
        """(N, 3) poses every ``step`` metres, both ends included."""
        n = max(2, int(np.ceil(self.length / step)) + 1)
        return self.sample(np.linspace(0.0, self.length, n))

    def offset(self, d: float) -> "Path":
        """The parallel path at lateral offset ``d`` (left positive). Arc radii shrink on the inside."""
        x, y, yaw = self.start
        start = (x - d * np.sin(yaw), y + d * np.cos(yaw), yaw)
        segs = []
        for seg in self.segments:
            if seg.curvature == 0.0:
                segs.append(seg)
            else:
                radius = 1.0 / seg.curvature  # signed
                new_radius = radius - d
                if new_radius * radius <= 0:
                    raise ValueError(f"offset {d=} crosses the centre of an arc of radius {radius=}")
                segs.append(Segment(seg.length * new_radius / radius, 1.0 / new_radius))
        return Path(start, segs)

    def reversed(self) -> "Path":
        """The same curve driven the other way."""
        ex, ey, eyaw = self.end
        return Path((ex, ey, float(wrap_angle(eyaw + np.pi))), [Segment(s.length, -s.curvature) for s in reversed(self.segments)])

    def then(self, *segments: Segment) -> "Path":
        return Path(self.start, list(self.segments) + list(segments))

    def to_arclines(self) -> list[dict]:
        """nuScenes map-expansion `arcline_path_3` records, one per segment.

        Each record encodes its segment in the first of three sub-segments: shape 'LSL'
        with lengths [L, 0, 0] for a left arc, 'RSR' for a right arc, and 'LSL' with
        [0, L, 0] for a straight; `radius` is the arc radius (999 for straights).
        """
        records = []
        for pose, seg in zip(self._segment_start_poses(), self.segments):
            end = _advance(pose, seg, seg.length)
            if seg.curvature == 0.0:
                shape, lengths, radius = "LSL", [0.0, seg.length, 0.0], 999.0
            else:
                shape = "LSL" if seg.curvature > 0 else "RSR"
                lengths, radius = [seg.length, 0.0, 0.0], abs(1.0 / seg.curvature)
            records.append(
                {
                    "start_pose": [float(pose[0]), float(pose[1]), float(pose[2])],
                    "end_pose": [float(end[0]), float(end[1]), float(end[2])],
                    "shape": shape,
                    "radius": float(radius),
                    "segment_length": [float(v) for v in lengths],
                }
            )
        return records


def concatenate(paths: list[Path]) -> Path:
    """Join paths end to start (the caller guarantees they connect)."""
    segs: list[Segment] = []
    for p in paths:
        segs.extend(p.segments)
    return Path(paths[0].start, segs)


def _advance(pose: tuple[float, float, float], seg: Segment, ds: float) -> tuple[float, float, float]:
    p = _advance_array(pose, seg, np.array([ds]))[0]
    return (float(p[0]), float(p[1]), float(p[2]))


def _advance_array(pose: tuple[float, float, float], seg: Segment, ds: np.ndarray) -> np.ndarray:
    x, y, yaw = (float(v) for v in pose)
    ds = np.asarray(ds, dtype=np.float64)
    k = float(seg.curvature)
    if k == 0.0:
        px = x + ds * np.cos(yaw)
        py = y + ds * np.sin(yaw)
        pyaw = np.full_like(ds, yaw)
    else:
        pyaw = yaw + k * ds
        px = x + (np.sin(pyaw) - np.sin(yaw)) / k
        py = y - (np.cos(pyaw) - np.cos(yaw)) / k
    return np.stack([px, py, wrap_angle(pyaw)], axis=-1)
