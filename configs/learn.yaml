# tpsdrive demo --config configs/learn.yaml --out runs/learn        (--set data.seed=S for the other worlds)
#
# The demo scaled up until TPS-Drive learns on a CPU (issue 13: does the method beat its baselines on
# its own world?): four times the world (40 scenes: ~1,250 training keyframes, 8 val scenes), both
# variants (TPS-Drive, compared with constant velocity; TPS-Drive*, compared with the ego-status MLP),
# 300 SFT steps each, no Stage 3 (Table 4 measures it: configs/ablation.yaml). It inherits the demo's
# temporal BEV, present-only s_t and planner (cell-aware memory with a 5 x 5 world patchify, the
# command token, clean-trajectory target, TPS-Drive*'s CV + yaw-rate prior, the planner fitted on
# cached decoded conditions; here 800 steps of 64 on 512 of them) and adds, against what the first runs of this
# preset diagnosed (README, "Does it learn?"): the persistence prior on every code level, scheduled
# sampling at p = 0.5 (half the world inputs are the model's own teacher-forced argmax: its
# free-running greedy decode had collapsed onto ~40 frequent codes), the decoder layers trained in
# full (language_model: full; with LoRA on the random frozen base the model forecast from the previous
# forecast cells and hardly from the current map), and full attention in all four layers (below).
# Budget: at most 90 minutes on 2 cores from an empty run directory (README: 93.8 min measured from an empty run
# directory with test jobs beside it; ~89-90 min alone, an estimate from the parts).
base: demo.yaml
data:
  n_scenes: 40
bev:
  history:
    ego_motion: true        # + per offset the ego's mean (vx, vy, yaw rate) over [t - h, t] from the poses as constant
                            # planes: the CAN-bus signal BEVFormer adds to every BEV query, how a planner "without ego
                            # status" knows its speed (a probe of the primary codes: speed RMSE 1.87 -> 0.88 m/s with
                            # the planes and their L_rec weight below; README, "Does it learn?")
stage1:
  rec_channel_weights: {"hist*_ego_v?": 5, "hist*_ego_yaw_rate": 5}   # the planes carry one scalar per map: unweighted
                            # (1 of 50 channels each) the codes kept less of it (probe 1.14 m/s; weight 20: 0.99)
# (stage1.rec_cell_focus: {"hist*_ego": 300}, weighting the ego's past footprints in L_rec, was measured and dropped:
#  it did not bring the no-ego variant near constant velocity and cost the tokenizer's detection quality, README)
stage0:
  steps: 300              # the budgets runs/learn was trained with (the demo's are smaller now)
head_finetune:
  steps: 150
stage1_primary:
  steps: 400
stage1_residual:
  steps: 200
stage2:
  steps: 300              # the 90-minute budget for two variants (400 steps: ~2 h 10 min in all, README)
  log_every: 20
  save_every: 100
  variants: [tps_drive, tps_drive_ego]   # issue 13's Done-when compares both (TPS-Drive vs CV, TPS-Drive* vs the MLP)
  model:
    persistence_prior: true   # the forecast copies the present by default (issue 13's forecast lever; the demo
                              # measured NDS 0 -> 0.138, above persistence's 0.134, and a weaker planner: README)
    persistence_shifts: [0, 1, 2]   # ... from the same cell or 1 / 2 rows ahead (ego-motion compensation: one token is
    persistence_gate: true          # 4.1 m, the ego drives 0-1.8 tokens in 0.5 s), each copy's weight gated on the state:
                              # on world seed 0 B_t's codes shifted by the ego's CV motion score NDS 0.193 against
                              # persistence's 0.137 (ceiling 0.240; measured on synthetic_val, README)
    scheduled_sampling: 0.5
    vlm:
      language_model: full    # tiny random backbones only (LoRA adapts a pretrained base; this one is random)
      lora:
        dropout: 0.0          # no dropout on the LoRA inputs: torch's CPU bernoulli took 24 ms per (4, 1509, 256)
                              # mask, 2.7 s of a 6.5 s step here (0.8 s of the demo's 3.3 s; README, "Training
                              # throughput"); the adapters sit on fully trained layers here anyway
      tiny:
        full_attention_interval: 1   # every layer full attention, so all four can read across the two maps; on a
                                     # CPU transformers' reference Gated DeltaNet kernels cost ~1 s of a 3.8 s step
                                     # (2.8 s with full attention; benchmarks/bench_sft_step.py). The 2B model keeps
                                     # Qwen3.5's 3:1 hybrid (configs/paper.yaml)
    planner:
      prediction_type: sample
  variant_model:           # TPS-Drive without ego status (issue 13; README, "The BEV plan check"): chosen by a rule
    tps_drive:             # written down before a held-out world 4 was run, on worlds 0-3 (/work/notes/session18_prereg.md)
      motion_inputs: true  # BEVFormer's CAN-bus content (ego speed, acceleration, yaw rate at t) as unquantised
      motion_source: can_bus   # VLM inputs: the temporal BEV's ego-motion planes lagged over the first 2 s
      planner:
        prior: condition   # a ridge readout of the planner's condition (scene + action states) as the prior
        residual_scale: 0.0        # the plan is the prior: the denoiser's residual cost L2 and EPDMS on worlds 0-2
        policy_heading: waypoints  # headings from the waypoints, as the baselines get theirs
        plan_check: bev            # the candidate (the prior, turned by each yaw rate) that stays on the BEV's road
        check_yaw_rates: [-0.2, -0.1, -0.05, 0.05, 0.1, 0.2]   # and clear of its agents in the first second,
        check_collision_horizon_s: 1.0                         # nearest the prior (planner/bev_check.py)
  planner_fit:             # the demo's planner schedule on 512 decoded conditions (100 epochs)
    steps: 800
    batch_size: 64
    decode_batch_size: 64
    max_conditions: 512    # evenly spaced over the 1,248 training keyframes: their decode took 13 of the
                           # 44 min of a variant (~0.6 s a prompt)
stage3:
  in_demo: false          # the 90-minute budget; Stage 3 is measured by configs/ablation.yaml
