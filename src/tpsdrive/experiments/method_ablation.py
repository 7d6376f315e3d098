"""The paper's Table 4: what each component adds, end to end (issue 6 item 4).

    tpsdrive experiment ablation --config configs/demo.yaml --out DIR [--seeds 0 1 2]

Rows (the paper's variant without ego status; same data and budget for every row):

    recon_only             primary codebook trained on reconstruction only -> Stage 2 SFT
    task_guided            primary codebook with the frozen CenterPoint head's losses -> SFT
    task_guided_residual   + the L - 1 residual codebooks (primary frozen) -> SFT
    reward_refined         task_guided_residual's SFT model + Stage 3 (GRPO)

and, with `--scene-terms collision=W drivable=W [pdm=W]`, an extra row (the issue's optional one):

    reward_refined_scene_terms   the same Stage 3 from the same SFT model, its reward with those
                                 scene terms on (rl/scene_rewards.py); scored like every row, its
                                 "reward" column with the default reward of the other rows

Checkpoints are shared where rows share them: per seed one Stage-0 head, one task-guided
primary (rows 2-4), one residual tokenizer and its SFT (rows 3-4). A primary-phase tokenizer
has one trained level, so rows 1-2 train the world model without residual heads. Each
tokenizer row gets a copy of the head fine-tuned on its decoded training features (the head
the forecasts are scored with). Every row is scored on the val split with the deterministic
policy (greedy world tokens, DDIM with fixed noise): future-frame NDS, L2 and CR (ST-P3 Avg),
EPDMS, and Stage 3's mean reward.

Seeds: every random initialisation and data order of a seed's run (Stage 0, both Stage-1
phases, the head fine-tuning, Stage 2's model and loop, Stage 3) is seeded with it; the world
is shared. `DIR/results.json`:

    {"rows": [{"name", "seeds", "nds", "l2", "cr", "epdms", "reward"}, ...],   metric = {"mean", "std", "per_seed"}
     "n_val_keyframes", "cr_step_percent", "runtime_s", "seed_runtime_s", "config"}

`runtime_s` is this call's wall time; `seed_runtime_s` {seed: seconds} sums, per seed, the wall
time of every call that worked on it (kept in `DIR/seed<k>/runtime.json`, each call's entry rewritten
after every trained stage and scored row, so a call killed mid-seed keeps the time up to its last
stage), so a seed that was resumed, or trained by its own process beside the others, reports what it
cost in total.

`cr_step_percent` = 100 / n_val_keyframes: how far one collision at one horizon moves that
horizon's CR (the ST-P3 Avg moves by a third of it). `DIR/table.md` is the markdown table.
Resumable: every stage resumes from its checkpoint under `DIR/seed<k>/`, and a scored row keeps
its `eval/score.json` (delete it to re-score). Seeds may run as separate calls (`--seeds k`, one
process or machine each); `--collect` then writes results.json / table.md from their scores.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ..config import ConfigError, Stage1Config, TPSDriveConfig, to_dict
from ..fileio import atomic_text, read_json, tree_stamp
from ..rl.rewards import RewardConfig
from ..training.stage2_sft import MODEL_DIR

ROWS = ("recon_only", "task_guided", "task_guided_residual", "reward_refined")
SCENE_ROW = "reward_refined_scene_terms"
SCENE_TERMS = ("collision", "drivable", "pdm")
LABELS = {"recon_only": "Reconstruction-only tokenizer", "task_guided": "Task-guided primary tokenizer",
          "task_guided_residual": "+ residual layers", "reward_refined": "+ reward-driven refinement",
          SCENE_ROW: "+ reward-driven refinement, scene reward terms on"}
METRICS = ("nds", "l2", "cr", "epdms", "reward")

__all__ = ["LABELS", "METRICS", "ROWS", "SCENE_ROW", "CallClock", "add_runtime", "collect_ablation", "markdown_table",
           "parse_scene_terms", "run_ablation", "seeded", "summarise"]


def seeded(cfg: TPSDriveConfig, seed: int) -> TPSDriveConfig:
    """`cfg` with every training seed (and the backbone / heads initialisation) set to `seed` (the run seed)."""
    return dataclasses.replace(cfg, seed=seed)


def _no_ego(cfg: TPSDriveConfig, residual_levels: int) -> TPSDriveConfig:
    r = dataclasses.replace
    m = cfg.stage2.model
    model = r(m, prompt=r(m.prompt, ego_status=False), num_residual_levels=residual_levels)
    return r(cfg, stage2=r(cfg.stage2, model=model))


def parse_scene_terms(items: list[str]) -> dict[str, float]:
    """`["collision=5", "drivable=5"]` -> {"collision": 5.0, "drivable": 5.0}: the extra row's scene weights."""
    weights = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in SCENE_TERMS:
            raise ConfigError(f"--scene-terms {item!r}: expected TERM=WEIGHT with TERM one of {', '.join(SCENE_TERMS)}")
        try:
            weights[key] = float(value)
        except ValueError:
            raise ConfigError(f"--scene-terms {item!r}: the weight {value!r} is not a number") from None
    try:  # RewardConfig checks each weight (finite, >= 0)
        RewardConfig(**weights)
    except ValueError as e:
        raise ConfigError(f"--scene-terms {' '.join(items)!r}: {e}") from None
    if not any(weights.values()):
        raise ConfigError(f"--scene-terms {' '.join(items)!r}: at least one of {', '.join(SCENE_TERMS)} must be > 0")
    return weights


