command: drake-mfc train diagrams/task_allocation.yaml --mode mfc --seed 0 --lr 3e-4
  --lambda 0.95 --steps 10000000 --checkpoint-every 25 --out drake_mfc/policies/task_allocation
  --quiet
scenario:
  name: task_allocation
  task: task_allocation
  agents: 300
  steps: 200
  seed: 0
  policy: oracle
  control: closed_loop
  open_loop_agents: 10000
  avoidance:
    enabled: false
    c_rep: 0.01
    gain: 1.5
    range: 1.0
    substeps: 100
    dt: 2.0
    init_min_distance: 0.1
    max_resample_rounds: 2000
    neighbor_search: auto
  noise:
    std:
    - 0.0
    - 0.0
  space:
    low:
    - -2.0
    - -2.0
    high:
    - 2.0
    - 2.0
    u_max: 0.2
    bins: 6
  task_params:
    rate: 0.4
    max_tasks: 5
    length: 10.0
    radius: 0.5
ppo:
  mode: mfc
  steps: 10000000
  seed: 0
  lr: 0.0003
  gamma: 0.99
  lam: 0.95
  kl_coeff: 0.03
  kl_target: 0.01
  clip: 0.2
  vf_clip: 10.0
  vf_coeff: 1.0
  entropy_coeff: 0.0
  train_batch: 4000
  minibatch: 1000
  sgd_iters: 5
  hidden:
  - 256
  - 256
  num_envs: 20
  target_samples: null
  obs_scale: 1.0
  checkpoint_every: 25
