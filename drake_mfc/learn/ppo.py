"""PPO over the batched swarm environment, with the loss of RLlib 1.13's PPO
(the paper's), in plain torch.

Per train batch (``train_batch`` environment steps from ``num_envs`` swarms):

1. roll out ``fragment = train_batch / num_envs`` steps of every swarm with the
   current policy, sampling raw actions from its diagonal Gaussian;
2. generalised advantage estimation (:func:`gae`): ``delta_t = r_t + gamma
   V(s_{t+1}) - V(s_t)``; an episode cut by its time limit, and a fragment cut
   by the batch, bootstrap from the value of the state after the cut;
   ``value_target = advantage + V(s_t)``;
3. advantages standardised over the batch (:func:`standardize`);
4. ``sgd_iters`` passes of shuffled minibatches minimising :func:`ppo_loss`:
   ``mean(-min(A ratio, A clip(ratio, 1 - clip, 1 + clip)) + kl_coeff KL(old || new)
   + vf_coeff min((V - value_target)^2, vf_clip) - entropy_coeff H)``;
5. :func:`update_kl_coeff` once with the batch's mean KL (mean over every
   minibatch of every pass, as RLlib averages its learner statistics).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..env.swarm import MARLView, MFCView, SwarmEnv
from ..scenario import Scenario
from .config import PPOConfig
from .networks import DTYPE, ValueNet, entropy, kl_divergence, log_prob


# -- the pieces (tested one by one) ---------------------------------------
def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, cuts: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and value targets ``[L, B]`` of a fragment.

    ``values[t] = V(s_t)``; ``next_values[t] = V(s_{t+1})``, the value of the
    state reached by step t (for a step that ended an episode: the last state of
    that episode, since every episode end here is a time-limit truncation);
    ``cuts[t]`` is True where an episode ended at step t (the recursion does not
    run across it). The last step of the fragment always bootstraps.
    """
    L = rewards.shape[0]
    delta = rewards + gamma * next_values - values
    adv = torch.zeros_like(delta)
    running = torch.zeros_like(delta[0])
    keep = (~cuts).to(delta.dtype)
    for t in range(L - 1, -1, -1):
        running = delta[t] + gamma * lam * keep[t] * running
        adv[t] = running
    return adv, adv + values


def training_scenario(scenario: Scenario, target_samples: int | None) -> Scenario:
    """The scenario training steps: with ``target_samples`` the formation /
    moving-Gaussian reward uses that many target samples (evaluation keeps the
    scenario's); other tasks are unchanged."""
    tp = scenario.to_dict()["task_params"]
    if target_samples is None or "target_samples" not in tp:
        return scenario
    return scenario.replace(task_params=dict(tp, target_samples=target_samples))


def training_reward_pairs(task: str, swarms: int, states: int, samples: int):
    """(exact, training) rewards ``[2 * swarms * states]`` along oracle and random
    rollouts (N = 300, every third epoch): the exact W1 against the scenario's
    300 target samples and the training reward against ``samples``."""
    from ..env.resolve import resolve_controller

    s = Scenario(task=task, agents=300, name=task)
    fast = training_scenario(s, samples)
    ex, ap = [], []
    for pol in ("oracle", "random"):
        env = SwarmEnv(s)
        ctl = resolve_controller(pol, env)
        env.reset(list(range(swarms)))
        ctl.reset(env)
        for t in range(3 * states):
            a = ctl.act(env)
            if t % 3 == 0:
                z = torch.zeros_like(env.positions)
                ex.append(s.task_obj.step(env.positions, z, t, env.seeds, {}, s.space).reward)
                ap.append(fast.task_obj.step(env.positions, z, t, env.seeds, {}, s.space).reward)
            env.step(a, need_reward=False)
    return torch.cat(ex).numpy(), torch.cat(ap).numpy()


def standardize(x: torch.Tensor) -> torch.Tensor:
    """RLlib's per-batch standardisation: ``(x - mean) / max(1e-4, std)`` (population std)."""
    return (x - x.mean()) / max(1e-4, float(x.std(unbiased=False)))


@dataclass
class LossTerms:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    kl: torch.Tensor
    entropy: torch.Tensor


