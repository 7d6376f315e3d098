"""What the constrained decode is asked (`DecodingConfig`) and what it returns (`ReasoningOutput`); see decoder.py."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

@dataclass(frozen=True)
class DecodingConfig:
    """How the constrained decode chooses tokens.

    greedy: argmax (deterministic); False samples.
    temperature: softmax temperature of sampling (> 0); also the temperature of `logprobs`.
        Ignored (1.0) when greedy.
    top_p: nucleus of sampling, in (0, 1]; 1 = the full masked distribution.
    max_scene_tokens: most scene-text tokens before `</scene>` (>= 1; must cover the shortest
        legal scene text in the tokenizer's tokens, checked at decode time).
    use_cache: decode incrementally with the static cache (False: recompute the prefix each step).
    merge_lora: run the LM's LoRA layers as plain linears W + (alpha / r) B A, computed once per
        call (a copy of each adapted weight for the call's duration; the modules are untouched
        and restored after). False runs the adapters as they are (three extra matmuls each).
    """

    greedy: bool = True
    temperature: float = 1.0
    top_p: float = 1.0
    max_scene_tokens: int = 160
    use_cache: bool = True
    merge_lora: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.greedy, bool):
            raise ValueError(f"DecodingConfig: greedy={self.greedy!r} must be a bool")
        if not (isinstance(self.temperature, (int, float)) and np.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"DecodingConfig: temperature={self.temperature!r} must be a finite number > 0")
        if not (isinstance(self.top_p, (int, float)) and 0.0 < self.top_p <= 1.0):
            raise ValueError(f"DecodingConfig: top_p={self.top_p!r} must be in (0, 1]")
        for name in ("use_cache", "merge_lora"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"DecodingConfig: {name}={getattr(self, name)!r} must be a bool")
        if isinstance(self.max_scene_tokens, bool) or not isinstance(self.max_scene_tokens, int) \
                or self.max_scene_tokens < 1:
            raise ValueError(f"DecodingConfig: max_scene_tokens={self.max_scene_tokens!r} must be an integer >= 1")


@dataclass
class ReasoningOutput:
    """What `ConstrainedDecoder.generate` returns (module docstring for shapes).

    prompt_length: T, the (left-padded) prompt width; generated token g sits at column T + g
        of `sequences`. scene_lengths (B,): scene-text tokens of each row (S_b, `</scene>` at
        generated index S_b, `<world>` at S_b + 1, z_n at S_b + 2 + n, `</world>` at
        S_b + 2 + N, action token a at S_b + 3 + N + a). gen_lengths (B,): S_b + 3 + N + A.
    mask_rows (B, G) / budgets (G,): the constraint row and scene budget of every step
        (`ConstrainedDecoder.allowed_masks` rebuilds the masks from them).
    timings: wall seconds of "prefill" (tables to the first logits), "scene" (steps before the
        world window), "world" (the steps where every row decodes a world code; exactly the N
        world steps at batch 1), "tail" (the rest); the device is synchronised at each boundary.
    """

    sequences: torch.Tensor
    attention_mask: torch.Tensor
    prompt_length: int
    generated: torch.Tensor
    generated_mask: torch.Tensor
    logprobs: torch.Tensor
    free_mask: torch.Tensor
    scene_texts: list[str]
    scene_lengths: torch.Tensor
    gen_lengths: torch.Tensor
    world_codes: torch.Tensor
    world_hidden: torch.Tensor
    scene_hidden: torch.Tensor
    scene_mask: torch.Tensor
    action_hidden: torch.Tensor
    mask_rows: torch.Tensor
    budgets: torch.Tensor
    timings: dict[str, float] = dataclasses.field(default_factory=dict)

    def condition(self) -> tuple[torch.Tensor, torch.Tensor]:
        """f_t = [world, scene, action] hidden states (B, N + S + A, D) and its mask (B, N + S + A)."""
        b, n = self.world_hidden.shape[:2]
        a = self.action_hidden.shape[1]
        ones = torch.ones(b, n, dtype=torch.bool, device=self.world_hidden.device)
        cond = torch.cat([self.world_hidden, self.scene_hidden, self.action_hidden], 1)
        mask = torch.cat([ones, self.scene_mask, ones[:, :1].expand(b, a)], 1)
        return cond, mask


