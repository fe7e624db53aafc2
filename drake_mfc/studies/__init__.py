"""The studies, on top of the shells: ``limit`` (the mean-field limit),
``sweep/`` (grids of runs, one module a backend), ``reproduce`` (the paper's
figures and tables), ``plots`` (the figures they and the CLI draw)."""
