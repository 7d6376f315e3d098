# tpsdrive demo --config configs/demo.yaml --out runs/demo
#
# The full method on the built-in synthetic world, on a CPU, in minutes. Sizes are scaled down
# from the paper's (configs/paper.yaml): a 100 x 100 BEV (1.024 m cells) -> 25 x 25 tokens
# (N = 625, as in the paper), 512-entry codebooks instead of 8,192.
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
    resolution_m: 1.024
  noise:
    enabled: true
  history:                  # temporal BEV (BEVFormer-style): past keyframes aligned into the current ego frame
    enabled: true           # false = the present frame alone (22 channels)
    offsets_keyframes: [1, 2]   # t - 0.5 s and t - 1 s
    channels: [occupancy]   # per offset: the 10 occupancy channels (names or groups map / occupancy)
    ego_footprint: true     # + the ego box at t - h: the ego's own motion, for a model without ego status
    missing: zeros          # scene start (no keyframe t - h): zeros, or current (BEVFormer's stand-in)
detector:
  hidden_channels: 32
  score_threshold: 0.01   # evaluation keeps low-score boxes: mAP / NDS integrate over recall
  top_k: 300
stage0:
  steps: 100              # the demo's budget (<= 13 min on 2 cores); learn.yaml trains longer
  batch_size: 8
  lr: 0.002
  save_every: 50          # a checkpoint mid-stage (Stage 0 / 1 and the head too): a kill loses at most half a stage
tokenizer:
  downsample: 4
  hidden_channels: 64
  latent_dim: 64
  num_levels: 4
  codebook_size: 512
  residual_codebook_size: 512
  dead_code_threshold: 0.3   # restart a code after ~120 idle steps (0.99^120 = 0.3); with the default 0.01 (~460
                             # steps) no code restarted within the budget and V1 batch perplexity stayed ~20
stage1:
  heatmap_weight: 1.0
  box_weight: 1.0
stage1_primary:
  steps: 100
  batch_size: 8
  lr: 0.002
  save_every: 50
stage1_residual:
  steps: 60
  batch_size: 8
  lr: 0.002
  save_every: 30
head_finetune:
  steps: 60
  batch_size: 8
  lr: 0.001
  save_every: 30
# Stage 2: tpsdrive train sft --tokenizer runs/demo/stage1r --config configs/demo.yaml --out runs/demo/stage2
# (two CPU processes: torchrun --nproc_per_node 2 -m tpsdrive.cli train sft ...; same result as one process
# with grad_accum_steps: 2). The backbone is the tiny random Qwen3.5-VL (4 layers x 256 wide, LoRA).
# No cameras by default so that the CPU demo fits in minutes: a sample is then the prompt, N = 625 current
# and 625 future codes and s_t (~1,460 tokens) and the ViT never runs; TPS-Drive proper reads the six
# cameras (configs/paper.yaml), here `--set stage2.model.prompt.cameras=[CAM_FRONT]` etc. (and set
# vision_encoder: lora, projector: full).
stage2:
  steps: 40               # the 20-minute budget; configs/learn.yaml trains 600
  variants: [tps_drive_ego]   # TPS-Drive* only, to fit the budget: the variant without ego status is in learn.yaml
  batch_size: 4           # global batch (processes x micro-batches x per-micro batch)
  grad_accum_steps: 1
  lr: 0.001
  weight_decay: 0.0
  warmup_steps: 10
  mixed_precision: auto   # bf16 on a GPU that has it, fp32 on the CPU
  log_every: 10
  save_every: 20          # mid-stage checkpoint (a kill loses at most half of the SFT)
  model:                        # its code sizes (K_1, K_l, the 25 x 25 token grid, L - 1) follow the tokenizer
    persistence_prior: false    # true: + a learned logit at each cell's current code (every level), so the forecast
                                # copies the present by default (vlm/persistence_prior.py). Measured here (seed 0):
                                # future NDS 0.000 -> 0.138 (persistence 0.134) but EPDMS 52.9-59.2 -> 43.1 (README), so
                                # the demo keeps the paper's form; learn.yaml and ablation.yaml turn it on
    prompt:
      cameras: []
      ego_status: false         # true = TPS-Drive* (ego kinematics in the prompt)
    vlm:
      family: qwen3_5
      tiny:
        hidden_size: 256
        num_layers: 4
      vision_encoder: frozen    # nothing feeds the ViT without cameras
      projector: frozen
      lora:
        dropout: 0.0            # no dropout on the LoRA inputs: torch's CPU bernoulli mask cost 0.8 s of a 3.3 s
                                # step here (README, "Training throughput"); 40 steps hardly overfit anyway
    planner:
      cond_dim: 256             # = the backbone's hidden size
      d_model: 128              # a small denoiser: it is fitted for many steps on cached conditions (planner_fit)
      n_layers: 3
      train_noise_samples: 8    # noisings per trajectory per step: the detached planner's signal for little cost
      prediction_type: sample   # the clean trajectory (epsilon needs far more steps; PlannerConfig docstring)
      world_pool: 5             # 5 x 5 cells -> one memory token with its cell embedding: 25 world tokens, not 625
      prior: cv_yaw_rate        # TPS-Drive*: denoise the residual to the kinematics' CV + yaw-rate rollout
      policy_smoothing: cubic   # every plan projected onto a cubic in time (heading as planned): the sampled plan's
                                # waypoint wiggle failed extended comfort; TPS-Drive* on 5 worlds, EPDMS +2.0 / +6.2
                                # (demo worlds 0 / 1, seen) and +1.6 / +1.4 / -0.1 (learn seeds 0 / 1 / 2, held
                                # out), L2 within +-0.02 m (README, "The plan's wiggle and extended comfort")
  # after the SFT steps: the detached planner fitted on the trained VLM's own decoded f_t of every training
  # sample, cached once (training/planner_fit.py)
  planner_fit:
    steps: 1200                 # over four fit seeds of one SFT model (world seed 0, synthetic_val: seen) 300 steps gave
                                # L2 0.67-0.73 m / EPDMS 45.6-61.0 (two of four below constant velocity's 52.0), 1,200
                                # steps 0.57-0.65 m / 52.2-60.6 for ~100 s more; on worlds 1 / 2 (held out) every fit
                                # of either length beat CV alike: the longer fit buys robustness against the jumpy
                                # fits, not a better mean (README, "The planner fit's length")
    batch_size: 32
    decode_batch_size: 64
    lr: 0.001
    warmup_steps: 50
    log_every: 100
    save_every: 400             # the fit's checkpoints (its conditions are cached: a kill loses < 1 min)
# Stage 3: tpsdrive train grpo --sft runs/demo/stage2 --config configs/demo.yaml --out runs/demo/stage3
# 2 rounds of 2 prompts x 4 rollouts, 2 inner epochs each (about 25 s a round on 2 cores): a smoke run of
# the stage inside the 13-minute budget (configs/ablation.yaml runs 8 rounds of 4 prompts).
stage3:
  steps: 4
  batch_size: 2
  group_size: 4
  inner_epochs: 2
  save_every: 2
  lr: 0.0001
