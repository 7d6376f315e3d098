"""TPS-Drive in the loop: the BEV its run was trained on, rendered from the simulator's current state.

    planner = TPSDrivePlanner("runs/demo/stage2_ego")        # a Stage-2/3 run dir (model/ + run_config.json)
    rollout = run_closed_loop(start, planner, "reactive")

Every 0.5 s (one keyframe) `SimulatedSensing.sample` builds the `Sample` the dataset reader would
have built had the scene been generated with the ego where it now is, from the same parts:

- the vector map: the scene's road written in the map-expansion schema (`write_map_expansion`, what
  `tpsdrive generate` writes) and cropped around the ego by the reader's own `ExpansionMap.crop`
  (radius `data.map_radius_m` of the run), with the lights' states now, into the ego frame;
- the boxes: every object within the generator's annotation range (`CaptureConfig.annotation_range_m`)
  at its simulated pose, its centre at half its height; velocity by the reader's perception rule (the
  backward difference from the previous keyframe, 0 for a new object); visibility levels from the
  generator's camera-rig occlusion test (`raycast.box_visibility`, the rule the generated tables
  were labelled with); no lidar points (the raster does not read them);
- the BEV: the run's BEV source (`make_bev_source` of the run config's `bev`: the raster with its
  perception noise, seeded per keyframe token as the reader seeds it, and, with history, the past
  keyframes' renders of THIS rollout warped by the ego's own motion);
- kinematics and command: the loop's (closedloop/loop.py).

Cameras are not rendered, so a run whose prompt holds images is refused; precomputed and camera BEV
sources are refused too (they need files or images the loop does not make).
"""

from __future__ import annotations

import tempfile
import zlib
from pathlib import Path

import numpy as np

from ..constants import DETECTION_CLASSES
from ..types import Boxes, Sample
from .loop import _NO_CAMERAS, ClosedLoopPlanner, Observation
from .world import STEPS_PER_PLAN_POSE

__all__ = ["SimulatedSensing", "TPSDrivePlanner"]


