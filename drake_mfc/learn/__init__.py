"""Learning: PPO with RLlib 1.13's loss over the batched environment (MFC and
MARL modes), policy files, and training runs.

The names below load on first use (PEP 562), so ``drake_mfc.learn.config``
(what ``drake-mfc train --help`` reads) does not import torch.
"""
from importlib import import_module

_WHERE = {"PPOConfig": "config", "Trainer": "ppo", "gae": "ppo", "ppo_loss": "ppo", "standardize": "ppo",
          "update_kl_coeff": "ppo", "train": "run", "PolicyFile": "policy", "LearnedPolicy": "policy",
          "load_policy": "policy", "save_policy": "policy"}

__all__ = list(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        value = getattr(import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
