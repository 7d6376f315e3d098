"""`tpsdrive experiment tokenizer-ablation`: what task guidance and residual codebooks buy (paper Table 4, tokenizer rows).

Same data and budget for every variant:
  (a) recon_only            primary phase with λh = λb = 0 (a plain VQ-VAE)
  (b) task_guided           primary phase guided by the frozen Stage-0 head
  (c) task_guided_residual  (b) + phase residual (V2..VL)

Each is scored on the val split's decoded current-frame BEV:
- NDS / mAP through the devkit, with the frozen Stage-0 head ("nds_frozen_head") and with a
  copy of it fine-tuned on the variant's decoded TRAIN features ("nds": the fair comparison —
  how much agent information survives quantization, not how well a decoder pleases one head);
- reconstruction error (mean squared error over channels) on agent cells (inside a GT box
  footprint of that frame) vs background cells;
- primary-codebook usage (fraction of codes used on val) and perplexity;
- agent occupancy IoU: cells occupied (any occupancy channel > 0.5) in the decoded BEV vs in the
  input BEV — squared error alone rewards a blurred output that erases the small agents.
A reference row scores the heads on the raw (un-tokenized) BEV. The BEV is the config's source: the
privileged, simulated raster, or learned features (bev.source camera / precomputed; no occupancy IoU
then: they have no occupancy channels).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from ..config import Stage1Config, TPSDriveConfig, to_dict
from ..data.datasets import BEVFrames, make_reader
from ..data.world.ensure import ensure_world
from ..eval.detection import evaluate_split
from ..perception.centerpoint import CenterPointHead
from ..tokenizer.losses import split_error, squared_error_map
from ..tokenizer.model import AgentCentricTokenizer
from ..training.stage0_detector import train_detector
from ..training.head_finetune import decode_all, finetune_head, stack_bev
from ..training.stage1_tokenizer import train_tokenizer
from .agent_mask import agent_masks

VARIANTS = ("recon_only", "task_guided", "task_guided_residual")


@torch.no_grad()
def predict_all(head: CenterPointHead, bev: torch.Tensor, batch: int = 16) -> list:
    head.eval()
    return [p for i in range(0, len(bev), batch) for p in head.predict(bev[i:i + batch])]


def score_head(nusc, split: str, head: CenterPointHead, frames: BEVFrames, bev: torch.Tensor, out: Path) -> dict:
    preds = predict_all(head, bev)
    predictions = {f.token: p for f, p in zip(frames.frames, preds)}
    return evaluate_split(nusc, split, predictions, {f.token: f.ego_pose for f in frames.frames}, out)


# what the scored BEV is, per bev.source (the table's last line)
BEV_NOTES = {
    "raster": "BEV = privileged, simulated raster perception (GT map + agents of the present frame + noise)",
    "camera": "BEV = the learned camera encoder's features (bev.source camera: six cameras -> lift-splat-shoot)",
    "precomputed": "BEV = precomputed feature maps (bev.source precomputed; their manifest names their source)",
}


def run_tokenizer_ablation(cfg: TPSDriveConfig, out: Path, progress: bool = True) -> dict:
    from nuscenes.nuscenes import NuScenes

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    dataroot = Path(cfg.data.dataroot) if cfg.data.dataroot else out / "data"
    if cfg.data.version == "v1.0-synthetic":
        ensure_world(cfg, dataroot)
    train_frames = BEVFrames(make_reader(cfg, dataroot, cfg.data.train_split), progress=progress)
    val_frames = BEVFrames(make_reader(cfg, dataroot, cfg.data.val_split), progress=progress)
    nusc = NuScenes(version=cfg.data.version, dataroot=str(dataroot), verbose=False)
    train_bev, val_bev = stack_bev(train_frames), stack_bev(val_frames)
    val_agent = agent_masks(val_frames, cfg.bev.grid)

    print("[ablation] Stage 0: detector on the raw BEV")
    head = train_detector(cfg, train_frames, out / "stage0", progress=progress)
    head.freeze()
    rows = []
    ref = score_head(nusc, cfg.data.val_split, head, val_frames, val_bev, out / "eval" / "raw_bev")
    # the reference gets the same fine-tuning budget as every variant
    raw_tuned = finetune_head(cfg, head, train_frames, out / "raw_bev" / "head_finetune", progress=progress)
    ref_tuned = score_head(nusc, cfg.data.val_split, raw_tuned, val_frames, val_bev, out / "eval" / "raw_bev_finetuned")
    reference = {"name": "raw_bev", "nds": ref_tuned["nds"], "nds_frozen_head": ref["nds"], "map": ref_tuned["map"],
                 "map_frozen_head": ref["map"]}

    tokenizers: dict[str, tuple[AgentCentricTokenizer, int]] = {}
    print("[ablation] (a) reconstruction-only primary codebook")
    tokenizers["recon_only"] = (train_tokenizer(cfg, train_frames, out / "recon_only", "primary", head=None,
                                                guidance=Stage1Config(0.0, 0.0), progress=progress), 1)
    print("[ablation] (b) task-guided primary codebook")
    tokenizers["task_guided"] = (train_tokenizer(cfg, train_frames, out / "task_guided", "primary", head=head,
                                                 progress=progress), 1)
    print("[ablation] (c) + residual codebooks")
    tokenizers["task_guided_residual"] = (train_tokenizer(cfg, train_frames, out / "task_guided_residual", "residual",
                                                          primary_dir=out / "task_guided", progress=progress),
                                          cfg.tokenizer.num_levels)
    for name in VARIANTS:
        tok, levels = tokenizers[name]
        dec_val = decode_all(tok, val_bev, levels)
        frozen = score_head(nusc, cfg.data.val_split, head, val_frames, dec_val, out / "eval" / name / "frozen_head")
        tuned_head = finetune_head(cfg, head, train_frames, out / name / "head_finetune", tok, levels, bev=train_bev,
                                   progress=progress)
        tuned = score_head(nusc, cfg.data.val_split, tuned_head, val_frames, dec_val, out / "eval" / name / "finetuned_head")
        err = squared_error_map(dec_val, val_bev)
        agent_err, bg_err = split_error(err, val_agent)
        codes = torch.cat([tok.encode(val_bev[i:i + 16], levels=1) for i in range(0, len(val_bev), 16)])[:, 0]
        usage, perplexity = code_statistics(codes, cfg.tokenizer.codebook_size)
        # the raster's occupancy channels only: learned features (bev.source camera / precomputed) have none
        iou = occupancy_iou(dec_val, val_bev) if cfg.bev.source == "raster" else None
        rows.append({"name": name, "nds": tuned["nds"], "nds_frozen_head": frozen["nds"], "map": tuned["map"],
                     "map_frozen_head": frozen["map"], "agent_rec_err": float(agent_err),
                     "background_rec_err": float(bg_err), "code_usage": usage, "perplexity": perplexity,
                     "agent_occupancy_iou": iou,
                     "levels": levels})
        np.save(out / name / "val_primary_codes.npy", codes.numpy())
    result = {"rows": rows, "reference": reference, "runtime_s": time.perf_counter() - t0,
              "n_train": len(train_frames), "n_val": len(val_frames),
              "note": BEV_NOTES.get(cfg.bev.source, f"BEV = bev.source {cfg.bev.source}")}
    (out / "results.json").write_text(json.dumps(result, indent=1))
    (out / "results.md").write_text(markdown_table(result))
    from .ablation_plots import plot_ablation

    plot_ablation(out, val_frames, val_bev, {n: tokenizers[n] for n in VARIANTS}, cfg)
    print((out / "results.md").read_text())
    return result


def occupancy_iou(decoded: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> float:
    """IoU of the cells where any occupancy channel exceeds `threshold`, decoded vs target (N, C, H, W)."""
    from ..data.bev import CHANNEL_INDEX, OCCUPANCY_CHANNELS

    idx = [CHANNEL_INDEX[c] for c in OCCUPANCY_CHANNELS]
    a, b = (decoded[:, idx] > threshold).any(1), (target[:, idx] > threshold).any(1)
    union = (a | b).sum().item()
    return float((a & b).sum().item() / union) if union else float("nan")


def code_statistics(codes: torch.Tensor, codebook_size: int) -> tuple[float, float]:
    """(fraction of the codebook used, perplexity exp(H) of the code distribution) of integer codes."""
    counts = torch.bincount(codes.reshape(-1), minlength=codebook_size).double()
    p = counts / counts.sum()
    entropy = -(p[p > 0] * p[p > 0].log()).sum()
    return float((counts > 0).double().mean()), float(entropy.exp())


def markdown_table(result: dict) -> str:
    lines = ["| variant | NDS (fine-tuned head) | NDS (frozen head) | mAP (fine-tuned) | mAP (frozen) | "
             "agent-cell error | background error | agent occupancy IoU | code usage | perplexity |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['name']} | {r['nds']:.4f} | {r['nds_frozen_head']:.4f} | {r['map']:.4f} | "
                     f"{r['map_frozen_head']:.4f} | {r['agent_rec_err']:.4f} | {r['background_rec_err']:.4f} | "
                     f"{'—' if r['agent_occupancy_iou'] is None else format(r['agent_occupancy_iou'], '.3f')} | {r['code_usage']:.3f} | {r['perplexity']:.1f} |")
    ref = result["reference"]
    lines.append(f"| (raw BEV, no tokenizer) | {ref['nds']:.4f} | {ref['nds_frozen_head']:.4f} | {ref['map']:.4f} | "
                 f"{ref['map_frozen_head']:.4f} | – | – | – | – | – |")
    lines += ["", f"{result['n_train']} train / {result['n_val']} val keyframes; runtime {result['runtime_s']:.0f} s. "
              + result["note"] + "."]
    return "\n".join(lines) + "\n"
