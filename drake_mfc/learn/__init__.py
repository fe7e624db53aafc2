"""Learning: PPO with RLlib 1.13's loss over the batched environment (MFC and
MARL modes), policy files, and training runs."""
from .config import PPOConfig
from .policy import LearnedPolicy, PolicyFile, load_policy, save_policy
from .ppo import Trainer, gae, ppo_loss, standardize, update_kl_coeff
from .run import train

__all__ = ["PPOConfig", "Trainer", "train", "gae", "ppo_loss", "standardize", "update_kl_coeff",
           "PolicyFile", "LearnedPolicy", "load_policy", "save_policy"]
