# J_N against N for the shipped formation policy (closed loop, no avoidance).
# drake-mfc sweep benchmarks/sweeps/limit_convergence_formation.yaml --out benchmarks/results/sweeps/limit_convergence_formation
scenario: ../../diagrams/formation.yaml
grid:
  agents: [2, 5, 10, 20, 50, 100, 300, 1000]
  limit: [false]
episodes: 20
seed: 0
