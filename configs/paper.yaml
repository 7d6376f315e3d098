# tpsdrive train tokenizer --phase primary --config configs/paper.yaml --detector runs/paper/stage0 --out runs/paper/stage1p
#
# The paper's sizes (Sec. 4.1): 200 x 200 BEV -> 25 x 25 latent, D' = 256, a primary codebook of
# 8,192 entries and L = 4 levels. Point data.dataroot at a real nuScenes copy (or a large
# synthetic world) and run on GPUs with `accelerate launch -m tpsdrive.cli ...`.
data:
  dataroot: data/nuscenes
  version: v1.0-trainval
  train_split: train
  val_split: val
bev:
  grid:
    x_extent_m: 51.2
    y_extent_m: 51.2
    resolution_m: 0.512
  history:                  # temporal BEV (BEVFormer-style): past keyframes aligned into the current ego frame
    enabled: true           # false = the present frame alone (22 channels)
    offsets_keyframes: [1, 2]   # t - 0.5 s and t - 1 s
    channels: [occupancy]   # per offset: the 10 occupancy channels (names or groups map / occupancy)
    ego_footprint: true     # + the ego box at t - h: the ego's own motion, for a model without ego status
    missing: zeros          # scene start (no keyframe t - h): zeros, or current (BEVFormer's stand-in)
detector:
  hidden_channels: 64
  score_threshold: 0.01
  top_k: 500
stage0:
  steps: 20000
  batch_size: 16
  lr: 0.001
tokenizer:
  downsample: 8
  hidden_channels: 128
  latent_dim: 256
  num_levels: 4
  codebook_size: 8192
  residual_codebook_size: 8192
stage1_primary:
  steps: 50000
  batch_size: 16
  lr: 0.0005
stage1_residual:
  steps: 20000
  batch_size: 16
  lr: 0.0005
# Stage 2: accelerate launch -m tpsdrive.cli train sft --tokenizer runs/paper/stage1r --config configs/paper.yaml --out runs/paper/stage2
# Qwen3.5-VL-2B from a local copy (nothing is downloaded), the six cameras, LoRA on the LM and ViT,
# the projector, new token rows, residual heads and planner trained in full (paper Sec. 3.4, Stage 2).
stage2:
  steps: 30000
  batch_size: 32          # global batch (GPUs x micro-batches x per-micro batch)
  grad_accum_steps: 4
  lr: 0.0001
  weight_decay: 0.01
  warmup_steps: 500
  mixed_precision: auto   # bf16 on the GPUs
  log_every: 50
  save_every: 2000
  model:                        # its code sizes (K_1, K_l, the 25 x 25 token grid, L - 1) follow the tokenizer
    prompt:
      cameras: [CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_FRONT_LEFT]
    vlm:
      family: qwen3_5
      pretrained_path: models/Qwen3.5-VL-2B   # a local checkpoint directory
      dtype: bfloat16
      vision_encoder: lora
      projector: full
    planner:
      cond_dim: 2048            # Qwen3.5-2B's hidden size
