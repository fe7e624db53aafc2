# The training settings of the shipped policies (sourced by train_shipped.sh and train_curves.sh).
# All but task allocation start from behaviour cloning of the rules controller (--init rules), then PPO.
shipped_args() {
  case "$1" in
    aggregation)           echo "--init rules --lr 3e-4 --steps 1000000" ;;
    task_allocation)       echo "--lr 3e-4 --lambda 0.95 --steps 10000000" ;;
    task_allocation_slots) echo "--init rules --init-epochs 40 --init-rounds 3 --init-episodes 100 --lr 5e-5 --lambda 0.95 --steps 80000" ;;
    formation)             echo "--init rules --lr 3e-4 --steps 60000 --train-target-samples 50" ;;
    moving_gaussian)       echo "--init rules --lr 3e-4 --steps 60000 --train-target-samples 50" ;;
    *) echo "unknown scenario $1" >&2; return 1 ;;
  esac
}
