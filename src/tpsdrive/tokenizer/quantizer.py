"""Residual vector quantizer of the Agent-Centric Tokenizer (paper Sec. 3.2, Eq. 1).

Level 1 quantises the encoder output e by its nearest entry of the primary codebook V_1
(squared Euclidean distance, Eq. 1); level l >= 2 quantises what the earlier levels left,
r_l = e - sum_{k<l} q^(k), with codebook V_l. The decoder sees sum_l q^(l).

Code search
-----------
argmin_m ||x - v_m||^2 = argmin_m (||x||^2 - 2 x.v_m + ||v_m||^2). ||x||^2 is the same for
every m, so the search is ONE fused ``addmm(||V||^2, x, V^T, alpha=-2)`` per level (rows in
chunks of `search_chunk_rows`, into one reused block) followed by a min over K; the (N, K, D) difference tensor is never
formed. `benchmarks/bench_vq.py` times it against the bare matmuls.

Training signals, per level l (r_l the level's input, q_l its quantised output):
  commit_l = ||r_l - sg(q_l)||^2 (mean), trains the encoder (weighted by beta in the loss);
  vq_l     = ||sg(r_l) - q_l||^2 (mean), trains the entries, only with codebook_update="grad";
  with codebook_update="ema" the entries are EMA means of their assigned inputs (Laplace-
  smoothed cluster sizes), i.e. on-line k-means, and vq_l is 0.
Gradients to the encoder pass the quantiser by the straight-through estimator. When the
encoder is frozen (the residual phase), `straight_through=False` returns the code vectors
themselves, so L_rec through the frozen decoder reaches the residual codebooks ("grad" mode).
Codes whose EMA usage count falls below `dead_code_threshold` are restarted from random rows of
the current batch. All randomness (k-means init, restarts) takes a `torch.Generator`.
EMA statistics and restarts are per process: under data parallelism "ema" codebooks (and
restarted codes) would diverge across ranks (all-reduce / broadcast them; not done here).

ema vs grad, measured (the default, "grad", is the better one)
-------------------------------------------------------------
``.venv/bin/python benchmarks/bench_vq.py --updates`` (CPU, fixed seeds): structured maps
(a road band + 1-4 Gaussian blobs), 8 x 32 x 32 input, downsample 4 (8 x 8 latent), D' = 16,
K = 64 at each of L = 3 levels, hidden 32, batch 16, Adam 2e-3, k-means init,
dead_code_threshold 0.01; 300 primary-phase steps then 150 residual-phase steps, same data,
seeds and budget for both. Evaluated on 256 held-out maps (eval mode):

    update  V1 codes used  V1 perplexity  rec MSE levels=1  rec MSE levels=3  V2/V3 used  V2/V3 ppl
    ema     23/64          13.5           0.00417           0.00435           64, 64      46.9, 43.4
    grad    30/64          11.5           0.00399           0.00398           64, 64      23.3, 25.2

"grad" uses more of V1 and reconstructs better with 1 and with 3 levels; "ema" has a flatter V1
histogram (perplexity). With "ema" the residual levels even raise the error, likely because EMA
fits V2..V_L to the latent residual (k-means) while the frozen decoder was trained on q^(1)
only, so a latent closer to e need not be a better decoder input; "grad" trains V2..V_L through the decoder
(L_rec, as the paper's residual phase prescribes). One seed, a small task: the gaps are small
and V1 usage is low for both at 300 steps (restarts at threshold 0.01 need ~460 idle steps).
"grad" also needs no all-reduce of EMA statistics under data parallelism. Hence the default.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .configuration import TokenizerConfig


def nearest_code(x: torch.Tensor, codebook: torch.Tensor, chunk_rows: int = 0) -> torch.Tensor:
    """Index of the nearest codebook entry (squared Euclidean, Eq. 1) of every row.

    x: (N, D) rows; codebook: (K, D). Returns (N,) int64. One matmul per chunk of rows into a
    reused (chunk_rows, K) distance block (chunk_rows = 0: all N rows at once), then a min
    over K; chunks small enough to stay in cache make the min nearly free (bench_vq.py).
    """
    x = x.detach().float()
    codebook = codebook.detach().float()
    sq = (codebook * codebook).sum(1)  # (K,) ||v_m||^2 (||x||^2 is constant per row: dropped)
    cb_t = codebook.t()  # (D, K)
    n, k = x.shape[0], codebook.shape[0]
    step = n if chunk_rows <= 0 else min(chunk_rows, n)
    dist = x.new_empty(step, k)  # (chunk, K) ||v||^2 - 2 x.v
    best = x.new_empty(step)
    out = torch.empty(n, dtype=torch.long, device=x.device)
    for s in range(0, n, step):
        m = min(step, n - s)
        torch.addmm(sq, x[s:s + m], cb_t, beta=1.0, alpha=-2.0, out=dist[:m])
        torch.min(dist[:m], 1, out=(best[:m], out[s:s + m]))
    return out


def _randint(high: int, size: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    dev = generator.device if generator is not None else device
    return torch.randint(high, (size,), generator=generator, device=dev).to(device)


def _randperm(n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    dev = generator.device if generator is not None else device
    return torch.randperm(n, generator=generator, device=dev).to(device)


def kmeans(x: torch.Tensor, k: int, iters: int, generator: torch.Generator | None = None,
           chunk_rows: int = 0) -> torch.Tensor:
    """(k, D) centroids of x (N, D) by `iters` Lloyd iterations from k random rows.

    Rows are drawn without replacement when N >= k, else with replacement (duplicates stay
    duplicates; the dead-code restart moves them later). Empty clusters keep their centroid.
    """
    x = x.detach().float()
    n = x.shape[0]
    pick = _randperm(n, generator, x.device)[:k] if n >= k else _randint(n, k, generator, x.device)
    c = x[pick].clone()  # (k, D)
    for _ in range(iters):
        idx = nearest_code(x, c, chunk_rows)
        counts = torch.bincount(idx, minlength=k).to(x.dtype)  # (k,)
        sums = torch.zeros_like(c).index_add_(0, idx, x)  # (k, D)
        full = counts > 0
        c[full] = sums[full] / counts[full, None]
    return c


class Codebook(nn.Module):
    """One level's codebook V_l: entries (K, D') and its EMA statistics.

    Buffers: cluster_size (K,) EMA usage counts (both modes; they drive the dead-code restart
    and, in "ema" mode, the Laplace-smoothed means); embed_sum (K, D') EMA sums of assigned
    rows ("ema" mode); initted () whether the data-dependent init has run.
    """

    def __init__(self, size: int, dim: int, config: TokenizerConfig) -> None:
        super().__init__()
        self.config = config
        self.embed = nn.Parameter(torch.randn(size, dim))  # (K, D')
        # One pseudo-observation per code: an unused code keeps its position under EMA and
        # its count decays from 1 towards the dead-code threshold.
        self.register_buffer("cluster_size", torch.ones(size))
        self.register_buffer("embed_sum", self.embed.detach().clone())
        self.register_buffer("initted", torch.tensor(config.init == "random"))
        self._trainable = True
        self.set_trainable(True)

    @property
    def size(self) -> int:
        return self.embed.shape[0]

    @property
    def trainable(self) -> bool:
        return self._trainable

    def set_trainable(self, trainable: bool) -> None:
        """A frozen codebook is never updated (no grad, no EMA, no init, no restart)."""
        self._trainable = trainable
        self.embed.requires_grad_(trainable and self.config.codebook_update == "grad")

    @torch.no_grad()
    def init_from(self, x: torch.Tensor, generator: torch.Generator | None) -> None:
        """k-means init on x (N, D'), the level's inputs of the first training batch."""
        c = kmeans(x, self.size, self.config.kmeans_iters, generator, self.config.search_chunk_rows)
        self.embed.copy_(c)
        self.embed_sum.copy_(c)
        self.cluster_size.fill_(1.0)
        self.initted.fill_(True)

    @torch.no_grad()
    def update(self, x: torch.Tensor, idx: torch.Tensor, counts: torch.Tensor,
               generator: torch.Generator | None) -> int:
        """EMA statistics (+ EMA entries in "ema" mode) and dead-code restart; returns #restarted.

        x: (N, D') detached inputs of the level; idx: (N,) their codes; counts: (K,) bincount.
        """
        cfg = self.config
        g = cfg.ema_decay
        self.cluster_size.mul_(g).add_(counts, alpha=1.0 - g)
        if cfg.codebook_update == "ema":
            sums = torch.zeros_like(self.embed_sum).index_add_(0, idx, x)  # (K, D')
            self.embed_sum.mul_(g).add_(sums, alpha=1.0 - g)
            n = self.cluster_size.sum()
            smoothed = (self.cluster_size + cfg.ema_epsilon) / (n + self.size * cfg.ema_epsilon) * n
            self.embed.copy_(self.embed_sum / smoothed[:, None])
        if cfg.dead_code_threshold <= 0:
            return 0
        dead = torch.nonzero(self.cluster_size < cfg.dead_code_threshold).squeeze(1)  # (n_dead,)
        nd = int(dead.numel())
        if nd:
            n_rows = x.shape[0]
            pick = _randperm(n_rows, generator, x.device)[:nd] if n_rows >= nd else _randint(n_rows, nd, generator, x.device)
            self.embed[dead] = x[pick]
            self.embed_sum[dead] = x[pick]
            self.cluster_size[dead] = 1.0
        return nd


@dataclass
class QuantizerOutput:
    """What `ResidualQuantizer.forward` returns, for `levels` = l levels used.

    quantized: (N, D') sum_{k<=l} q^(k) as the decoder should see it (straight-through or not).
    codes: (N, l) int64.
    commit_loss / vq_loss: (l,) per-level means (vq_loss is 0 in "ema" mode).
    perplexity: (l,) exp(entropy) of this batch's code histogram, per level.
    usage: (l,) fraction of codes used in this batch, per level.
    restarted: (l,) number of codes restarted by this call, per level.
    """

    quantized: torch.Tensor
    codes: torch.Tensor
    commit_loss: torch.Tensor
    vq_loss: torch.Tensor
    perplexity: torch.Tensor
    usage: torch.Tensor
    restarted: torch.Tensor


class ResidualQuantizer(nn.Module):
    """L codebooks in a residual hierarchy (Sec. 3.2); works on rows (N, D')."""

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__()
        self.config = config
        self.levels = nn.ModuleList(Codebook(k, config.latent_dim, config) for k in config.codebook_sizes)

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    @property
    def codebooks(self) -> list[torch.Tensor]:
        """[(K_l, D')] the entries of V_1..V_L."""
        return [cb.embed for cb in self.levels]

    def _check_levels(self, levels: int | None) -> int:
        levels = self.num_levels if levels is None else int(levels)
        if not 1 <= levels <= self.num_levels:
            raise ValueError(f"{levels=} must be in [1, {self.num_levels}]")
        return levels

    @torch.no_grad()
    def encode(self, x: torch.Tensor, levels: int | None = None) -> torch.Tensor:
        """Codes (N, l) of rows x (N, D'); no state changes."""
        levels = self._check_levels(levels)
        r = x.detach().float().clone()  # (N, D') residual
        codes = []
        for cb in self.levels[:levels]:
            idx = nearest_code(r, cb.embed, self.config.search_chunk_rows)
            r -= cb.embed.detach().float()[idx]
            codes.append(idx)
        return torch.stack(codes, 1)

    def lookup(self, codes: torch.Tensor) -> torch.Tensor:
        """sum_l V_l[codes[..., l]]: codes (..., l) -> (..., D')."""
        l = codes.shape[-1]
        self._check_levels(l)
        out = F.embedding(codes[..., 0], self.levels[0].embed)
        for i in range(1, l):
            out = out + F.embedding(codes[..., i], self.levels[i].embed)
        return out

    def forward(self, x: torch.Tensor, levels: int | None = None, straight_through: bool = True,
                generator: torch.Generator | None = None) -> QuantizerOutput:
        """Quantise rows x (N, D') with the first `levels` codebooks.

        In training mode, each trainable level runs its k-means init (first batch), EMA
        update and dead-code restart; frozen levels are only read.
        """
        levels = self._check_levels(levels)
        update = self.training
        r = x  # (N, D') residual, carries grad to the encoder through commit_l
        q_sum = None
        codes, commit, vq, ppl, usage, restarted = [], [], [], [], [], []
        zero = x.new_zeros(())
        for cb in self.levels[:levels]:
            r_det = r.detach()
            if update and cb.trainable and not bool(cb.initted):
                cb.init_from(r_det, generator)
            idx = nearest_code(r_det, cb.embed, self.config.search_chunk_rows)  # (N,)
            q = F.embedding(idx, cb.embed)  # (N, D'), grad to the entries iff they require it
            commit.append(F.mse_loss(r, q.detach()))
            vq.append(F.mse_loss(r_det, q) if self.config.codebook_update == "grad" else zero)
            counts = torch.bincount(idx, minlength=cb.size).to(x.dtype)  # (K,)
            p = counts / counts.sum().clamp_min(1.0)
            ppl.append(torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum()))
            usage.append((counts > 0).to(x.dtype).mean())
            n_re = cb.update(r_det, idx, counts, generator) if update and cb.trainable else 0
            restarted.append(n_re)
            q_sum = q if q_sum is None else q_sum + q
            r = r - q.detach()
            codes.append(idx)
        quantized = x + (q_sum - x).detach() if straight_through else q_sum
        return QuantizerOutput(
            quantized=quantized,
            codes=torch.stack(codes, 1),
            commit_loss=torch.stack(commit),
            vq_loss=torch.stack(vq),
            perplexity=torch.stack(ppl).detach(),
            usage=torch.stack(usage).detach(),
            restarted=torch.tensor(restarted),
        )
