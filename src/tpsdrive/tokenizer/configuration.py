"""Configuration of the Agent-Centric Tokenizer (paper Sec. 3.2).

Defaults are the paper's sizes: a 200 x 200 BEV is encoded to a 25 x 25 latent grid of
D' = 256, quantised by a residual hierarchy of codebooks with 8,192 entries each.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

CODEBOOK_UPDATES = ("ema", "grad")
CODEBOOK_INITS = ("kmeans", "random")


@dataclass(frozen=True)
class TokenizerConfig:
    """Encoder E, residual quantizer V_1..V_L and decoder D of the tokenizer.

    in_channels: C, channels of the BEV map B (22 for `RasterBEVSource`; `TPSDriveConfig` sets it from
        bev.channel_names, history channels included).
    input_size: (H, W) of the BEV map, cells. Both must be divisible by `downsample`.
    downsample: spatial reduction of the encoder, a power of 2 (one stride-2 block per factor
        of 2). The paper: 200 x 200 -> 25 x 25, i.e. 8, so N = H' * W' = 625 tokens per level.
    hidden_channels: width of the convolutional encoder / decoder.
    latent_dim: D', the dimension of e_{i,j} and of every codebook entry.
    num_levels: L, the number of quantisation levels COUNTING THE PRIMARY ONE, as in the
        paper's Sec. 3.2 ("L - 1 supplementary codebooks {V_l}_{l=2..L}"). The paper's
        implementation details ("a primary codebook of 8,192 entries alongside L = 4 residual
        codebooks") can also be read as 4 residual levels on top of the primary (5 in all);
        L is a config value, so either reading is one override away (default: 4 in all).
    codebook_size: K_1, entries of the primary codebook V_1 (paper: 8,192).
    residual_codebook_size: K_l for l >= 2 (paper: 8,192).
    beta: commitment weight of L_commit (Eq. 2; VQ-VAE's 0.25).
    codebook_update: how codebook entries learn. "ema": exponential moving averages of the
        assigned encoder outputs (k-means on line, Laplace-smoothed counts; no L_vq gradient).
        "grad": entries are parameters trained by L_vq (and, in the residual phase, by L_rec
        through the frozen decoder). The default is the one measured better, see
        `tpsdrive.tokenizer.quantizer`'s module docstring.
    ema_decay: gamma of the EMA updates of codebooks and of the usage counts (both modes).
    ema_epsilon: Laplace smoothing of the EMA cluster sizes.
    dead_code_threshold: a code whose EMA usage count (EMA, decay `ema_decay`, of the number
        of rows it wins per training batch) falls below this is restarted from a random
        encoder output (residual) of the current batch. Every code starts with a count of 1
        and so survives ~log(threshold)/log(ema_decay) unused steps (~460 with the defaults:
        "won less than once in the last ~100 batches" is dead). 0 disables restarts.
    init: "kmeans": on the first training batch each level's codebook is initialised by
        `kmeans_iters` Lloyd iterations on that batch's inputs to the level; "random": the
        N(0, 1) initialisation is kept.
    kmeans_iters: Lloyd iterations of the "kmeans" init.
    search_chunk_rows: rows per distance matmul of the code search (bounds the (rows, K)
        distance block; 512 x 8192 fp32 = 16 MiB stays cache-friendly, measured fastest on
        CPU in benchmarks/bench_vq.py; 0 = all rows at once).
    rec_weight: lambda_r of Eq. 2 in the `loss` that `forward` returns.
    channel_weights: () (L_rec is the plain mean over channels, the paper's) or one weight >= 0 per
        input channel (C values, not all 0): L_rec averages the channels' squared errors with these
        weights. `TPSDriveConfig` fills it from `stage1.rec_channel_weights` (by channel name).
    cell_focus: () or one value >= 0 per input channel: L_rec's per-cell weight is then
        1 + max_c cell_focus_c * [target_c > 0.5], so the cells a small but important channel marks
        (the ego's past footprints, ~8 of 10,000 cells) count as much as the rest of the map instead
        of vanishing in the cell mean. `TPSDriveConfig` fills it from `stage1.rec_cell_focus`.
    latent_rec_weight: weight of one more L_rec term in the primary phase, on D(e): the decoder applied
        to the encoder's UNQUANTIZED output (0 = the paper's L_primary). The straight-through estimator
        trains E on e but D only ever decodes V1 codes, and D(e) came out 4.4x worse than D(q^(1)) (README,
        the tokenizer ablation): the frozen decoder then turns residual levels that bring sum q closer to
        e into a worse map. With this term D also learns the neighbourhood of its codes (a departure from
        the paper's objective, off in every preset).
    """

    in_channels: int = 22
    input_size: tuple[int, int] = (200, 200)
    downsample: int = 8
    hidden_channels: int = 128
    latent_dim: int = 256
    num_levels: int = 4
    codebook_size: int = 8192
    residual_codebook_size: int = 8192
    beta: float = 0.25
    codebook_update: str = "grad"
    ema_decay: float = 0.99
    ema_epsilon: float = 1e-5
    dead_code_threshold: float = 0.01
    init: str = "kmeans"
    kmeans_iters: int = 10
    search_chunk_rows: int = 512
    rec_weight: float = 1.0
    channel_weights: tuple[float, ...] = ()
    cell_focus: tuple[float, ...] = ()
    latent_rec_weight: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_size", tuple(int(s) for s in self.input_size))  # JSON gives lists
        object.__setattr__(self, "channel_weights", tuple(float(w) for w in self.channel_weights))
        if self.channel_weights and (len(self.channel_weights) != self.in_channels or min(self.channel_weights) < 0
                                     or not sum(self.channel_weights) > 0):
            raise ValueError(f"TokenizerConfig: channel_weights={self.channel_weights} must be {self.in_channels} "
                             f"weights >= 0 (one per input channel, not all 0), or () for the plain mean")
        object.__setattr__(self, "cell_focus", tuple(float(w) for w in self.cell_focus))
        if self.cell_focus and (len(self.cell_focus) != self.in_channels or min(self.cell_focus) < 0):
            raise ValueError(f"TokenizerConfig: cell_focus={self.cell_focus} must be {self.in_channels} values >= 0 "
                             f"(one per input channel), or () for no per-cell weights")
        if len(self.input_size) != 2 or min(self.input_size) < 1:
            raise ValueError(f"TokenizerConfig: {self.input_size=} must be (H, W) with H, W >= 1")
        d = self.downsample
        if d < 1 or d & (d - 1):
            raise ValueError(f"TokenizerConfig: {self.downsample=} must be a power of 2")
        if self.input_size[0] % d or self.input_size[1] % d:
            raise ValueError(f"TokenizerConfig: {self.downsample=} must divide {self.input_size=}")
        for name in ("in_channels", "hidden_channels", "latent_dim", "num_levels", "codebook_size",
                     "residual_codebook_size", "kmeans_iters"):
            if getattr(self, name) < 1:
                raise ValueError(f"TokenizerConfig: {name}={getattr(self, name)} must be >= 1")
        if self.search_chunk_rows < 0:
            raise ValueError(f"TokenizerConfig: {self.search_chunk_rows=} must be >= 0")
        if self.beta < 0 or self.rec_weight < 0 or self.latent_rec_weight < 0:
            raise ValueError(f"TokenizerConfig: {self.beta=}, {self.rec_weight=} and {self.latent_rec_weight=} must "
                             "be >= 0")
        if self.codebook_update not in CODEBOOK_UPDATES:
            raise ValueError(f"TokenizerConfig: {self.codebook_update=} must be one of {CODEBOOK_UPDATES}")
        if self.init not in CODEBOOK_INITS:
            raise ValueError(f"TokenizerConfig: {self.init=} must be one of {CODEBOOK_INITS}")
        if not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"TokenizerConfig: {self.ema_decay=} must be in (0, 1)")
        if not self.ema_epsilon > 0:
            raise ValueError(f"TokenizerConfig: {self.ema_epsilon=} must be > 0")
        if self.dead_code_threshold < 0:
            raise ValueError(f"TokenizerConfig: {self.dead_code_threshold=} must be >= 0")

    @property
    def latent_size(self) -> tuple[int, int]:
        """(H', W') of the latent grid."""
        return self.input_size[0] // self.downsample, self.input_size[1] // self.downsample

    @property
    def codebook_sizes(self) -> tuple[int, ...]:
        """(K_1, ..., K_L)."""
        return (self.codebook_size,) + (self.residual_codebook_size,) * (self.num_levels - 1)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        d["channel_weights"] = list(self.channel_weights)
        d["cell_focus"] = list(self.cell_focus)
        return d
