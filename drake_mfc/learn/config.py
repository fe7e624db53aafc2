"""PPO settings (docs/model.md, "Learning"; the paper's Table I) as one validated dataclass.

Every hyperparameter is a named option of ``drake-mfc train`` (``--lr`` for
``lr``, and so on), defined with its help, type and bounds in its field; every
field is written into the run folder's ``config.yaml``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..core.errors import ConfigError
from ..common.settings import (BOOL, UNIT, Kind, choice, integer, nonneg_float, number, optional, positive_float,
                        setting, validate)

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


def positive_ints(text: str, what: str, example: str) -> tuple[int, ...]:
    """An argparse type's work: ``text`` as comma-separated integers >= 1 (``what`` they are)."""
    import argparse

    try:
        v = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated {what}, e.g. {example}") from None
    if not v or min(v) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: {what} must be >= 1")
    return v


def _widths(text: str) -> tuple[int, ...]:
    """argparse type of ``--hidden``: comma-separated layer widths."""
    return positive_ints(text, "layer widths", "256,256")


def _sizes(text: str) -> tuple[int, ...]:
    """argparse type of ``--swarm-sizes`` (and ``--calibrate-sizes``): comma-separated swarm sizes."""
    return positive_ints(text, "swarm sizes", "5,10,20,50,300")


SWARM_SIZES = Kind(lambda v: v is None or (isinstance(v, (tuple, list)) and bool(v)
                                           and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1
                                                   for n in v)),
                   "null or a non-empty list of swarm sizes >= 1, e.g. 5,10,20,50,300", _sizes)
HIDDEN = Kind(lambda v: isinstance(v, (tuple, list)) and bool(v)
              and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in v),
              "a non-empty list of layer widths >= 1, e.g. 256,256", _widths)
NONNEG_NUMBER = number(lambda v: 0 <= v < float("inf"), "a finite number >= 0", nonneg_float)
POSITIVE_NUMBER = number(lambda v: 0 < v < float("inf"), "a finite number > 0", positive_float)


