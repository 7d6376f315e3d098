"""The Agent-Centric Tokenizer (paper Sec. 3.2): encoder E, residual quantizer V_1..V_L, decoder D.

    e = E(B)                    (B, D', H', W')   H' = H / downsample
    z^(l), q^(l)                 level l quantises e - sum_{k<l} q^(k)   (Eq. 1)
    B~ = D(sum_{l<=L} q^(l))    (B, C, H, W)

Two training phases (`set_phase`, Stage 1 of the paper):
  "primary":  E, V_1, D trainable; forward uses level 1 only (B^ = D(q^(1))). The task-guidance
              losses (frozen CenterPoint head) are added by the training stage.
  "residual": E, V_1, D frozen (requires_grad False, BatchNorm in eval mode even under
              `.train()`); V_2..V_L learn on L_rec(D(sum_l q^(l)), B) through the frozen decoder.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..keys import (
    OUT_CODES,
    OUT_COMMIT_LOSS,
    OUT_COMMIT_LOSS_PER_LEVEL,
    OUT_EMBEDDING,
    OUT_LOSS,
    OUT_PERPLEXITY,
    OUT_QUANTIZED,
    OUT_RECONSTRUCTION,
    OUT_REC_LOSS,
    OUT_RESTARTED,
    OUT_USAGE,
    OUT_VQ_LOSS,
    OUT_VQ_LOSS_PER_LEVEL,
)
from ..pretrained import PreTrained
from .configuration import TokenizerConfig
from .losses import reconstruction_loss
from .quantizer import ResidualQuantizer

PHASES = ("primary", "residual")
LEGACY_FORMAT = "tpsdrive.tokenizer/1"  # its own format before pretrained.py's

# Keys of the dict `AgentCentricTokenizer.forward` returns (l = levels used).


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.SiLU())


class Encoder(nn.Module):
    """E_phi: (B, C, H, W) -> (B, D', H / d, W / d), one stride-2 block per factor of 2 of d."""

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__()
        h = config.hidden_channels
        layers = [_block(config.in_channels, h)]
        for _ in range(config.downsample.bit_length() - 1):
            layers += [_block(h, h, stride=2), _block(h, h)]
        layers.append(nn.Conv2d(h, config.latent_dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Decoder(nn.Module):
    """D_psi, the encoder's mirror: (B, D', H', W') -> (B, C, H, W) by nearest x2 upsampling."""

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__()
        h = config.hidden_channels
        layers: list[nn.Module] = [_block(config.latent_dim, h)]
        for _ in range(config.downsample.bit_length() - 1):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), _block(h, h), _block(h, h)]
        layers.append(nn.Conv2d(h, config.in_channels, 3, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.net(q)


class AgentCentricTokenizer(PreTrained, nn.Module):
    """BEV map <-> L token maps. See the module docstring for the phases."""

    def __init__(self, config: TokenizerConfig | None = None) -> None:
        super().__init__()
        self.config = config or TokenizerConfig()
        self.encoder = Encoder(self.config)
        self.quantizer = ResidualQuantizer(self.config)
        self.decoder = Decoder(self.config)
        # (C,) weights of L_rec's channel average, or None for the plain mean; from the config, not the weights file
        self.register_buffer("channel_weight", torch.tensor(self.config.channel_weights) if self.config.channel_weights
                             else None, persistent=False)
        self.register_buffer("cell_focus", torch.tensor(self.config.cell_focus).view(1, -1, 1, 1)
                             if self.config.cell_focus else None, persistent=False)  # (1, C, 1, 1)
        self.phase = "primary"
        self.set_phase("primary")

    # --- phases ------------------------------------------------------------------------------
    def set_phase(self, phase: str) -> "AgentCentricTokenizer":
        """"primary": E, V_1, D trainable, V_2.. frozen; "residual": the reverse (see module doc)."""
        if phase not in PHASES:
            raise ValueError(f"{phase=} must be one of {PHASES}")
        self.phase = phase
        primary = phase == "primary"
        for m in (self.encoder, self.decoder):
            m.requires_grad_(primary)
        for i, cb in enumerate(self.quantizer.levels):
            cb.set_trainable((i == 0) == primary)
        return self.train(self.training)

    def train(self, mode: bool = True) -> "AgentCentricTokenizer":
        super().train(mode)
        if self.phase == "residual":  # frozen modules keep their BatchNorm statistics
            self.encoder.eval()
            self.decoder.eval()
        return self

    @property
    def default_levels(self) -> int:
        """Levels `forward` uses by default: 1 in the primary phase, L in the residual phase."""
        return 1 if self.phase == "primary" else self.config.num_levels

    # --- inference API -----------------------------------------------------------------------
    @property
    def codebooks(self) -> list[torch.Tensor]:
        """[(K_l, D')] for l = 1..L."""
        return self.quantizer.codebooks

    def _check_bev(self, bev: torch.Tensor) -> None:
        c, (h, w) = self.config.in_channels, self.config.input_size
        if bev.dim() != 4 or tuple(bev.shape[1:]) != (c, h, w):
            raise ValueError(f"bev must be (B, {c}, {h}, {w}), got {tuple(bev.shape)}")

    def embed(self, bev: torch.Tensor) -> torch.Tensor:
        """Encoder output e: (B, C, H, W) -> (B, D', H', W')."""
        self._check_bev(bev)
        return self.encoder(bev)

    @torch.no_grad()
    def encode(self, bev: torch.Tensor, levels: int | None = None) -> torch.Tensor:
        """Codes of all (or the first `levels`) levels: (B, C, H, W) -> (B, l, H', W') int64."""
        e = self.embed(bev)  # (B, D', H', W')
        b, d, h, w = e.shape
        codes = self.quantizer.encode(e.permute(0, 2, 3, 1).reshape(-1, d), levels)  # (B*H'*W', l)
        return codes.reshape(b, h, w, -1).permute(0, 3, 1, 2).contiguous()

    def quantized_from_codes(self, codes: torch.Tensor, levels: int | None = None) -> torch.Tensor:
        """sum_{l <= levels} V_l[codes_l]: (B, >=levels, H', W') -> (B, D', H', W')."""
        levels = codes.shape[1] if levels is None else int(levels)
        if not 1 <= levels <= codes.shape[1]:
            raise ValueError(f"{levels=} must be in [1, {codes.shape[1]}] for codes of shape {tuple(codes.shape)}")
        q = self.quantizer.lookup(codes[:, :levels].permute(0, 2, 3, 1))  # (B, H', W', D')
        return q.permute(0, 3, 1, 2)

    def decode(self, codes: torch.Tensor, levels: int | None = None) -> torch.Tensor:
        """D(sum_{l <= levels} q^(l)): codes (B, l, H', W') -> (B, C, H, W); levels None = all given."""
        return self.decoder(self.quantized_from_codes(codes, levels))

    # --- training ----------------------------------------------------------------------------
    def forward(self, bev: torch.Tensor, levels: int | None = None,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Encode, quantise with `levels` levels (default: `default_levels`), decode, losses.

        bev: (B, C, H, W). Returns the OUT_* keys above (always the same keys). In training
        mode the trainable codebooks update (init, EMA, restarts), using `generator`.
        """
        cfg = self.config
        e = self.embed(bev)  # (B, D', H', W')
        b, d, h, w = e.shape
        rows = e.permute(0, 2, 3, 1).reshape(-1, d)  # (N = B*H'*W', D')
        qo = self.quantizer(rows, levels if levels is not None else self.default_levels,
                            straight_through=self.phase == "primary", generator=generator)
        q = qo.quantized.reshape(b, h, w, d).permute(0, 3, 1, 2)  # (B, D', H', W')
        rec = self.decoder(q)  # (B, C, H, W)
        cell_weight = None
        if self.cell_focus is not None:  # (B, H, W): 1 + the largest focus of a channel marking the cell
            cell_weight = 1 + (self.cell_focus * (bev > 0.5)).amax(1)
        l_rec = lambda x: reconstruction_loss(x, bev, weight=cell_weight, channel_weight=self.channel_weight)  # noqa: E731
        rec_loss = l_rec(rec)
        vq, commit = qo.vq_loss.sum(), qo.commit_loss.sum()
        loss = cfg.rec_weight * rec_loss + vq + cfg.beta * commit
        if cfg.latent_rec_weight and self.phase == "primary":  # D on the unquantized e too (config docstring)
            loss = loss + cfg.latent_rec_weight * l_rec(self.decoder(e))
        return {
            OUT_RECONSTRUCTION: rec,
            OUT_CODES: qo.codes.reshape(b, h, w, -1).permute(0, 3, 1, 2),
            OUT_QUANTIZED: q,
            OUT_EMBEDDING: e,
            OUT_LOSS: loss,
            OUT_REC_LOSS: rec_loss,
            OUT_VQ_LOSS: vq,
            OUT_COMMIT_LOSS: commit,
            OUT_VQ_LOSS_PER_LEVEL: qo.vq_loss,
            OUT_COMMIT_LOSS_PER_LEVEL: qo.commit_loss,
            OUT_PERPLEXITY: qo.perplexity,
            OUT_USAGE: qo.usage,
            OUT_RESTARTED: qo.restarted,
        }

    # --- checkpoints (PreTrained: config.json + model.safetensors, incl. the EMA buffers; the phase) ------
    config_class = TokenizerConfig
    legacy_formats = (LEGACY_FORMAT,)

    def pretrained_extra(self) -> dict:
        return {"phase": self.phase}

    def load_parts(self, directory, meta: dict, **kwargs) -> None:
        self.set_phase(meta["phase"])

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location: str | torch.device = "cpu") -> AgentCentricTokenizer:
        """Inverse of `save_pretrained`; the model comes back in eval mode in its saved phase."""
        return super().from_pretrained(directory).to(map_location).eval()
