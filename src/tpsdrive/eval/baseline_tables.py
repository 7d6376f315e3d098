"""`tpsdrive eval baselines`: every baseline scored by every planning metric, in the paper's tables.

Baselines (``eval/baselines.py``): constant velocity, constant velocity + yaw rate, the ego-status
MLP (trained on the train split, 8 waypoints so that PDM scoring gets the full 4 s), and the
human (logged expert) trajectory. Each outputs 8 poses at 0.5 s in the ego frame at t; the
headings of the model baselines come from consecutive waypoints (``heading_from_waypoints``:
0 below 1 m of displacement), the human's are logged.

Metrics on the val split: nuScenes L2 / CR under ST-P3 and UniAD (first 6 poses,
``eval/planning.py``), NAVSIM v1 PDMS and v2 EPDMS (all 8 poses, ``eval/pdm``) on the PDM scenes
exported from the same keyframes (those with a full 4 s future). Output in ``out_dir``:
``results.json`` (every number), ``tables.md`` (the three tables, markdown) and ``tables.tex``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ..constants import NAVSIM_FUTURE_STEPS, NUSCENES_FUTURE_STEPS
from ..fileio import atomic_text
from .baselines import EgoStatusMLP, constant_velocity_batch, constant_velocity_yaw_rate_batch, ego_features
from .pdm.evaluate import PDMEvalConfig, references, score_scenes
from .pdm.export import export_scenes
from .planning import build_planning_npz, evaluate_planning, heading_from_waypoints
from .report import pdm_table, planning_table

BASELINES = ("Constant velocity", "Constant velocity + yaw rate", "Ego status MLP", "Human (expert)")


def _read_split(reader) -> dict[str, np.ndarray]:
    """tokens (N,), features (N, 8), velocity (N, 2), yaw_rate (N,), gt (N, 8, 3), valid (N,) of every keyframe."""
    tokens, feats, vel, yaw_rate, gt, valid = [], [], [], [], [], []
    for i in range(len(reader)):
        sample, targets = reader[i]
        traj = targets.trajectory
        tokens.append(sample.token)
        feats.append(ego_features(sample))
        vel.append(sample.kinematics.velocity)
        yaw_rate.append(sample.kinematics.yaw_rate)
        gt.append(np.array(traj.poses[:NAVSIM_FUTURE_STEPS], dtype=np.float64))
        valid.append(bool(traj.valid[:NAVSIM_FUTURE_STEPS].all()))
    return {"tokens": np.array(tokens), "features": np.array(feats), "velocity": np.array(vel),
            "yaw_rate": np.array(yaw_rate), "gt": np.array(gt), "valid": np.array(valid)}


def _with_heading(xy: np.ndarray) -> np.ndarray:
    """(N, 8, 2) waypoints -> (N, 8, 3) poses with headings from consecutive waypoints."""
    return np.concatenate([xy, heading_from_waypoints(xy)[..., None]], axis=-1)


def baseline_plans(train: dict, val: dict, mlp_steps: int = 500, seed: int = 0) -> dict[str, np.ndarray]:
    """name -> (N_val, 8, 3) plans of every baseline."""
    fit = train["valid"]
    if not fit.any():
        raise ValueError("the train split has no keyframe with a full 4 s future to fit the ego-status MLP on")
    mlp = EgoStatusMLP(steps_out=NAVSIM_FUTURE_STEPS)
    mlp.fit(train["features"][fit], train["gt"][fit, :, :2], steps=mlp_steps, seed=seed)
    return {
        BASELINES[0]: _with_heading(constant_velocity_batch(val["velocity"], steps=NAVSIM_FUTURE_STEPS)),
        BASELINES[1]: _with_heading(constant_velocity_yaw_rate_batch(val["velocity"], val["yaw_rate"], steps=NAVSIM_FUTURE_STEPS)),
        BASELINES[2]: _with_heading(mlp.predict(val["features"])),
        BASELINES[3]: val["gt"].copy(),
    }


def run_baselines(make_reader, dataroot: str, out_dir: str | Path, train_split: str, val_split: str,
                  workers: int = 1) -> dict:
    """Score every baseline on ``val_split`` (MLP fitted on ``train_split``); write results and tables.

    make_reader(dataroot, split) -> NuScenesReader. Returns the results dict.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    val_reader = make_reader(dataroot, val_split)
    train, val = _read_split(make_reader(dataroot, train_split)), _read_split(val_reader)
    plans = baseline_plans(train, val)
    scenes = export_scenes(dataroot, val_split)
    refs = references(scenes, PDMEvalConfig(), workers)
    index = {t: i for i, t in enumerate(val["tokens"])}
    t_ref = time.perf_counter()
    results = {"val_split": val_split, "train_split": train_split, "n_val_keyframes": len(val["tokens"]),
               "n_pdm_scenes": len(scenes), "rows": []}
    gt_inputs = build_planning_npz(val_reader, None)
    for name, plan in plans.items():
        inputs = dataclasses.replace(gt_inputs, pred=np.nan_to_num(plan[:, :NUSCENES_FUTURE_STEPS, :2]))
        row = {"name": name, "stp3": evaluate_planning(inputs, "stp3"), "uniad": evaluate_planning(inputs, "uniad")}
        by_token = {s.token: plan[index[s.token]] for s in scenes}
        for v in ("v1", "v2"):
            res = score_scenes(scenes, by_token, v, workers=workers, refs=refs)
            res.pop("per_scene")
            row[v] = res
        results["rows"].append(row)
    results["runtime_s"] = {"total": time.perf_counter() - t0, "pdm_reference": t_ref - t0}
    _write(out_dir, results)
    return results


def tables(results: dict, fmt: str = "markdown") -> str:
    """The planning, PDMS and EPDMS tables of a results dict, with a caption line each (markdown)."""
    rows = results["rows"]
    head = (f"val split `{results['val_split']}`: {results['n_val_keyframes']} keyframes (L2 / CR), "
            f"{results['n_pdm_scenes']} PDM scenes; MLP trained on `{results['train_split']}`")
    parts = [planning_table([{"name": r["name"], "stp3": r["stp3"], "uniad": r["uniad"]} for r in rows], fmt),
             pdm_table([{"name": r["name"], "result": r["v1"]} for r in rows], "v1", fmt),
             pdm_table([{"name": r["name"], "result": r["v2"]} for r in rows], "v2", fmt)]
    if fmt == "markdown":
        titles = ["nuScenes open-loop planning (L2 m, CR %)", "NAVSIM v1 (PDMS, %)", "NAVSIM v2 (EPDMS, %)"]
        return f"{head}\n\n" + "\n".join(f"**{t}**\n\n{p}" for t, p in zip(titles, parts))
    return "\n".join(parts)


def _write(out_dir: Path, results: dict) -> None:
    for name, text in (("results.json", json.dumps(results, indent=1)), ("tables.md", tables(results)),
                       ("tables.tex", tables(results, "latex"))):
        atomic_text(out_dir / name, text)
