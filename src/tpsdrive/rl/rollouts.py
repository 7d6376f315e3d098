"""Stage-3 rollouts: G stochastic reasoning + trajectory samples per prompt, and their log-probabilities.

    ro = generate_rollouts(model, decoder, batch, group_size=G, decoding=DecodingConfig(greedy=False, ...),
                           planner_eta=1.0, generator=g)
        rows r = b * G + g (prompt b, rollout g); R = B * G
        ro.sequences (R, T')          left-padded prompt + generated (scene, world, action), mask (R, T')
        ro.world_positions (R, N)     columns of z(1)_n in `sequences` (the INPUT position of each code)
        ro.world_codes (R, N)         the sampled primary codes
        ro.cond_positions (R, C)      f_t = [world, scene, action] columns, packed, cond_mask (R, C)
        ro.trajectories (R, 8, 3)     the planner's stochastic samples (x, y, heading), ego frame at t
    logp, hidden = world_logprobs(model, ro.sequences, ro.attention_mask, ro.world_positions,
                                  ro.world_codes, temperature)   # (R, N) with grad through the model

Sampling. The decoder samples the scene text and the world codes under the same constraints
as inference (`ConstrainedDecoder`, temperature / top-p of `decoding`); the planner then
denoises from fresh noise with stochastic DDIM (eta > 0) or DDPM, conditioned on that
rollout's own hidden states (and the ego status and the command when the planner reads them).

Log-probabilities. `world_logprobs` recomputes, by one teacher-forced pass of the backbone over
the rollout sequences (M-RoPE grid positions included, `Backbone.forward`), the log-probability
of each sampled code under the distribution the decoder drew it from inside `<world>`:
log softmax over the K `<bev_k>` logits (with the persistence prior's beta at each cell's
current code when the model has one) / temperature (the constraint there is the `<bev_*>`
range itself; the nucleus truncation of top-p < 1 is not part of it, as in vlm/decoding/decoder.py). The
state at the position before z_n predicts z_n. The backbone runs in eval mode for this pass
(no LoRA dropout), so the policy that is scored is the policy that sampled.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..keys import (
    ATTENTION_MASK,
    COMMAND,
    CURRENT_MOTION,
    CURRENT_RESIDUAL_CODES,
    EGO_STATUS,
    IMAGE_GRID_THW,
    INPUT_IDS,
    PIXEL_VALUES,
    PLANNER_EGO,
)
from ..vlm.decoding import ConstrainedDecoder, DecodingConfig

__all__ = ["Rollouts", "generate_rollouts", "repeat_prompts", "world_logprobs"]


@dataclass
class Rollouts:
    """G rollouts of B prompts (module docstring for shapes); rows r = b * G + g."""

    group_size: int
    sequences: torch.Tensor
    attention_mask: torch.Tensor
    prompt_length: int
    world_positions: torch.Tensor
    world_codes: torch.Tensor
    cond_positions: torch.Tensor
    cond_mask: torch.Tensor
    trajectories: torch.Tensor
    pixel_values: torch.Tensor | None = None
    image_grid_thw: torch.Tensor | None = None
    ego: torch.Tensor | None = None
    command: torch.Tensor | None = None
    current_residual: torch.Tensor | None = None  # (R, L-1, N) B_t's residual codes (the model's residual inputs)
    current_motion: torch.Tensor | None = None  # (R, n_motion) B_t's ego-motion values (the model's motion inputs)

    def planner_inputs(self) -> dict[str, torch.Tensor | None]:
        """The planner's ego / command inputs of every rollout row (None where it reads none)."""
        return {PLANNER_EGO: self.ego, COMMAND: self.command}


def repeat_prompts(batch: dict, group_size: int) -> dict:
    """A left-padded prompt batch with every sample repeated G times in a row (b -> b*G .. b*G + G - 1).

    Images: `pixel_values` (P, F) holds the patches of every image in order and `image_grid_thw`
    (I, 3) their grids; each sample's images are repeated with it (images per sample = I / B).
    """
    ids, mask = batch[INPUT_IDS], batch[ATTENTION_MASK]
    b = ids.shape[0]
    out = {INPUT_IDS: ids.repeat_interleave(group_size, 0), ATTENTION_MASK: mask.repeat_interleave(group_size, 0)}
    for key in (EGO_STATUS, COMMAND, CURRENT_RESIDUAL_CODES, CURRENT_MOTION):
        if batch.get(key) is not None:
            out[key] = batch[key].repeat_interleave(group_size, 0)
    if batch.get(PIXEL_VALUES) is not None:
        thw = batch[IMAGE_GRID_THW]
        if thw.shape[0] % b:
            raise ValueError(f"repeat_prompts: {thw.shape[0]} images do not split evenly over {b} samples")
        per = thw.shape[0] // b
        chunks = list(torch.split(batch[PIXEL_VALUES], thw.prod(-1).tolist()))
        pv, grids = [], []
        for i in range(b):
            for _ in range(group_size):
                pv += chunks[i * per:(i + 1) * per]
                grids.append(thw[i * per:(i + 1) * per])
        out[PIXEL_VALUES], out[IMAGE_GRID_THW] = torch.cat(pv), torch.cat(grids)
    return out


