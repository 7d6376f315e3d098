"""Stage 3: reward-driven refinement (paper Sec. 3.4, Stage 3), on the shared training loop.

    tpsdrive train grpo --sft runs/demo/stage2 --config configs/demo.yaml --out runs/demo/stage3

A round (every `inner_epochs` = mu optimizer steps; the loop hands the same prompt batch to the
mu steps of a round, `train(..., repeat=mu)`):

1. rollouts (no gradient, the policy as it is at the round's start = pi_old): per prompt, G
   samples of s_t and the N world codes under the constrained decoding of inference
   (temperature / top-p of the config), then a stochastic trajectory from the planner
   (stochastic DDIM or DDPM) conditioned on that rollout's hidden states (rl/rollouts.py);
2. reward r_i from ground truth (rl/rewards.py: L2 to the GT trajectory, jerk, curvature, yaw
   rate, reversing; optional, off by default: collision with the GT agents, drivable-area
   violation, 1 - PDMS, from the keyframe's PDM scene, rl/scene_rewards.py), group-normalised
   advantages A_i (no value network);
3. pi_old and the frozen Stage-2 reference pi_ref score the sampled world codes once
   (teacher-forced, `world_logprobs`); both are cached for the round.

Every step of the round then minimises

    world_weight * [ L_clip(ratio = pi / pi_old, A, clip_eps) + kl_weight * KL_k3(pi || pi_ref) ]
  + plan_weight  * [ sum_i w_i l_denoise(tau_i | f_i) / R + bc_weight * l_denoise(tau_GT | f_i) ]

with w_i = G softmax(A_i / planner_beta) within the group (equal rewards: w = 1, the plain
denoising loss on the rollouts' own trajectories) and f_i the rollout's condition from the
current policy's teacher-forced pass (detached unless stage2.model.detach_planner_condition is
False). The world objective trains what Stage 2 trained in the backbone (LoRA, the new token
rows); the residual heads take no part in a rollout's likelihood and are frozen here; the
planner trains through its two terms. The reference is the policy's backbone with its trainable
tensors at the values the module was built with, the Stage-2 ones (rl/reference.py: a snapshot of
those tensors, not a second model; not optimised, not checkpointed: it is rebuilt from `--sft`).

Rollout randomness: round j samples from a generator seeded by (seed, j), so a run resumed at a
round boundary (checkpoints fall there: save_every is a multiple of mu) repeats its rollouts.
Logged every step: reward mean / std, each reward term, |A|, KL, clip fraction, ratio mean,
the loss terms.

Writes `<out>/model` (TPSDriveModel.save_pretrained) and `<out>/run_config.json` (the Stage-2
run config's tokenizer / detector / head dirs, so `TPSDrive.from_pretrained(<out>)` works).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..config import ConfigError, TPSDriveConfig, to_dict
from ..data.sft_dataset import SFTSamples
from ..fileio import read_json
from ..keys import INDEX, OUT_LOSS, TRAJECTORY, TRAJECTORY_VALID
from ..pretrained import state_sha256
from ..rl.objective import clipped_ratio_loss, group_advantages, k3_kl, reward_weights
from ..rl.reference import SnapshotReference
from ..rl.rollouts import generate_rollouts, world_logprobs
from ..rl.scene_rewards import SceneRewards, full_reward
from ..vlm.decoding import DecodingConfig
from ..vlm.inference import RECORDED_DIRS, default_detector_dir, recorded_dir, relative_dirs, resolve_bev_paths
from ..vlm.model import TPSDriveModel
from ..vlm.motion_inputs import with_motion_source
from .loop import dataset_record, train
from .scalars import ScalarLog
from .stage2_sft import MODEL_DIR, RUN_CONFIG, freeze_unfed_parts, sft_samples

__all__ = ["GRPOModule", "PromptDataset", "frozen_in_stage3", "prompt_subset", "train_grpo"]


class PromptDataset(torch.utils.data.Dataset):
    """The Stage-2 samples as Stage-3 prompts: item i -> the prefix (up to `<scene>`), GT trajectory, kinematics."""

    def __init__(self, samples: SFTSamples, builder, image_reader=None) -> None:
        if builder.config.cameras and image_reader is None:
            raise ValueError(f"PromptDataset: the prompt's cameras {builder.config.cameras} need the image_reader")
        self.samples, self.builder, self.image_reader = samples, builder, image_reader

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        s = self.samples
        current = torch.as_tensor(s.current_codes[i])
        if self.builder.config.cameras:
            sample, _ = self.image_reader[int(s.reader_index[i])]
            prefix = self.builder.prefix_from_sample(sample, current)
        else:
            prefix = self.builder.build_prefix(None, current, int(s.command[i]), s.kinematics_of(i))
        return {"prefix": prefix, INDEX: i}

    def collate(self, items: list[dict]) -> dict:
        idx = [it[INDEX] for it in items]
        s = self.samples
        batch = self.builder.collate([it["prefix"] for it in items], padding_side="left",
                                     trajectory=torch.from_numpy(s.trajectory[idx]),
                                     trajectory_valid=torch.from_numpy(s.trajectory_valid[idx]),
                                     ego_status=torch.from_numpy(s.kinematics[idx]),
                                     current_residual_codes=torch.from_numpy(s.current_residual_codes[idx]).flatten(2),
                                     current_motion=torch.from_numpy(s.current_motion[idx]))
        batch[INDEX] = torch.tensor(idx, dtype=torch.long)
        return batch


def frozen_in_stage3(model: TPSDriveModel) -> list[str]:
    """Freeze what Stage 3 does not train (the residual heads, the residual / motion inputs, and the persistence priors: they shape the
    forecast's distribution, but pi_ref -- `SnapshotReference` -- snapshots the backbone only, so a prior
    trained here would move pi and pi_ref together and escape the KL term); returns their names."""
    parts = {"residual_heads": model.residual_heads, "persistence": model.persistence,
             "residual_persistence": model.residual_persistence, "residual_inputs": model.residual_inputs,
             "motion_inputs": model.motion_inputs}
    names = [f"{k}.{n}" for k, m in parts.items() if m is not None for n, p in m.named_parameters() if p.requires_grad]
    for m in parts.values():
        if m is not None:
            m.requires_grad_(False)
    return names


class GRPOModule(nn.Module):
    """The Stage-3 objective as a module for the shared loop: forward(prompt batch) -> {loss, logs}."""

    def __init__(self, model: TPSDriveModel, cfg: TPSDriveConfig,
                 tokens: list[str] | None = None, scene: SceneRewards | None = None) -> None:
        """model: the Stage-2 policy, frozen where Stage 3 does not train it; pi_ref is its state now.

        tokens / scene: the prompts' sample tokens (by dataset index) and their SceneRewards, needed
        when the reward's collision / drivable / pdm weights are on (rl/scene_rewards.py)."""
        super().__init__()
        if cfg.stage3.reward.uses_scene() and (tokens is None or scene is None):
            raise ConfigError("stage3.reward: collision / drivable / pdm weights need the prompts' scenes "
                              "(train_grpo builds them from the training reader)")
        self.tokens, self.scene = tokens, scene
        self.model = model
        self.reference = SnapshotReference(model)  # a plain attribute: not a submodule, not checkpointed
        self.s3 = cfg.stage3
        self.seed = cfg.stage3.seed
        self.decoder = model.decoder()
        self.decoding = DecodingConfig(greedy=False, temperature=self.s3.temperature, top_p=self.s3.top_p,
                                       max_scene_tokens=self.s3.max_scene_tokens)
        self.register_buffer("calls", torch.zeros((), dtype=torch.long))  # forward calls so far (restored on resume)
        self._round: dict | None = None

    # -- a round's rollouts ----------------------------------------------------------------------

    @torch.no_grad()
    def _new_round(self, batch: dict) -> dict:
        s3 = self.s3
        g = s3.group_size
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + int(self.calls) // s3.inner_epochs)
        ro = generate_rollouts(self.model, self.decoder, batch, g, self.decoding, planner_eta=s3.planner_eta,
                               planner_scheduler=s3.planner_scheduler, generator=gen)
        b = batch[TRAJECTORY].shape[0]
        plans = ro.trajectories.view(b, g, *ro.trajectories.shape[1:])
        tokens = [self.tokens[int(i)] for i in batch[INDEX]] if self.scene is not None else None
        total, terms = full_reward(plans, batch[TRAJECTORY][:, None], batch[TRAJECTORY_VALID][:, None], s3.reward,
                                   tokens, self.scene)
        adv = group_advantages(total)  # (B, G)
        args = (ro.sequences, ro.attention_mask, ro.world_positions, ro.world_codes, s3.temperature,
                ro.pixel_values, ro.image_grid_thw, ro.current_residual, ro.current_motion)
        logp_old, _ = world_logprobs(self.model, *args)
        with self.reference.swapped_in():
            logp_ref, _ = world_logprobs(self.model, *args)
        return {"ro": ro, "reward": total, "terms": terms, "adv": adv,
                "weights": reward_weights(adv, s3.planner_beta), "logp_old": logp_old, "logp_ref": logp_ref,
                "gt": batch[TRAJECTORY].repeat_interleave(g, 0), "valid": batch[TRAJECTORY_VALID].repeat_interleave(g, 0)}

    # -- one step --------------------------------------------------------------------------------

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        s3 = self.s3
        if self._round is None or int(self.calls) % s3.inner_epochs == 0:
            self._round = self._new_round(batch)
        self.calls += 1
        rd, ro = self._round, self._round["ro"]
        mask = torch.ones_like(ro.world_codes, dtype=torch.bool)  # (R, N): every world code is an action
        logp, hidden = world_logprobs(self.model, ro.sequences, ro.attention_mask, ro.world_positions, ro.world_codes,
                                      s3.temperature, ro.pixel_values, ro.image_grid_thw, ro.current_residual,
                                      ro.current_motion)
        l_clip, stats = clipped_ratio_loss(logp, rd["logp_old"], rd["adv"].reshape(-1), mask, s3.clip_eps)
        kl = k3_kl(logp, rd["logp_ref"], mask)
        cond, cond_mask = self.model.planner_condition(hidden, ro.cond_positions, ro.cond_mask)
        planner = self.model.planner
        inputs = dict(ro.planner_inputs(), segments=self.model.condition_segments(cond_mask))
        l_rl = planner(cond, cond_mask, ro.trajectories, weights=rd["weights"].reshape(-1), **inputs)[OUT_LOSS]
        l_bc = planner(cond, cond_mask, rd["gt"], valid=rd["valid"], **inputs)[OUT_LOSS]
        loss = s3.world_weight * (l_clip + s3.kl_weight * kl) + s3.plan_weight * (l_rl + s3.bc_weight * l_bc)
        out = {OUT_LOSS: loss, "l_clip": l_clip, "kl": kl, "l_plan_rl": l_rl, "l_bc": l_bc,
               "clip_fraction": stats["clip_fraction"], "ratio_mean": stats["ratio_mean"],
               "reward_mean": rd["reward"].mean(), "reward_std": rd["reward"].std(dim=1, unbiased=False).mean(),
               "advantage_abs": rd["adv"].abs().mean()}
        out.update({f"r_{k}": v.mean() for k, v in rd["terms"].items()})
        return out


