"""Stage 2, second phase: the detached diffusion planner fitted to convergence on cached conditions.

The planner is trained "independently of the backbone" (paper Sec. 3.3): L_plan never reaches
the VLM. Trained only beside the VLM's SFT steps it sees each trajectory a few times (600
steps x batch 4 on the CPU presets), far from convergence, while the ego-status MLP baseline
it is compared with is fitted to convergence on the same inputs. So after the SFT steps:

1. every training sample's condition f_t (B, S, D) is computed ONCE with the trained,
   frozen VLM and cached (`<out>/planner_fit/conditions.safetensors`):
   - "decoded" (default): what inference feeds the planner -- the constrained greedy decode of
     s_t and the N world tokens from the sample's prompt (`ConstrainedDecoder.generate`), so
     the planner is fitted on the states it will read at test time (forecast errors included);
   - "teacher_forced": the hidden states of the SFT sequence (true s_t and TRUE future codes:
     one forward pass per sample, cheap, but the world states then encode the true future map,
     which the planner does not get at test time);
2. the planner (warm-started from its SFT weights) is trained on the cache with the shared
   loop (training/loop.py: deterministic batches, checkpoints, exact resume) for
   `stage2.planner_fit.steps` steps of `batch_size` samples -- many epochs for the cost of
   the small denoiser alone;
3. the fitted planner replaces the SFT one in `<out>/model`.

With `planner.prior: condition` the linear prior is fitted on the cache first (closed form, recorded in
`<out>/planner_fit/condition_prior.json`) and the denoiser then learns the residual to it.

    fit = fit_planner(model, samples, cfg.stage2.planner_fit, out / "planner_fit")
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from torch import nn

from ..fileio import FileFormatError, read_json, read_safetensors, write_safetensors
from ..keys import (
    ATTENTION_MASK,
    COMMAND,
    COND,
    COND_CACHE_MASK,
    COND_MASK,
    COND_POSITIONS,
    CURRENT_MOTION,
    CURRENT_RESIDUAL_CODES,
    IMAGE_GRID_THW,
    INPUT_IDS,
    OUT_LOSS,
    PIXEL_VALUES,
    PLANNER_EGO,
    PLANNER_SEGMENTS,
    TRAJECTORY,
    VALID,
)
from ..pretrained import state_sha256
from ..vlm.decoding import DecodingConfig
from .configuration import PlannerFitConfig
from .loop import LAST, train

CACHE_NAME = "conditions.safetensors"
PRIOR_NAME = "condition_prior.json"  # prior="condition": the ridge's lambda and cross-validated error
# Keys of a cached batch


def condition_subset(n: int, max_conditions: int) -> list[int]:
    """Indices of the samples that get a cached condition: all n, or `max_conditions` evenly spaced (first and
    last included; consecutive keyframes of a scene are near-duplicates, so spacing keeps the scenes' spread)."""
    if not max_conditions or max_conditions >= n:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (max_conditions - 1))) for i in range(max_conditions)}) if max_conditions > 1 else [0]