def _positions(prompt_length: int, scene_lengths: torch.Tensor, n: int, a: int) -> tuple[torch.Tensor, ...]:
    """(R,) scene lengths -> world columns (R, N), packed f_t columns (R, N + S_max + A) and their mask."""
    device = scene_lengths.device
    r = scene_lengths.shape[0]
    s = scene_lengths[:, None]
    world = prompt_length + s + 2 + torch.arange(n, device=device)[None]  # (R, N)
    s_max = int(scene_lengths.max()) if r else 0
    scene = prompt_length + torch.arange(s_max, device=device)[None].expand(r, -1)  # (R, S_max)
    scene_ok = torch.arange(s_max, device=device)[None] < s
    action = prompt_length + s + 3 + n + torch.arange(a, device=device)[None]  # (R, A)
    cond = torch.cat([world, scene, action], 1)
    mask = torch.cat([torch.ones_like(world, dtype=torch.bool), scene_ok, torch.ones_like(action, dtype=torch.bool)], 1)
    return world, torch.where(mask, cond, torch.zeros_like(cond)), mask


def world_logprobs(model, sequences: torch.Tensor, attention_mask: torch.Tensor, world_positions: torch.Tensor,
                   world_codes: torch.Tensor, temperature: float, pixel_values: torch.Tensor | None = None,
                   image_grid_thw: torch.Tensor | None = None,
                   current_residual: torch.Tensor | None = None,
                   current_motion: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(R, N) log-probs of the sampled codes (module docstring) and the (R, T', D) hidden states;
    current_residual (R, L-1, N) / current_motion (R, n_motion) when the model reads B_t's residual codes /
    ego-motion values (residual_inputs, motion_inputs)."""
    bb = model.backbone
    was_training = bb.training
    bb.eval()
    try:
        out = bb(input_ids=sequences, attention_mask=attention_mask, pixel_values=pixel_values,
                 image_grid_thw=image_grid_thw, compute_logits=False,
                 input_offsets=model.input_offsets(sequences, current_residual, current_motion))
    finally:
        bb.train(was_training)
    hidden = out.hidden_states  # (R, T', D)
    d = hidden.shape[-1]
    h = hidden.gather(1, (world_positions - 1)[..., None].expand(-1, -1, d))  # (R, N, D): the state before z_n
    logits = model.world_code_logits(h.float(), sequences)  # (R, N, K), the persistence prior included
    logp = torch.log_softmax(logits.float() / temperature, -1)  # (R, N, K)
    return logp.gather(2, world_codes[..., None].long())[..., 0], hidden


@torch.no_grad()
def generate_rollouts(model, decoder: ConstrainedDecoder, batch: dict, group_size: int, decoding: DecodingConfig,
                      planner_eta: float = 1.0, planner_scheduler: str = "ddim",
                      generator: torch.Generator | None = None) -> Rollouts:
    """Sample G rollouts per prompt of a left-padded prefix batch (module docstring)."""
    if decoding.greedy:
        raise ValueError("generate_rollouts: decoding.greedy=True gives G identical rollouts; sample instead")
    rep = repeat_prompts(batch, group_size)
    out = decoder.generate(rep[INPUT_IDS], rep[ATTENTION_MASK], pixel_values=rep.get(PIXEL_VALUES),
                           image_grid_thw=rep.get(IMAGE_GRID_THW), config=decoding, generator=generator,
                           current_residual=rep.get(CURRENT_RESIDUAL_CODES), current_motion=rep.get(CURRENT_MOTION))
    n, a = decoder.num_world_tokens, len(decoder.action_ids)
    world, cond_pos, cond_mask = _positions(out.prompt_length, out.scene_lengths, n, a)
    cond, mask = out.condition()
    inputs = model.planner_inputs(rep, mask)  # ego / command / segments
    kwargs = {"generator": generator, "scheduler": planner_scheduler, **inputs}
    if planner_scheduler == "ddim":
        kwargs["eta"] = planner_eta
    traj = model.planner.sample(cond, mask, **kwargs)  # (R, 8, 3)
    return Rollouts(group_size=group_size, sequences=out.sequences, attention_mask=out.attention_mask,
                    prompt_length=out.prompt_length, world_positions=world, world_codes=out.world_codes,
                    cond_positions=cond_pos, cond_mask=cond_mask, trajectories=traj,
                    pixel_values=rep.get(PIXEL_VALUES), image_grid_thw=rep.get(IMAGE_GRID_THW), ego=inputs[PLANNER_EGO],
                    command=inputs[COMMAND], current_residual=rep.get(CURRENT_RESIDUAL_CODES),
                    current_motion=rep.get(CURRENT_MOTION))
