"""One forward per generated token: `CachedStepper` (StaticCache prefill, then the decoder layers called
directly on (B, 1, D)) and `RecomputeStepper` (the whole prefix through `Backbone.forward` every step: the
reference). See decoder.py's docstring, "Cache".
"""

from __future__ import annotations

import torch

from ...keys import IMAGE_GRID_THW, PIXEL_VALUES
from .fast_paths import FastLinearAttention

class RecomputeStepper:
    """Reference stepper: the whole prefix through `Backbone.forward` at every step (no cache)."""

    def __init__(self, bb, ids, mask, positions, pixel_values, image_grid_thw, mm_token_type_ids, gen_max,
                 input_offsets: torch.Tensor | None = None) -> None:
        b, t = ids.shape
        self.bb, self.t = bb, t
        pad = bb.tokenizer.pad_token_id or 0
        self.ids = torch.cat([ids, ids.new_full((b, gen_max), pad)], 1)
        self.mask = torch.cat([mask, mask.new_ones(b, gen_max)], 1)
        self.positions = positions
        self.mm = None if mm_token_type_ids is None else torch.cat([mm_token_type_ids, mm_token_type_ids.new_zeros(b, gen_max)], 1)
        self.vision = {PIXEL_VALUES: pixel_values, IMAGE_GRID_THW: image_grid_thw}
        # (B, T + G, D) offsets of the prompt's input embeddings (residual inputs), 0 on the generated tokens
        self.offsets = None if input_offsets is None else torch.cat(
            [input_offsets, input_offsets.new_zeros(b, gen_max, input_offsets.shape[-1])], 1)

    def prefill(self) -> torch.Tensor:
        return self._run(self.t)

    def refresh(self) -> None:
        """The positions tensor was updated in place; it is read at every step."""

    def step(self, token_ids: torch.Tensor, s: int) -> torch.Tensor:
        self.ids[:, self.t + s] = token_ids
        return self._run(self.t + s + 1)

    def _run(self, n: int) -> torch.Tensor:
        out = self.bb(input_ids=self.ids[:, :n], attention_mask=self.mask[:, :n], position_ids=self.positions[:, :, :n],
                      mm_token_type_ids=None if self.mm is None else self.mm[:, :n], compute_logits=False,
                      input_offsets=None if self.offsets is None else self.offsets[:, :n], **self.vision)
        return out.hidden_states[:, -1]


class CachedStepper:
    """Prefill into a StaticCache, then the decoder layers one token at a time (module docstring)."""

    def __init__(self, bb, ids, mask, positions, pixel_values, image_grid_thw, mm_token_type_ids, gen_max,
                 embed_rows: torch.Tensor, input_offsets: torch.Tensor | None = None) -> None:
        from transformers import StaticCache

        b, t = ids.shape
        self.bb, self.t = bb, t
        self.lm = bb.hf_model.model.language_model
        text_cfg = bb.hf_config.get_text_config(decoder=True)
        self.layers = list(self.lm.layers[: text_cfg.num_hidden_layers])
        types = list(getattr(text_cfg, "layer_types", None) or ["full_attention"] * len(self.layers))
        unsupported = sorted(set(types) - {"full_attention", "linear_attention"})
        if unsupported:
            raise NotImplementedError(f"cached constrained decoding: layer types {unsupported} are not supported")
        self.is_full = [ty == "full_attention" for ty in types]
        self.cache = StaticCache(config=bb.hf_config, max_cache_len=t + gen_max)
        self.inputs = (ids, mask, positions[:, :, :t], pixel_values, image_grid_thw, mm_token_type_ids)
        self.offsets = input_offsets  # (B, T, D) added to the prompt's embeddings at the prefill, or None
        self.embed_rows = embed_rows
        # key mask of the full-attention layers: the prompt's tokens, then one more column per step
        self.keys = torch.zeros(b, t + gen_max, dtype=torch.bool, device=ids.device)
        self.keys[:, :t] = mask.bool()
        self.key_mask = self.keys[:, None, None, :]
        # rotary tables of every decode step (positions (3, B, T + G): the text continues each row's prompt)
        self.positions = positions
        self.refresh()

    def refresh(self) -> None:
        """(Re)build the rotary tables of the decode steps from the positions tensor (updated in place)."""
        b, g = self.positions.shape[1], self.positions.shape[2] - self.t
        dummy = self.embed_rows[:1, None].expand(b, g, -1)
        self.cos, self.sin = self.lm.rotary_emb(dummy, self.positions[:, :, self.t:])

    def prefill(self) -> torch.Tensor:
        ids, mask, positions, pv, thw, mm = self.inputs
        out = self.bb(input_ids=ids, attention_mask=mask, pixel_values=pv, image_grid_thw=thw, mm_token_type_ids=mm,
                      position_ids=positions, cache=self.cache, use_cache=True, compute_logits=False,
                      input_offsets=self.offsets)
        self.fast = FastLinearAttention(self.layers, self.cache).__enter__()
        return out.hidden_states[:, -1]

    def close(self) -> None:
        if getattr(self, "fast", None) is not None:
            self.fast.__exit__(None, None, None)
            self.fast = None

    def step(self, token_cols: torch.Tensor, s: int) -> torch.Tensor:
        h = self.embed_rows.index_select(0, token_cols).unsqueeze(1)  # (B, 1, D)
        self.keys[:, self.t + s] = True
        pe = (self.cos[:, s:s + 1], self.sin[:, s:s + 1])
        for layer, full in zip(self.layers, self.is_full):
            h = layer(h, position_embeddings=pe, attention_mask=self.key_mask if full else None, position_ids=None,
                      cache=self.cache, use_cache=True)
            if isinstance(h, tuple):
                h = h[0]
        return self.lm.norm(h)[:, 0]