@torch.no_grad()
def condition_cache(model, dataset, cfg: PlannerFitConfig, progress: bool = True) -> dict[str, torch.Tensor]:
    """f_t of every sample of an SFTDataset under `cfg.condition` -> {COND (M, S, D) float32, COND_CACHE_MASK (M, S) bool}.

    Each row is packed (its real states first: world, scene, action) and padded at the end to the
    longest condition of the split (S = N + max S_b + A), the layout of the SFT batches.
    """
    model.eval()
    n = len(dataset)
    rows: list[tuple[torch.Tensor, torch.Tensor]] = []
    chunks = range(0, n, cfg.decode_batch_size)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc=f"planner conditions ({cfg.condition})", leave=False)
    decoder = model.decoder() if cfg.condition == "decoded" else None
    for start in chunks:
        items = [dataset[i] for i in range(start, min(n, start + cfg.decode_batch_size))]
        if decoder is not None:
            seqs = [dataset.prefix(i) for i in range(start, start + len(items))]
            batch = model.builder.collate(seqs, padding_side="left")
            out = decoder.generate(batch[INPUT_IDS], batch[ATTENTION_MASK], pixel_values=batch.get(PIXEL_VALUES),
                                   image_grid_thw=batch.get(IMAGE_GRID_THW), config=DecodingConfig(greedy=True),
                                   current_residual=torch.stack([it[CURRENT_RESIDUAL_CODES] for it in items]),
                                   current_motion=torch.stack([it[CURRENT_MOTION] for it in items]))
            cond, mask = out.condition()  # (b, S, D), (b, S)
        else:
            batch = dataset.collate(items)
            hidden = model.backbone(input_ids=batch[INPUT_IDS], attention_mask=batch[ATTENTION_MASK],
                                    pixel_values=batch.get(PIXEL_VALUES), image_grid_thw=batch.get(IMAGE_GRID_THW),
                                    compute_logits=False, input_offsets=model.input_offsets(
                                        batch[INPUT_IDS], batch.get(CURRENT_RESIDUAL_CODES),
                                        batch.get(CURRENT_MOTION))).hidden_states
            cond, mask = model.planner_condition(hidden, batch[COND_POSITIONS], batch[COND_MASK])
        rows += [(c[m.bool()].float().cpu(), m) for c, m in zip(cond, mask)]  # packed: [world, scene, action]
    width = max(len(c) for c, _ in rows)
    cond = torch.zeros(n, width, rows[0][0].shape[-1])
    mask = torch.zeros(n, width, dtype=torch.bool)
    for i, (c, _) in enumerate(rows):
        cond[i, :len(c)], mask[i, :len(c)] = c, True
    return {COND: cond, COND_CACHE_MASK: mask}


class ConditionDataset(torch.utils.data.Dataset):
    """Cached conditions + the samples' trajectories, kinematics and commands; item i -> dict of (…) tensors."""

    def __init__(self, cache: dict[str, torch.Tensor], samples, segments: torch.Tensor) -> None:
        self.cache, self.segments = cache, segments
        self.traj = torch.from_numpy(samples.trajectory).float()  # (M, 8, 3)
        self.valid = torch.from_numpy(samples.trajectory_valid)  # (M, 8)
        self.ego = torch.from_numpy(samples.kinematics).float()  # (M, 5)
        self.command = torch.from_numpy(samples.command).long()  # (M,)
        if len(self.traj) != len(cache[COND]):
            raise ValueError(f"{len(cache[COND])} cached conditions for {len(self.traj)} samples")

    def __len__(self) -> int:
        return len(self.traj)

    def __getitem__(self, i: int) -> dict:
        return {COND: self.cache[COND][i], COND_CACHE_MASK: self.cache[COND_CACHE_MASK][i], PLANNER_SEGMENTS: self.segments[i], TRAJECTORY: self.traj[i],
                VALID: self.valid[i], PLANNER_EGO: self.ego[i], COMMAND: self.command[i]}


class PlannerOnConditions(nn.Module):
    """The loop's module: forward(batch of ConditionDataset) -> {OUT_LOSS} of the planner alone."""

    def __init__(self, planner, noise_samples: int = 1) -> None:
        super().__init__()
        self.planner, self.noise_samples = planner, noise_samples

    def forward(self, batch: dict) -> dict:
        pc = self.planner.config
        out = self.planner(batch[COND], batch[COND_CACHE_MASK], batch[TRAJECTORY], valid=batch[VALID], ego=batch[PLANNER_EGO] if pc.ego_dim else None,
                           command=batch[COMMAND] if pc.num_commands else None, segments=batch[PLANNER_SEGMENTS],
                           noise_samples=self.noise_samples)
        return {OUT_LOSS: out[OUT_LOSS]}


