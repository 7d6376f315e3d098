# tpsdrive demo --config configs/learn.yaml --out runs/learn
#
# The demo scaled up until TPS-Drive learns on a CPU (issue 13: does the method beat its baselines on
# its own world?): four times the world (40 scenes: ~1,250 training keyframes, 8 val scenes), Stage 2
# trained for 600 steps, both variants (TPS-Drive, compared with constant velocity; TPS-Drive*,
# compared with the ego-status MLP). It inherits the demo's temporal BEV, present-only s_t, and
# planner (cell-aware memory with a 5 x 5 world patchify, clean-trajectory target, TPS-Drive*'s
# residual to the CV + yaw-rate prior, the planner fitted on cached decoded conditions; here 3,000
# steps of 64). The backbone keeps the demo's 4 x 256 tiny Qwen3.5 but alternates Gated DeltaNet and
# full attention (2:2 instead of 3:1), so two layers can attend across the maps. Against what the
# first run of this preset diagnosed (README, "Does it learn?"): scheduled sampling at p = 0.5 (half
# the world inputs are the model's own teacher-forced argmax: its free-running 625-cell greedy decode
# had collapsed onto ~40 frequent codes), and the decoder layers trained in full (language_model:
# full): with LoRA on the random frozen base the model forecast from the previous forecast cells and
# hardly from the current map. Runtime in the README.
base: demo.yaml
data:
  n_scenes: 40
stage0:
  steps: 300              # the budgets runs/learn was trained with (the demo's are smaller now)
head_finetune:
  steps: 150
stage1_primary:
  steps: 400
stage1_residual:
  steps: 200
stage2:
  steps: 600              # the first run's world CE flattened from ~step 450 (scheduled sampling costs +1/3 a step)
  log_every: 20
  save_every: 100
  variants: [tps_drive, tps_drive_ego]   # issue 13's Done-when compares both (TPS-Drive vs CV, TPS-Drive* vs the MLP)
  model:
    persistence_prior: true   # the forecast copies the present by default (issue 13's forecast lever; the demo
                              # measured NDS 0 -> 0.138, above persistence's 0.134, and a weaker planner: README)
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
    decode_batch_size: 32
stage3:
  steps: 8                # 4 rounds of 2 prompts x 4 rollouts (about 2 minutes a round on 2 cores at N = 625)
  save_every: 2
