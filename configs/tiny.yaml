# The tests' tiny run: the smallest world and model that still exercise every part of the method.
# tests/tiny_tpsdrive.py reads this file (`tiny_config`, or `tiny_overrides` to lay it over another preset as
# --set overrides, e.g. over configs/demo.yaml); a test states only what it varies (its budgets, a split).
# Not a result: every number a run of it gives is noise.
#   tpsdrive train all --config configs/tiny.yaml --dataroot D --out runs/tiny --set stage0.steps=2 ...
world:
  scenario:
    duration_s: 5.0         # 10 keyframes a scene
  capture:
    cameras:
      image_width: 64
      image_height: 36
    lidar:
      num_azimuth: 64
bev:
  grid:
    resolution_m: 3.2       # a 32 x 32 BEV
detector:
  hidden_channels: 8
  num_blocks: 2
tokenizer:                  # 4 x 4 tokens, 3 levels of 16 codes (the world model's sizes follow)
  downsample: 8
  hidden_channels: 8
  latent_dim: 8
  codebook_size: 16
  residual_codebook_size: 16
  num_levels: 3
stage2:
  model:
    prompt:
      cameras: []
    vlm:
      tiny: {hidden_size: 64, num_layers: 2, intermediate_size: 128, num_heads: 2, num_kv_heads: 1, head_dim: 32,
             full_attention_interval: 2, linear_num_key_heads: 2, linear_num_value_heads: 2, linear_head_dim: 16,
             vision_depth: 2, vision_hidden_size: 32, vision_num_heads: 2, vision_intermediate_size: 64}
      lora: {r: 4, alpha: 8.0, dropout: 0.0}
    planner: {cond_dim: 64, d_model: 32, n_layers: 1, n_heads: 2, ffn_mult: 2, dropout: 0.0, num_train_timesteps: 20,
              num_inference_steps: 4}
camera_bev:                 # the camera BEV encoder (bev.source: camera): the tiny world's 64 x 36 images
  image_size: [36, 64]
  stride: 4
  depth_bins: 12
  image_channels: 8
  bev_channels: 8
  hidden_channels: 8
