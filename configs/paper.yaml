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
