"""A scene's ~10 Hz world states from its 2 Hz nuScenes annotations and ego poses (real data has no sidecar).

    ws = annotation_world_states(reader, scene)   # a `WorldStates`, as `load_world_states` returns for the
                                                  # synthetic world's sidecar; eval/pdm/export.py reads either

The PDM scenes (NAVSIM-style scoring) need every agent and the ego at 0.1 s; the synthetic generator
writes them (`world_states/<scene>.npz`), real nuScenes annotates objects at the 2 Hz keyframes only.
These are the documented approximations that stand in for it:

- **Time grid.** Each keyframe interval [t_k, t_k+1] is cut into ``STEPS_PER_KEYFRAME`` (5) equal steps,
  so every keyframe lies exactly on step 5 k (the export's keyframe lookup and its 0.5 s human
  trajectory are exact) and a step is 0.1 s to within the keyframe jitter (real nuScenes keyframes
  are 0.5 s ± ~10 ms apart: ±2 ms a step). The grid spans the scene's first to last keyframe.
- **Agents** (objects 1 .., one per annotated instance of a detection class; other categories are
  left out, as the reader leaves them out): box centre (x, y) and yaw linearly interpolated (yaw
  unwrapped) between two consecutive keyframes at which the instance is annotated; present only there
  (an instance annotated at one keyframe alone is present at that step only; a skipped keyframe is a
  gap). Speed: the signed component along the box heading of the segment's displacement / duration
  (the sidecar's speed is along the heading too), the last segment's at the instance's last step, 0
  for an instance seen once. Size (length, width, height) from its first annotation (nuScenes'
  ``size`` is width, length, height). Token: the instance token.
- **Ego** (object 0): the ego poses of every LIDAR_TOP sample_data of the scene (the 20 Hz sweeps
  between keyframes included, when the dataset has them; keyframes only otherwise), x / y / yaw
  linearly interpolated at the grid times, so the keyframe steps are the keyframe ego poses exactly.
  Speed: the signed component along the heading of the central difference of the interpolated
  positions (one-sided at the ends).
"""

from __future__ import annotations

import os

import numpy as np

from ..constants import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M, STEPS_PER_KEYFRAME
from ..errors import DatasetError
from ..frames import Pose, quaternion_yaw
from .world.world_states import WorldStates

LIDAR_CHANNEL = "LIDAR_TOP"


def grid_times_us(keyframe_times_us: np.ndarray) -> np.ndarray:
    """(5 (K - 1) + 1,) int µs: each keyframe interval cut into STEPS_PER_KEYFRAME equal steps."""
    t = np.asarray(keyframe_times_us, dtype=np.int64)
    if len(t) < 2:
        return t.copy()
    frac = np.arange(STEPS_PER_KEYFRAME) / STEPS_PER_KEYFRAME
    inner = t[:-1, None] + np.rint(np.diff(t)[:, None] * frac).astype(np.int64)
    return np.concatenate([inner.ravel(), t[-1:]])


def _ego_track(reader, scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times µs, xy (n, 2), yaw (n,)) of every LIDAR_TOP sample_data's ego pose from the first keyframe's to the last's."""
    nusc = reader.nusc
    where = os.path.join(reader.dataroot, reader.version, "sample_data.json")
    first = nusc.get("sample", scene.sample_tokens[0])["data"][LIDAR_CHANNEL]
    last = nusc.get("sample", scene.sample_tokens[-1])["data"][LIDAR_CHANNEL]
    times, xy, yaw, seen = [], [], [], set()
    token = first
    while True:
        if token in seen:
            raise DatasetError(f"{where}: record {token!r}: the LIDAR_TOP 'next' chain of scene {scene.name} has a cycle")
        seen.add(token)
        try:
            sd = nusc.get("sample_data", token)
            pose = Pose.from_record(nusc.get("ego_pose", sd["ego_pose_token"]))
        except KeyError as e:
            raise DatasetError(f"{where}: the LIDAR_TOP chain of scene {scene.name} names a missing record ({e})") from None
        times.append(int(sd["timestamp"]))
        xy.append(pose.translation[:2])
        yaw.append(pose.yaw)
        if token == last or not sd.get("next"):
            break
        token = sd["next"]
    if token != last:
        raise DatasetError(f"{where}: the LIDAR_TOP chain from scene {scene.name}'s first keyframe ends before its last "
                           f"keyframe's sample_data {last!r}")
    order = np.argsort(times, kind="stable")
    return np.asarray(times, np.int64)[order], np.asarray(xy, np.float64)[order], np.unwrap(np.asarray(yaw)[order])


