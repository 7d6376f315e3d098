# tpsdrive demo --config configs/demo.yaml --out runs/demo
#
# The full method on the built-in synthetic world, on a CPU, in minutes.
# Every key is a field of tpsdrive.config.TPSDriveConfig; unlisted keys keep their defaults.
data:
  dataroot: ""            # "" = <--out>/data
  version: v1.0-synthetic
  n_scenes: 10
  seed: 0
  workers: 2
world:
  scenario:
    duration_s: 20.0
  capture:
    cameras:
      image_width: 256
      image_height: 144
bev:
  grid:
    x_extent_m: 51.2
    y_extent_m: 51.2
    resolution_m: 0.512
  noise:
    enabled: true
