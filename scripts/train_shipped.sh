#!/usr/bin/env bash
# Trains the shipped MFC policies (drake_mfc/policies/<task>/), one after the
# other, each resuming from its checkpoint if one exists. These are the exact
# commands behind the shipped files (each also records its command in
# config.yaml and in the policy header).
# Usage: bash scripts/train_shipped.sh [task ...]
set -euo pipefail
cd "$(dirname "$0")/.."
declare -A ARGS=(
  [aggregation]="--steps 3000000"
  [task_allocation]="--steps 3000000"
  [formation]="--steps 2000000 --train-target-samples 50"
  [moving_gaussian]="--steps 2000000 --train-target-samples 50"
)
tasks=("$@")
[ ${#tasks[@]} -eq 0 ] && tasks=(aggregation task_allocation formation moving_gaussian)
for t in "${tasks[@]}"; do
  out="drake_mfc/policies/$t"
  resume=""
  [ -f "$out/checkpoint.safetensors" ] && resume="--resume"
  drake-mfc train "diagrams/$t.yaml" --mode mfc --seed 0 --lr 3e-4 --checkpoint-every 25 \
      ${ARGS[$t]} --out "$out" $resume --quiet
done
