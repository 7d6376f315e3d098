# tpsdrive demo --config configs/learn.yaml --out runs/learn
#
# The demo scaled up until TPS-Drive learns on a CPU (issue 5's "TPS-Drive learns" check): four
# times the world (40 scenes: ~1,250 training keyframes, 8 val scenes), Stage 2 trained for 800
# steps, and the ego-status variant TPS-Drive* only (the synthetic BEV shows no ego motion, so
# without the ego status no planner can know the speed; see the README). The backbone keeps
# the demo's 4 x 256 tiny Qwen3.5 but alternates Gated DeltaNet and full attention (2:2
# instead of 3:1), so two layers can attend across the maps. Two choices against what the first
# run of this preset diagnosed (README, "Does it learn?"): scheduled sampling at p = 0.5 (half
# the world inputs are the model's own teacher-forced argmax: its free-running 625-cell greedy
# decode had collapsed onto ~40 frequent codes), a planner that predicts the clean trajectory
# (prediction_type: sample; epsilon left it at 0.86 m at 1 s), and the decoder layers trained
# in full (language_model: full): with LoRA on the random frozen base the model forecast from
# the previous forecast cells and hardly from the current map. Runtime in the README.
base: demo.yaml
data:
  n_scenes: 40
stage1_primary:
  steps: 400              # the budgets runs/learn was trained with (the demo's are smaller now)
stage1_residual:
  steps: 200
stage2:
  steps: 600              # the first run's world CE flattened from ~step 450 (scheduled sampling costs +1/3 a step)
  log_every: 20
  save_every: 100
  variants: [tps_drive, tps_drive_ego]   # issue 13's Done-when compares both (TPS-Drive vs CV, TPS-Drive* vs the MLP)
  model:
    scheduled_sampling: 0.5
    vlm:
      language_model: full    # tiny random backbones only (LoRA adapts a pretrained base; this one is random)
      tiny:
        full_attention_interval: 2
    planner:
      prediction_type: sample
  planner_fit:             # the demo's planner schedule, longer on 4x the data
    steps: 3000
    batch_size: 64
stage3:
  steps: 8                # 4 rounds of 2 prompts x 4 rollouts (about 2 minutes a round on 2 cores at N = 625)
  save_every: 2
