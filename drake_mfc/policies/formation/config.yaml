command: drake-mfc train diagrams/formation.yaml --init rules --init-episodes 600
  --init-rounds 1 --init-epochs 60 --lr 3e-5 --train-target-samples 50 --bc-coeff
  1 --steps 400000 --checkpoint-every 5 --out runs/formation_lr3e5 --quiet
scenario:
  name: formation
  task: formation
  agents: 300
  steps: 100
  seed: 0
  policy: policies/formation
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
    target_samples: 300
    means:
    - - 1.0
      - 0.0
    - - -1.0
      - 0.0
    weights:
    - 0.5
    - 0.5
    variance: 0.05
ppo:
  mode: mfc
  steps: 400000
  seed: 0
  lr: 3.0e-05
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
  target_samples: 50
  obs_scale: 1.0
  init: rules
  init_episodes: 600
  init_std: 0.1
  init_epochs: 60
  init_rounds: 1
  init_occupied_only: false
  bc_coeff: 1.0
  checkpoint_every: 5
