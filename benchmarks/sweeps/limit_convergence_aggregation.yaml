# J_N against N for the shipped aggregation policy (closed loop, no avoidance), the paper's Theorem 1
# seen numerically; the mean-field limit is one extra cell (agents 1000 with limit: true).
# drake-mfc sweep benchmarks/sweeps/limit_convergence_aggregation.yaml --out benchmarks/results/sweeps/limit_convergence_aggregation
scenario: ../../diagrams/aggregation.yaml
grid:
  agents: [2, 5, 10, 20, 50, 100, 300, 1000]
  limit: [false]
episodes: 50
seed: 0
