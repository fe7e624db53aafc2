# The training settings of the shipped policies (sourced by train_shipped.sh and train_curves.sh).
shipped_args() {
  case "$1" in
    aggregation)     echo "--lr 3e-4 --steps 3000000" ;;
    task_allocation) echo "--lr 3e-4 --lambda 0.95 --steps 10000000" ;;
    formation)       echo "--lr 3e-4 --steps 2000000 --train-target-samples 50" ;;
    moving_gaussian) echo "--lr 3e-4 --steps 3000000 --train-target-samples 50" ;;
    *) echo "unknown task $1" >&2; return 1 ;;
  esac
}
