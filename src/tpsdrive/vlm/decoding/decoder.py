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

import time
from collections.abc import Sequence

import torch

from ...data.scene.template import SceneTemplate
from ..persistence_prior import current_codes
from ..positions import world_grid_positions
from ..vocab import ACTION, BEV_OPEN, SCENE_OPEN, WORLD_CLOSE
from .config import DecodingConfig, ReasoningOutput
from .constraints import constraint_tables, masked_logprobs
from .fast_paths import FusedNorms, MergedLoRA, effective_rows
from .steppers import CachedStepper, RecomputeStepper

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
                 template: SceneTemplate | None = None, persistence=None, residual_inputs=None,
                 motion_inputs=None) -> None:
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
        self.residual_inputs = residual_inputs  # ResidualInputEmbedding (vlm/residual_inputs.py) or None
        self.motion_inputs = motion_inputs  # MotionInputEmbedding (vlm/motion_inputs.py) or None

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
                 generator: torch.Generator | None = None,
                 current_residual: torch.Tensor | None = None,
                 current_motion: torch.Tensor | None = None) -> ReasoningOutput:
        """Decode scene, world and action segments for a batch of prompt prefixes (module docstring).

        current_residual (B, L-1, N) / current_motion (B, n_motion): the prompts' residual codes / ego-motion values
        of B_t, required when the decoder has residual / motion inputs (their offsets enter the prefill)."""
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
        offsets = None
        if self.residual_inputs is not None:
            if current_residual is None:
                raise ValueError("ConstrainedDecoder.generate: this model reads B_t's residual codes (residual_inputs); "
                                 f"pass current_residual ({b}, L-1, {n})")
            offsets = self.residual_inputs(ids, current_residual.to(device), self.vocab)  # (B, T, D)
        if self.motion_inputs is not None:
            if current_motion is None:
                raise ValueError("ConstrainedDecoder.generate: this model reads B_t's ego-motion values (motion_inputs); "
                                 f"pass current_motion ({b}, {self.motion_inputs.num_motion})")
            moved = self.motion_inputs(ids, current_motion.to(device), self.vocab, n)  # (B, T, D)
            offsets = moved if offsets is None else offsets + moved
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
        head_rows = effective_rows(bb.hf_model.lm_head, cols).float()  # (|U|, D) LM-head rows of U
        embed_rows = effective_rows(bb.get_input_embeddings(), cols)  # (|U|, D) input-embedding rows of U
        was_training = bb.training
        bb.eval()
        lm = bb.hf_model.model.language_model
        merged = MergedLoRA(lm, cfg.merge_lora)
        norms = FusedNorms(lm, cfg.use_cache)  # the reference (no-cache) path keeps transformers' own norms
        stepper = None
        try:
            merged.__enter__()
            norms.__enter__()
            if cfg.use_cache:
                stepper = CachedStepper(bb, ids, mask, positions, pixel_values, image_grid_thw, mm, gen_max, embed_rows,
                                        offsets)
            else:
                stepper = RecomputeStepper(bb, ids, mask, positions, pixel_values, image_grid_thw, mm, gen_max, offsets)
            h = stepper.prefill()
            marks = {"prefill": clock(device)}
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
                    marks["scene"] = clock(device)
                elif s == world[1] and world[0] < world[1]:
                    marks["world"] = clock(device)
                if world[0] <= s < world[1]:
                    # fast path: all rows decode world codes, the mask is the <bev_*> range itself
                    logits = h.float() @ bev_rows.T  # (B, K)
                    if prior is not None:
                        logits = prior.add(logits, *current_code(s), hidden=h.float())
                    logp = torch.log_softmax(logits / temperature, -1)  # (B, K)
                    tok = (logp.argmax(-1) if cfg.greedy else sample_choice(logp, cfg.top_p, generator))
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
                    tok = logp.argmax(-1) if cfg.greedy else sample_choice(logp, cfg.top_p, generator)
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
            marks["tail"] = clock(device)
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


def clock(device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def sample_choice(logp: torch.Tensor, top_p: float, generator: torch.Generator | None) -> torch.Tensor:
    """Draw one column per row from exp(logp) (rows sum to 1), restricted to the top-p nucleus."""
    probs = logp.exp()
    if top_p < 1.0:
        sorted_p, order = probs.sort(-1, descending=True)
        keep = (sorted_p.cumsum(-1) - sorted_p) < top_p  # the first entry is always kept
        sorted_p = sorted_p * keep
        probs = torch.zeros_like(probs).scatter_(1, order, sorted_p)
    return torch.multinomial(probs, 1, generator=generator)[:, 0]
