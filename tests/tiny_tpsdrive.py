"""A tiny random TPS-Drive run in the layout `tpsdrive train sft` writes (no training), for inference / eval tests.

    cfg = load_config(None, TINY + MODEL)
    build_tiny_run(cfg, root)   # root/stage0/detector, root/stage1/tokenizer, root/stage2/{model, run_config.json}

Tiny parts: a 32 x 32 BEV (3.2 m cells) -> 4 x 4 tokens, 3 levels of 16 codes; a tiny CenterPoint
head; the smallest tiny Qwen3.5-VL without cameras; a 1-layer planner.
"""

from __future__ import annotations

import json
from pathlib import Path

TINY = ["bev.grid.resolution_m=3.2", "detector.hidden_channels=8", "detector.num_blocks=2",
        "tokenizer.downsample=8", "tokenizer.hidden_channels=8", "tokenizer.latent_dim=8",
        "tokenizer.codebook_size=16", "tokenizer.residual_codebook_size=16", "tokenizer.num_levels=3"]
# (the world model's code sizes follow the tokenizer's: 16 codes, 4 x 4 cells, L - 1 = 2)
MODEL = ["stage2.model.prompt.cameras=[]",
         "stage2.model.vlm.tiny={hidden_size: 64, num_layers: 2, intermediate_size: 128, num_heads: 2, num_kv_heads: 1, "
         "head_dim: 32, full_attention_interval: 2, linear_num_key_heads: 2, linear_num_value_heads: 2, "
         "linear_head_dim: 16, vision_depth: 2, vision_hidden_size: 32, vision_num_heads: 2, "
         "vision_intermediate_size: 64}",
         "stage2.model.vlm.lora={r: 4, alpha: 8.0, dropout: 0.0}",
         "stage2.model.planner={cond_dim: 64, d_model: 32, n_layers: 1, n_heads: 2, ffn_mult: 2, dropout: 0.0, "
         "num_train_timesteps: 20, num_inference_steps: 4}"]


# The Stage-2 / 3 tests' setup: a tiny tokenizer on a 32 x 32 BEV trained on synthetic_val (4 scenes, 156
# keyframes with a keyframe 0.5 s later), and 2-step budgets.
SFT_SPLIT = "synthetic_val"
SFT_TINY = ["bev.grid.resolution_m=3.2", "tokenizer.downsample=8", "tokenizer.hidden_channels=8",
            "tokenizer.latent_dim=8", "tokenizer.codebook_size=16", "tokenizer.residual_codebook_size=16",
            "tokenizer.num_levels=3", f"data.train_split={SFT_SPLIT}"]
SFT_STEPS = ["stage2.steps=2", "stage2.batch_size=2", "stage2.lr=0.001", "stage2.mixed_precision=fp32"]


def sets(overrides: list[str]) -> list[str]:
    """`--set` arguments of a list of overrides."""
    return [a for o in overrides for a in ("--set", o)]


def build_tiny_run(cfg, root: Path) -> Path:
    """Random-init parts saved under `root` (module docstring); returns `root`."""
    import torch

    from tpsdrive.config import to_dict
    from tpsdrive.perception.centerpoint import CenterPointHead
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.vlm.model import TPSDriveModel

    torch.manual_seed(0)
    AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").save_pretrained(  # a finished Stage 1: all L levels
        str(root / "stage1" / "tokenizer"))
    head = CenterPointHead(cfg.detector)
    head.save_pretrained(root / "stage0" / "detector")
    model = TPSDriveModel(cfg.stage2.model)
    g = torch.Generator().manual_seed(1)
    traj = torch.cumsum(torch.rand(32, 8, 3, generator=g) * torch.tensor([2.0, 0.2, 0.05]), 1)
    model.fit_planner_normalizer(traj)
    model.save_pretrained(root / "stage2" / "model")
    rc = {"tokenizer_dir": str((root / "stage1" / "tokenizer").resolve()), "data": to_dict(cfg.data),
          "bev": to_dict(cfg.bev), "stage2": to_dict(cfg.stage2)}
    (root / "stage2" / "run_config.json").write_text(json.dumps(rc))
    return root
