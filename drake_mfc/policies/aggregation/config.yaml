command: drake-mfc train diagrams/aggregation.yaml --mode mfc --seed 0 --init rules
  --steps 1000000 --checkpoint-every 10 --out runs/i13/aggregation --quiet
scenario:
  name: aggregation
  task: aggregation
  agents: 300
  steps: 50
  seed: 0
  policy: policies/aggregation
  control: closed_loop
  open_loop_agents: 10000
  avoidance:
    enabled: false
    c_rep: 0.001
    gain: 1.5
    range: 1.0
    substeps: 100
    dt: 2.0
    init_min_distance: 0.1
    max_resample_rounds: 2000
    neighbor_search: auto
    max_speed: null
    stable_fraction: 0.5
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
    move_cost: 0.3
ppo:
  mode: mfc
  steps: 1000000
  seed: 0
  lr: 0.0003
  gamma: 0.99
  lam: 1.0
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
  init: rules
  init_episodes: 200
  init_std: 0.1
  checkpoint_every: 10
