"""Constrained reasoning decode of the backbone: `<scene>` s_t `</scene>` `<world>` z_1..z_N `</world>` `<action>`.

    dec = ConstrainedDecoder(backbone, num_world_tokens=N)          # tables built once per tokenizer
    out = dec.generate(input_ids, attention_mask, pixel_values=pv, image_grid_thw=thw,
                       config=DecodingConfig(greedy=False, temperature=0.7), generator=g)
        out.scene_texts      list[str], B texts; each parses with SceneTemplate.parse
        out.world_codes      (B, N)      primary codes 0..K-1 (raster order)
        out.world_hidden     (B, N, D)   hidden state at the INPUT position of each z_n (it has seen z_n)
        out.scene_hidden     (B, S, D)   hidden states at the scene-text input positions, scene_mask (B, S)
        out.action_hidden    (B, A, D)   hidden states at the action-prompt input positions
        out.generated        (B, G)      generated ids (pad after each row's end), generated_mask (B, G)
        out.logprobs         (B, G)      log-prob of each generated token under the masked distribution
        out.free_mask        (B, G)      True where the token was chosen by the model (scene span, `</scene>`,
                                         world codes), False where it was forced (`<world>`, `</world>`, action)
        out.sequences        (B, T + G)  left-padded prompt + generated, attention_mask (B, T + G)
    logp = masked_logprobs(logits, dec.allowed_masks(out))           # training: the same constrained distribution

Input. `input_ids` (B, T) prompt prefixes, each ending with the `<scene>` marker, left- or
right-padded (`attention_mask` 1 = token; rows are shifted to left padding inside, so every
row's next token sits at the same column and all rows decode in lock step). Pixel inputs as
the processor gives them (`pixel_values`, `image_grid_thw`). Left padding is also what the
linear-attention layers of Qwen3.5 need: a zeroed padding state before the prompt leaves the
Gated-DeltaNet recurrent and conv states at zero, padding after it would decay them.

Constraints (one column set U, masks precomputed once per tokenizer, `ConstraintTables`):
  U = [scene-legal token ids, `</scene>`] + [`<world>`, `</world>`, action ids] + [`<bev_0..K-1>`]
  (a) scene span: from DFA state q a token c is allowed iff its text walks the character DFA
      of `SceneTemplate().grammar` from q (`</scene>` iff q is accepting) AND the shortest
      completion after it still fits the budget: D[q, c] = 1 + dist(next state) <= R_s with
      R_s = max_scene_tokens + 1 - s at step s, dist(q) = fewest tokens (incl. `</scene>`)
      from q to the closed span. So the span always closes within max_scene_tokens text
      tokens and parses; near the budget the model still chooses among the shortest
      completions (the forced-completion fallback).
  (b) then `<world>` (forced), exactly N steps whose mask is the `<bev_*>` range only,
      `</world>` and the action ids (forced, teacher-forced prompt tokens).
  The LM head is evaluated on the rows of U only (logits (B, |U|)); softmax over the allowed
  entries of U equals the full-vocabulary masked softmax. With a persistence prior
  (`persistence`, persistence_prior.py) the logit of z_n's current code -- the n-th code of the
  prompt's `<bev>` map -- gets + beta at each world step, before the temperature.

Choice. greedy: argmax of the masked logits (deterministic; ties -> lowest column). Sampling:
softmax(masked logits / temperature), truncated to the top-p nucleus, drawn with
`torch.multinomial(..., generator=generator)`. `logprobs` are log softmax(masked logits /
temperature) of the chosen token (1.0 for greedy) -- the distribution `masked_logprobs`
recomputes; the nucleus truncation is not part of it (exact when top_p = 1). Forced tokens have
one allowed entry: log-prob 0.

Positions. The prompt's M-RoPE positions come from `Backbone.rope_index` (with the backbone's
`spatial_grid`, the current map's cells on the grid of positions.py); generated text continues
each row's prompt one position per step; when a row closes `</scene>` at step s, its world
cells (steps s + 2 .. s + 1 + N) are rewritten to the forecast frame of that grid and the
rotary tables refreshed, so a full forward of `out.sequences` sees the same positions.

Cache (`use_cache=True`, the default). Prefill: one pass of the full backbone (ViT, M-RoPE
positions from `Backbone.rope_index`, deepstack) into a transformers `StaticCache` sized
T + G_max, which holds preallocated key/value tensors for the full-attention layers and, for
Qwen3.5, the Gated-DeltaNet conv (B, C, k) and recurrent (B, H_v, d_k, d_v) states
(`LinearAttentionLayer`: fixed size, updated in place; not a KV cache). Decode steps bypass
the model's forward: the decoder layers are called directly on (B, 1, D) with rotary tables
precomputed for every step, one preallocated key mask (B, 1, 1, T + G_max) opened one column
per step, and the embedding / LM-head rows of U taken once (peft's trainable-token wrappers
would copy the vocabulary matrix every call). After the first world step the mask is the
`<bev_*>` range for every row, so those steps read the K head rows directly (no mask work).
For the call's duration only (instance-level `forward` overrides, removed on exit; weights
untouched): the LM's LoRA linears run merged (`merge_lora`), float32 RMSNorms run as one
`F.rms_norm`, and Qwen3.5's Gated-DeltaNet layers take a single-token step of their own (the
same math as transformers' conv update + recurrent delta rule, in a few in-place ops).
`use_cache=False` recomputes the whole prefix through `Backbone.forward` every step with
transformers' own modules (the reference and the benchmark baseline; LoRA merged alike).

Timing (demo backbone, 4 layers x 256, N = 625, batch 1, one CPU thread): about 2-3 ms per
world token, transformers' `generate` about 6-8 ms; `benchmarks/bench_plan_latency.py`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..data.scene_labels import SceneTemplate
from .persistence_prior import current_codes
from .positions import world_grid_positions
from .vocab import (
    ACTION,
    BEV_OPEN,
    SCENE_CLOSE,
    SCENE_OPEN,
    WORLD_CLOSE,
    WORLD_OPEN,
    SpatialVocab,
)

INF_COST = 1 << 20  # D-table entry of an illegal token (never <= any budget)
FREE_COST = -(1 << 20)  # D-table entry of an allowed token in a non-scene (pseudo) row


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


def masked_logprobs(logits: torch.Tensor, masks: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """log softmax of `logits / temperature` over the allowed entries; -inf elsewhere.

    logits (..., V) and masks (..., V) bool (True = allowed) share their last axis: the full
    vocabulary, or the decoder's column set (`ConstrainedDecoder.columns`, logits[..., columns])
    -- the result on the allowed entries is the same. Differentiable (Stage 3 ratios).
    """
    if masks.shape != logits.shape:
        raise ValueError(f"masked_logprobs: masks {tuple(masks.shape)} must match logits {tuple(logits.shape)}")
    if not temperature > 0:
        raise ValueError(f"masked_logprobs: temperature={temperature} must be > 0")
    z = logits.float()
    if temperature != 1.0:
        z = z / temperature
    return torch.log_softmax(z.masked_fill(~masks.bool(), float("-inf")), dim=-1)


# ---------------------------------------------------------------------------------------------
# Tables (once per tokenizer)
# ---------------------------------------------------------------------------------------------
def token_texts(tokenizer, num_ids: int | None = None) -> list[str]:
    """The text each token id adds in context (byte-level 'Ġ' / SentencePiece '▁' as spaces); '' for added tokens.

    Computed as decode([anchor, id]) minus decode([anchor]) with a plain anchor token, so
    decoders that strip a leading space of a lone token do not distort it. Ids that decode
    to partial UTF-8 (U+FFFD) or lie beyond the tokenizer get ''.
    """
    n = len(tokenizer) if num_ids is None else num_ids
    anchor_ids = tokenizer.encode("a", add_special_tokens=False)
    if len(anchor_ids) != 1:
        raise ValueError(f"token_texts: the tokenizer encodes 'a' as {anchor_ids}, expected one token")
    anchor = anchor_ids[0]
    prefix = tokenizer.decode([anchor], skip_special_tokens=False, clean_up_tokenization_spaces=False)
    added = set(getattr(tokenizer, "added_tokens_decoder", {}) or {}) | set(tokenizer.all_special_ids)
    ids = list(range(min(n, len(tokenizer))))
    texts = tokenizer.batch_decode([[anchor, i] for i in ids], skip_special_tokens=False,
                                   clean_up_tokenization_spaces=False)
    out = []
    for i, t in zip(ids, texts):
        if i in added or not t.startswith(prefix) or "\ufffd" in t:
            out.append("")
        else:
            out.append(t[len(prefix):])
    return out + [""] * (n - len(ids))


class ConstraintTables:
    """Column set U, the scene DFA over it and the constraint rows, for one tokenizer + vocabulary + tail.

    columns (|U|,) long: vocabulary ids of U (module docstring for the layout).
    scene_cols: V_s, the first V_s columns (scene-legal ids, then `</scene>` at V_s - 1).
    trans (Q, V_s) long: next DFA state of each scene column (-1 illegal / `</scene>`).
    cost (Q, V_s) int32: D[q, c] = tokens to the closed span after choosing c (INF illegal).
    pseudo (P, |U|) bool: allowed columns of the non-scene rows: WORLD_OPEN, BEV, one per tail
        token, PAD (after the end). Row code r < Q: scene state r; r >= Q: pseudo row r - Q.
    program (1 + N + len(tail) + 1,) long: row codes after `</scene>`: <world>, N x BEV, tail, PAD.
    dist_start: fewest tokens of a whole scene span incl. `</scene>`.
    """

    def __init__(self, tokenizer, vocab: SpatialVocab, num_world_tokens: int, tail_ids: Sequence[int],
                 template: SceneTemplate | None = None, num_ids: int | None = None) -> None:
        if num_world_tokens < 1:
            raise ValueError(f"ConstraintTables: num_world_tokens={num_world_tokens} must be >= 1")
        self.template = template or SceneTemplate()
        grammar = self.template.grammar
        texts = token_texts(tokenizer, num_ids)
        table = grammar.token_transitions(texts)  # per state: {token id: next state}
        scene_ids = sorted({t for row in table for t in row})
        if not scene_ids:
            raise ValueError("ConstraintTables: no token of the tokenizer walks the scene grammar")
        self.vocab = vocab
        self.num_world_tokens = int(num_world_tokens)
        self.tail_ids = [int(t) for t in tail_ids]
        close_id = vocab.marker_id(SCENE_CLOSE)
        open_world = vocab.marker_id(WORLD_OPEN)
        forced = [open_world, *self.tail_ids]
        extra = list(dict.fromkeys(forced))  # forced ids, deduplicated, in order
        bev = list(range(vocab.bev_start, vocab.bev_end))
        overlap = set(extra) & (set(scene_ids) | {close_id} | set(bev))
        if overlap:
            raise ValueError(f"ConstraintTables: forced ids {sorted(overlap)} are scene or spatial tokens")
        columns = [*scene_ids, close_id, *extra, *bev]
        self.columns = torch.tensor(columns, dtype=torch.long)
        self.scene_cols = len(scene_ids) + 1
        self.close_col = self.scene_cols - 1
        col_of = {tid: c for c, tid in enumerate(columns)}
        self.bev_col0 = col_of[vocab.bev_start]

        q = grammar.num_states
        trans = np.full((q, self.scene_cols), -1, dtype=np.int64)
        for state, row in enumerate(table):
            for tid, nxt in row.items():
                trans[state, col_of[tid]] = nxt
        accepting = np.zeros(q, dtype=bool)
        accepting[list(grammar.accepting)] = True
        # dist(q): fewest tokens from q to the closed span, `</scene>` included (Bellman-Ford on the token graph).
        dist = np.where(accepting, 1, INF_COST).astype(np.int64)
        legal = trans >= 0
        safe = np.where(legal, trans, 0)
        for _ in range(q + 1):
            via = np.where(legal, dist[safe], INF_COST).min(1, initial=INF_COST) + 1
            new = np.minimum(dist, np.minimum(via, INF_COST))
            if np.array_equal(new, dist):
                break
            dist = new
        cost = np.where(legal, 1 + dist[safe], INF_COST)
        cost[:, self.close_col] = np.where(accepting, 1, INF_COST)
        cost = np.minimum(cost, INF_COST)
        self.dist_start = int(dist[0])
        if self.dist_start >= INF_COST:
            raise ValueError("ConstraintTables: the tokenizer's tokens cannot spell a complete scene text")
        self.num_states = q
        self.trans = torch.from_numpy(trans)
        self.cost = torch.from_numpy(cost.astype(np.int32))

        u = len(columns)
        rows = [[open_world], bev, *([t] for t in self.tail_ids), [self.tail_ids[-1] if self.tail_ids else open_world]]
        pseudo = torch.zeros(len(rows), u, dtype=torch.bool)
        for r, ids in enumerate(rows):
            pseudo[r, [col_of[t] for t in ids]] = True
        self.pseudo = pseudo
        self.row_world_open, self.row_bev, self.row_pad = q, q + 1, q + len(rows) - 1
        self.program = torch.tensor([self.row_world_open, *([self.row_bev] * self.num_world_tokens),
                                     *(q + 2 + j for j in range(len(self.tail_ids))), self.row_pad], dtype=torch.long)
        self.texts = texts
        self.column_texts = [texts[t] for t in columns]

    @property
    def num_columns(self) -> int:
        return int(self.columns.numel())

    def gen_length(self, scene_len: torch.Tensor | int):
        """Generated tokens of a row whose scene text has `scene_len` tokens."""
        return scene_len + 2 + self.num_world_tokens + len(self.tail_ids)

    def allowed(self, rows: torch.Tensor, budgets: torch.Tensor) -> torch.Tensor:
        """(..., |U|) bool masks of row codes `rows` (...) at scene budgets `budgets` (broadcast to rows)."""
        budgets = torch.as_tensor(budgets, device=rows.device).expand_as(rows)
        in_scene = rows < self.num_states
        cost = self.cost.to(rows.device)[rows.clamp(max=self.num_states - 1)]  # (..., V_s)
        scene = cost <= budgets.unsqueeze(-1)
        scene = F.pad(scene, (0, self.num_columns - self.scene_cols), value=False)
        pseudo = self.pseudo.to(rows.device)[(rows - self.num_states).clamp(min=0)]
        return torch.where(in_scene.unsqueeze(-1), scene, pseudo)


_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def constraint_tables(tokenizer, vocab: SpatialVocab, num_world_tokens: int, tail_ids: Sequence[int],
                      template: SceneTemplate | None = None, num_ids: int | None = None) -> ConstraintTables:
    """`ConstraintTables`, cached per tokenizer object (and vocabulary, N, tail, template, len(tokenizer))."""
    key = (len(tokenizer), num_ids, repr(vocab.to_dict()), int(num_world_tokens), tuple(int(t) for t in tail_ids),
           id(template) if template is not None else None)
    per_tok = _TABLES.setdefault(tokenizer, {})
    if key not in per_tok:
        per_tok[key] = ConstraintTables(tokenizer, vocab, num_world_tokens, tail_ids, template, num_ids)
    return per_tok[key]


# ---------------------------------------------------------------------------------------------
# Steppers: one forward per generated token
# ---------------------------------------------------------------------------------------------
def _effective_rows(module: torch.nn.Module, ids: torch.Tensor) -> torch.Tensor:
    """Rows `ids` of an embedding / LM-head weight as the forward pass uses them (peft token deltas swapped in)."""
    adapter = getattr(module, "token_adapter", None)
    base = adapter.base_layer.weight if adapter is not None else module.weight
    ids = ids.to(base.device)
    rows = base.index_select(0, ids).clone()
    if adapter is None or getattr(adapter, "disable_adapters", False) or getattr(adapter, "merged", False):
        return rows
    for name in adapter.active_adapters:
        if name not in adapter.trainable_tokens_delta:
            continue
        token_idx = torch.as_tensor(adapter.token_indices[name], device=base.device)
        delta = adapter.trainable_tokens_delta[name]
        slot = torch.full((base.shape[0],), -1, dtype=torch.long, device=base.device)
        slot[token_idx] = torch.arange(token_idx.numel(), device=base.device)
        where = slot[ids]  # (|U|,) row of the delta, -1 = a frozen row
        hit = where >= 0
        rows[hit] = delta[where[hit]].to(rows)
    return rows


class _MergedLoRA:
    """Context: every vanilla peft LoRA linear under `root` forwards as F.linear(x, W + sum_a delta_a, b).

    The merged weights are computed on entry (one copy per adapted linear); on exit the
    instance-level `forward` overrides are removed, so the modules and their weights are
    exactly as before. Layers with adapters disabled / already merged / a LoRA variant
    (DoRA, ...) keep their own forward.
    """

    def __init__(self, root: torch.nn.Module, enabled: bool = True) -> None:
        self.patched: list[torch.nn.Module] = []
        self.root, self.enabled = root, enabled

    def __enter__(self) -> _MergedLoRA:
        if not self.enabled:
            return self
        try:
            from peft.tuners.lora import LoraLayer
        except ImportError:  # pragma: no cover - peft is a dependency
            return self
        for m in self.root.modules():
            if not isinstance(m, LoraLayer) or not isinstance(getattr(m, "base_layer", None), torch.nn.Linear):
                continue
            if m.disable_adapters or m.merged or any(a in m.lora_variant for a in m.active_adapters):
                continue
            active = [a for a in m.active_adapters if a in m.lora_A]
            base = m.base_layer
            w = base.weight
            if active:
                w = w + sum(m.get_delta_weight(a) for a in active).to(w.dtype)
            m.forward = functools.partial(F.linear, weight=w.detach(), bias=base.bias)
            self.patched.append(m)
        return self

    def __exit__(self, *exc) -> None:
        for m in self.patched:
            del m.forward
        self.patched.clear()


# RMSNorm classes of the LM -> whether the scale is (1 + weight) (Qwen3.5) or weight (Qwen3-VL, Qwen2.5-VL)
_RMS_NORMS = {"Qwen3_5RMSNorm": True, "Qwen3VLTextRMSNorm": False, "Qwen2RMSNorm": False}


class _FusedNorms:
    """Context: the LM's float32 RMSNorm modules forward as one `F.rms_norm` (scale precomputed) instead of 7 ops.

    Same math as the transformers classes in `_RMS_NORMS` (float32 throughout); other dtypes and
    classes keep their own forward. Instance-level overrides, removed on exit.
    """

    def __init__(self, root: torch.nn.Module, enabled: bool = True) -> None:
        self.root, self.enabled, self.patched = root, enabled, []

    def __enter__(self) -> _FusedNorms:
        if not self.enabled:
            return self
        for m in self.root.modules():
            offset = _RMS_NORMS.get(type(m).__name__)
            w = getattr(m, "weight", None)
            eps = getattr(m, "variance_epsilon", getattr(m, "eps", None))
            if offset is None or w is None or eps is None or w.dtype != torch.float32 or w.ndim != 1:
                continue
            scale = (1.0 + w.detach()) if offset else w.detach()
            m.forward = functools.partial(F.rms_norm, normalized_shape=(w.shape[0],), weight=scale, eps=float(eps))
            self.patched.append(m)
        return self

    def __exit__(self, *exc) -> None:
        for m in self.patched:
            del m.forward
        self.patched.clear()


def _gated_deltanet_step(m: torch.nn.Module, cache, hidden_states: torch.Tensor, **kwargs) -> torch.Tensor:
    """One cached decode token through a Qwen3.5 Gated-DeltaNet layer `m`: (B, 1, D) -> (B, 1, D).

    The math of transformers' single-token path (causal_conv1d_update + the recurrent gated
    delta rule with q/k l2-norm), written as a handful of in-place tensor ops on the cache's
    conv state (B, C, k) and recurrent state (B, H_v, d_k, d_v).
    """
    b = hidden_states.shape[0]
    li = m.layer_idx
    conv = cache.get_conv_state(li)
    state = cache.get_recurrent_state(li)
    x = hidden_states[:, 0]
    qkv = m.in_proj_qkv(x)  # (B, C)
    z = m.in_proj_z(x)
    beta = m.in_proj_b(x).float().sigmoid()  # (B, H_v)
    g = -m.A_log.float().exp() * F.softplus(m.in_proj_a(x).float() + m.dt_bias)
    conv[..., :-1] = conv[..., 1:].clone()
    conv[..., -1] = qkv
    cache.increase_count(li, 0)
    y = (conv * m.conv1d.weight[:, 0]).sum(-1)
    if m.conv1d.bias is not None:
        y = y + m.conv1d.bias
    y = F.silu(y)
    q, k, v = torch.split(y, [m.key_dim, m.key_dim, m.value_dim], dim=-1)
    rep = m.num_v_heads // m.num_k_heads
    q = q.reshape(b, m.num_k_heads, m.head_k_dim).float()
    k = k.reshape(b, m.num_k_heads, m.head_k_dim).float()
    if rep > 1:
        q, k = q.repeat_interleave(rep, 1), k.repeat_interleave(rep, 1)
    q = q * torch.rsqrt((q * q).sum(-1, keepdim=True) + 1e-6) / (m.head_k_dim ** 0.5)
    k = k * torch.rsqrt((k * k).sum(-1, keepdim=True) + 1e-6)
    v = v.reshape(b, m.num_v_heads, m.head_v_dim).float()
    s32 = state if state.dtype == torch.float32 else state.float()
    s32.mul_(g.exp()[..., None, None])
    delta = (v - (s32 * k[..., None]).sum(-2)) * beta[..., None]  # (B, H_v, d_v)
    s32.add_(k[..., None] * delta[..., None, :])
    o = (s32 * q[..., None]).sum(-2)  # (B, H_v, d_v)
    if s32 is not state:
        state.copy_(s32)
    o = m.norm(o.reshape(-1, m.head_v_dim).to(x.dtype), z.reshape(-1, m.head_v_dim))
    return m.out_proj(o.reshape(b, 1, -1))


class _FastLinearAttention:
    """Context: Qwen3.5 Gated-DeltaNet layers of `layers` take `_gated_deltanet_step` for (B, 1) inputs with `cache`."""

    def __init__(self, layers: Sequence[torch.nn.Module], cache) -> None:
        self.mods = [layer.linear_attn for layer in layers if getattr(layer, "linear_attn", None) is not None
                     and type(layer.linear_attn).__name__ == "Qwen3_5GatedDeltaNet"]
        self.cache = cache

    def __enter__(self) -> _FastLinearAttention:
        for m in self.mods:
            def forward(hidden_states, cache=None, attention_mask=None, _m=m, **kwargs):
                if cache is self.cache and hidden_states.shape[1] == 1:
                    return _gated_deltanet_step(_m, cache, hidden_states)
                return type(_m).forward(_m, hidden_states, cache=cache, attention_mask=attention_mask, **kwargs)
            m.forward = forward
        return self

    def __exit__(self, *exc) -> None:
        for m in self.mods:
            m.__dict__.pop("forward", None)


class _RecomputeStepper:
    """Reference stepper: the whole prefix through `Backbone.forward` at every step (no cache)."""

    def __init__(self, bb, ids, mask, positions, pixel_values, image_grid_thw, mm_token_type_ids, gen_max) -> None:
        b, t = ids.shape
        self.bb, self.t = bb, t
        pad = bb.tokenizer.pad_token_id or 0
        self.ids = torch.cat([ids, ids.new_full((b, gen_max), pad)], 1)
        self.mask = torch.cat([mask, mask.new_ones(b, gen_max)], 1)
        self.positions = positions
        self.mm = None if mm_token_type_ids is None else torch.cat([mm_token_type_ids, mm_token_type_ids.new_zeros(b, gen_max)], 1)
        self.vision = {"pixel_values": pixel_values, "image_grid_thw": image_grid_thw}

    def prefill(self) -> torch.Tensor:
        return self._run(self.t)

    def refresh(self) -> None:
        """The positions tensor was updated in place; it is read at every step."""

    def step(self, token_ids: torch.Tensor, s: int) -> torch.Tensor:
        self.ids[:, self.t + s] = token_ids
        return self._run(self.t + s + 1)

    def _run(self, n: int) -> torch.Tensor:
        out = self.bb(input_ids=self.ids[:, :n], attention_mask=self.mask[:, :n], position_ids=self.positions[:, :, :n],
                      mm_token_type_ids=None if self.mm is None else self.mm[:, :n], compute_logits=False, **self.vision)
        return out.hidden_states[:, -1]


class _CachedStepper:
    """Prefill into a StaticCache, then the decoder layers one token at a time (module docstring)."""

    def __init__(self, bb, ids, mask, positions, pixel_values, image_grid_thw, mm_token_type_ids, gen_max,
                 embed_rows: torch.Tensor) -> None:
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
                      position_ids=positions, cache=self.cache, use_cache=True, compute_logits=False)
        self.fast = _FastLinearAttention(self.layers, self.cache).__enter__()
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


# ---------------------------------------------------------------------------------------------
# The decoder
# ---------------------------------------------------------------------------------------------
def to_left_padding(input_ids: torch.Tensor, attention_mask: torch.Tensor,
                    *others: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    """Shift each row so its tokens end at the last column (left padding); `others` (B, T) shift alike."""
    mask = attention_mask.bool()
    t = input_ids.shape[1]
    lengths = mask.sum(1)
    # a row is contiguous iff its tokens occupy [first, first + length)
    first = torch.where(mask.any(1), mask.float().argmax(1), torch.zeros_like(lengths))
    cols = torch.arange(t, device=input_ids.device)[None]
    contiguous = (mask == ((cols >= first[:, None]) & (cols < (first + lengths)[:, None]))).all()
    if not bool(contiguous):
        raise ValueError("attention_mask: each row's tokens must be one contiguous run (left or right padding)")
    shift = t - (first + lengths)  # roll right by this much
    src = (cols - shift[:, None]) % t
    out = [torch.gather(x, 1, src) if x is not None else None for x in (input_ids, attention_mask, *others)]
    return tuple(out)


class ConstrainedDecoder:
    """The constrained reasoning decode of one backbone (module docstring).

    backbone: a `Backbone` with a spatial vocabulary (its `vocab`).
    num_world_tokens: N, the world codes per sample.
    action_ids: the teacher-forced action prompt after `</world>` (default: [`<action>`]).
    template: the scene template (default SceneTemplate()).
    persistence: the model's PersistencePrior (persistence_prior.py) or None: its beta is added to
        the logit of each cell's current code (read from the prompt) at every world step.
    """

    def __init__(self, backbone, num_world_tokens: int, action_ids: Sequence[int] | None = None,
                 template: SceneTemplate | None = None, persistence=None) -> None:
        if backbone.vocab is None:
            raise ValueError("ConstrainedDecoder: the backbone has no spatial vocabulary (build it with num_codes=K)")
        self.bb = backbone
        self.vocab = backbone.vocab
        self.template = template or SceneTemplate()
        self.action_ids = [self.vocab.marker_id(ACTION)] if action_ids is None else [int(a) for a in action_ids]
        self.tail_ids = [self.vocab.marker_id(WORLD_CLOSE), *self.action_ids]
        self.tables = constraint_tables(backbone.tokenizer, self.vocab, num_world_tokens, self.tail_ids, template,
                                        num_ids=backbone.num_embeddings)
        self.num_world_tokens = int(num_world_tokens)
        self.persistence = persistence

    @property
    def columns(self) -> torch.Tensor:
        """(|U|,) vocabulary ids of the constrained column set."""
        return self.tables.columns

    def allowed_masks(self, out: ReasoningOutput, full_vocab: bool = False) -> torch.Tensor:
        """(B, G, |U|) bool masks of every generated position (all False after a row's end).

        full_vocab: scatter them into (B, G, V) over the backbone's vocabulary instead.
        """
        m = self.tables.allowed(out.mask_rows, out.budgets[None, :]) & out.generated_mask[..., None]
        if not full_vocab:
            return m
        full = torch.zeros(*m.shape[:2], self.bb.num_embeddings, dtype=torch.bool, device=m.device)
        full[..., self.tables.columns.to(m.device)] = m
        return full

    @torch.no_grad()
    def generate(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                 pixel_values: torch.Tensor | None = None, image_grid_thw: torch.Tensor | None = None,
                 mm_token_type_ids: torch.Tensor | None = None, config: DecodingConfig | None = None,
                 generator: torch.Generator | None = None) -> ReasoningOutput:
        """Decode scene, world and action segments for a batch of prompt prefixes (module docstring)."""
        cfg = config or DecodingConfig()
        t_start = time.perf_counter()
        tb = self.tables
        bb = self.bb
        if tb.dist_start > cfg.max_scene_tokens + 1:
            raise ValueError(f"DecodingConfig: max_scene_tokens={cfg.max_scene_tokens} is below the shortest scene text "
                             f"in this tokenizer's tokens ({tb.dist_start - 1} tokens)")
        if input_ids.ndim != 2:
            raise ValueError(f"input_ids must be (B, T), got {tuple(input_ids.shape)}")
        device = bb.hf_model.device
        input_ids = input_ids.to(device)
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        attention_mask = attention_mask.to(device).long()
        if mm_token_type_ids is None and image_grid_thw is not None:
            mm_token_type_ids = bb.processor.mm_token_type_ids(input_ids)
        ids, mask, mm = to_left_padding(input_ids, attention_mask,
                                        None if mm_token_type_ids is None else mm_token_type_ids.to(device))
        scene_open = self.vocab.marker_id(SCENE_OPEN)
        if not bool((ids[:, -1] == scene_open).all()) or not bool(mask[:, -1].all()):
            raise ValueError(f"every prompt must end with the {SCENE_OPEN} marker (id {scene_open}); last ids "
                             f"{ids[:, -1].tolist()}")
        b = ids.shape[0]
        n, q = self.num_world_tokens, tb.num_states
        gen_max = int(tb.gen_length(cfg.max_scene_tokens))
        positions, _ = bb.rope_index(ids, image_grid_thw.to(device) if image_grid_thw is not None else None, mask)
        positions = positions.to(device)
        start = positions.masked_fill(~mask.bool()[None], 0).amax(dim=(0, 2)) + 1  # (B,) next text position
        positions = torch.cat([positions, (start[:, None] + torch.arange(gen_max, device=device))[None].expand(3, b, -1)
                               .to(positions.dtype)], 2)
        grid = bb.spatial_grid
        if grid is not None:  # the world cells join the current map's M-RoPE grid (positions.py)
            bev_at = (ids == self.vocab.marker_id(BEV_OPEN)).float().argmax(1) + 1  # (B,) first current cell
            if not bool((ids == self.vocab.marker_id(BEV_OPEN)).any(1).all()):
                raise ValueError(f"bev_positions='grid': every prompt must hold its current map after {BEV_OPEN}")
            grid_base = positions[0, torch.arange(b, device=device), bev_at]  # (B,) P
        if pixel_values is not None:
            pixel_values = pixel_values.to(device)
        if image_grid_thw is not None:
            image_grid_thw = image_grid_thw.to(device)

        cols = tb.columns.to(device)
        head_rows = _effective_rows(bb.hf_model.lm_head, cols).float()  # (|U|, D) LM-head rows of U
        embed_rows = _effective_rows(bb.get_input_embeddings(), cols)  # (|U|, D) input-embedding rows of U
        was_training = bb.training
        bb.eval()
        lm = bb.hf_model.model.language_model
        merged = _MergedLoRA(lm, cfg.merge_lora)
        norms = _FusedNorms(lm, cfg.use_cache)  # the reference (no-cache) path keeps transformers' own norms
        stepper = None
        try:
            merged.__enter__()
            norms.__enter__()
            if cfg.use_cache:
                stepper = _CachedStepper(bb, ids, mask, positions, pixel_values, image_grid_thw, mm, gen_max, embed_rows)
            else:
                stepper = _RecomputeStepper(bb, ids, mask, positions, pixel_values, image_grid_thw, mm, gen_max)
            h = stepper.prefill()
            marks = {"prefill": _clock(device)}
            hidden = torch.zeros(b, gen_max, h.shape[-1], dtype=h.dtype, device=device)
            chosen = torch.zeros(b, gen_max, dtype=torch.long, device=device)
            logprobs = torch.zeros(b, gen_max, dtype=torch.float32, device=device)
            rows_log = torch.full((b, gen_max), tb.row_pad, dtype=torch.long, device=device)
            budgets = torch.zeros(gen_max, dtype=torch.long, device=device)
            state = torch.zeros(b, dtype=torch.long, device=device)
            close_step = torch.full((b,), -1, dtype=torch.long, device=device)
            program = tb.program.to(device)
            trans, cost, pseudo = tb.trans.to(device), tb.cost.to(device), tb.pseudo.to(device)
            pad_cols = torch.zeros(b, tb.num_columns - tb.scene_cols, dtype=torch.bool, device=device)
            temperature = 1.0 if cfg.greedy else float(cfg.temperature)
            end = gen_max
            world = (gen_max, gen_max)  # steps where every row is inside <world> (set once all rows closed)
            bev_rows = head_rows[tb.bev_col0: tb.bev_col0 + self.vocab.num_codes]  # (K, D)
            prior = self.persistence
            # the persistence prior: the current code of each cell, read from the prompt
            # (B, N, S) the current code(s) each cell's prior copies, (B, N, S) whether on the map
            src, src_ok = (None, None) if prior is None else prior.sources(current_codes(ids, self.vocab, n))

            def current_code(step: int) -> tuple[torch.Tensor, torch.Tensor]:
                """(B, S) source codes of the cell each row decodes at `step`, (B, S) bool: on the map and the
                row inside <world>."""
                j = step - close_step - 2  # z_1 is chosen two steps after </scene>
                inside = (close_step >= 0) & (j >= 0) & (j < n)
                at = j.clamp(0, n - 1)[:, None, None].expand(-1, 1, src.shape[-1])
                return src.gather(1, at)[:, 0], src_ok.gather(1, at)[:, 0] & inside[:, None]

            s = 0
            while s < end:
                budget = cfg.max_scene_tokens + 1 - s
                if s == world[0] and world[0] < world[1]:
                    marks["scene"] = _clock(device)
                elif s == world[1] and world[0] < world[1]:
                    marks["world"] = _clock(device)
                if world[0] <= s < world[1]:
                    # fast path: all rows decode world codes, the mask is the <bev_*> range itself
                    logits = h.float() @ bev_rows.T  # (B, K)
                    if prior is not None:
                        logits = prior.add(logits, *current_code(s), hidden=h.float())
                    logp = torch.log_softmax(logits / temperature, -1)  # (B, K)
                    tok = (logp.argmax(-1) if cfg.greedy else _sample(logp, cfg.top_p, generator))
                    logprobs[:, s] = logp.gather(1, tok[:, None])[:, 0]
                    tok = tok + tb.bev_col0
                    rows_log[:, s] = tb.row_bev
                else:
                    closed = close_step >= 0
                    offset = (s - close_step - 1).clamp(0, program.numel() - 1)
                    row = torch.where(closed, program[offset], state)
                    scene_allowed = torch.cat([cost.index_select(0, state) <= budget, pad_cols], 1)
                    allowed = torch.where(closed[:, None], pseudo.index_select(0, (row - q).clamp(min=0)),
                                          scene_allowed)
                    logits = h.float() @ head_rows.T  # (B, |U|)
                    if prior is not None:
                        code, ok = current_code(s)
                        logits = prior.add(logits, code + tb.bev_col0, ok, hidden=h.float())
                    logp = masked_logprobs(logits, allowed, temperature)  # (B, |U|)
                    tok = logp.argmax(-1) if cfg.greedy else _sample(logp, cfg.top_p, generator)
                    logprobs[:, s] = logp.gather(1, tok[:, None])[:, 0]
                    rows_log[:, s] = row
                    if end == gen_max:  # scene DFA and the closing of the span
                        in_scene = ~closed
                        nxt = trans.index_select(0, state).gather(1, tok.clamp(max=tb.scene_cols - 1)[:, None])[:, 0]
                        state = torch.where(in_scene & (tok < tb.close_col), nxt, state)
                        close_step = torch.where(in_scene & (tok == tb.close_col), torch.full_like(close_step, s),
                                                 close_step)
                        if grid is not None and bool((close_step == s).any()):
                            # z_1..z_N of these rows come at steps s + 2 .. s + 1 + N
                            rows = (close_step == s).nonzero(as_tuple=True)[0]
                            at = ids.shape[1] + s + 2 + torch.arange(n, device=device)
                            positions[:, rows[:, None], at] = world_grid_positions(grid_base[rows], grid)
                            stepper.refresh()
                        if bool((close_step >= 0).all()):
                            lo, hi = int(close_step.max()), int(close_step.min())
                            end = int(tb.gen_length(lo))
                            world = (lo + 2, hi + 2 + n)  # z_1 of the last row to close .. z_N of the first
                chosen[:, s] = tok
                budgets[s] = budget
                h = stepper.step(tok if cfg.use_cache else cols[tok], s)
                hidden[:, s] = h
                s += 1
            marks["tail"] = _clock(device)
        finally:
            if stepper is not None and hasattr(stepper, "close"):
                stepper.close()
            norms.__exit__(None, None, None)
            merged.__exit__(None, None, None)
            bb.train(was_training)
        out = self._assemble(ids, mask, chosen[:, :end], hidden[:, :end], logprobs[:, :end], rows_log[:, :end],
                             budgets[:end], close_step)
        prev, timings = t_start, {}
        for phase in ("prefill", "scene", "world", "tail"):
            timings[phase] = marks.get(phase, prev) - prev
            prev = marks.get(phase, prev)
        if "scene" not in marks:  # no common world window: everything after the prefill counts as scene + tail
            timings["tail"] = marks["tail"] - marks["prefill"]
        out.timings = timings
        return out

    def _assemble(self, ids, mask, chosen, hidden, logprobs, rows, budgets, scene_len) -> ReasoningOutput:
        tb = self.tables
        b, t = ids.shape
        g = chosen.shape[1]
        device = ids.device
        n, a = self.num_world_tokens, len(self.action_ids)
        cols = tb.columns.to(device)
        steps = torch.arange(g, device=device)[None]
        gen_len = tb.gen_length(scene_len)
        gen_mask = steps < gen_len[:, None]
        pad = self.bb.tokenizer.pad_token_id or 0
        generated = torch.where(gen_mask, cols[chosen], torch.full_like(chosen, pad))
        free = gen_mask & ((steps <= scene_len[:, None]) | ((steps >= scene_len[:, None] + 2)
                                                            & (steps < scene_len[:, None] + 2 + n)))
        logprobs = torch.where(gen_mask, logprobs, torch.zeros_like(logprobs))
        d = hidden.shape[-1]

        def take(offsets: torch.Tensor) -> torch.Tensor:  # (B, L) generated indices -> (B, L, D)
            return torch.gather(hidden, 1, offsets.clamp(0, g - 1)[..., None].expand(-1, -1, d))

        world_idx = scene_len[:, None] + 2 + torch.arange(n, device=device)[None]
        world_ids = torch.gather(generated, 1, world_idx)
        s_max = int(scene_len.max().item()) if b else 0
        scene_idx = torch.arange(s_max, device=device)[None].expand(b, -1)
        scene_mask = scene_idx < scene_len[:, None]
        scene_hidden = take(scene_idx) * scene_mask[..., None]
        action_idx = scene_len[:, None] + 3 + n + torch.arange(a, device=device)[None]
        texts = ["".join(tb.column_texts[c] for c in chosen[i, : int(scene_len[i])].tolist()) for i in range(b)]
        return ReasoningOutput(
            sequences=torch.cat([ids, generated], 1), attention_mask=torch.cat([mask, gen_mask.long()], 1),
            prompt_length=t, generated=generated, generated_mask=gen_mask, logprobs=logprobs, free_mask=free,
            scene_texts=texts, scene_lengths=scene_len, gen_lengths=gen_len,
            world_codes=self.vocab.ids_to_codes(world_ids), world_hidden=take(world_idx), scene_hidden=scene_hidden,
            scene_mask=scene_mask, action_hidden=take(action_idx), mask_rows=rows, budgets=budgets)


def _clock(device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def _sample(logp: torch.Tensor, top_p: float, generator: torch.Generator | None) -> torch.Tensor:
    """Draw one column per row from exp(logp) (rows sum to 1), restricted to the top-p nucleus."""
    probs = logp.exp()
    if top_p < 1.0:
        sorted_p, order = probs.sort(-1, descending=True)
        keep = (sorted_p.cumsum(-1) - sorted_p) < top_p  # the first entry is always kept
        sorted_p = sorted_p * keep
        probs = torch.zeros_like(probs).scatter_(1, order, sorted_p)
    return torch.multinomial(probs, 1, generator=generator)[:, 0]
