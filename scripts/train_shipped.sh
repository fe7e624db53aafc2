#!/usr/bin/env bash
# Trains the shipped MFC policies (drake_mfc/policies/<task>/), one after the
# other, each resuming from its checkpoint if one exists. These are the exact
# commands behind the shipped files (each also records its command in
# config.yaml and in the policy header). Settings: scripts/shipped_args.sh.
# Usage: bash scripts/train_shipped.sh [task ...]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/shipped_args.sh
tasks=("$@")
[ ${#tasks[@]} -eq 0 ] && tasks=(aggregation task_allocation task_allocation_slots formation moving_gaussian)
for t in "${tasks[@]}"; do
  out="drake_mfc/policies/$t"
  resume=""
  [ -f "$out/checkpoint.safetensors" ] && resume="--resume"
  drake-mfc train "diagrams/$t.yaml" --mode mfc --seed 0 $(shipped_args "$t") --checkpoint-every 25 \
      --out "$out" $resume --quiet
done