def ppo_loss(mean, log_std, old_mean, old_log_std, actions, old_logp, advantages, values, value_targets,
             kl_coeff: float, clip: float, vf_clip: float, vf_coeff: float = 1.0,
             entropy_coeff: float = 0.0) -> LossTerms:
    """RLlib 1.13 PPO loss (torch policy) for one minibatch."""
    logp = log_prob(mean, log_std, actions)
    ratio = torch.exp(logp - old_logp)
    surrogate = torch.minimum(advantages * ratio, advantages * torch.clamp(ratio, 1.0 - clip, 1.0 + clip))
    kl = kl_divergence(old_mean, old_log_std, mean, log_std)
    ent = entropy(log_std)
    vf = torch.clamp((values - value_targets) ** 2, 0.0, vf_clip)
    total = (-surrogate + kl_coeff * kl + vf_coeff * vf - entropy_coeff * ent).mean()
    return LossTerms(total, (-surrogate).mean(), vf.mean(), kl.mean(), ent.mean())


def update_kl_coeff(kl_coeff: float, kl: float, kl_target: float) -> float:
    """x1.5 when the batch KL exceeds twice the target, x0.5 below half of it."""
    if kl > 2.0 * kl_target:
        return kl_coeff * 1.5
    if kl < 0.5 * kl_target:
        return kl_coeff * 0.5
    return kl_coeff


# -- the trainer ------------------------------------------------------------
@dataclass
class BatchStats:
    iteration: int
    steps: int
    episodes: int
    mean_return: float           # mean return of the episodes finished in this batch (nan if none)
    kl: float
    kl_coeff: float              # the coefficient after this batch's update
    entropy: float
    value_loss: float
    policy_loss: float
    steps_per_s: float
    wall_s: float