def _along_heading(dxy: np.ndarray, dt_s: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Signed speed: the displacement per second projected on the heading."""
    return (dxy[..., 0] * np.cos(yaw) + dxy[..., 1] * np.sin(yaw)) / dt_s


def _instances(reader, scene) -> dict[str, dict]:
    """instance token -> {"class", "size" (l, w, h), "k" [keyframe indices], "xy", "yaw"} of the scene's detection-class
    annotations."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    nusc = reader.nusc
    out: dict[str, dict] = {}
    for k, token in enumerate(scene.sample_tokens):
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            w, length, h = (float(v) for v in ann["size"])
            rec = out.setdefault(ann["instance_token"], {"class": name, "size": (length, w, h), "k": [], "xy": [], "yaw": []})
            rec["k"].append(k)
            rec["xy"].append([float(v) for v in ann["translation"][:2]])
            rec["yaw"].append(quaternion_yaw(ann["rotation"]))
    return out


def annotation_world_states(reader, scene) -> WorldStates:
    """`WorldStates` of one reader scene (``reader._scenes[i]``) built from its annotations and ego poses (module
    docstring); ``path`` names the table it came from, for the export's error messages."""
    n_kf = len(scene.sample_tokens)
    times = grid_times_us(scene.timestamps)
    n_t = len(times)

    # the ego: object 0
    t_ego, xy_ego, yaw_ego = _ego_track(reader, scene)
    ex, ey = np.interp(times, t_ego, xy_ego[:, 0]), np.interp(times, t_ego, xy_ego[:, 1])
    eyaw = np.interp(times, t_ego, yaw_ego)
    if n_t > 1:
        ts = times * 1e-6
        dxy = np.stack([np.gradient(ex, ts), np.gradient(ey, ts)], axis=-1)
        espeed = _along_heading(dxy, np.ones(n_t), eyaw)
    else:
        espeed = np.zeros(n_t)

    instances = _instances(reader, scene)
    n_a = 1 + len(instances)
    x, y, yaw, speed = (np.full((n_t, n_a), np.nan) for _ in range(4))
    present = np.zeros((n_t, n_a), dtype=bool)
    x[:, 0], y[:, 0], yaw[:, 0], speed[:, 0], present[:, 0] = ex, ey, eyaw, espeed, True
    size = np.zeros((n_a, 3))
    size[0] = (EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M)
    class_name, instance_token = ["ego"], [""]
    frac = np.arange(STEPS_PER_KEYFRAME) / STEPS_PER_KEYFRAME
    for a, (inst, rec) in enumerate(instances.items(), start=1):
        class_name.append(rec["class"])
        instance_token.append(inst)
        size[a] = rec["size"]
        ks, xy, yw = np.asarray(rec["k"]), np.asarray(rec["xy"]), np.unwrap(np.asarray(rec["yaw"]))
        # segment i: keyframes ks[i] -> ks[i] + 1 when the instance is annotated at both (else None)
        seg = [float(_along_heading(xy[i + 1] - xy[i], (int(scene.timestamps[ks[i] + 1]) - int(scene.timestamps[ks[i]]))
                                    * 1e-6, 0.5 * (yw[i] + yw[i + 1]))) if ks[i + 1] == ks[i] + 1 else None
               for i in range(len(ks) - 1)] + [None]
        for i, k in enumerate(int(v) for v in ks):
            if seg[i] is not None:  # interpolate the segment's 5 steps (its end is the next annotation's own step)
                steps = STEPS_PER_KEYFRAME * k + np.arange(STEPS_PER_KEYFRAME)
                x[steps, a], y[steps, a], yaw[steps, a] = (v0 + frac * (v1 - v0) for v0, v1 in
                                                           ((xy[i, 0], xy[i + 1, 0]), (xy[i, 1], xy[i + 1, 1]),
                                                            (yw[i], yw[i + 1])))
                speed[steps, a], present[steps, a] = seg[i], True
            else:  # the last annotation of a run: its own step, the speed of the segment into it (0 if none)
                step = STEPS_PER_KEYFRAME * k
                x[step, a], y[step, a], yaw[step, a] = xy[i, 0], xy[i, 1], yw[i]
                speed[step, a] = seg[i - 1] if i > 0 and seg[i - 1] is not None else 0.0
                present[step, a] = True
    assert present[:, 0].all() and len(times) == STEPS_PER_KEYFRAME * (n_kf - 1) + 1
    return WorldStates(f"{os.path.join(reader.dataroot, reader.version, 'sample_annotation.json')} (scene {scene.name}, "
                       "agents interpolated from the 2 Hz annotations)", times, x, y, yaw, speed, present, size,
                       np.asarray(class_name), np.asarray(instance_token))
