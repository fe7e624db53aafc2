"""drake_mfc: learned mean-field control of robot swarms.

- the core: ``space``, ``rules``, ``dynamics``, ``avoidance``, ``tasks/``,
  ``_kernels``, ``rng``, ``transport`` (optimal transport): plain batched code
  with a leading swarm axis, never importing pydrake or cflib;
- the shells: the batched environment (``env``, ``gym_env``, ``marl_env``,
  ``controllers``, ``evaluate``, ``learn/``), the Drake diagram (``systems/``,
  ``diagram``) and flight (``flight/``: planning, formats, lab, twin);
- the studies: ``limit``, ``sweep``, ``reproduce``; the command line: ``cli/``;
  settings defined once: ``settings``.

docs/architecture.md is the map, with where each kind of change goes.
"""
__version__ = "0.1.0"

#: Gymnasium ids registered on ``import drake_mfc`` (as ale_py and panda_gym do)
GYM_IDS = {"aggregation": "drake_mfc/Aggregation-v0", "formation": "drake_mfc/Formation-v0",
           "task_allocation": "drake_mfc/TaskAllocation-v0", "moving_gaussian": "drake_mfc/MovingGaussian-v0"}


#: any scenario, a task of your own included: ``gym.make(SWARM_ID, scenario="my.yaml")``
SWARM_ID = "drake_mfc/Swarm-v0"


def register_gym_envs() -> None:
    """Register the Gymnasium ids (string entry points: nothing heavy is imported)."""
    try:
        import gymnasium
    except ImportError:          # gymnasium is a dependency; tolerate its absence anyway
        return
    for task, env_id in {**GYM_IDS, None: SWARM_ID}.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point="drake_mfc.gym_env:MFCEnv",
                               vector_entry_point="drake_mfc.gym_env:MFCVectorEnv",
                               kwargs={"task": task}, disable_env_checker=True)


def load_policy(path_or_name: str, scenario=None):
    """A trained policy as a controller factory: ``load_policy("policies/formation")``
    or a ``policy.safetensors`` path. Returns a :class:`drake_mfc.learn.policy.PolicyFile`
    whose ``controller(env)`` gives the controller for a :class:`~drake_mfc.env.SwarmEnv`;
    its path (``.path``) is what ``Scenario.with_options(policy=...)`` takes for
    ``evaluate`` and ``build_diagram``."""
    from .learn.policy import load_policy_named

    return load_policy_named(path_or_name)


register_gym_envs()
