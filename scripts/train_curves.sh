#!/usr/bin/env bash
# Extra training runs for the learning curves (benchmarks/learning_curves.py):
# MFC with seeds 1 and 2 (seed 0 is the shipped policy) and MARL for several N,
# with the shipped policies' settings; each run's progress.csv is copied to
# benchmarks/results/curves/<task>/ (the logs are committed, not the policies).
# Runs resume from their checkpoints under runs/curves/, or, on a fresh clone,
# from a run parked by `bash scripts/train_curves.sh park` (checkpoint and log
# committed under benchmarks/results/curves/<task>/inprogress/<run>/).
# Usage: [SEEDS="1 2"] bash scripts/train_curves.sh mfc TASK...
#        bash scripts/train_curves.sh marl STEPS TASK N...
#          (run marl_N<n>; with STEPS other than the curves' 200000, marl_N<n>_steps<STEPS>,
#           e.g. the same-budget comparison: marl 3000000 aggregation 2)
#        bash scripts/train_curves.sh park      (park every unfinished run for the next session)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/shipped_args.sh
what=$1; shift
run() {   # run OUT CSV ARGS...
  local out=$1 csv=$2; shift 2
  local resume="" parked
  parked="$(dirname "$csv")/inprogress/$(basename "$out")"
  if [ ! -f "$out/checkpoint.safetensors" ] && [ -f "$parked/checkpoint.safetensors" ]; then
    mkdir -p "$out" && cp "$parked/checkpoint.safetensors" "$parked/progress.csv" "$out/"
  fi
  [ -f "$out/checkpoint.safetensors" ] && resume="--resume"
  if [ ! -f "$csv" ]; then
    drake-mfc train "$@" --out "$out" $resume --quiet --checkpoint-every 25
    mkdir -p "$(dirname "$csv")" && cp "$out/progress.csv" "$csv"
    rm -rf "$parked"
  fi
}
if [ "$what" = park ]; then
  for ck in runs/curves/*/*/checkpoint.safetensors; do
    [ -f "$ck" ] || continue
    d=$(dirname "$ck"); task=$(basename "$(dirname "$d")"); name=$(basename "$d")
    if [ ! -f "benchmarks/results/curves/$task/${name}.csv" ] && [ ! -f "benchmarks/results/curves/$task/${name}_seed0.csv" ]; then
      dest="benchmarks/results/curves/$task/inprogress/$name"
      mkdir -p "$dest" && cp "$ck" "$d/progress.csv" "$dest/"
      echo "parked $d ($(tail -1 "$d/progress.csv" | cut -d, -f2) steps) in $dest"
    fi
  done
elif [ "$what" = mfc ]; then
  for t in "$@"; do
    mkdir -p "benchmarks/results/curves/$t"
    [ -f "drake_mfc/policies/$t/progress.csv" ] && cp "drake_mfc/policies/$t/progress.csv" "benchmarks/results/curves/$t/mfc_seed0.csv"
    for seed in ${SEEDS:-1 2}; do
      run "runs/curves/$t/mfc_seed$seed" "benchmarks/results/curves/$t/mfc_seed$seed.csv" \
          "diagrams/$t.yaml" --mode mfc --seed $seed $(shipped_args "$t")
    done
  done
else
  steps=$1 task=$2; shift 2
  for n in "$@"; do
    name=marl_N$n; [ "$steps" = 200000 ] || name=marl_N${n}_steps$steps
    run "runs/curves/$task/$name" "benchmarks/results/curves/$task/${name}_seed0.csv" \
        "diagrams/$task.yaml" --mode marl --agents "$n" --seed 0 $(marl_args "$task") --steps "$steps"
  done
fi
