# tpsdrive experiment ablation --config configs/ablation.yaml --out runs/ablation --seeds 0 1 2
#
# The paper's Table 4 (issue 6) on a CPU: four rows x three seeds on one world, with the recipe of
# configs/learn.yaml (issue 13: temporal BEV with the ego-motion planes, the full tiny LM with
# full attention, scheduled sampling, the gated shifted persistence prior, the clean-trajectory
# planner fitted on 512 cached conditions) and its Stage-0 / Stage-1 budgets. Sized so that
# synthetic_val is >= 1,000 keyframes (one collision at one horizon moves that horizon's CR by
# <= 0.1 %): 52 scenes, every 2nd in val -> 26 val scenes x 40 keyframes = 1,040. To pay for
# twelve evaluations of 1,040 keyframes the map is smaller than learn's: +-32.8 m at 1.024 m
# (64 x 64 cells) -> 16 x 16 = 256 world tokens (the 4 m token cell; the paper's N = 625 needs
# +-51.2 m). Every row is the variant without ego status (the ablation sets it).
base: learn.yaml
data:
  n_scenes: 52
world:
  val_every: 2
bev:
  grid:
    x_extent_m: 32.768
    y_extent_m: 32.768
stage2:
  steps: 300              # learn's SFT budget, for each of the three SFT rows
  model:                  # 16 x 16 = 256 world cells follow from the smaller BEV grid
    planner:
      world_pool: 4       # 16 x 16 cells -> 4 x 4 world tokens (learn's 5 does not divide 16)
stage3:
  steps: 16               # 8 rounds of 4 prompts x 4 rollouts (32 prompts; the demo's 3 rounds x 2 prompts
  batch_size: 4           # are a smoke test: runs/learn3's Stage 3 saw 8 prompts and its updates were noise)
  save_every: 4
