"""The batched environment's shell over the core: ``swarm`` (``SwarmEnv``: B
swarms at once, its MFC and MARL views), ``gym`` and ``marl`` (the Gymnasium and
PettingZoo adapters), ``controllers`` (zero, random, rules, oracle: a new
built-in controller goes there), ``resolve`` (a scenario's policy name to a
controller), ``evaluate`` (returns over episodes), ``memory`` (the size check
before a large batch)."""