class SimulatedSensing:
    """The reader's inputs of one rollout (module docstring)."""

    def __init__(self, run_config: dict, scenario, workdir: str | Path) -> None:
        from ..configio import build
        from ..data.bev import TemporalBEVSource
        from ..data.configuration import BEVConfig, DataConfig
        from ..data.datasets import make_bev_source
        from ..data.map_expansion import load_expansion_map
        from ..data.world.capture import CaptureConfig
        from ..data.world.sensors import camera_rig
        from ..data.world.writer import write_map_expansion

        bev = build(BEVConfig, run_config.get("bev", {}))
        if bev.source != "raster":
            raise ValueError(f"closed loop: the run's bev.source={bev.source!r}; the loop renders the raster source only")
        data = build(DataConfig, run_config.get("data", {}))
        self.source = make_bev_source(bev)
        self.temporal = isinstance(self.source, TemporalBEVSource)
        self.radius, self.seed = float(data.map_radius_m), int(data.seed)
        self.scene = scenario.name
        path = Path(workdir) / f"{scenario.name}.json"
        write_map_expansion(scenario, str(path))
        self.emap = load_expansion_map(str(path))
        self.lights = [lt.token for lt in scenario.road.lights]
        capture = CaptureConfig()
        self.range_m, self.rig = capture.annotation_range_m, camera_rig(capture.cameras)
        self.renders: dict[int, tuple[np.ndarray, object]] = {}  # keyframe -> (base render, its ego pose)
        self.previous: dict[int, np.ndarray] = {}  # object id -> its centre (x, y) one keyframe ago

    def boxes(self, world, ego_pose) -> Boxes:
        """The objects near the ego now (global frame, then the ego frame of ego_pose)."""
        from ..data.world.raycast import BoxArrays, box_visibility, visibility_levels

        b = world.boxes()
        keep = np.hypot(b.xy[:, 0] - ego_pose.translation[0], b.xy[:, 1] - ego_pose.translation[1]) <= self.range_m
        ids, xy, yaw = b.ids[keep], b.xy[keep], b.yaw[keep]
        size = np.stack([b.length[keep], b.width[keep], b.height[keep]], 1).reshape(-1, 3)
        centre = np.concatenate([xy, size[:, 2:3] / 2], 1).reshape(-1, 3)
        cls = np.array([DETECTION_CLASSES.index(c) for c in b.cls[keep]], dtype=np.int64)
        dt = STEPS_PER_PLAN_POSE / 10.0
        vel = np.array([(p - self.previous[int(i)]) / dt if int(i) in self.previous else np.zeros(2)
                        for i, p in zip(ids, xy)]).reshape(-1, 2)
        self.previous = {int(i): p.copy() for i, p in zip(ids, xy)}
        vis = (visibility_levels(box_visibility(self.rig, ego_pose, BoxArrays(centre, size, yaw, cls)))
               if len(ids) else np.zeros(0, np.int64))
        boxes = Boxes(center=centre, size=size, yaw=yaw.astype(np.float64), velocity=vel, class_index=cls,
                      visibility=np.asarray(vis, np.int64), num_lidar_pts=np.zeros(len(ids), np.int64),
                      instance_tokens=[f"{self.scene}/agent/{int(i)}" for i in ids], attributes=[""] * len(ids))
        return boxes.transformed(ego_pose.inverse())

    def sample(self, obs: Observation, world) -> Sample:
        ego_pose = obs.ego.pose
        token = f"{obs.scene}-{obs.step:04d}"
        rng = np.random.default_rng([self.seed, zlib.crc32(token.encode("utf-8"))])  # the reader's per-keyframe seed
        states = {tok: world.light_state(tok) for tok in self.lights}
        vmap = self.emap.crop(ego_pose.translation[:2], self.radius, states).transformed(ego_pose.inverse())
        boxes = self.boxes(world, ego_pose)
        k = obs.step // STEPS_PER_PLAN_POSE
        if self.temporal:
            base = np.asarray(self.source.base.render(vmap, boxes, rng), dtype=np.float32)
            past = [(self.renders[k - h][0], ego_pose.inverse().compose(self.renders[k - h][1]))
                    if k - h in self.renders else None for h in self.source.offsets_keyframes]
            bev = self.source.stack(base, past)
            self.renders[k] = (base, ego_pose)
            for old in [j for j in self.renders if j < k - max(self.source.offsets_keyframes)]:
                del self.renders[old]
        else:
            bev = np.asarray(self.source.render(vmap, boxes, rng), dtype=np.float32)
        return Sample(token=token, scene_token=obs.scene, timestamp_us=int(obs.step * 100_000), cameras=_NO_CAMERAS,
                      bev=bev, command=obs.command, kinematics=obs.kinematics, ego_pose=ego_pose)


class TPSDrivePlanner(ClosedLoopPlanner):
    """A trained TPS-Drive (`vlm.inference.TPSDrive`) planning from `SimulatedSensing`'s samples."""

    requires_world = True  # for its sensors: the simulator's state is what the raster is drawn from

    def __init__(self, checkpoint: str | Path) -> None:
        from ..vlm.inference import TPSDrive

        self.tps = TPSDrive.from_pretrained(checkpoint)
        if self.tps.builder.config.cameras:
            raise ValueError(f"closed loop: {checkpoint} reads cameras {self.tps.builder.config.cameras} in its prompt; "
                             "the loop renders no images")
        ego = bool(self.tps.model.config.prompt.ego_status)
        self.name = "TPS-Drive*" if ego else "TPS-Drive"
        self._workdir = tempfile.mkdtemp(prefix="tpsdrive-closed-loop-")
        self.sensing: SimulatedSensing | None = None

    def reset(self, scene: str) -> None:
        self.sensing = None

    def plan(self, obs: Observation) -> np.ndarray:
        if self.sensing is None or self.sensing.scene != obs.scene:
            self.sensing = SimulatedSensing(self.tps.run_config, obs.world.scenario, self._workdir)
        sample = self.sensing.sample(obs, obs.world)
        out = self.tps.plan([sample])[0]
        return np.asarray(out.trajectory, np.float64)
