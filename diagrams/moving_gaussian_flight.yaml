# drake-mfc scenario: the paper's flight experiment. The moving Gaussian with its shipped
# MFC policy, decentralised open loop (every drone draws its own moves from the decision
# rules of one large-swarm rollout) and potential-field collision avoidance. `drake-mfc plan`
# uses it by default; it sets agents to the fleet's enabled drones and the avoidance speed
# limit from the arena (flight/arena.yaml). Every key: drake_mfc/scenario.py. The model: docs/model.md.
task: moving_gaussian
agents: 10
steps: 60                  # 60 epochs (1.2 turns of the Gaussian) = 30 Poly4D pieces of 2 epochs
seed: 0
policy: policies/moving_gaussian
control: open_loop
open_loop_agents: 10000
avoidance:
  enabled: true
  c_rep: 0.03              # keeps the 10 drones about 0.46 m apart (the arena's c_rep_min); stable with the speed limit
  gain: 1.5
  range: 1.0
  substeps: 100
  dt: 2.0
  init_min_distance: 0.1
  max_speed: null          # plan: speed_margin * v_max of the arena, in swarm units
  stable_fraction: 0.5
noise:
  std: [0.0, 0.0]
space:
  low: [-2.0, -2.0]
  high: [2.0, 2.0]
  u_max: 0.2
  bins: 6
task_params:
  radius: 1.0
  variance: 0.05
  period: 50.0
  target_samples: 300
