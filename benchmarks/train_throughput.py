"""Environment steps per second of the whole PPO training loop (rollouts and
updates): drake_mfc's PPO over the batched environment against
stable-baselines3's PPO on the same environment through the Gymnasium adapter,
with the same hyperparameters (Table I; lr 3e-4), in the same run.

    pip install -c constraints.txt -e ".[bench]"      # stable-baselines3 (optional extra)
    python benchmarks/train_throughput.py [--batches 3] [--tasks aggregation formation]

Formation is also measured with the training-only reward approximation
(``--train-target-samples 50``: exact W1 against 50 instead of 300 target
samples; evaluation keeps 300). Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import platform
import time
import warnings

import torch

from drake_mfc.learn import PPOConfig, Trainer
from drake_mfc.scenario import Scenario

warnings.filterwarnings("ignore")


def ours(scn: Scenario, cfg: PPOConfig, batches: int) -> float:
    tr = Trainer(scn, cfg)
    tr.train_batch()                                   # warm-up: numba, first allocations
    t0, s0 = time.perf_counter(), tr.steps
    for _ in range(batches):
        tr.train_batch()
    return (tr.steps - s0) / (time.perf_counter() - t0)


def sb3(scn: Scenario, cfg: PPOConfig, batches: int) -> float:
    try:
        from stable_baselines3 import PPO
    except ImportError:
        raise SystemExit("benchmarks/train_throughput.py compares with stable-baselines3, which is not installed: "
                         "pip install -c constraints.txt -e \".[bench]\"") from None
    from torch import nn

    from drake_mfc.env.gym import MFCEnv

    env = MFCEnv(scn.task, scenario=scn)
    model = PPO("MlpPolicy", env, n_steps=cfg.train_batch, batch_size=cfg.minibatch, n_epochs=cfg.sgd_iters,
                learning_rate=cfg.lr, gamma=cfg.gamma, gae_lambda=cfg.lam, clip_range=cfg.clip,
                vf_coef=cfg.vf_coeff, ent_coef=cfg.entropy_coeff, normalize_advantage=True, seed=0,
                policy_kwargs=dict(net_arch=dict(pi=list(cfg.hidden), vf=list(cfg.hidden)), activation_fn=nn.Tanh),
                device="cpu", verbose=0)
    model.learn(total_timesteps=cfg.train_batch)       # warm-up batch
    t0 = time.perf_counter()
    model.learn(total_timesteps=batches * cfg.train_batch, reset_num_timesteps=False)
    return batches * cfg.train_batch / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, default=3, help="timed train batches (4000 steps each) per run")
    p.add_argument("--tasks", nargs="+", default=["aggregation", "formation"])
    a = p.parse_args()
    cfg = PPOConfig(lr=3e-4)
    print(f"# PPO training throughput, env steps/s of the whole loop (N = 300, train batch {cfg.train_batch}, "
          f"minibatch {cfg.minibatch}, {cfg.sgd_iters} passes, 2 x 256 tanh; {a.batches} timed batches after one "
          f"warm-up; {platform.machine()}, {torch.get_num_threads()} threads)\n")
    print("| task | reward in training | stable-baselines3 (1 env) | drake_mfc (20 swarms) | ratio |")
    print("|---|---|---|---|---|")
    for task in a.tasks:
        scn = Scenario.load(f"diagrams/{task}.yaml")
        base = sb3(scn, cfg, a.batches)
        mine = ours(scn, cfg, a.batches)
        label = "exact W1, 300 samples" if task in ("formation", "moving_gaussian") else "exact"
        print(f"| {task} | {label} | {base:,.0f} | {mine:,.0f} | {mine / base:.1f}x |", flush=True)
        if task in ("formation", "moving_gaussian"):
            fast = ours(scn, cfg.replace(target_samples=50), a.batches)
            print(f"| {task} | exact W1, 50 samples (training only) | {base:,.0f} | {fast:,.0f} | "
                  f"{fast / base:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
