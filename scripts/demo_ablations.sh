#!/usr/bin/env bash
# Demo-scale ablations of issue 13's levers, one process at a time on the demo world, reusing its
# Stage 0 / 1 where the BEV is unchanged (copied from runs/demo). Each writes runs/<name>/metrics.json.
#   bash scripts/demo_ablations.sh            (after `make demo`; about 1 h 20 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
reuse() {  # reuse() OUT: the demo's world and Stage 0 / 1 under OUT
  mkdir -p "runs/$1"
  for d in data stage0 stage1_primary stage1_residual stage1_head; do
    [ -e "runs/$1/$d" ] || cp -r "runs/demo/$d" "runs/$1/$d"
  done
}
run() {  # run() OUT [--set k=v ...]
  local out=$1; shift
  echo "== $out: $*"
  /usr/bin/time -f "$out %e s" $PY -m tpsdrive.cli demo --config configs/demo.yaml --out "runs/$out" "$@"
}
S3="--set stage3.steps=2"  # one GRPO round: the ablations compare Stage 2; their Stage-3 rows are a smoke check
reuse abl_nocmd;      run abl_nocmd $S3 --set stage2.model.planner_command=false
reuse abl_nopersist;  run abl_nopersist $S3 --set stage2.model.persistence_prior=false
reuse abl_nofit;      run abl_nofit $S3 --set stage2.planner_fit=null
reuse abl_noprior;    run abl_noprior $S3 --set stage2.model.planner.prior=none
reuse abl_noego;      run abl_noego $S3 --set 'stage2.variants=[tps_drive]'
# no temporal BEV: the BEV changes, so Stage 0 / 1 are trained again on the same world
mkdir -p runs/abl_nohist_noego; [ -e runs/abl_nohist_noego/data ] || cp -r runs/demo/data runs/abl_nohist_noego/data
run abl_nohist_noego $S3 --set bev.history.enabled=false --set 'stage2.variants=[tps_drive]'
reuse abl_tf;         run abl_tf $S3 --set stage2.planner_fit.condition=teacher_forced
