"""drake_mfc: learned mean-field control of robot swarms.

The folders are the architecture (docs/architecture.md):

- ``core/``: the model, once (space, decision rules, dynamics, avoidance,
  tasks, optimal transport, random streams, kernels, errors); plain batched
  code that imports no pydrake, no cflib and no shell;
- the shells over it: ``env/`` (the batched environment, its Gymnasium and
  PettingZoo adapters, controllers, evaluation), ``learn/`` (PPO on it),
  ``diagram/`` (the Drake diagram: the builder and ``systems/``), ``flight/``
  (planning, formats, the lab, the twin);
- ``studies/`` (the mean-field limit, sweeps, the paper's figures) and ``cli/``
  (one module a command) on top; ``common/`` (settings, atomic files, shipped
  files, ROS messages) shared above the core.

The public face, imported lazily: :class:`Scenario`, :func:`build_diagram`,
:func:`simulate`, :class:`SwarmEnv`, :func:`evaluate`, :func:`load_policy`, the
errors, the Gymnasium ids (registered on import).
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
            gymnasium.register(env_id, entry_point="drake_mfc.env.gym:MFCEnv",
                               vector_entry_point="drake_mfc.env.gym:MFCVectorEnv",
                               kwargs={"task": task}, disable_env_checker=True)


def load_policy(path_or_name: str, scenario=None):
    """A trained policy as a controller factory: ``load_policy("policies/formation")``
    or a ``policy.safetensors`` path. Returns a :class:`drake_mfc.learn.policy.PolicyFile`
    whose ``controller(env)`` gives the controller for a :class:`~drake_mfc.env.swarm.SwarmEnv`;
    its path (``.path``) is what ``Scenario.with_options(policy=...)`` takes for
    ``evaluate`` and ``build_diagram``."""
    from .learn.policy import load_policy_named

    return load_policy_named(path_or_name)


#: names imported on first use, so ``import drake_mfc`` stays light (no torch, no pydrake)
_LAZY = {"Scenario": "scenario", "build_diagram": "diagram.builder", "simulate": "diagram.builder",
         "SwarmEnv": "env.swarm", "evaluate": "env.evaluate",
         **{e: "core.errors" for e in ("DrakeMfcError", "ConfigError", "PolicyError", "PlanError", "UploadError")}}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'drake_mfc' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


register_gym_envs()