def _rows(scene_terms: dict | None) -> tuple[str, ...]:
    return ROWS + (SCENE_ROW,) if scene_terms else ROWS


def summarise(per_seed: list[float]) -> dict:
    """{"mean", "std" (population), "per_seed"} of one metric over the seeds."""
    a = np.asarray(per_seed, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std()), "per_seed": [float(x) for x in a]}


def markdown_table(rows: list[dict]) -> str:
    head = "| Method | seeds | future NDS | L2 ST-P3 Avg (m) | CR ST-P3 Avg (%) | EPDMS | reward |"
    lines = [head, "|:---|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        cells = [f"{row[m]['mean']:.3f} ± {row[m]['std']:.3f}" if m != "cr" else
                 f"{row[m]['mean']:.2f} ± {row[m]['std']:.2f}" for m in METRICS]
        label = LABELS[row["name"]]
        if row.get("scene_terms"):
            label += " (" + ", ".join(f"{k} {w:g}" for k, w in row["scene_terms"].items()) + ")"
        lines.append(f"| {label} | {len(row['seeds'])} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Per seed: " + "; ".join(
        f"{row['name']}: " + ", ".join(f"{m} {row[m]['per_seed']}" for m in METRICS) for row in rows))
    return "\n".join(lines) + "\n"


SCORE = "score.json"
RUNTIME = "runtime.json"


def add_runtime(seed_dir: Path, seconds: float) -> float:
    """Append one call's `seconds` to `seed_dir/runtime.json`; returns the seed's total over its calls."""
    return CallClock(seed_dir).tick(float(seconds))


class CallClock:
    """One call's wall time on a seed, kept as its own entry of `seed_dir/runtime.json` and rewritten at every
    `tick()`: a call killed mid-seed (a session's end) keeps the time up to its last tick, where writing once at
    the end lost the whole call. Entries of earlier calls are never touched."""

    def __init__(self, seed_dir: Path) -> None:
        self.path = Path(seed_dir) / RUNTIME
        self.calls = json.loads(self.path.read_text())["calls_s"] if self.path.is_file() else []
        self.index = len(self.calls)
        self.calls.append(0.0)
        self.start = time.perf_counter()

    def tick(self, elapsed: float | None = None) -> float:
        """Record this call's time so far (`elapsed` s, default: since it began); returns the seed's total."""
        self.calls[self.index] = time.perf_counter() - self.start if elapsed is None else float(elapsed)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_text(self.path, json.dumps({"calls_s": self.calls, "total_s": sum(self.calls)}, indent=1))
        return sum(self.calls)


SOURCE_STAMP = "source_tree_stamp"  # score.json: the tree_stamp of the model dir it scored


