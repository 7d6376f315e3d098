"""TPS-Drive's metrics row (issue 5 item 8), and the forecasting persistence baseline, on one split.

    row = evaluate_tpsdrive(TPSDrive.from_pretrained(d), reader, out_dir)   # reader: with the raster BEV
        {"stp3": {"L2", "CR", ...}, "uniad": {...},   nuScenes open-loop L2 / CR of the first 6 poses
         "reward_mean", "reward_terms",               Stage 3's offline reward of the plans (rl/rewards.py)
         "nds", "map",                                future-frame (t+dt) detection, devkit, forecast head
         "nds_frozen_head", "map_frozen_head",        the same with the frozen Stage-0 head (when another is used)
         "pdms", "epdms", "pdm_v1", "pdm_v2",    NAVSIM v1 / v2 on the exported PDM scenes (all 8 poses)
         "head", "n_keyframes", "n_forecast", "runtime_s", "latency_s_per_sample",
         "skipped": {metric: reason}}                 the metrics the data cannot give; their values are None
    persistence_row(planner, reader, out_dir)  -> {"nds", "map", ...}: future codes = current codes
    oracle_row(planner, reader, out_dir)       -> {"nds", "map", ...}: future codes = the tokenizer's codes
                                                  of the TRUE B_{t+dt} (the ceiling of any forecast)

Scored the way `baseline_tables.run_baselines` scores the baselines: `build_planning_npz` on the
reader (GT boxes of t+1..t+6 in the ego frame at t) with the plans' first 6 (x, y) as `pred`,
`evaluate_planning` under "stp3" and "uniad"; `export_scenes` + `references` + `score_scenes`
(v1, v2) on the keyframes with a full 4 s future. Future-frame detection: the boxes a plan
forecasts for t+dt (ego frame at t+dt) are written as the predictions of the keyframe t+dt
with that keyframe's ego pose, and scored with `evaluate_tokens` (devkit, token subset) over
the keyframes that have a forecast.

Skipped, never a crash (the metric's value None, its reason in "skipped"): "stp3" / "uniad" when
no planned keyframe has a full 3 s future; "pdms" / "epdms" (and "pdm_v1" / "pdm_v2") without the
world-state sidecar (``<dataroot>/<version>/world_states/<scene>.npz``: real nuScenes has none) or
without a keyframe with a full 4 s future; "nds" / "map" (and the frozen-head pair) when no planned
keyframe has a keyframe dt later in its scene or those keyframes carry no annotations (a test
split); "reward_mean" when its scene terms are on and the PDM scenes are missing; any other
metric that comes out non-finite. `tpsdrive eval model` writes this row to a JSON file.

`max_samples` scores only the first keyframes of the reader (tests, quick runs); the GT
arrays are built without rendering BEV maps (a shallow copy of the reader without its BEV source).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path

import numpy as np

from ..constants import KEYFRAME_DT_S, NUSCENES_FUTURE_STEPS
from .detection import evaluate_tokens
from .pdm.evaluate import SCORE_NAME, PDMEvalConfig, references, score_scenes
from .pdm.export import export_scenes, missing_world_states
from .planning import PlanningInputs, build_planning_npz, evaluate_planning

__all__ = ["ROW_KEYS", "evaluate_tpsdrive", "oracle_row", "persistence_row"]

# The keys every row has (`tpsdrive eval model`'s output format); a skipped metric's value is None.
ROW_KEYS = ("n_keyframes", "stp3", "uniad", "nds", "map", "pdms", "epdms", "skipped")
# Scalar metrics a row may hold; one that comes out non-finite is reported as skipped.
_SCALAR_METRICS = ("nds", "map", "nds_frozen_head", "map_frozen_head", "pdms", "epdms", "reward_mean")


def gt_reader(reader):
    """The same reader without its BEV source (GT-only reads skip the raster)."""
    r = copy.copy(reader)
    r.bev_source = None
    return r


def _indices(reader, max_samples: int | None) -> list[int]:
    n = len(reader) if max_samples is None else min(len(reader), int(max_samples))
    if n < 1:
        raise ValueError(f"max_samples={max_samples}: nothing to evaluate")
    return list(range(n))


def _batches(reader, indices: list[int], batch_size: int):
    """Yields lists of (Sample, Targets) of `batch_size` consecutive indices."""
    for i in range(0, len(indices), batch_size):
        yield [reader[j] for j in indices[i:i + batch_size]]


def _subset(inputs: PlanningInputs, rows: list[int]) -> PlanningInputs:
    idx = np.asarray(rows)
    return PlanningInputs(inputs.pred[idx], inputs.gt[idx], inputs.boxes[idx], inputs.box_valid[idx],
                          inputs.box_class[idx], inputs.box_visible[idx], valid=inputs.valid[idx])


def _detection(reader, forecasts: dict[str, tuple], poses: dict, out_dir: Path) -> dict:
    """Devkit NDS / mAP of {future token: (ego-frame boxes, scores)}; NaN when no keyframe has a forecast."""
    if not forecasts:
        return {"nds": float("nan"), "map": float("nan"), "n": 0}
    res = evaluate_tokens(reader.nusc, forecasts, poses, out_dir)
    return {"nds": res["nds"], "map": res["map"], "n": len(forecasts), "summary": res}


def _detection_rows(planner, reader, codes_by_future: dict, poses: dict, out_dir: Path, prefix: str = "") -> dict:
    """NDS / mAP of decoded future codes {future token: (L, H', W')} with the forecast head (+ frozen beside it)."""
    import torch

    tokens = list(codes_by_future)
    heads = [("", planner.head)]
    if planner.head is not planner.frozen_head:
        heads.append(("_frozen_head", planner.frozen_head))
    row = {}
    for suffix, head in heads:
        forecasts = {}
        for i in range(0, len(tokens), 16):
            chunk = tokens[i:i + 16]
            codes = torch.from_numpy(np.stack([codes_by_future[t] for t in chunk]))
            forecasts.update(zip(chunk, planner.detect(codes, head=head)))
        det = _detection(reader, forecasts, poses, out_dir / f"{prefix}detection{suffix}")
        row[f"nds{suffix}"], row[f"map{suffix}"] = det["nds"], det["map"]
    row["n_forecast"] = len(tokens)
    return row


def evaluate_tpsdrive(planner, reader, out_dir: str | Path, max_samples: int | None = None, batch_size: int = 8,
                      workers: int = 1, generator=None, pdm_config: PDMEvalConfig | None = None,
                      reward_config=None) -> dict:
    """One metrics row of `planner` (a TPSDrive) on `reader`'s keyframes (module docstring).

    reward_config: the RewardConfig of "reward_mean" (default: RewardConfig()).
    """
    import torch

    from ..rl.rewards import RewardConfig
    from ..rl.scene_rewards import SceneRewards, full_reward

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    indices = _indices(reader, max_samples)
    plans, codes_by_future, poses, gt_traj = {}, {}, {}, {}
    plan_s = 0.0
    for items in _batches(reader, indices, batch_size):
        tp = time.perf_counter()
        outs = planner.plan([s for s, _ in items], generator=generator,
                            future_poses=[t.future_ego_pose for _, t in items])
        plan_s += time.perf_counter() - tp
        for o, (s, t) in zip(outs, items):
            plans[s.token] = o.trajectory
            gt_traj[s.token] = (t.trajectory.poses, t.trajectory.valid)
            if t.future_token is not None:
                codes_by_future[t.future_token] = o.world_codes
                poses[t.future_token] = t.future_ego_pose
    row: dict = {"head": planner.head_kind, "n_keyframes": len(indices)}
    skipped: dict[str, str] = {}
    # planning: L2 / CR (first 6 poses) exactly as the baselines are scored
    gt_rd = gt_reader(reader)
    gt_inputs = build_planning_npz(gt_rd, None)
    tokens = list(reader.sample_tokens)
    pred = np.stack([plans[tokens[i]][:NUSCENES_FUTURE_STEPS, :2] for i in indices])
    inputs = dataclasses.replace(_subset(gt_inputs, indices), pred=np.nan_to_num(pred))
    if inputs.valid.any():
        row["stp3"], row["uniad"] = evaluate_planning(inputs, "stp3"), evaluate_planning(inputs, "uniad")
    else:
        row["stp3"] = row["uniad"] = None
        skipped["stp3"] = skipped["uniad"] = (f"none of the {len(indices)} keyframes has a full 3 s future "
                                              f"({NUSCENES_FUTURE_STEPS} poses in its scene)")
    # PDMS / EPDMS (all 8 poses) on the exported scenes of the planned keyframes
    missing = missing_world_states(reader)
    if missing:
        scenes = None
        pdm_reason = (f"no world-state sidecar {missing[0]} ({len(missing)} of {len(reader._scenes)} scenes lack "
                      "one; the PDM scenes need the agents at 10 Hz, which only the synthetic generator writes)")
    else:
        scenes = [s for s in export_scenes(reader.dataroot, reader.split, version=reader.version, reader=gt_rd)
                  if s.token in plans]
        pdm_reason = None if scenes else f"none of the {len(indices)} keyframes has a full 4 s future (8 poses)"
    # Stage 3's reward of the plans against the GT trajectory (all 8 poses, valid ones for L2; the
    # scene terms from the same PDM scenes when their weights are on)
    rcfg = reward_config or RewardConfig()
    if rcfg.uses_scene() and scenes is None:
        row["reward_mean"], row["reward_terms"] = None, None
        skipped["reward_mean"] = f"its scene terms need the PDM scenes: {pdm_reason}"
    else:
        order = [tokens[i] for i in indices]
        plan_t = torch.from_numpy(np.stack([plans[k] for k in order])).float()[:, None]  # (N, 1, 8, 3)
        total, terms = full_reward(plan_t, torch.from_numpy(np.stack([gt_traj[k][0] for k in order])).float()[:, None],
                                   torch.from_numpy(np.stack([gt_traj[k][1] for k in order]))[:, None], rcfg, order,
                                   SceneRewards(scenes) if rcfg.uses_scene() else None)
        row["reward_mean"] = float(total.mean())
        row["reward_terms"] = {k: float(v.mean()) for k, v in terms.items()}
    if pdm_reason is None:
        refs = references(scenes, pdm_config or PDMEvalConfig(), workers)
        for version, key in (("v1", "pdm_v1"), ("v2", "pdm_v2")):
            res = score_scenes(scenes, plans, version, cfg=pdm_config or PDMEvalConfig(), workers=workers, refs=refs)
            res.pop("per_scene")
            row[key], row[SCORE_NAME[version]] = res, res[SCORE_NAME[version]]
    else:
        for key in ("pdm_v1", "pdm_v2", "pdms", "epdms"):
            row[key] = None
        skipped["pdms"] = skipped["epdms"] = pdm_reason
    # future-frame detection of the forecast
    det_keys = ["nds", "map"] + (["nds_frozen_head", "map_frozen_head"] if planner.head is not planner.frozen_head else [])
    det_reason = None
    if not codes_by_future:
        det_reason = f"none of the {len(indices)} keyframes has a keyframe {reader.delta_keyframes} later in its scene"
    elif not any(reader.nusc.get("sample", t)["anns"] for t in codes_by_future):
        det_reason = (f"the {len(codes_by_future)} future keyframes of split {reader.split!r} carry no annotations "
                      "(a test split?)")
    if det_reason is None:
        row.update(_detection_rows(planner, reader, codes_by_future, poses, out_dir))
    else:
        row.update({k: None for k in det_keys}, n_forecast=len(codes_by_future))
        skipped.update({k: det_reason for k in det_keys})
    for key in _SCALAR_METRICS:
        if key not in skipped and key in row and not np.isfinite(row[key]):
            skipped[key] = f"not finite ({row[key]})"
            row[key] = None
    row["skipped"] = skipped
    row["latency_s_per_sample"] = plan_s / len(indices)
    row["runtime_s"] = time.perf_counter() - t0
    return row


def shift_rows(codes: np.ndarray, rows: int) -> np.ndarray:
    """(..., H', W') token codes of B_t -> the same map moved `rows` rows back (towards the bottom edge): cell
    (r, c) gets the code of (r - rows, c), what a static world looks like after the ego drove `rows` tokens
    forward (row 0 is the front edge). The first `rows` rows, whose source is off the map, keep their own codes."""
    rows = int(rows)
    if rows < 0:
        raise ValueError(f"shift_rows: rows={rows} must be >= 0 (the ego drives forward)")
    out = codes.copy()
    if 0 < rows < codes.shape[-2]:
        out[..., rows:, :] = codes[..., :-rows, :]
    return out


def persistence_row(planner, reader, out_dir: str | Path, max_samples: int | None = None,
                    batch_size: int = 16, oracle: bool = False, compensate: bool = False) -> dict:
    """The forecasting persistence baseline: the codes of B_t stand in for B_{t+dt}; decoded and detected alike.

    oracle: use the codes of the true B_{t+dt} instead (`oracle_row`).
    compensate: ego-motion-compensated persistence: B_t's codes moved back by the rows the ego covers in dt
    at its current forward speed (`shift_rows`, round(max(v_x, 0) * dt / token size); constant velocity from
    the kinematics at t, so a baseline WITH ego status).
    """
    if oracle and compensate:
        raise ValueError("persistence_row: oracle and compensate exclude each other")
    t0 = time.perf_counter()
    index = {tok: i for i, tok in enumerate(reader.sample_tokens)}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    codes_by_future, poses = {}, {}
    for items in _batches(reader, _indices(reader, max_samples), batch_size):
        keep = [(s, t) for s, t in items if t.future_token is not None]
        if not keep:
            continue
        if any(s.bev is None for s, _ in keep):
            raise ValueError("persistence_row needs a reader with a bev_source (TPSDrive.make_reader)")
        bevs = [reader[index[t.future_token]][0].bev for _, t in keep] if oracle else [s.bev for s, _ in keep]
        codes = planner.encode(bevs).numpy()  # (b, L, H', W')
        for (s, t), c in zip(keep, codes):
            if compensate:
                grid = reader.bev_source.grid
                token_m = grid.resolution_m * grid.shape[0] / c.shape[-2]
                dt = reader.delta_keyframes * KEYFRAME_DT_S
                c = shift_rows(c, round(max(float(s.kinematics.velocity[0]), 0.0) * dt / token_m))
            codes_by_future[t.future_token] = c
            poses[t.future_token] = t.future_ego_pose
    prefix = "oracle_" if oracle else "persistence_compensated_" if compensate else "persistence_"
    row = _detection_rows(planner, reader, codes_by_future, poses, out_dir, prefix=prefix)
    row["head"] = planner.head_kind
    row["runtime_s"] = time.perf_counter() - t0
    return row


def oracle_row(planner, reader, out_dir: str | Path, max_samples: int | None = None, batch_size: int = 16) -> dict:
    """The forecast ceiling: the tokenizer's codes of the true B_{t+dt}, decoded and detected as a forecast is."""
    return persistence_row(planner, reader, out_dir, max_samples, batch_size, oracle=True)
