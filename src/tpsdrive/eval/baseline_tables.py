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

import json
import time
from pathlib import Path

from ..fileio import atomic_text
from .baselines import BASELINES, ConstantVelocityAgent, EgoStatusMLPAgent, ExpertAgent
from .report import pdm_table, planning_table
from .score import Scorer, gt_reader

__all__ = ["BASELINES", "baseline_agents", "run_baselines", "tables"]


def baseline_agents(train_reader, mlp_steps: int = 500, seed: int = 0) -> list:
    """The baselines as agents, in the tables' order (`BASELINES`); the MLP fitted on `train_reader`."""
    return [ConstantVelocityAgent(), ConstantVelocityAgent(yaw_rate=True),
            EgoStatusMLPAgent.fitted(gt_reader(train_reader), steps=mlp_steps, seed=seed), ExpertAgent()]


def run_baselines(make_reader, dataroot: str, out_dir: str | Path, train_split: str, val_split: str,
                  workers: int = 1) -> dict:
    """Score every baseline on ``val_split`` (MLP fitted on ``train_split``) with the one scoring path
    (eval/score.py, as TPS-Drive is scored); write results and tables.

    make_reader(dataroot, split) -> NuScenesReader. Returns the results dict: "rows" of {"name", "stp3",
    "uniad", "v1", "v2"} (v1 / v2: the PDM results, "pdms" / "epdms" and their sub-scores).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    agents = baseline_agents(make_reader(dataroot, train_split))
    scorer = Scorer(make_reader(dataroot, val_split), workers=workers, batch_size=64)
    scenes, reason = scorer.pdm_scenes()
    if reason is None:
        scorer.pdm_references()
    t_ref = time.perf_counter()
    results = {"val_split": val_split, "train_split": train_split, "n_val_keyframes": len(scorer.indices),
               "n_pdm_scenes": len(scenes or ()), "skipped": {} if reason is None else {"pdms": reason, "epdms": reason},
               "rows": []}
    for agent in agents:
        row = scorer.score(agent, out_dir / "agents" / agent.name.replace(" ", "_"))
        results["rows"].append({"name": row["name"], "stp3": row["stp3"], "uniad": row["uniad"],
                                "v1": row["pdm_v1"], "v2": row["pdm_v2"]})
    results["runtime_s"] = {"total": time.perf_counter() - t0, "pdm_reference": t_ref - t0}
    _write(out_dir, results)
    return results


def tables(results: dict, fmt: str = "markdown") -> str:
    """The planning, PDMS and EPDMS tables of a results dict, with a caption line each (markdown)."""
    rows = results["rows"]
    head = (f"val split `{results['val_split']}`: {results['n_val_keyframes']} keyframes (L2 / CR), "
            f"{results['n_pdm_scenes']} PDM scenes; MLP trained on `{results['train_split']}`")
    skipped = results.get("skipped", {}).get("pdms")
    parts = [planning_table([{"name": r["name"], "stp3": r["stp3"], "uniad": r["uniad"]} for r in rows], fmt)]
    for version in ("v1", "v2"):
        parts.append((f"(skipped: {skipped})\n" if fmt == "markdown" else f"% skipped: {skipped}\n") if skipped else
                     pdm_table([{"name": r["name"], "result": r[version]} for r in rows], version, fmt))
    if fmt == "markdown":
        titles = ["nuScenes open-loop planning (L2 m, CR %)", "NAVSIM v1 (PDMS, %)", "NAVSIM v2 (EPDMS, %)"]
        return f"{head}\n\n" + "\n".join(f"**{t}**\n\n{p}" for t, p in zip(titles, parts))
    return "\n".join(parts)


def _write(out_dir: Path, results: dict) -> None:
    for name, text in (("results.json", json.dumps(results, indent=1)), ("tables.md", tables(results)),
                       ("tables.tex", tables(results, "latex"))):
        atomic_text(out_dir / name, text)