def cached_score(out: Path, compute, source: Path | None = None) -> dict:
    """`out/score.json` if a previous run wrote it for the same ``source`` (the model dir scored: its
    `fileio.tree_stamp`, so a model extended or retrained in place is scored again), else `compute()` (written
    there)."""
    path = Path(out) / SCORE
    stamp = tree_stamp(source) if source is not None else None
    if path.is_file():
        score = read_json(path, dict)
        if score.get(SOURCE_STAMP) == stamp:
            return score
    score = compute()
    if stamp is not None:
        score = {**score, SOURCE_STAMP: stamp}
    atomic_text(path, json.dumps(score, indent=1, default=float))
    return score


def _score(planner, val, out: Path, reward_config) -> dict:
    from ..eval.score import score
    from ..rl.scene_rewards import reward_metric

    r = score(planner, val, out, workers=2, extra=[reward_metric(reward_config)])
    return {"nds": r["nds"], "l2": r["stp3"]["L2"]["avg"], "cr": r["stp3"]["CR"]["avg"], "epdms": r["epdms"],
            "reward": r["reward_mean"], "n_keyframes": r["n_keyframes"]}


def _one_seed(cfg: TPSDriveConfig, dataroot: Path, out: Path, progress: bool,
              scene_terms: dict[str, float] | None = None, tick=lambda: None) -> dict[str, dict]:
    """The four rows of one seed, five with `scene_terms` (module docstring); returns {row: metrics}.
    `tick()` is called after every trained stage and scored row (CallClock.tick)."""
    from ..data.datasets import BEVFrames, make_reader
    from ..training.stage0_detector import train_detector
    from ..training.stage1_tokenizer import train_tokenizer
    from ..training.stage2_sft import train_sft
    from ..training.stage3_grpo import train_grpo
    from ..vlm.inference import TPSDrive
    from ..training.head_finetune import finetune_head

    train_reader = make_reader(cfg, dataroot, cfg.data.train_split)
    frames = BEVFrames(train_reader, progress=progress)
    head = train_detector(cfg, frames, out / "stage0", progress=progress)
    head.freeze()
    tick()
    tokenizers = {
        "recon_only": train_tokenizer(cfg, frames, out / "recon_only" / "stage1", "primary", head=None,
                                      guidance=Stage1Config(0.0, 0.0), progress=progress),
        "task_guided": train_tokenizer(cfg, frames, out / "task_guided" / "stage1", "primary", head=head,
                                       progress=progress)}
    tokenizers["task_guided_residual"] = train_tokenizer(cfg, frames, out / "task_guided_residual" / "stage1",
                                                         "residual", primary_dir=out / "task_guided" / "stage1",
                                                         progress=progress)
    tick()
    val = make_reader(cfg, dataroot, cfg.data.val_split)
    scores = {}

    def score(model_dir: Path, eval_dir: Path) -> dict:
        row = cached_score(eval_dir, lambda: _score(TPSDrive.from_pretrained(model_dir), val, eval_dir,
                                                    cfg.stage3.reward), source=Path(model_dir) / MODEL_DIR)
        tick()
        return row

    for name, tok in tokenizers.items():
        levels = tok.default_levels
        finetune_head(cfg, head, frames, out / name / "head", tok, levels, progress=progress)
        rcfg = _no_ego(cfg, levels - 1)
        train_sft(rcfg, train_reader, out / name / "stage1", out / name / "stage2", progress=progress,
                  detector_dir=out / "stage0", head_dir=out / name / "head")
        scores[name] = score(out / name / "stage2", out / name / "eval")
        if name == "task_guided_residual":
            train_grpo(rcfg, train_reader, out / name / "stage2", out / "reward_refined", progress=progress)
            scores["reward_refined"] = score(out / "reward_refined", out / "reward_refined" / "eval")
            if scene_terms:
                s3 = rcfg.stage3
                scfg = dataclasses.replace(rcfg, stage3=dataclasses.replace(
                    s3, reward=dataclasses.replace(s3.reward, **scene_terms)))
                train_grpo(scfg, train_reader, out / name / "stage2", out / SCENE_ROW, progress=progress)
                scores[SCENE_ROW] = score(out / SCENE_ROW, out / SCENE_ROW / "eval")
    return scores


