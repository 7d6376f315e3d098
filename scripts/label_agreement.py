"""Per-field agreement of the present-only s_t labels with the old future-path labels and with the world's truth.

    PYTHONPATH=src OMP_NUM_THREADS=1 .venv/bin/python -m tpsdrive.cli generate --out /tmp/w --scenes 10 --seed 3
    PYTHONPATH=src OMP_NUM_THREADS=1 .venv/bin/python scripts/label_agreement.py /tmp/w

For every keyframe of a synthetic dataroot, the rule labeler's s_t (``RuleLabeler.label``: P along
the ego's current lane by the command, the present only) is compared field by field with

- old: the same rules measured along the path the labeler used before (rules version 1): the ego
  origin, the valid GT future poses (each kept once 0.2 m beyond the last kept one), then the
  lanes by the command, then straight on;
- truth, from the simulator's sidecars and scene description:
  * area, crosswalk, signal, lead, vru: the same rules measured along the route the ego really
    drove — its 10 Hz track in ``world_states/<scene>.npz`` (object 0) from t to the end of the
    scene, ego frame at t, continued past the scene's end like P (lanes by the command, then
    straight). Column "= truth, full track": only keyframes whose remaining track covers
    ``path_length_m`` (the horizon the rules look along), no guess. The light states on the map are the
    traffic-light sidecar's. (The simulator does not record which vehicle each IDM followed, so
    'lead' is the rule's lead along the driven route, not the IDM's.)
  * lanes: "N lane(s) per direction" of the scene description (the road's; keyframes on a
    junction's connectors count too, where the lanes across the ego's axis may differ);
  * lighting, weather: the scene description;
  * speed, braking: the ego speed of the world-state sidecar at the keyframe, binned by the rules.
  * command: none (it is an input, the same in all three).

Prints one table row per template field: agreement with old (%), with truth (%) and N of each.
"""

from __future__ import annotations

import argparse
import os
import re
from collections import Counter
from dataclasses import replace

import numpy as np

from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.data.scene.rules import LabelInputs, RuleLabeler, scene_description
from tpsdrive.data.scene.template import SceneStruct, SceneTemplate
from tpsdrive.data.world.writer import VERSION
from tpsdrive.data.world.world_states import load_world_states
from tpsdrive.frames import global_to_ego
from tpsdrive.types import EgoKinematics

OLD_MIN_ADVANCE_M = 0.2  # rules version 1: GT poses closer than this to the last kept one were dropped
ROUTE_FIELDS = ("area", "crosswalk", "signal", "lead", "vru")  # truth along the driven route
DESCRIPTION = re.compile(r"(\d+) lane\(s\) per direction.*; (day|night), (clear|rain)$")


def old_path_poses(trajectory) -> np.ndarray:
    """(K, 3) the ego origin and the valid GT future poses, each >= OLD_MIN_ADVANCE_M beyond the last kept one."""
    kept = [np.zeros(3)]
    for pose in trajectory.poses[trajectory.valid]:
        if np.hypot(*(pose[:2] - kept[-1][:2])) >= OLD_MIN_ADVANCE_M:
            kept.append(np.asarray(pose, dtype=np.float64))
    return np.array(kept)


def driven_track(ws, sample, min_length_m: float) -> tuple[np.ndarray, bool]:
    """(K, 3) the ego's 10 Hz track from t to the scene's end, ego frame at t; whether it is ``min_length_m`` long."""
    step = ws.step_of(sample.timestamp_us)
    xy = global_to_ego(np.column_stack([ws.x[step:, 0], ws.y[step:, 0], np.zeros(len(ws.x) - step)]), sample.ego_pose)
    yaw = sample.ego_pose.inverse().apply_yaw(ws.yaw[step:, 0])
    track = np.column_stack([xy[:, :2], yaw])
    keep = [0] + [i for i in range(1, len(track)) if np.hypot(*(track[i, :2] - track[i - 1, :2])) > 1e-3]
    track = track[keep]
    length = float(np.hypot(*np.diff(track[:, :2], axis=0).T).sum())
    return track, length >= min_length_m


