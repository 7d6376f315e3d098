"""The decode's constraint tables, built once per tokenizer: the legal token columns U, the scene grammar's
D-table, the masks of every phase, and the masked distribution training recomputes (`masked_logprobs`).
See decoder.py's docstring, "Constraints".
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ...data.scene.template import SceneTemplate
from ..vocab import SCENE_CLOSE, WORLD_OPEN, SpatialVocab

INF_COST = 1 << 20  # D-table entry of an illegal token (never <= any budget)
FREE_COST = -(1 << 20)  # D-table entry of an allowed token in a non-scene (pseudo) row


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


