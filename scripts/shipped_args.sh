# The training settings of the shipped policies (sourced by train_shipped.sh and train_curves.sh).
# Every one starts from behaviour cloning of the rules controller (--init rules), then PPO.
shipped_args() {
  case "$1" in
    aggregation)           echo "--init rules --lr 3e-4 --steps 1000000" ;;
    task_allocation)       echo "--init rules --init-episodes 3000 --init-epochs 30 --init-occupied-only true --hidden 512,512 --obs-scale 8 --lr 3e-5 --lambda 0.95 --bc-coeff 1 --steps 1000000" ;;
    task_allocation_slots) echo "--init rules --init-episodes 500 --init-epochs 30 --init-occupied-only true --network binwise --hidden 128,128 --obs-scale 8 --lr 3e-5 --lambda 0.95 --bc-coeff 1 --steps 1000000" ;;
    formation)             echo "--init rules --init-episodes 600 --init-rounds 1 --init-epochs 60 --lr 3e-5 --train-target-samples 50 --bc-coeff 1 --steps 400000" ;;
    moving_gaussian)       echo "--init rules --init-episodes 600 --init-rounds 1 --init-epochs 60 --lr 3e-5 --train-target-samples 50 --bc-coeff 1 --steps 400000" ;;
    *) echo "unknown scenario $1" >&2; return 1 ;;
  esac
}
# The settings of the MARL runs (scripts/train_curves.sh marl; no cloning, which needs per-bin rules)
marl_args() {
  case "$1" in
    aggregation)                   echo "--lr 3e-4" ;;
    task_allocation|task_allocation_slots) echo "--lr 3e-4 --lambda 0.95" ;;
    formation|moving_gaussian)     echo "--lr 3e-4 --train-target-samples 50" ;;
    *) echo "unknown scenario $1" >&2; return 1 ;;
  esac
}
