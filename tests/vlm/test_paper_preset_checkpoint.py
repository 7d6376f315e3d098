"""configs/paper.yaml's pretrained path, end to end on a checkpoint in Hugging Face format.

The test writes a tiny Qwen3.5-VL with `save_pretrained` (the layout of a local Qwen3.5-VL-2B download:
config, safetensors, tokenizer, preprocessor config), points the paper preset's `vlm.pretrained_path` at it
and builds the Stage-2 model through the code a user with the real weights runs: the checkpoint's weights
loaded (not a fresh tiny model), its tokenizer with the chat template and the added tokens, LoRA on the LM
and ViT blocks, the projector in full, the new token rows, and one training step on a sample with the six
cameras of the preset.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing in here may download
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np
import torch
from safetensors.torch import load_file

from tiny_tpsdrive import TINY_VLM, fake_checkpoint
from tpsdrive.config import load_config
from tpsdrive.constants import CAMERA_CHANNELS
from tpsdrive.data.scene.template import TEMPLATE_FIELDS
from tpsdrive.keys import OUT_LOSS
from tpsdrive.types import EgoKinematics
from tpsdrive.vlm.model import TPSDriveModel


def test_the_paper_preset_trains_on_a_local_hugging_face_checkpoint(tmp_path):
    ckpt, rows = fake_checkpoint(tmp_path / "Qwen3.5-VL-2B")
    cfg = load_config("configs/paper.yaml", [f"stage2.model.vlm.pretrained_path={ckpt}",
                                             "stage2.model.vlm.dtype=float32",  # bf16 kernels on a CPU are slow
                                             f"stage2.model.planner.cond_dim={TINY_VLM.hidden_size}"])
    mc = cfg.stage2.model
    assert (mc.num_codes, mc.num_cells, mc.num_residual_levels) == (8192, 625, 3)  # the paper's, from its tokenizer
    assert set(mc.prompt.cameras) == set(CAMERA_CHANNELS) and (mc.vlm.vision_encoder, mc.vlm.projector) == ("lora", "full")
    torch.manual_seed(0)
    model = TPSDriveModel(mc)
    bb = model.backbone

    # the checkpoint's weights, not a random tiny model (the patch embedding is frozen and not wrapped by peft)
    saved = {k: v for f in sorted(ckpt.glob("*.safetensors")) for k, v in load_file(str(f)).items()}
    patch = next(k for k in saved if k.endswith("visual.patch_embed.proj.weight"))
    mine = next(v for k, v in bb.model.state_dict().items() if k.endswith("visual.patch_embed.proj.weight"))
    assert torch.equal(mine, saved[patch])
    assert bb.num_embeddings == rows + max(0, len(bb.vocab.new_token_ids) - 64)  # 64 padded rows, then resized

    # what trains: LoRA on the LM (Gated DeltaNet included) and the ViT blocks, the merger in full, the new rows
    c = bb.trainable_parameter_counts()
    assert c["lora_lm"] > 0 and c["lora_vision"] > 0 and c["projector_full"] > 0 and c["other"] == 0
    assert c["token_rows"] == len(bb.vocab.new_token_ids) * bb.hidden_size * (1 if TINY_VLM.tie_word_embeddings else 2)
    names = [n for n, p in bb.named_parameters() if p.requires_grad]
    assert any(".visual.blocks." in n and "lora_" in n for n in names)
    assert any("linear_attn.in_proj_qkv.lora_A" in n for n in names)

    # the prompt is a Qwen chat turn holding the six images
    rng = np.random.default_rng(0)
    images = {ch: (rng.random((144, 256, 3)) * 255).astype(np.uint8) for ch in CAMERA_CHANNELS}
    current = torch.as_tensor(rng.integers(0, 8192, (25, 25)))
    future = torch.as_tensor(rng.integers(0, 8192, 625))
    template = model.builder.template
    scene = template.parse("; ".join(f"{f.key}: {template.field_values(f.key)[0]}" for f in TEMPLATE_FIELDS))
    seq = model.builder.build(images, current, 0, EgoKinematics(velocity=np.array([5.0, 0.0]),
                                                                  acceleration=np.zeros(2), yaw_rate=0.0,
                                                                  source="can_bus"), scene, future)
    text = bb.processor.tokenizer.decode(seq.input_ids[:seq.prefix_len])
    assert text.startswith("<|im_start|>user") and "<|im_start|>assistant" in text
    assert len(seq.image_grid_thw) == 6

    # one SFT step: the loss is finite and the ViT's adapters receive a gradient from it
    t = torch.arange(1, 9, dtype=torch.float32)[None, :, None] * 0.5
    traj = torch.cat([5.0 * t, torch.zeros_like(t), torch.zeros_like(t)], -1)  # (1, 8, 3) straight at 5 m/s
    model.fit_planner_normalizer(traj.repeat(4, 1, 1))
    residual = torch.as_tensor(rng.integers(0, 8192, (1, 3, 625)))
    batch = model.builder.collate([seq], residual_codes=residual, trajectory=traj)
    model.train()
    loss = model(batch, generator=torch.Generator().manual_seed(0))[OUT_LOSS]
    assert torch.isfinite(loss)
    loss.backward()
    vit = [p for n, p in bb.named_parameters() if ".visual.blocks." in n and "lora_B" in n]
    assert vit and any(p.grad is not None and p.grad.abs().sum() > 0 for p in vit)