def fit_planner(model, dataset, cfg: PlannerFitConfig, out: str | Path, progress: bool = True,
                on_save=None, resume: bool = True, export: str | Path | None = None) -> list[dict]:
    """Cache f_t of `dataset` (an SFTDataset; reused from `<out>/conditions.safetensors`), then train
    model.planner on it (module docstring). Returns the loop's per-step logs. A fit checkpoint of other VLM
    weights (the SFT was extended or retrained in place) is not resumed: the fit starts again on the new
    conditions. `export`: the directory `on_save` writes (`training.loop.train`)."""
    from accelerate import PartialState

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / CACHE_NAME
    subset = condition_subset(len(dataset), cfg.max_conditions)
    # the conditions are the VLM's: its weights (everything but the planner) are part of the key, so an SFT run
    # extended or retrained in place is decoded again
    vlm = {k: v for k, v in model.state_dict().items() if not k.startswith("planner.")}
    key = {"condition": cfg.condition, "samples": len(dataset), "vlm_sha256": state_sha256(vlm)}
    if len(subset) < len(dataset):
        key["subset"] = len(subset)
        dataset = type(dataset)(dataset.samples.subset(subset), dataset.builder, dataset.image_reader)
    key = json.dumps(key)
    state = PartialState(cpu=not torch.cuda.is_available())
    with state.main_process_first():
        cache = None
        if path.is_file():
            try:  # a cache: a truncated or foreign file is recomputed
                loaded = read_safetensors(path)
                meta = read_json(out / "conditions.json", dict) if (out / "conditions.json").is_file() else {}
            except FileFormatError:
                loaded, meta = {}, {}
            if meta.get("key") == key and COND in loaded and COND_CACHE_MASK in loaded:
                cache = {COND: loaded[COND], COND_CACHE_MASK: loaded[COND_CACHE_MASK].bool()}
        if cache is None:
            cache = condition_cache(model, dataset, cfg, progress=progress and state.is_main_process)
            if state.is_main_process:
                tmp = path.with_suffix(".tmp")
                write_safetensors({COND: cache[COND].contiguous(), COND_CACHE_MASK: cache[COND_CACHE_MASK].to(torch.uint8)}, str(tmp))
                tmp.replace(path)
                (out / "conditions.json").write_text(json.dumps({"key": key}))
    planner = model.planner
    planner.requires_grad_(True)
    segments = model.condition_segments(cache[COND_CACHE_MASK])  # (M, S)
    if planner.config.prior == "condition":  # closed form on the cache, before the denoiser's fit (same on a resume)
        fit_on = dataset.samples
        record = planner.fit_condition_prior(
            cache[COND], cache[COND_CACHE_MASK], segments,
            torch.from_numpy(fit_on.command).long() if planner.config.num_commands else None,
            torch.from_numpy(fit_on.trajectory).float(), torch.from_numpy(fit_on.trajectory_valid))
        if state.is_main_process:
            (out / PRIOR_NAME).write_text(json.dumps(record))
            print(f"[planner_fit] condition prior: ridge lambda {record['lambda']}, cross-validated L2 per pose "
                  f"{record['cv_l2_m']} m ({record['n']} conditions)", flush=True)
    run_config = {"stage": "planner_fit", "fit": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
                  "planner": planner.config.to_dict(), "samples": len(dataset), "vlm_sha256": json.loads(key)["vlm_sha256"]}
    last = out / LAST
    if resume and (last / "config.json").is_file() and state.is_main_process:
        saved = read_json(last / "config.json", dict)
        if saved.get("vlm_sha256") != run_config["vlm_sha256"]:  # (older fits recorded none: also refitted)
            print(f"[planner_fit] {last} fitted the planner on another VLM's conditions: fitting again", flush=True)
            shutil.rmtree(last)
    state.wait_for_everyone()
    return train(PlannerOnConditions(planner, cfg.noise_samples), ConditionDataset(cache, dataset.samples, segments), cfg, out,
                 json.loads(json.dumps(run_config)), resume=resume, progress=progress, on_save=on_save, export=export)
