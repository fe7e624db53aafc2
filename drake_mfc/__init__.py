"""drake_mfc: learned mean-field control of robot swarms.

The core (space, rules, dynamics, avoidance, tasks, rng) is plain batched torch
code with a leading swarm axis; the environment, the Drake diagram and the
flight tools are shells around it.
"""
__version__ = "0.1.0"