def prompt_subset(n: int, s3) -> np.ndarray:
    """The sorted indices of the `s3.max_prompts` prompts (of n) a Stage-3 run trains on (seeded by s3.seed)."""
    if s3.max_prompts > n:
        raise ConfigError(f"stage3.max_prompts={s3.max_prompts} exceeds the {n} training samples")
    return np.sort(np.random.default_rng(s3.seed).choice(n, s3.max_prompts, replace=False))


def _stage2_run_config(sft_dir: Path) -> dict:
    path = sft_dir / RUN_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{sft_dir}: no {RUN_CONFIG}; --sft must be a `tpsdrive train sft` output dir")
    return read_json(path, dict)


def train_grpo(cfg: TPSDriveConfig, data, sft_dir: str | Path, out: str | Path, resume: bool = True,
               progress: bool = True, stop_at: int | None = None, image_reader=None) -> TPSDriveModel:
    """Refine the Stage-2 model in `sft_dir` with Stage 3; saves `<out>/model`, returns the model (eval, CPU).

    data: the training split's reader (its Stage-2 SFT cache under `<sft_dir>/sft_cache` is
    reused) or ready SFTSamples.
    """
    sft_dir, out = Path(sft_dir), Path(out)
    s3 = cfg.stage3
    rc2 = resolve_bev_paths(_stage2_run_config(sft_dir), sft_dir)
    # the Stage-2 run's upstream dirs where they now lie (moved runs); the head is optional here (not loaded)
    doc = {k: recorded_dir(rc2, k, sft_dir) for k in RECORDED_DIRS if k in rc2 and
           (k != "head_dir" or Path(rc2[k]).exists() or (sft_dir / rc2.get(k + "_relative", "\0")).exists())}
    rc2 = {**rc2, **doc}
    if isinstance(data, SFTSamples):
        samples = data
    else:
        samples, tok_hash = sft_samples(cfg, data, rc2["tokenizer_dir"], sft_dir / "sft_cache", progress)
        if rc2.get("upstream_sha256") and tok_hash != rc2["upstream_sha256"]:
            raise ValueError(f"{rc2['tokenizer_dir']}: tokenizer sha256 {tok_hash[:12]}… is not the one {sft_dir} was "
                             f"trained with ({rc2['upstream_sha256'][:12]}…): it was retrained or replaced")
        image_reader = image_reader or data
    if s3.max_prompts:
        samples = samples.subset(prompt_subset(len(samples), s3))
    policy = TPSDriveModel.from_pretrained(sft_dir / MODEL_DIR, trainable=True)
    if policy.config.motion_inputs:  # the policy's motion values m (vlm/motion_inputs.py)
        samples = with_motion_source(samples, policy.config.motion_source)
    if policy.config.prompt.cameras and image_reader is None:
        raise ConfigError("the Stage-2 model reads cameras: pass the reader (image_reader)")
    freeze_unfed_parts(policy)
    frozen_in_stage3(policy)
    tokens = scene = None
    if s3.reward.uses_scene():  # the GT agents / map of every prompt's keyframe, from the training reader
        if isinstance(data, SFTSamples):
            raise ConfigError("stage3.reward: collision / drivable / pdm weights need the training reader "
                              "(its PDM scenes), not ready SFTSamples")
        scene = SceneRewards.from_reader(data)
        tokens = list(samples.tokens)
    module = GRPOModule(policy, cfg, tokens, scene)
    dataset = PromptDataset(samples, policy.builder, image_reader if policy.config.prompt.cameras else None)
    # the SFT weights it refines (a Stage-2 run extended or retrained in place is another start), the data
    sft_sha = state_sha256(policy.state_dict())
    run_config = {"stage": "grpo", "sft_sha256": sft_sha, "samples": len(samples),
                  "stage3": to_dict(s3), "data": rc2.get("data"), "bev": rc2.get("bev"), **dataset_record(data)}
    doc["sft_dir"] = str(sft_dir.resolve())
    detector = default_detector_dir(sft_dir, rc2)  # the one the Stage-2 model loads, so the refined model
    if detector is not None:                        # loads the same wherever `out` lies
        doc["detector_dir"] = str(Path(detector).resolve())
    if rc2.get("upstream_sha256"):
        doc["tokenizer_sha256"] = rc2["upstream_sha256"]  # what the Stage-2 model was trained on
    out.mkdir(parents=True, exist_ok=True)
    doc.update(relative_dirs({**doc, "bev": run_config["bev"]}, out))
    (out / RUN_CONFIG).write_text(json.dumps({**doc, **run_config}, indent=1))
    log = ScalarLog(out)
    try:
        train(module, dataset, s3, out, run_config, collate=dataset.collate, resume=resume, progress=progress,
              stop_at=stop_at, on_log=log, on_save=lambda ckpt: policy.save_pretrained(out / MODEL_DIR),
              repeat=s3.inner_epochs, data_source=getattr(data, "dataroot", None), export=out / MODEL_DIR)
    finally:
        log.close()
    return policy.eval()