@dataclass(frozen=True)
class PPOConfig:
    """Every PPO setting, defined once: its default, its check and, for the
    hyperparameters, the ``drake-mfc train`` option and help (the command line is
    built from these fields, in this order; :func:`drake_mfc.common.settings.options`)."""

    #: ``mfc``: one agent observing histograms, acting with the M*2D decision rule;
    #: ``marl``: the N agents of each swarm share one policy (docs/model.md, "The MFC MDP and the MARL baseline")
    mode: str = setting("mfc", choice(MODES))
    #: total environment steps (swarm epochs; in MARL one step moves all N agents)
    steps: int = setting(1_000_000, integer(1))
    seed: int = setting(0, integer(0))
    #: Adam learning rate. Table I says 5e-5; at that rate PPO learns nothing
    #: within 1M steps on these tasks (FACTS), the shipped policies use 3e-4
    lr: float = setting(5e-5, POSITIVE_NUMBER, option="--lr",
                        help="Adam learning rate (preset shipped: 3e-4; paper, Table I: 5e-5)")
    #: ``constant``: ``lr`` throughout (the paper's); ``linear``: each train
    #: batch uses ``lr x (1 - steps so far / steps)``, reaching 0 at ``steps``
    lr_schedule: str = setting("constant", choice(LR_SCHEDULES), option="--lr-schedule",
                               help="constant, or linear (lr x (1 - steps so far / --steps))")
    #: factor on the rewards the value net and GAE see (1: the paper's). The
    #: discounted returns here are of order -1 / (1 - gamma) = -100, far outside
    #: what the value net's output reaches in a run at these learning rates and
    #: where ``vf_clip`` zeroes the value gradient; 0.01 makes them of order 1.
    #: The advantages are standardised per batch, so this changes only how well
    #: the value net learns; logged returns stay unscaled
    reward_scale: float = setting(1.0, POSITIVE_NUMBER, option="--reward-scale",
                                  help="factor on the rewards the value net and GAE see (logged returns stay "
                                       "unscaled; 0.01 makes returns of order 1)")
    gamma: float = setting(0.99, UNIT, option="--gamma", help="discount factor")
    #: GAE lambda (1: Monte-Carlo returns with value bootstrapping at cuts)
    lam: float = setting(1.0, UNIT, option="--lambda", help="GAE lambda")
    #: initial KL coefficient, adapted once per train batch towards ``kl_target``
    kl_coeff: float = setting(0.03, NONNEG_NUMBER, option="--kl-coeff", help="initial KL penalty coefficient")
    kl_target: float = setting(0.01, NONNEG_NUMBER, option="--kl-target",
                               help="KL target of the coefficient adaptation")
    clip: float = setting(0.2, POSITIVE_NUMBER, option="--clip", help="surrogate ratio clip")
    #: the squared value error is clamped at this value (RLlib's vf_clip_param)
    vf_clip: float = setting(10.0, POSITIVE_NUMBER, option="--vf-clip", help="clamp of the squared value error")
    vf_coeff: float = setting(1.0, NONNEG_NUMBER, option="--vf-coeff", help="value loss coefficient")
    entropy_coeff: float = setting(0.0, NONNEG_NUMBER, option="--entropy-coeff", help="entropy bonus coefficient")
    #: environment steps per train batch (MARL: each step gives N agent samples)
    train_batch: int = setting(4000, integer(1), option="--train-batch", help="environment steps per train batch")
    #: samples per SGD minibatch (agent samples in MARL)
    minibatch: int = setting(1000, integer(1), option="--minibatch", help="samples per SGD minibatch")
    #: passes over each train batch
    sgd_iters: int = setting(5, integer(1), option="--sgd-iters", help="SGD passes per train batch")
    hidden: tuple[int, ...] = setting((256, 256), HIDDEN, option="--hidden",
                                      help="hidden layer widths of both networks")
    #: the policy network: ``mlp`` (RLlib's fully connected model, the paper's)
    #: or ``binwise`` (one network shared by the bins, reading each bin's own
    #: view of the observation's point slots; task_allocation_slots only, MFC
    #: only). The value network is always the mlp
    network: str = setting("mlp", choice(NETWORKS), option="--network",
                           help="policy network: mlp (the paper's) or binwise (one network shared by the bins, "
                                "reading the task slots as each bin sees them; task_allocation_slots only)")
    #: swarms stepped together; train_batch / num_envs steps each per batch
    num_envs: int = setting(20, integer(1), option="--num-envs", help="swarms stepped together")
    #: MFC: the swarm sizes the episodes are drawn from, in turn (each batch of
    #: ``num_envs`` episodes has one N; the next batch the next N). None: the
    #: scenario's N only (``--agents``). A policy for a lab's fleet sees coarse
    #: histograms of few drones there, which one trained at N = 300 never saw
    #: (docs/training.md, "Swarm sizes")
    swarm_sizes: tuple[int, ...] | None = setting(None, SWARM_SIZES, option="--swarm-sizes",
                                                  help="MFC: comma-separated swarm sizes the episodes take in turn, "
                                                       "e.g. 5,10,20,50,300 (default: the scenario's N only)")
    #: training-only override of the formation / moving-Gaussian target sample
    #: count (None: the scenario's). Evaluation always uses the scenario's
    #: exact W1; see docs/training.md, "Training formation fast"
    target_samples: int | None = setting(None, optional(integer(1), "an integer >= 1 or null"),
                                         option="--train-target-samples",
                                         help="formation / moving Gaussian: target samples of the training reward "
                                              "(evaluation keeps the scenario's)")
    #: constant factor on the observation inside both networks (1: the paper's
    #: raw histogram fractions; the bin count M makes a uniform histogram all ones)
    obs_scale: float = setting(1.0, POSITIVE_NUMBER, option="--obs-scale",
                               help="constant factor on observations inside the networks")
    #: ``rules``: before PPO, clone the task's ``rules`` controller (the policy
    #: mean regresses on its raw decision rules, the value net on the discounted
    #: returns of the same episodes); ``none``: start from RLlib's initialisation
    init: str = setting("none", choice(INITS), option="--init",
                        help="warm start: none, or rules (behaviour cloning of the task's rules controller "
                             "before PPO; MFC only)")
    #: episodes of the rules controller (plus ``init_std`` exploration) behaviour
    #: cloning learns from; their steps count in ``steps``
    init_episodes: int = setting(200, integer(1), option="--init-episodes",
                                 help="--init rules: episodes to clone from (their steps count)")
    #: the policy's action standard deviation after cloning (PPO then adapts it)
    init_std: float = setting(0.1, POSITIVE_NUMBER, option="--init-std",
                              help="--init rules: action standard deviation after cloning")
    #: passes of the cloning regression over its data
    init_epochs: int = setting(30, integer(1), option="--init-epochs",
                               help="--init rules: passes of the cloning regression")
    #: DAgger rounds after the first fit: ``init_episodes`` more episodes acting
    #: with the cloned policy (plus exploration), labelled by the rules, then a refit
    init_rounds: int = setting(0, integer(0), option="--init-rounds",
                               help="--init rules: DAgger rounds (episodes acting with the cloned policy, labelled "
                                    "by the rules, then a refit)")
    #: the cloning regression counts only the entries of bins that hold agents
    #: (an empty bin's rule moves no one; frees the network for the bins that
    #: matter, which task allocation needs)
    init_occupied_only: bool = setting(False, BOOL, option="--init-occupied-only",
                                       help="--init rules: true: the cloning regression counts only the bins that "
                                            "hold agents")
    #: weight of a behaviour-cloning term in the PPO loss: the squared distance
    #: (summed over the action's entries, averaged over samples) of the policy
    #: mean to the rules controller's raw decision rules on the batch's
    #: observations (0: plain PPO). Keeps PPO near the cloned
    #: rules while it improves on them; MFC only
    bc_coeff: float = setting(0.0, NONNEG_NUMBER, option="--bc-coeff",
                              help="weight of a behaviour-cloning term in the PPO loss (squared distance of the "
                                   "policy mean to the rules controller's rules; 0: plain PPO)")
    #: the policy's initial log standard deviation (the output layer's log-std
    #: half made this constant; PPO then adapts it per observation). None:
    #: RLlib's initialisation, about 0 (a standard deviation of 1 over the raw
    #: range [-1, 1]). Cloning (``init: rules``) sets log(init_std) instead
    init_log_std: float | None = setting(None, optional(number(lambda v: -20 <= v <= 2),
                                                        "a number in [-20, 2] or null"),
                                         option="--init-log-std",
                                         help="a policy's initial log standard deviation without a warm start; "
                                              "None: RLlib's initialisation, about 0")
    #: write DIR/checkpoint.safetensors every this many train batches (0: never)
    checkpoint_every: int = setting(10, integer(0), option="--checkpoint-every",
                                    help="train batches between checkpoints (0: only at the end)")

    def __post_init__(self):
        validate(self)
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if self.swarm_sizes is not None:
            object.__setattr__(self, "swarm_sizes", tuple(self.swarm_sizes))
            if self.mode != "mfc":
                raise ConfigError("swarm_sizes", list(self.swarm_sizes), "null in MARL mode (one N a run: its "
                                  "samples are per agent)")
        # what one setting means for another
        if self.network != "mlp" and self.mode != "mfc":
            raise ConfigError("network", self.network, "mlp in MARL mode (binwise emits per-bin rules)")
        if self.init != "none" and self.mode != "mfc":
            raise ConfigError("init", self.init, "none in MARL mode (the rules controller emits per-bin rules)")
        if self.mode != "mfc" and self.bc_coeff != 0:
            raise ConfigError("bc_coeff", self.bc_coeff, "0 in MARL mode (the rules controller emits per-bin rules)")
        if self.train_batch < self.num_envs:
            raise ConfigError("train_batch", self.train_batch, f"at least num_envs = {self.num_envs}")
        if self.steps < self.train_batch:
            raise ConfigError("steps", self.steps, f"at least one train batch ({self.train_batch} steps; "
                                                   "or give a smaller train_batch)")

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
        if self.swarm_sizes is not None:
            d["swarm_sizes"] = list(self.swarm_sizes)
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
        for k in ("hidden", "swarm_sizes"):
            if isinstance(kw.get(k), list):
                kw[k] = tuple(kw[k])
        return cls(**kw)
