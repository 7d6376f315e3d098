"""One scoring path for every planner: an `Agent` (eval/agent.py) and a reader in, one metrics row out.

    scorer = Scorer(reader, max_samples=None, batch_size=8, workers=1)   # the GT side, built once
    row = scorer.score(agent, out_dir)                                   # TPS-Drive, a baseline, persistence ...
    row = score(agent, reader, out_dir)                                  # the same, for one agent

    row = {"name", "n_keyframes",
           "stp3": {"L2", "CR", ...}, "uniad": {...},   nuScenes open-loop L2 / CR of the first 6 poses
           "pdms", "epdms", "pdm_v1", "pdm_v2",        NAVSIM v1 / v2 on the exported PDM scenes (all 8 poses)
           "nds", "map",                               future-frame (t+dt) detection of the forecast codes
           "nds_frozen_head", "map_frozen_head",       the same with the frozen Stage-0 head (when another is used)
           "n_forecast", "latency_s_per_sample", "runtime_s", **agent.describe(), **extra metrics,
           "skipped": {metric: reason}}                the metrics the agent or the data cannot give: value None

Planning: `build_planning_npz` on the reader (GT boxes of t+1..t+6 in the ego frame at t) with the
plans' first 6 (x, y) as `pred` (NaN read as 0), `evaluate_planning` under "stp3" and "uniad".
PDM: `export_scenes` + `references` + `score_scenes` (v1, v2) on the planned keyframes with a full
4 s future. Detection: the forecast codes of keyframe t are decoded by the agent's
`forecast_decoder` with its head (and with the frozen Stage-0 head beside it, when they differ);
the boxes (ego frame at t+dt) are the predictions of keyframe t+dt, written with that keyframe's ego
pose and scored by the devkit (`evaluate_tokens`, token subset) over the keyframes with a forecast.

Skipped, never a crash: "stp3" / "uniad" when the agent plans no trajectory or no planned keyframe
has a full 3 s future; "pdms" / "epdms" (and "pdm_v1" / "pdm_v2") without a trajectory, without the
map-expansion files (``data.require_maps=false`` data) or without a keyframe with a full 4 s future
(the agents come from the world-state sidecar where the synthetic world has one, else from the 2 Hz
annotations: real nuScenes, `pdm/export.py`); "nds" / "map" (and the frozen-head pair) when the agent
forecasts nothing, no planned keyframe has a keyframe dt later in its scene, or those carry no
annotations (a test split); any scalar metric that comes out non-finite.

Extra columns. `extra` takes row metrics (`RowMetric`: `ScoredPlans` -> (row entries, skipped)),
computed from the plans and the GT the scorer already holds: Stage 3's offline reward is one
(rl/scene_rewards.py `reward_metric`); the experiments that want it pass it, the evaluation does not
depend on it.

The GT side (the planning arrays, the PDM scenes and their references) is built once per scorer and
shared by the agents scored with it; the GT reads skip the BEV raster (`gt_reader`), and so do the
agents that do not read it (`Agent.reads_bev`).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..constants import NUSCENES_FUTURE_STEPS
from .agent import Agent
from .detection import evaluate_tokens
from .pdm.evaluate import SCORE_NAME, PDMEvalConfig, references, score_scenes
from .pdm.metric_cache import build_cache
from .pdm.rules import NAVSIM_TAG, PROFILE_VERSIONS, rules_config
from .pdm.export import export_scenes, missing_maps
from .planning import PlanningInputs, build_planning_npz, evaluate_planning

__all__ = ["ROW_KEYS", "RowMetric", "ScoredPlans", "Scorer", "gt_reader", "score"]

# The keys every row has (`tpsdrive eval model`'s output format); a skipped metric's value is None.
ROW_KEYS = ("n_keyframes", "stp3", "uniad", "nds", "map", "pdms", "epdms", "skipped")
DETECTION_CHUNK = 16  # forecasts decoded per call of the decoder


@dataclass
class ScoredPlans:
    """What an extra row metric reads: the plans of the scored keyframes and their GT (reader order).

    tokens: the N sample tokens. plans: (N, 8, 3) float64 (x, y, heading), ego frame at t.
    gt: (N, 8, 3) float64 GT poses; gt_valid: (N, 8) bool (poses past the scene's end are padding).
    scenes: the PDM scenes of the planned keyframes (None when they cannot be exported, `scenes_reason` says why).
    """

    tokens: list[str]
    plans: np.ndarray
    gt: np.ndarray
    gt_valid: np.ndarray
    scenes: list | None
    scenes_reason: str | None


RowMetric = Callable[[ScoredPlans], tuple[dict, dict]]


def gt_reader(reader):
    """The same reader without its BEV source (GT-only reads skip the raster)."""
    r = copy.copy(reader)
    r.bev_source = None
    return r


def _subset(inputs: PlanningInputs, rows: list[int]) -> PlanningInputs:
    idx = np.asarray(rows)
    return PlanningInputs(inputs.pred[idx], inputs.gt[idx], inputs.boxes[idx], inputs.box_valid[idx],
                          inputs.box_class[idx], inputs.box_visible[idx], valid=inputs.valid[idx])


class Scorer:
    """Scores agents on one reader's keyframes (module docstring).

    reader: a NuScenesReader, or a NavsimReader (PDM scenes from eval/pdm/navsim_export.py with its maps_root; no
        detection metrics); with a BEV source when an agent reads the BEV (TPSDrive.make_reader).
    max_samples: score only the first keyframes (tests, quick runs). batch_size: samples per `plan` call.
    workers: processes of the PDM scoring. pdm_config: the PDM scorer's settings, else those of the rule
    profile `rules` (eval/pdm/rules.py), which also names the scores given (navsim-v1: PDMS only, navsim-v2:
    EPDMS only; the other is skipped with the reason). pdm_cache: a metric-cache directory for the PDM references.
    """

    def __init__(self, reader, max_samples: int | None = None, batch_size: int = 8, workers: int = 1,
                 pdm_config: PDMEvalConfig | None = None, rules: str = "project",
                 pdm_cache: str | Path | None = None) -> None:
        n = len(reader) if max_samples is None else min(len(reader), int(max_samples))
        if n < 1:
            raise ValueError(f"max_samples={max_samples}: nothing to evaluate")
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size} must be >= 1")
        self.reader, self.gt = reader, gt_reader(reader)
        self.indices = list(range(n))
        self.batch_size, self.workers = batch_size, workers
        self.pdm_config = pdm_config or rules_config(rules)
        self.rules, self.pdm_versions = rules, PROFILE_VERSIONS[rules]
        self.pdm_cache = pdm_cache
        self._planning: PlanningInputs | None = None
        self._scenes: tuple[list | None, str | None] | None = None
        self._refs: list[dict] | None = None

    # -- the GT side, built on first use and shared by every agent ------------------------------------

    def planning_inputs(self) -> PlanningInputs:
        """The planning arrays of the scored keyframes (pred = GT until an agent's plans replace it)."""
        if self._planning is None:
            self._planning = _subset(build_planning_npz(self.gt, None), self.indices)
        return self._planning

    def pdm_scenes(self) -> tuple[list | None, str | None]:
        """(the PDM scenes of the scored keyframes, None) or (None, why there are none)."""
        if self._scenes is None and _is_navsim(self.reader):
            self._scenes = self._navsim_scenes()
        if self._scenes is None:
            reader = self.reader
            missing = missing_maps(reader)
            if missing:
                self._scenes = None, (f"no map-expansion file {missing[0]} ({len(missing)} of {len(reader._scenes)} "
                                      "scenes lack one; the PDM scenes need the drivable area and the lanes)")
            elif not any(self.gt.nusc.get("sample", reader.sample_tokens[i])["anns"] for i in self.indices):
                self._scenes = None, ("the scored keyframes carry no annotations (a test split?): the PDM scenes' agents "
                                      "come from them, and a road without agents would score NC / TTC as perfect")
            else:
                wanted = {reader.sample_tokens[i] for i in self.indices}
                scenes = [s for s in export_scenes(reader.dataroot, reader.split, version=reader.version, reader=self.gt)
                          if s.token in wanted]
                self._scenes = (scenes, None) if scenes else (
                    None, f"none of the {len(self.indices)} keyframes has a full 4 s future (8 poses)")
        return self._scenes

    def _navsim_scenes(self) -> tuple[list | None, str | None]:
        from ..data.nuplan_map import NuPlanMaps
        from .pdm.navsim_export import navsim_pdm_scene

        if self.reader.maps_root is None:
            return None, "the NAVSIM reader has no maps_root (nuPlan's maps): the PDM scenes need their lanes"
        maps = NuPlanMaps(self.reader.maps_root)
        return [navsim_pdm_scene(self.gt, i, maps) for i in self.indices], None

    def pdm_references(self) -> list[dict]:
        """The GT-only part of every PDM scene: from the metric cache `pdm_cache` when given (computed and written
        where missing; eval/pdm/metric_cache.py), else computed in memory."""
        if self._refs is None:
            scenes = self.pdm_scenes()[0]
            if self.pdm_cache is None:
                self._refs = references(scenes, self.pdm_config, self.workers)
            else:
                refs, report = build_cache(scenes, self.pdm_cache, self.pdm_config, self.rules, self.workers)
                report.check(f"the PDM scenes of {self.reader.dataroot}")
                self._refs = refs
        return self._refs

    # -- one agent ------------------------------------------------------------------------------------

    def _predict(self, agent: Agent):
        """Run the agent over the scored keyframes: (outputs, targets) in reader order, and the seconds planning."""
        source = self.reader if agent.reads_bev else self.gt
        outputs, targets, plan_s = [], [], 0.0
        for i in range(0, len(self.indices), self.batch_size):
            items = [source[j] for j in self.indices[i:i + self.batch_size]]
            samples, tgts = [s for s, _ in items], [t for _, t in items]
            t0 = time.perf_counter()
            outs = agent.plan(samples, tgts) if agent.requires_targets else agent.plan(samples)
            plan_s += time.perf_counter() - t0
            if len(outs) != len(samples) or any(o.token != s.token for o, s in zip(outs, samples)):
                raise ValueError(f"agent {agent.name!r} returned {len(outs)} outputs for {len(samples)} samples, "
                                 "expected one per sample in their order")
            outputs += outs
            targets += tgts
        return outputs, targets, plan_s

    def score(self, agent: Agent, out_dir: str | Path, name: str | None = None,
              extra: Sequence[RowMetric] = (), plans: dict | None = None) -> dict:
        """The metrics row of `agent` (module docstring); the devkit's detection files go under `out_dir`.
        plans: a dict to receive {sample token: (8, 3) plan} of every scored keyframe (when the agent plans)."""
        t0 = time.perf_counter()
        out_dir = Path(out_dir)
        name = name or agent.name
        outputs, targets, plan_s = self._predict(agent)
        n = len(self.indices)
        row: dict = {"name": name, **agent.describe(), "n_keyframes": n}
        skipped: dict[str, str] = {}
        has_plan = [o.trajectory is not None for o in outputs]
        if any(has_plan) and not all(has_plan):
            raise ValueError(f"agent {agent.name!r} planned {sum(has_plan)} of {n} keyframes; expected all or none")
        if all(has_plan):
            row.update(self._planning_rows(outputs, targets, skipped, extra))
            if plans is not None:
                plans.update({o.token: np.asarray(o.trajectory, dtype=np.float64) for o in outputs})
        else:
            reason = f"{name} plans no trajectory"
            row.update({k: None for k in ("stp3", "uniad", "pdm_v1", "pdm_v2", "pdms", "epdms")})
            skipped.update({k: reason for k in ("stp3", "uniad", "pdms", "epdms")})
        row.update(self._detection_rows(agent, name, outputs, targets, out_dir, skipped))
        for key, value in list(row.items()):
            if key not in skipped and isinstance(value, float) and not np.isfinite(value):
                skipped[key] = f"not finite ({value})"
                row[key] = None
        row["skipped"] = skipped
        row["latency_s_per_sample"] = plan_s / n
        row["runtime_s"] = time.perf_counter() - t0
        return row

    def _planning_rows(self, outputs, targets, skipped: dict, extra: Sequence[RowMetric]) -> dict:
        row: dict = {}
        plans = {o.token: np.asarray(o.trajectory, dtype=np.float64) for o in outputs}
        tokens = [o.token for o in outputs]
        pred = np.stack([plans[t][:NUSCENES_FUTURE_STEPS, :2] for t in tokens])
        inputs = dataclasses.replace(self.planning_inputs(), pred=np.nan_to_num(pred))
        if inputs.valid.any():
            row["stp3"], row["uniad"] = evaluate_planning(inputs, "stp3"), evaluate_planning(inputs, "uniad")
        else:
            row["stp3"] = row["uniad"] = None
            skipped["stp3"] = skipped["uniad"] = (f"none of the {len(tokens)} keyframes has a full 3 s future "
                                                  f"({NUSCENES_FUTURE_STEPS} poses in its scene)")
        scenes, reason = self.pdm_scenes()
        if reason is None:
            for version, key in (("v1", "pdm_v1"), ("v2", "pdm_v2")):
                if version not in self.pdm_versions:
                    row[key] = row[SCORE_NAME[version]] = None
                    skipped[SCORE_NAME[version]] = (f"the {self.rules} rules (navsim {NAVSIM_TAG[self.rules]}) "
                                                    f"define no {SCORE_NAME[version].upper()}")
                    continue
                res = score_scenes(scenes, plans, version, cfg=self.pdm_config, workers=self.workers,
                                   refs=self.pdm_references())
                res.pop("per_scene")
                res["rules"] = self.rules
                row[key], row[SCORE_NAME[version]] = res, res[SCORE_NAME[version]]
        else:
            row.update({k: None for k in ("pdm_v1", "pdm_v2", "pdms", "epdms")})
            skipped["pdms"] = skipped["epdms"] = reason
        if extra:
            scored = ScoredPlans(tokens, np.stack([plans[t] for t in tokens]),
                                 np.stack([np.asarray(t.trajectory.poses, np.float64) for t in targets]),
                                 np.stack([np.asarray(t.trajectory.valid, bool) for t in targets]), scenes, reason)
            for metric in extra:
                values, why = metric(scored)
                row.update(values)
                skipped.update(why)
        return row

    def _detection_rows(self, agent: Agent, name: str, outputs, targets, out_dir: Path, skipped: dict) -> dict:
        import torch

        decoder = agent.forecast_decoder
        heads = [] if decoder is None else [("", decoder.head)] + (
            [("_frozen_head", decoder.frozen_head)] if decoder.head is not decoder.frozen_head else [])
        keys = [f"{m}{suffix}" for suffix, _ in heads for m in ("nds", "map")] or ["nds", "map"]
        codes = {t.future_token: o.world_codes for o, t in zip(outputs, targets)
                 if t.future_token is not None and o.world_codes is not None}
        poses = {t.future_token: t.future_ego_pose for t in targets if t.future_token in codes}
        reason = None
        if decoder is None:
            reason = f"{name} forecasts no world codes"
        elif _is_navsim(self.reader):
            reason = "NAVSIM data: the devkit's detection metrics need nuScenes tables"
        elif not any(t.future_token is not None for t in targets):
            reason = f"none of the {len(outputs)} keyframes has a keyframe {self.reader.delta_keyframes} later in its scene"
        elif not codes:
            reason = f"{name} forecasts no world codes"
        elif not any(self.reader.nusc.get("sample", t)["anns"] for t in codes):
            reason = (f"the {len(codes)} future keyframes of split {self.reader.split!r} carry no annotations "
                      "(a test split?)")
        if reason is not None:
            skipped.update({k: reason for k in keys})
            return {**{k: None for k in keys}, "n_forecast": len(codes)}
        row: dict = {}
        tokens = list(codes)
        for suffix, head in heads:
            forecasts = {}
            for i in range(0, len(tokens), DETECTION_CHUNK):
                chunk = tokens[i:i + DETECTION_CHUNK]
                batch = torch.from_numpy(np.stack([codes[t] for t in chunk]))
                forecasts.update(zip(chunk, decoder.detect(batch, head=head)))
            (out_dir / f"detection{suffix}").mkdir(parents=True, exist_ok=True)
            res = evaluate_tokens(self.reader.nusc, forecasts, poses, out_dir / f"detection{suffix}")
            row[f"nds{suffix}"], row[f"map{suffix}"] = res["nds"], res["map"]
        row["n_forecast"] = len(tokens)
        return row


def _is_navsim(reader) -> bool:
    from ..data.navsim import NavsimReader

    return isinstance(reader, NavsimReader)


def score(agent: Agent, reader, out_dir: str | Path, max_samples: int | None = None, batch_size: int = 8,
          workers: int = 1, pdm_config: PDMEvalConfig | None = None, name: str | None = None,
          extra: Sequence[RowMetric] = (), plans: dict | None = None, rules: str = "project",
          pdm_cache: str | Path | None = None) -> dict:
    """The metrics row of one agent on `reader` (a `Scorer` used once; `plans` as `Scorer.score` takes it)."""
    return Scorer(reader, max_samples, batch_size, workers, pdm_config, rules, pdm_cache).score(agent, out_dir, name,
                                                                                                extra, plans)