class Trainer:
    """PPO on ``scenario`` (mode and hyperparameters from ``config``).

    Deterministic for a seed on one machine: network initialisation, action
    sampling and minibatch shuffling draw from one torch generator seeded with
    ``config.seed``; the episodes use seeds ``((seed + 1) << 32) + k`` (episode
    k of the run), disjoint from evaluation seeds.
    """

    def __init__(self, scenario: Scenario, config: PPOConfig):
        self.config = config
        train_scn = training_scenario(scenario, config.target_samples)
        self.scenario = scenario
        #: one environment a swarm size (config.swarm_sizes, else the scenario's N); the episode
        #: batches take them in turn, and ``env``/``view`` are the current batch's
        self.sizes = tuple(config.swarm_sizes or (train_scn.agents,))
        self.envs = [SwarmEnv(train_scn, agents=n) for n in self.sizes]
        self.views = [MFCView(e) if config.mode == "mfc" else MARLView(e) for e in self.envs]
        self.env, self.view = self.envs[0], self.views[0]
        self.gen = torch.Generator().manual_seed(config.seed)
        from .policy import new_policy_net

        self.policy = new_policy_net(config.network, self.env, self.view.obs_dim, self.view.act_dim,
                                     config.hidden, self.gen, config.obs_scale)
        if config.init_log_std is not None:
            self.policy.set_log_std(float(config.init_log_std))
        self.value = ValueNet(self.view.obs_dim, config.hidden, self.gen, config.obs_scale)
        # fused: one kernel for all parameters (the per-tensor loop cost ~10 ms a step at 225k parameters)
        self.optim = torch.optim.Adam(list(self.policy.parameters()) + list(self.value.parameters()),
                                      lr=config.lr, fused=True)
        self.kl_coeff = float(config.kl_coeff)
        self.iteration = 0
        self.steps = 0
        self.episodes_started = 0
        self.episodes_done = 0
        self.obs: torch.Tensor | None = None
        self.running_return = torch.zeros(config.num_envs, dtype=torch.float64)
        self._rules_ctl = None

    # -- episodes ---------------------------------------------------------
    def _size_index(self, episodes_started: int) -> int:
        """Which swarm size the episode batch starting at ``episodes_started`` has."""
        return (episodes_started // self.config.num_envs) % len(self.sizes)

    def _new_episodes(self) -> torch.Tensor:
        B = self.config.num_envs
        k = self._size_index(self.episodes_started)
        self.env, self.view = self.envs[k], self.views[k]
        base = (self.config.seed + 1) << 32
        seeds = torch.arange(self.episodes_started, self.episodes_started + B, dtype=torch.int64) + base
        self.episodes_started += B
        self.running_return.zero_()
        return self.view.reset(seeds)

    def _flat(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.to(DTYPE).reshape(-1, self.view.obs_dim)

    # -- one train batch ----------------------------------------------------
    @torch.no_grad()
    def rollout(self):
        cfg = self.config
        L = cfg.fragment
        if self.obs is None:
            self.obs = self._new_episodes()
        obs_l, act_l, logp_l, mean_l, lstd_l, val_l, nval_l, rew_l, cut_l, bc_l = ([] for _ in range(10))
        finished: list[float] = []
        marl = cfg.mode == "marl"
        v = None                      # V(s_t), carried over from the previous step's V(s_{t+1})
        for _ in range(L):
            o = self._flat(self.obs)
            if cfg.bc_coeff > 0:
                bc_l.append(self._clone_labels(self._rules().rules_of(self.obs)).to(DTYPE))
            mean, log_std = self.policy(o)
            a = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=self.gen, dtype=DTYPE)
            if v is None:
                v = self.value(o)
            act = a.reshape(self.env.batch_size, self.env.agents, -1) if marl else a
            nxt, r, done, _ = self.view.step(act.to(torch.float64))
            self.running_return += r
            nv = self.value(self._flat(nxt))
            per = r.repeat_interleave(self.env.agents) if marl else r
            obs_l.append(o); act_l.append(a); mean_l.append(mean); lstd_l.append(log_std)
            logp_l.append(log_prob(mean, log_std, a)); val_l.append(v); nval_l.append(nv)
            rew_l.append(per.to(DTYPE) * cfg.reward_scale); cut_l.append(torch.full_like(v, bool(done), dtype=torch.bool))
            v = nv                    # the state reached is the next step's state
            if done:
                finished.extend(self.running_return.tolist())
                self.episodes_done += self.env.batch_size
                nxt = self._new_episodes()
                v = None
            self.obs = nxt
        self.steps += L * cfg.num_envs
        st = torch.stack
        adv, targets = gae(st(rew_l), st(val_l), st(nval_l), st(cut_l), cfg.gamma, cfg.lam)
        batch = {"obs": st(obs_l), "actions": st(act_l), "logp": st(logp_l), "mean": st(mean_l),
                 "log_std": st(lstd_l), "values": st(val_l), "adv": adv, "targets": targets}
        if bc_l:
            batch["bc"] = st(bc_l)
        batch = {k: v.reshape(-1, *v.shape[2:]) for k, v in batch.items()}
        batch["adv"] = standardize(batch["adv"])
        return batch, finished

    def update(self, batch) -> dict[str, float]:
        cfg = self.config
        n = batch["obs"].shape[0]
        mb = min(cfg.minibatch, n)
        # one [n, columns] table, shuffled once per pass (one gather instead of one per tensor and
        # minibatch); minibatches are then row slices and the fields column views of it
        keys = [k for k in ("obs", "actions", "logp", "mean", "log_std", "values", "adv", "targets", "bc")
                if k in batch]
        cols = [batch[k].reshape(n, -1) for k in keys]
        table = torch.cat(cols, dim=1)
        spans, at = {}, 0
        for k, c in zip(keys, cols):
            spans[k] = (at, at + c.shape[1], batch[k].dim() == 1)
            at += c.shape[1]
        sums = torch.zeros(4, dtype=torch.float64)          # kl, entropy, value, policy
        count = 0
        for _ in range(cfg.sgd_iters):
            perm = torch.randperm(n, generator=self.gen)
            shuffled = table[perm]
            for start in range(0, n - mb + 1, mb):
                rows = shuffled[start:start + mb]
                f = {k: (rows[:, a] if vec else rows[:, a:b]) for k, (a, b, vec) in spans.items()}
                mean, log_std = self.policy(f["obs"])
                values = self.value(f["obs"])
                t = ppo_loss(mean, log_std, f["mean"], f["log_std"], f["actions"], f["logp"], f["adv"], values,
                             f["targets"], self.kl_coeff, cfg.clip, cfg.vf_clip, cfg.vf_coeff, cfg.entropy_coeff)
                total = t.total
                if "bc" in f:
                    total = total + cfg.bc_coeff * ((mean - f["bc"]) ** 2).sum(-1).mean()
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                self.optim.step()
                sums += torch.stack((t.kl.detach(), t.entropy.detach(), t.value.detach(),
                                     t.policy.detach())).to(torch.float64)
                count += 1
        kl, ent, vl, pl = (sums / max(1, count)).tolist()
        stats = {"kl": kl, "entropy": ent, "value_loss": vl, "policy_loss": pl}
        self.kl_coeff = update_kl_coeff(self.kl_coeff, stats["kl"], cfg.kl_target)
        return stats

    def train_batch(self) -> BatchStats:
        import time

        t0 = time.perf_counter()
        if self.config.lr_schedule == "linear":
            frac = max(0.0, 1.0 - self.steps / self.config.steps)
            for g in self.optim.param_groups:
                g["lr"] = self.config.lr * frac
        batch, finished = self.rollout()
        s = self.update(batch)
        self.iteration += 1
        wall = time.perf_counter() - t0
        steps = self.config.fragment * self.config.num_envs
        return BatchStats(self.iteration, self.steps, self.episodes_done,
                          float(np.mean(finished)) if finished else math.nan, s["kl"], self.kl_coeff,
                          s["entropy"], s["value_loss"], s["policy_loss"], steps / wall, wall)

    # -- behaviour cloning warm start -------------------------------------
    def behaviour_clone(self, minibatch: int = 256, lr: float = 1e-3) -> BatchStats:
        """``config.init == "rules"``: clone the task's rules controller before PPO.

        Round 0 runs ``init_episodes`` episodes (in batches of ``num_envs``
        swarms, seeds of the run's episode counter, steps counted in
        ``self.steps``) acting with the rules' raw vector plus N(0, init_std^2)
        exploration; each further round of ``init_rounds`` (DAgger) runs as many
        episodes acting with the current policy's mean plus the same
        exploration, so the data covers the states the cloned policy itself
        reaches. Labels are always the rules of the visited observation
        (:meth:`_clone_labels`). After every round the policy mean is fitted by
        MSE on all the data so far (with ``init_occupied_only``, on the entries of
        the bins that hold agents only) and the value net to the discounted
        returns-to-go of the episodes, ``init_epochs`` passes of Adam (``lr``).
        The log standard deviation output is then set to log(init_std).
        """
        import time

        cfg = self.config
        t0 = time.perf_counter()
        ctl = self._rules()
        A = self.view.act_dim
        M = self.env.space.num_bins
        per_bin = A // M                  # the raw vector is bin-major (rules.py)
        obs_l, lab_l, ret_l, returns = [], [], [], []
        opt = torch.optim.Adam(list(self.policy.parameters()) + list(self.value.parameters()), lr=lr, fused=True)
        pol_loss = val_loss = 0.0
        for rnd in range(cfg.init_rounds + 1):
            done_eps = 0
            returns = []
            while done_eps < cfg.init_episodes:
                o = self._new_episodes()
                ctl.reset(self.env)
                ep_rew = []
                done = False
                while not done:
                    lab = self._clone_labels(ctl.rules_of(o))
                    if rnd == 0:
                        act = lab
                    else:
                        with torch.no_grad():
                            act = self.policy(o.to(DTYPE))[0].to(torch.float64)
                    a = act + cfg.init_std * torch.randn(lab.shape, generator=self.gen, dtype=torch.float64)
                    obs_l.append(o.to(DTYPE)); lab_l.append(lab.to(DTYPE))
                    o, r, done, _ = self.view.step(a)
                    ep_rew.append(r)
                rew = torch.stack(ep_rew)                                    # [T, B]
                zero = torch.zeros_like(rew)
                # discounted returns-to-go: GAE with lambda 1 and zero values
                ret_l.append(gae(rew * cfg.reward_scale, zero, zero, zero.bool(), cfg.gamma, 1.0)[0].to(DTYPE))
                returns += rew.sum(0).tolist()
                done_eps += self.env.batch_size
                self.episodes_done += self.env.batch_size
                self.steps += rew.numel()
            X, Y, R = torch.cat(obs_l), torch.cat(lab_l), torch.cat(ret_l).reshape(-1)
            n = X.shape[0]
            for _ in range(cfg.init_epochs):
                perm = torch.randperm(n, generator=self.gen)
                pol_loss = val_loss = 0.0
                for start in range(0, n, minibatch):
                    idx = perm[start:start + minibatch]
                    mean, _ = self.policy(X[idx])
                    err = (mean - Y[idx]) ** 2
                    if cfg.init_occupied_only:     # only the rules of bins that hold agents act on anyone
                        w = (X[idx, :M] > 0).to(err.dtype).repeat_interleave(per_bin, dim=1)
                        lp = (err * w).sum() / w.sum().clamp(min=1.0)
                    else:
                        lp = err.mean()
                    lv = ((self.value(X[idx]) - R[idx]) ** 2).mean()
                    opt.zero_grad(set_to_none=True)
                    (lp + lv).backward()
                    opt.step()
                    pol_loss += float(lp.detach()) * len(idx) / n
                    val_loss += float(lv.detach()) * len(idx) / n
        self.obs = None                    # PPO starts on fresh episodes
        self.policy.set_log_std(math.log(cfg.init_std))
        wall = time.perf_counter() - t0
        # the mean return of the last round's episodes (rules in round 0, then the cloned policy);
        # value_loss / policy_loss: the regressions' mean squared errors in their last pass
        return BatchStats(0, self.steps, self.episodes_done, float(np.mean(returns)), 0.0, self.kl_coeff,
                          float(entropy(torch.full((A,), math.log(cfg.init_std)))), val_loss, pol_loss,
                          n / wall, wall)

    def _rules(self):
        """The task's rules controller (the cloning teacher), made once."""
        if self._rules_ctl is None:
            from ..env.controllers import make_controller
            self._rules_ctl = make_controller("rules", self.env)
        return self._rules_ctl

    def _clone_labels(self, rules) -> torch.Tensor:
        """Raw labels ``[B, M*2D]`` of rules: their raw vector clipped to [-1, 1],
        with a variance at the floor V_MIN labelled -1.25 rather than -1: the map
        clips at -1, so a small regression error keeps it on the floor instead of
        adding a variance 0.125 * error (0.0013 for an error of 0.01 would add
        moves of 0.035 to every agent)."""
        from ..core.rules import V_MIN

        sp = self.env.space
        B, M, D = rules.means.shape
        raw = torch.clamp(rules.to_raw(sp), -1.0, 1.0).reshape(B, M, 2 * D)
        floor = rules.variances <= V_MIN * (1 + 1e-9)
        raw[..., D:] = torch.where(floor, torch.full_like(rules.variances, -1.25), raw[..., D:])
        return raw.reshape(B, -1)

    # -- checkpoints ------------------------------------------------------
    def state_tensors(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Everything needed to continue exactly: weights, Adam, generator, the
        swarms mid-episode, counters."""
        t: dict[str, torch.Tensor] = {}
        for k, v in self.policy.state_dict().items():
            t[f"policy.{k}"] = v
        for k, v in self.value.state_dict().items():
            t[f"value.{k}"] = v
        opt = self.optim.state_dict()
        for pid, st in opt["state"].items():
            for k, v in st.items():
                t[f"adam.{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
        t["generator"] = self.gen.get_state()
        t["running_return"] = self.running_return
        if self.obs is not None:
            e = self.env
            t["env.positions"] = e.positions
            t["env.seeds"] = e.seeds
            for k, v in e.task_state.items():
                t[f"env.task.{k}"] = v
        meta = {"iteration": self.iteration, "steps": self.steps, "episodes_started": self.episodes_started,
                "episodes_done": self.episodes_done, "kl_coeff": self.kl_coeff,
                "env_t": self.env.t if self.obs is not None else None,
                "config": self.config.to_dict()}
        return {k: v.detach().contiguous().clone() for k, v in t.items()}, meta

    def load_state(self, t: dict[str, torch.Tensor], meta: dict) -> None:
        self.policy.load_state_dict({k[7:]: v for k, v in t.items() if k.startswith("policy.")})
        self.value.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("value.")})
        opt = self.optim.state_dict()
        state: dict[int, dict] = {}
        for k, v in t.items():
            if k.startswith("adam."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v
        opt["state"] = state
        self.optim.load_state_dict(opt)
        self.gen.set_state(t["generator"])
        self.running_return = t["running_return"].clone()
        self.iteration, self.steps = int(meta["iteration"]), int(meta["steps"])
        self.episodes_started, self.episodes_done = int(meta["episodes_started"]), int(meta["episodes_done"])
        self.kl_coeff = float(meta["kl_coeff"])
        if meta.get("env_t") is not None:
            k = self._size_index(self.episodes_started - self.config.num_envs)
            self.env, self.view = self.envs[k], self.views[k]
            e = self.env
            e.set_state(t["env.seeds"].clone(), int(meta["env_t"]), t["env.positions"].clone(),
                        {k[9:]: v.clone() for k, v in t.items() if k.startswith("env.task.")})
            self.obs = e.observation() if self.config.mode == "mfc" else e.agent_observation()
