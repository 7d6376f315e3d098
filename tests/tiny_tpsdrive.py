"""A tiny random TPS-Drive run in the layout `tpsdrive train sft` writes (no training), for inference / eval tests.

    cfg = tiny_config()                 # configs/tiny.yaml
    build_tiny_run(cfg, root)   # root/stage0/detector, root/stage1/tokenizer, root/stage2/{model, run_config.json}

Tiny parts: a 32 x 32 BEV (3.2 m cells) -> 4 x 4 tokens, 3 levels of 16 codes; a tiny CenterPoint
head; the smallest tiny Qwen3.5-VL without cameras; a 1-layer planner.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml

TINY_PRESET = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
_WHOLE = ("tiny", "lora", "planner")  # sections set as one value (as a --set of a dict replaces them)


def tiny_overrides(sections: tuple[str, ...] | None = None) -> list[str]:
    """configs/tiny.yaml as `--set` overrides (to lay it over another preset): every top-level section but
    `world` (the session world is generated once, conftest.py), or only `sections`."""
    def flat(d: dict, prefix: str):
        for k, v in d.items():
            if isinstance(v, dict) and k not in _WHOLE:
                yield from flat(v, f"{prefix}{k}.")
            else:
                text = yaml.safe_dump(v, default_flow_style=True, width=10**6).strip()
                yield f"{prefix}{k}={text.removesuffix('...').strip()}"

    preset = yaml.safe_load(TINY_PRESET.read_text())
    keep = [k for k in preset if (k != "world" if sections is None else k in sections)]
    return list(flat({k: preset[k] for k in keep}, ""))


def tiny_config(overrides: list[str] | tuple[str, ...] = ()):
    """The tiny preset (world included) with `overrides`."""
    from tpsdrive.config import load_config

    return load_config(str(TINY_PRESET), list(overrides))


TINY = tiny_overrides()  # the tiny BEV, detector, tokenizer, backbone and planner (the world model's sizes follow)
TINY_WORLD = tiny_overrides(("world",))  # 5 s scenes, small cameras and lidar
TINY_VLM = tiny_config().stage2.model.vlm.tiny  # the tiny Qwen3.5-VL's sizes (TinyVLMConfig)

# The Stage-2 / 3 tests' setup: the tiny tokenizer trained on synthetic_val (4 scenes, 156 keyframes with a
# keyframe 0.5 s later), and 2-step budgets.
SFT_SPLIT = "synthetic_val"
SFT_TINY = TINY + [f"data.train_split={SFT_SPLIT}"]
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


def fake_checkpoint(directory, pad_rows: int = 64):
    """A tiny Qwen3.5-VL saved like a real checkpoint (Hugging Face format: config + safetensors + tokenizer +
    preprocessor config), the directory a user's Qwen3.5-VL-2B download would be. -> (directory, embedding rows).

    Its embedding has `pad_rows` rows beyond the tokenizer, as real Qwen checkpoints do.
    """
    import torch

    from tpsdrive.vlm import build_tiny_tokenizer, tiny_hf_config, tiny_image_processor
    from tpsdrive.vlm.backbone import family_classes

    tok = build_tiny_tokenizer()
    hf = tiny_hf_config("qwen3_5", TINY_VLM, tok)
    hf.text_config.vocab_size = len(tok) + pad_rows
    torch.manual_seed(1)
    family_classes("qwen3_5")[1]._from_config(hf).save_pretrained(str(directory))
    tok.save_pretrained(str(directory))
    tiny_image_processor(TINY_VLM.patch_size, TINY_VLM.temporal_patch_size, TINY_VLM.spatial_merge_size,
                         TINY_VLM.min_pixels, TINY_VLM.max_pixels).save_pretrained(str(directory))
    return directory, len(tok) + pad_rows
