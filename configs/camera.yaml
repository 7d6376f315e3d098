# tpsdrive demo --config configs/camera.yaml --out runs/camera
#
# The demo with the honest BEV: B_t is learned from the six rendered cameras (bev.source: camera,
# data/bev_camera.py: lift-splat-shoot with BEVFormer-style temporal fusion of the previous keyframe and the ego
# motion), not drawn from the ground truth. The pipeline first trains the encoder (`tpsdrive train bev`, into
# <out>/bev) on the training split's cameras against the clean raster's map and occupancy layers; Stage 0-3 then
# read its 32 learned feature channels unchanged. Everything else is configs/demo.yaml, so the two reports compare
# the raster (an upper bound on perception) with the camera encoder on the same world and budgets (README,
# "The camera BEV").
base: demo.yaml
bev:
  source: camera
camera_bev:
  image_size: [144, 256]    # the world's cameras (world.capture.cameras)
  stride: 8                 # an 18 x 32 feature map per camera
  depth_bins: 48            # 1-50 m
  image_channels: 32
  bev_channels: 32
  hidden_channels: 48
stage_bev:
  steps: 600
  batch_size: 4
  lr: 0.002
  warmup_steps: 20
  save_every: 200
