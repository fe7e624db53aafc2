# drake-mfc scenario: task_allocation (the model: docs/model.md). Every key: drake_mfc/scenario.py.
task: task_allocation
agents: 300
seed: 0
policy: policies/task_allocation   # the shipped MFC policy (drake_mfc/policies/task_allocation)
control: closed_loop
avoidance:
  enabled: false
  c_rep: 0.001            # stable without a speed limit up to about 1e-3 at N = 100..300 (benchmarks/results/avoidance_stability*.md)
  max_speed: null          # speed limit before each Euler substep; null: the paper's formula exactly
  gain: 1.5
  range: 1.0
  substeps: 100
  dt: 2.0
  init_min_distance: 0.1
noise:
  std: [0.0, 0.0]
space:
  low: [-2.0, -2.0]
  high: [2.0, 2.0]
  u_max: 0.2
  bins: 6
task_params:
  rate: 0.4
  max_tasks: 5
  length: 10.0
  radius: 0.5