def run_ablation(cfg: TPSDriveConfig, out: str | Path, seeds: tuple[int, ...] = (0, 1, 2),
                 progress: bool = True, scene_terms: dict[str, float] | None = None) -> dict:
    """Train and score the four rows (+ the scene-terms row) for every seed; writes results.json and table.md."""
    from ..data.world.ensure import ensure_world

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not seeds:
        raise ValueError("run_ablation: no seeds")
    dataroot = Path(cfg.data.dataroot) if cfg.data.dataroot else out / "data"
    if cfg.data.version == "v1.0-synthetic":
        ensure_world(cfg, dataroot)
    per_seed, seed_runtime = {}, {}
    for seed in seeds:
        print(f"[ablation] seed {seed}")
        clock = CallClock(out / f"seed{seed}")
        per_seed[seed] = _one_seed(seeded(cfg, seed), dataroot, out / f"seed{seed}", progress, scene_terms,
                                   tick=clock.tick)
        seed_runtime[seed] = clock.tick()
    return _write_results(cfg, out, seeds, per_seed, seed_runtime, time.perf_counter() - t0, scene_terms)


def collect_ablation(cfg: TPSDriveConfig, out: str | Path, seeds: tuple[int, ...] = (0, 1, 2),
                     scene_terms: dict[str, float] | None = None) -> dict:
    """results.json / table.md from the rows' cached scores alone (no training, no scoring).

    For seeds run as separate calls (`--seeds k` per process or machine): each finished seed has
    `DIR/seed<k>/<row>/eval/score.json` for the four rows (five with `scene_terms`); a missing one
    is an error naming it. `seed_runtime_s` comes from `DIR/seed<k>/runtime.json` where a call
    recorded it.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if not seeds:
        raise ValueError("collect_ablation: no seeds")
    per_seed, seed_runtime = {}, {}
    for seed in seeds:
        sd = out / f"seed{seed}"
        per_seed[seed] = {}
        for name in _rows(scene_terms):
            path = sd / name / "eval" / SCORE
            if not path.is_file():
                raise FileNotFoundError(f"{path}: row {name!r} of seed {seed} is not scored yet (expected its "
                                        f"{SCORE} from `experiment ablation --seeds {seed}`)")
            per_seed[seed][name] = json.loads(path.read_text())
        if (sd / RUNTIME).is_file():
            seed_runtime[seed] = float(json.loads((sd / RUNTIME).read_text())["total_s"])
    return _write_results(cfg, out, seeds, per_seed, seed_runtime, time.perf_counter() - t0, scene_terms)


def _write_results(cfg: TPSDriveConfig, out: Path, seeds: tuple[int, ...], per_seed: dict, seed_runtime: dict,
                   runtime_s: float, scene_terms: dict[str, float] | None = None) -> dict:
    rows = [{"name": name, "seeds": list(seeds),
             **{m: summarise([per_seed[s][name][m] for s in seeds]) for m in METRICS}} for name in _rows(scene_terms)]
    if scene_terms:
        rows[-1]["scene_terms"] = dict(scene_terms)
    n = per_seed[seeds[0]][ROWS[0]]["n_keyframes"]
    result = {"rows": rows, "n_val_keyframes": n, "cr_step_percent": 100.0 / n,
              "runtime_s": runtime_s, "seed_runtime_s": {str(k): v for k, v in seed_runtime.items()},
              "config": to_dict(cfg)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1, default=float))
    per = ", ".join(f"seed {k} {v:.0f} s" for k, v in seed_runtime.items()) or "not recorded"
    (out / "table.md").write_text(markdown_table(rows) + f"\nsynthetic val: {n} keyframes (one collision at one "
                                  f"horizon moves its CR by {100.0 / n:.2f} %); runtime {runtime_s:.0f} s this call; "
                                  f"per seed, over every call: {per}\n")
    return result
