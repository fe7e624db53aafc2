# A scenario of a task that is not in drake_mfc: cover the ring drawn in cover_task.py
# (docs/extending.md). Run drake-mfc from this folder: the task is the file beside it.
task: cover_task.py:Coverage
agents: 300
seed: 0
policy: oracle
task_params:
  move_cost: 0.1
  drawing:
    - "........"
    - "..####.."
    - ".##..##."
    - ".#....#."
    - ".#....#."
    - ".##..##."
    - "..####.."
    - "........"
