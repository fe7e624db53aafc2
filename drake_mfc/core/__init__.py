"""The swarm core: all the mathematics of docs/model.md, once, as batched array
code with a leading swarm axis (``[B, N, 2]`` positions, ``[B, 36, 4]`` rules).

``space`` (X, U, clipping, the histogram), ``rules`` (per-bin Gaussian decision
rules), ``dynamics`` (one epoch), ``avoidance`` (the potential field and its
Euler substeps), ``tasks/`` (reward, task state, the registry: a new task goes
there), ``transport`` (exact W1), ``rng`` (counter-based streams), ``_kernels``
(fused numba kernels with their plain references), ``errors`` (the package's
exceptions).

Nothing here imports pydrake, cflib or any shell (env/, diagram/, flight/,
learn/, studies/, cli/); ``tests/test_structure.py`` walks the imports.
"""
