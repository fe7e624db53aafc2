"""PPO settings (docs/model.md, "Learning"; the paper's Table I) as one validated dataclass.

Every field is a named option of ``drake-mfc train`` (``--lr`` for ``lr``, and so
on) and is written into the run folder's ``config.yaml``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError

MODES = ("mfc", "marl")
#: warm starts: ``none`` (RLlib's initialisation) or ``rules`` (behaviour cloning
#: of the task's ``rules`` controller, then PPO; MFC only)
INITS = ("none", "rules")
LR_SCHEDULES = ("constant", "linear")
#: policy networks (drake_mfc/learn/networks.py)
NETWORKS = ("mlp", "binwise")

#: ``paper``: Table I exactly (the dataclass defaults). ``shipped``: the settings
#: that trained the shipped policies (scripts/shipped_args.sh), per task; the
#: default of ``drake-mfc train`` (Table I's learning rate learns nothing in
#: 400k steps here).
PRESETS = ("shipped", "paper", "scratch")
#: ``scratch``: no warm start, for a task without rules to clone
#: (benchmarks/time_to_score.py; RESULTS.md "Time to a good policy"). From
#: Table I: rewards x 0.01 for the value net (its targets were of order -100,
#: beyond what it learns in a run and where vf_clip zeroes its gradient; this
#: alone doubled the score at 400k steps), lambda 0.95 (now that the value is
#: learned), lr 3e-3 and KL target 0.1 (at 5e-5 / 0.01 the KL penalty lets the
#: 144-entry policy move too little per batch), an initial standard deviation
#: of e^0.5 (saturating raw entries are reached by clipping: a smaller one
#: learned slower), a linear learning-rate decay, and 40 swarms of 100 steps
#: a batch instead of 20 of 200 (aggregation seeds 0, 1, 2 reached 0.9 within
#: 2M steps with 40, only seed 0 with 20; the rollout is ~45% cheaper)
_SCRATCH = {"lr": 3e-3, "kl_target": 0.1, "lam": 0.95, "reward_scale": 0.01, "init_log_std": 0.5,
            "lr_schedule": "linear", "init": "none", "num_envs": 40}
#: formation / moving Gaussian: a close clone (600 episodes, one DAgger round,
#: 60 passes), then slow PPO (3e-4 moved the clone by a KL of 15 in its first
#: batch and lowered the score) held near the rules by the cloning term
_TARGETS = {"lr": 3e-5, "target_samples": 50, "init": "rules", "init_episodes": 600, "init_rounds": 1,
            "init_epochs": 60, "bc_coeff": 1.0}
#: task allocation: its rules are discontinuous (each bin switches between tasks
#: at full speed), so a wider network, observations x 8, 3000 episodes and only
#: the occupied bins in the regression (clone 0.37 of the oracle against 0.12 for
#: 100 episodes on 256 x 256), then slow PPO held near the rules
_TASKS = {"lr": 3e-5, "lam": 0.95, "init": "rules", "init_episodes": 3000, "init_epochs": 30,
          "init_occupied_only": True, "hidden": (512, 512), "obs_scale": 8.0, "bc_coeff": 1.0}
#: task allocation with the task slots: the binwise network (one network shared
#: by the bins) clones the rules closely from 500 episodes (a 512 x 512 mlp
#: from 3000 episodes learns only what the bin resolution shows), then slow PPO
_SLOTS = {"lr": 3e-5, "lam": 0.95, "init": "rules", "init_episodes": 500, "init_epochs": 30,
          "init_occupied_only": True, "network": "binwise", "hidden": (128, 128), "obs_scale": 8.0,
          "bc_coeff": 1.0}
_SHIPPED = {"aggregation": {"lr": 3e-4, "init": "rules"},
            "task_allocation": _TASKS,
            "task_allocation_slots": _SLOTS,
            "formation": _TARGETS,
            "moving_gaussian": _TARGETS}

#: MARL (the curves' runs, scripts/shipped_args.sh marl_args): no cloning
_MARL = {"aggregation": {"lr": 3e-4}, "task_allocation": {"lr": 3e-4, "lam": 0.95},
         "task_allocation_slots": {"lr": 3e-4, "lam": 0.95},
         "formation": {"lr": 3e-4, "target_samples": 50}, "moving_gaussian": {"lr": 3e-4, "target_samples": 50}}


def preset_key(scenario) -> str:
    """What the presets are keyed by: the task, or ``task_allocation_slots`` for
    task allocation with the task slots in its observation."""
    if scenario.task_obj.point_slots(scenario.space) is not None:
        return f"{scenario.task}_slots"
    return scenario.task


def preset_settings(name: str, task: str, mode: str = "mfc") -> dict:
    """The PPO fields a preset sets for a task (explicit options override them);
    ``task`` is a :func:`preset_key`."""
    if name not in PRESETS:
        raise ConfigError("preset", name, ", ".join(PRESETS))
    if name == "paper":
        return {}
    if name == "scratch":
        return dict(_SCRATCH)
    if mode == "mfc":
        # a task of the user's own has no shipped settings (and maybe no rules): train from scratch
        return dict(_SHIPPED.get(task, _SCRATCH))
    return dict(_MARL.get(task, {"lr": 3e-4}))


@dataclass(frozen=True)
class PPOConfig:
    #: ``mfc``: one agent observing histograms, acting with the M*2D decision rule;
    #: ``marl``: the N agents of each swarm share one policy (docs/model.md, "The MFC MDP and the MARL baseline")
    mode: str = "mfc"
    #: total environment steps (swarm epochs; in MARL one step moves all N agents)
    steps: int = 1_000_000
    seed: int = 0
    #: Adam learning rate. Table I says 5e-5; at that rate PPO learns nothing
    #: within 1M steps on these tasks (FACTS), the shipped policies use 3e-4
    lr: float = 5e-5
    gamma: float = 0.99
    #: GAE lambda (1: Monte-Carlo returns with value bootstrapping at cuts)
    lam: float = 1.0
    #: initial KL coefficient, adapted once per train batch towards ``kl_target``
    kl_coeff: float = 0.03
    kl_target: float = 0.01
    clip: float = 0.2
    #: the squared value error is clamped at this value (RLlib's vf_clip_param)
    vf_clip: float = 10.0
    vf_coeff: float = 1.0
    entropy_coeff: float = 0.0
    #: environment steps per train batch (MARL: each step gives N agent samples)
    train_batch: int = 4000
    #: samples per SGD minibatch (agent samples in MARL)
    minibatch: int = 1000
    #: passes over each train batch
    sgd_iters: int = 5
    hidden: tuple[int, ...] = (256, 256)
    #: the policy network: ``mlp`` (RLlib's fully connected model, the paper's)
    #: or ``binwise`` (one network shared by the bins, reading each bin's own
    #: view of the observation's point slots; task_allocation_slots only, MFC
    #: only). The value network is always the mlp
    network: str = "mlp"
    #: swarms stepped together; train_batch / num_envs steps each per batch
    num_envs: int = 20
    #: training-only override of the formation / moving-Gaussian target sample
    #: count (None: the scenario's). Evaluation always uses the scenario's
    #: exact W1; see docs/training.md, "Training formation fast"
    target_samples: int | None = None
    #: constant factor on the observation inside both networks (1: the paper's
    #: raw histogram fractions; the bin count M makes a uniform histogram all ones)
    obs_scale: float = 1.0
    #: the policy's initial log standard deviation (the output layer's log-std
    #: half made this constant; PPO then adapts it per observation). None:
    #: RLlib's initialisation, about 0 (a standard deviation of 1 over the raw
    #: range [-1, 1]). Cloning (``init: rules``) sets log(init_std) instead
    init_log_std: float | None = None
    #: ``constant``: ``lr`` throughout (the paper's); ``linear``: each train
    #: batch uses ``lr x (1 - steps so far / steps)``, reaching 0 at ``steps``
    lr_schedule: str = "constant"
    #: factor on the rewards the value net and GAE see (1: the paper's). The
    #: discounted returns here are of order -1 / (1 - gamma) = -100, far outside
    #: what the value net's output reaches in a run at these learning rates and
    #: where ``vf_clip`` zeroes the value gradient; 0.01 makes them of order 1.
    #: The advantages are standardised per batch, so this changes only how well
    #: the value net learns; logged returns stay unscaled
    reward_scale: float = 1.0
    #: ``rules``: before PPO, clone the task's ``rules`` controller (the policy
    #: mean regresses on its raw decision rules, the value net on the discounted
    #: returns of the same episodes); ``none``: start from RLlib's initialisation
    init: str = "none"
    #: episodes of the rules controller (plus ``init_std`` exploration) behaviour
    #: cloning learns from; their steps count in ``steps``
    init_episodes: int = 200
    #: the policy's action standard deviation after cloning (PPO then adapts it)
    init_std: float = 0.1
    #: passes of the cloning regression over its data
    init_epochs: int = 30
    #: DAgger rounds after the first fit: ``init_episodes`` more episodes acting
    #: with the cloned policy (plus exploration), labelled by the rules, then a refit
    init_rounds: int = 0
    #: the cloning regression counts only the entries of bins that hold agents
    #: (an empty bin's rule moves no one; frees the network for the bins that
    #: matter, which task allocation needs)
    init_occupied_only: bool = False
    #: weight of a behaviour-cloning term in the PPO loss: the squared distance
    #: (summed over the action's entries, averaged over samples) of the policy
    #: mean to the rules controller's raw decision rules on the batch's
    #: observations (0: plain PPO). Keeps PPO near the cloned
    #: rules while it improves on them; MFC only
    bc_coeff: float = 0.0
    #: write DIR/checkpoint.safetensors every this many train batches (0: never)
    checkpoint_every: int = 10

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError("mode", self.mode, ", ".join(MODES))
        if self.network not in NETWORKS:
            raise ConfigError("network", self.network, ", ".join(NETWORKS))
        if self.network != "mlp" and self.mode != "mfc":
            raise ConfigError("network", self.network, "mlp in MARL mode (binwise emits per-bin rules)")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError("lr_schedule", self.lr_schedule, ", ".join(LR_SCHEDULES))
        if self.init not in INITS:
            raise ConfigError("init", self.init, ", ".join(INITS))
        if self.init != "none" and self.mode != "mfc":
            raise ConfigError("init", self.init, "none in MARL mode (the rules controller emits per-bin rules)")
        if not isinstance(self.init_occupied_only, bool):
            raise ConfigError("init_occupied_only", self.init_occupied_only, "true or false")
        if self.mode != "mfc" and isinstance(self.bc_coeff, (int, float)) and self.bc_coeff != 0:
            raise ConfigError("bc_coeff", self.bc_coeff, "0 in MARL mode (the rules controller emits per-bin rules)")
        for name, low in (("steps", 1), ("seed", 0), ("train_batch", 1), ("minibatch", 1),
                          ("sgd_iters", 1), ("num_envs", 1), ("checkpoint_every", 0),
                          ("init_episodes", 1), ("init_epochs", 1), ("init_rounds", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(name, v, f"an integer >= {low}")
        for name in ("lr", "clip", "vf_clip", "obs_scale", "init_std", "reward_scale"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 < v < float("inf"):
                raise ConfigError(name, v, "a finite number > 0")
        for name in ("kl_coeff", "kl_target", "vf_coeff", "entropy_coeff", "bc_coeff"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
                raise ConfigError(name, v, "a finite number >= 0")
        for name in ("gamma", "lam"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ConfigError(name, v, "a number in [0, 1]")
        if (not isinstance(self.hidden, (tuple, list)) or not self.hidden
                or not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in self.hidden)):
            raise ConfigError("hidden", self.hidden, "a non-empty list of layer widths >= 1, e.g. 256,256")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if self.train_batch < self.num_envs:
            raise ConfigError("train_batch", self.train_batch, f"at least num_envs = {self.num_envs}")
        if self.steps < self.train_batch:
            raise ConfigError("steps", self.steps, f"at least one train batch ({self.train_batch} steps; "
                                                   "or give a smaller train_batch)")
        if self.init_log_std is not None and (isinstance(self.init_log_std, bool)
                                              or not isinstance(self.init_log_std, (int, float))
                                              or not -20 <= self.init_log_std <= 2):
            raise ConfigError("init_log_std", self.init_log_std, "a number in [-20, 2] or null")
        if self.target_samples is not None and (isinstance(self.target_samples, bool)
                                                or not isinstance(self.target_samples, int)
                                                or self.target_samples < 1):
            raise ConfigError("target_samples", self.target_samples, "an integer >= 1 or null")

    def check_for(self, scenario) -> None:
        """Settings that do not fit this scenario: a minibatch larger than the batch
        (agent samples in MARL), target samples on a task without targets."""
        samples = self.train_batch * (scenario.agents if self.mode == "marl" else 1)
        if self.minibatch > samples:
            what = f"{self.train_batch} steps x {scenario.agents} agents" if self.mode == "marl" else \
                f"{self.train_batch} steps"
            raise ConfigError("minibatch", self.minibatch, f"at most the train batch ({samples} samples: {what})")
        if self.init != "none":
            clone = (self.init_rounds + 1) * self.init_episodes * scenario.horizon
            if self.steps < clone:
                raise ConfigError("steps", self.steps,
                                  f"at least the behaviour cloning's {clone} steps ((init_rounds + 1) x "
                                  f"init_episodes x {scenario.horizon} epochs), or --init none, or fewer "
                                  "--init-episodes")
        if self.network == "binwise" and scenario.task_obj.point_slots(scenario.space) is None:
            raise ConfigError("network", self.network, f"mlp for {scenario.name or scenario.task} (binwise reads "
                              "point slots: task_allocation with task_params.observe_slots: true)")
        if self.target_samples is not None and not hasattr(scenario.task_obj, "target_samples"):
            raise ConfigError("train_target_samples", self.target_samples,
                              f"null for {scenario.task} (only formation and moving_gaussian have target samples)")

    @property
    def fragment(self) -> int:
        """Steps each swarm contributes to a train batch."""
        return max(1, self.train_batch // self.num_envs)

    def replace(self, **changes) -> "PPOConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PPOConfig":
        if not isinstance(data, dict):
            raise ConfigError("config", type(data).__name__, "a mapping")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(unknown[0], data[unknown[0]], "one of " + ", ".join(sorted(known)))
        kw = dict(data)
        if "hidden" in kw and isinstance(kw["hidden"], list):
            kw["hidden"] = tuple(kw["hidden"])
        return cls(**kw)
