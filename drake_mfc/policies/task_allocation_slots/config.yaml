command: drake-mfc train diagrams/task_allocation_slots.yaml --mode mfc --seed 0 --init
  rules --init-episodes 500 --init-epochs 30 --init-occupied-only true --network binwise
  --hidden 128,128 --obs-scale 8 --lr 3e-5 --lambda 0.95 --bc-coeff 1 --steps 1000000
  --checkpoint-every 10 --out runs/bw2 --quiet
scenario:
  name: task_allocation_slots
  task: task_allocation
  agents: 300
  steps: 200
  seed: 0
  policy: oracle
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
    rate: 0.4
    max_tasks: 5
    length: 10.0
    radius: 0.5
    observe_slots: true
ppo:
  mode: mfc
  steps: 1000000
  seed: 0
  lr: 3.0e-05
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
  - 128
  - 128
  network: binwise
  num_envs: 20
  target_samples: null
  obs_scale: 8.0
  init: rules
  init_episodes: 500
  init_std: 0.1
  init_epochs: 30
  init_rounds: 0
  init_occupied_only: true
  bc_coeff: 1.0
  checkpoint_every: 10
