"""Stage 1: the Agent-Centric Tokenizer (paper Sec. 3.2, two phases of Sec. 3.4).

    tpsdrive train tokenizer --phase primary  --detector runs/s0 --config configs/demo.yaml --out runs/s1p
    tpsdrive train tokenizer --phase residual --primary  runs/s1p --config configs/demo.yaml --out runs/s1r

Phase primary optimises E, V1, D with
    L_primary = λr·L_rec + λh·L_hm + λb·L_box + L_vq + β·L_commit
where L_hm, L_box are the FROZEN Stage-0 head's losses on the decoded features against the GT
boxes (λr = tokenizer.rec_weight, β = tokenizer.beta, λh / λb = stage1.heatmap_weight /
stage1.box_weight; λh = λb = 0 is the reconstruction-only VQ-VAE of the ablation).
Phase residual freezes E, V1, D and trains V2..VL on λr·L_rec(D(Σ_ℓ q^(ℓ)), B) alone through
the frozen decoder (measured on the demo world, mean of the first / last 20 steps' reconstruction loss: with
the VQ and commitment terms added, 0.0497 -> 0.0476 in 200 steps, the VQ term holding the
codes at the residuals' k-means centroids; on reconstruction alone 0.0493 -> 0.0438 in 100) (codebooks move by gradients: `tokenizer.codebook_update = 'grad'`, the
measured better choice; see tokenizer/quantizer.py).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..config import Stage1Config, TPSDriveConfig, to_dict
from ..data.datasets import BEVFrames, collate_bev
from ..keys import BEV, BOXES, LOSS_BOX, LOSS_HEATMAP, OUT_LOSS, OUT_PERPLEXITY, OUT_RECONSTRUCTION, OUT_REC_LOSS
from ..perception.centerpoint import CenterPointHead
from ..pretrained import state_sha256
from ..tokenizer.model import AgentCentricTokenizer
from .loop import dataset_record, train
from .stage0_detector import load_detector

TOKENIZER_DIR = "tokenizer"


class TokenizerTraining(nn.Module):
    """`forward` of either phase; the head (primary phase only) is frozen and not a parameter owner."""

    def __init__(self, tokenizer: AgentCentricTokenizer, head: CenterPointHead | None, guidance: Stage1Config) -> None:
        super().__init__()
        self.tokenizer = tokenizer
        self._head = [head.freeze()] if head is not None else []  # a list: keeps it out of state_dict / parameters
        self.guidance = guidance

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        bev = batch[BEV]
        out = self.tokenizer(bev)
        logs = {OUT_LOSS: out[OUT_LOSS], "rec": out[OUT_REC_LOSS], "perplexity_l1": out[OUT_PERPLEXITY][0]}
        if self.tokenizer.phase == "residual":
            # E is frozen, so the commitment term has nothing to train, and the codebook (VQ) term would pull
            # V2..VL back to the k-means centroids of the residuals; the phase trains on reconstruction alone.
            logs[OUT_LOSS] = self.tokenizer.config.rec_weight * out[OUT_REC_LOSS]
        guided = self.tokenizer.phase == "primary" and self._head and (self.guidance.heatmap_weight or self.guidance.box_weight)
        if guided:
            head = self._head[0]
            if next(head.parameters()).device != bev.device:  # kept out of .to() / prepare(): move it here
                head.to(bev.device)
            det = head.loss(head(out[OUT_RECONSTRUCTION]), head.build_targets(batch[BOXES], bev.device))
            logs[OUT_LOSS] = (logs[OUT_LOSS] + self.guidance.heatmap_weight * det[LOSS_HEATMAP]
                            + self.guidance.box_weight * det[LOSS_BOX])
            logs["hm"], logs["box"] = det[LOSS_HEATMAP], det[LOSS_BOX]
        return logs


def build_tokenizer(cfg: TPSDriveConfig) -> AgentCentricTokenizer:
    return AgentCentricTokenizer(cfg.tokenizer)


def train_tokenizer(cfg: TPSDriveConfig, frames: BEVFrames, out: str | Path, phase: str,
                    detector_dir: str | Path | None = None, primary_dir: str | Path | None = None,
                    head: CenterPointHead | None = None, guidance: Stage1Config | None = None,
                    resume: bool = True, progress: bool = True, stop_at: int | None = None,
                    primary: AgentCentricTokenizer | None = None) -> AgentCentricTokenizer:
    """Train one phase; saves `<out>/tokenizer` (save_pretrained) and returns the tokenizer.

    phase 'primary': a new tokenizer; guided by `head` (or the one in `detector_dir`) unless the
    guidance weights are 0. phase 'residual': continues `primary` (or the tokenizer saved in `primary_dir`).
    (The CLI loads the upstream part before it builds the BEV frames and passes it, so a bad file is
    reported before that work.)
    """
    out = Path(out)
    guidance = guidance or cfg.stage1
    upstream = ""
    if phase == "primary":
        torch.manual_seed(cfg.stage1_primary.seed)  # every variant starts from the same initialisation
        tokenizer = build_tokenizer(cfg).set_phase("primary")
        if head is None and (guidance.heatmap_weight or guidance.box_weight):
            if detector_dir is None:
                raise ValueError("phase primary with task guidance needs the Stage-0 detector (--detector DIR)")
            head = load_detector(Path(detector_dir) / "detector")
        train_cfg = cfg.stage1_primary
        if head is not None and (guidance.heatmap_weight or guidance.box_weight):
            upstream = state_sha256(head.state_dict())
    elif phase == "residual":
        if primary is None and primary_dir is None:
            raise ValueError("phase residual needs the phase-primary output (--primary DIR)")
        if cfg.tokenizer.codebook_update == "ema":
            raise ValueError("phase residual with tokenizer.codebook_update='ema' has no gradient-trained parameters; "
                             "use 'grad' (the measured better choice)")
        if primary is None:
            primary = AgentCentricTokenizer.from_pretrained(str(Path(primary_dir) / TOKENIZER_DIR))
        tokenizer = primary.set_phase("residual")
        head, train_cfg = None, cfg.stage1_residual
        upstream = state_sha256(tokenizer.state_dict())
    else:
        raise ValueError(f"{phase=}, expected 'primary' or 'residual'")
    module = TokenizerTraining(tokenizer, head, guidance)
    run_config = {"phase": phase, "upstream_sha256": upstream, "data": to_dict(cfg.data), "bev": to_dict(cfg.bev),
                  "tokenizer": to_dict(cfg.tokenizer), "guidance": to_dict(guidance), "train": to_dict(train_cfg),
                  **dataset_record(frames)}
    train(module, frames, train_cfg, out, run_config, collate=collate_bev, resume=resume,
          progress=progress, stop_at=stop_at, on_save=lambda ckpt: tokenizer.save_pretrained(str(out / TOKENIZER_DIR)),
          data_source=getattr(frames, "source", None), export=out / TOKENIZER_DIR)
    return tokenizer