def agreement(dataroot: str, version: str = VERSION) -> tuple[dict[str, Counter], int]:
    """Field key -> Counter(old_agree, old_n, truth_agree, truth_n, full_agree, full_n); and the keyframe count."""
    reader = NuScenesReader(dataroot, version)
    rule = RuleLabeler()
    template = SceneTemplate()
    world_states: dict[str, object] = {}
    counts = {f.key: Counter() for f in template.fields}
    for i in range(len(reader)):
        sample, targets = reader[i]
        scene = reader.nusc.get("scene", sample.scene_token)
        description = scene_description(reader, sample)
        inputs = LabelInputs.at(sample, targets, description)
        new = rule.label(inputs)
        old_path = rule.path_through(old_path_poses(targets.trajectory), inputs.vector_map, inputs.command)
        old = rule.to_struct(rule.measure_along(inputs, old_path), inputs)
        if scene["name"] not in world_states:
            world_states[scene["name"]] = load_world_states(os.path.join(dataroot, version, "world_states", f"{scene['name']}.npz"))
        ws = world_states[scene["name"]]
        truth, full = _truth(rule, inputs, sample, ws, description)
        for fld in template.fields:
            c = counts[fld.key]
            c["old_n"] += 1
            c["old_agree"] += fld.render(new) == fld.render(old)
            value = truth.get(fld.key)
            if value is not None:
                c["truth_n"] += 1
                c["truth_agree"] += fld.render(new) == value
                c["full_n"] += full or fld.key not in ROUTE_FIELDS
                c["full_agree"] += (full or fld.key not in ROUTE_FIELDS) and fld.render(new) == value
    return counts, len(reader)


def _truth(rule: RuleLabeler, inputs: LabelInputs, sample, ws, description: str) -> tuple[dict[str, str], bool]:
    """(template key -> the true value text where the world gives one, whether the driven track covers the horizon)."""
    template = rule.template
    out: dict[str, str] = {}
    m = DESCRIPTION.search(description)
    if m is None:
        raise ValueError(f"scene description {description!r} is not the synthetic world's (expected '... N lane(s) per "
                         f"direction, ...; <lighting>, <weather>')")
    n_lanes, out["lighting"], out["weather"] = int(m.group(1)), m.group(2), m.group(3)
    out["lanes"] = "4+" if n_lanes >= 4 else str(n_lanes)
    speed = float(ws.speed[ws.step_of(sample.timestamp_us), 0])
    by_speed = rule.label(replace(inputs, kinematics=EgoKinematics(np.array([speed, 0.0]), np.zeros(2), 0.0, "world_states")))
    fields = {f.key: f for f in template.fields}
    out["speed"], out["braking"] = fields["speed"].render(by_speed), fields["braking"].render(by_speed)
    track, full = driven_track(ws, sample, rule.config.path_length_m)
    driven: SceneStruct = rule.to_struct(rule.measure_along(inputs, rule.path_through(track, inputs.vector_map, inputs.command)), inputs)
    out.update({key: fields[key].render(driven) for key in ROUTE_FIELDS})
    return out, full


def format_table(counts: dict[str, Counter]) -> str:
    """A Markdown table: field, % agreement with old labels, with truth, with truth on full tracks, N of each."""
    def pct(c: Counter, name: str) -> str:
        return f"{100.0 * c[name + '_agree'] / c[name + '_n']:.1f} %" if c[name + "_n"] else "-"

    lines = ["| field | = old labels | = truth | = truth, full track | N (old / truth / full) |",
             "| --- | --- | --- | --- | --- |"]
    for key, c in counts.items():
        lines.append(f"| {key} | {pct(c, 'old')} | {pct(c, 'truth')} | {pct(c, 'full')} | "
                     f"{c['old_n']} / {c['truth_n']} / {c['full_n']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataroot", help="a synthetic dataroot (tpsdrive generate --out ...)")
    ap.add_argument("--version", default=VERSION)
    args = ap.parse_args(argv)
    counts, n = agreement(args.dataroot, args.version)
    print(f"{n} keyframes of {args.dataroot}")
    print(format_table(counts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
