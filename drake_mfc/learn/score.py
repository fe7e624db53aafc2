"""The normalised score of a policy in training: what ``train --eval-every`` logs.

``score = (J - J_zero) / (J_oracle - J_zero)``: J is the mean return of the
deterministic policy (the mean of its Gaussian) over ``episodes`` fixed
episodes (seeds ``0 .. episodes - 1``) at N = ``agents`` (300), closed loop,
with the scenario's exact reward (never the training-only approximation of
``--train-target-samples``); J_zero and J_oracle are the ``zero`` and
``oracle`` controllers' mean returns over the same episodes. 0 is standing
still, 1 the full-information oracle (benchmarks/policy_scores.py uses the same
normalisation over 100 episodes).

The two references cost more than a policy's evaluation (the oracle solves an
assignment per swarm and epoch), so they are computed once per scenario and
kept in a small JSON cache: ``$DRAKE_MFC_SCORE_CACHE``, else
``$XDG_CACHE_HOME/drake-mfc/scores`` (default ``~/.cache/drake-mfc/scores``).
The key hashes the evaluated scenario, the episodes, N and the source of the
model (every module the rewards and controllers are made of), so a changed
model never reads a stale reference. A cache that cannot be written only costs
the recomputation.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import DrakeMfcError
from ..scenario import Scenario

#: N of the score's episodes (the paper's swarm size)
EVAL_AGENTS = 300
#: default episodes per evaluation (fixed seeds 0 .. 19, one batch of swarms)
EVAL_EPISODES = 20
_FORMAT = 1
_PACKAGE = Path(__file__).resolve().parents[1]


def cache_dir() -> Path:
    """Where the references are kept (see the module docstring)."""
    if os.environ.get("DRAKE_MFC_SCORE_CACHE"):
        return Path(os.environ["DRAKE_MFC_SCORE_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "drake-mfc" / "scores"


def _model_source_hash() -> str:
    """SHA-256 over the modules that define the environment, rewards and the
    reference controllers (not the learning, flight or Drake shells)."""
    h = hashlib.sha256()
    files = sorted(_PACKAGE.glob("*.py")) + sorted(f for d in ("core", "env", "common") for f in (_PACKAGE / d).rglob("*.py"))
    for f in files:
        if f.name == "__main__.py":
            continue
        h.update(f.relative_to(_PACKAGE).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def eval_scenario(scenario: Scenario, agents: int = EVAL_AGENTS) -> Scenario:
    """The scenario a score is measured on: ``scenario`` at N = ``agents``,
    closed loop, episodes from seed 0 (its policy field is replaced per controller)."""
    return scenario.replace(agents=agents, control="closed_loop", seed=0, policy="zero")


@dataclass(frozen=True)
class References:
    zero: float          # mean return of the zero controller
    oracle: float        # mean return of the oracle
    episodes: int
    agents: int

    def score(self, mean_return: float) -> float:
        gap = self.oracle - self.zero
        if not math.isfinite(mean_return) or gap == 0:
            return math.nan
        return (mean_return - self.zero) / gap


def _task_source_hash(scn: Scenario) -> str:
    """SHA-256 of the file that defines the scenario's task class (a task of the
    user's own code changes without the package changing)."""
    import inspect

    try:
        return hashlib.sha256(Path(inspect.getsourcefile(type(scn.task_obj))).read_bytes()).hexdigest()
    except (TypeError, OSError):
        return ""


def _key(scn: Scenario, episodes: int) -> str:
    d = scn.to_dict()
    d.pop("name", None)
    d.pop("policy", None)
    blob = json.dumps({"format": _FORMAT, "scenario": d, "episodes": episodes, "model": _model_source_hash(),
                       "task_source": _task_source_hash(scn)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def references(scenario: Scenario, episodes: int = EVAL_EPISODES, agents: int = EVAL_AGENTS,
               cache: bool = True) -> References:
    """J_zero and J_oracle of ``scenario`` (evaluated as :func:`eval_scenario`
    says), from the cache when it holds them, else computed and stored."""
    from ..env.evaluate import evaluate
    from ..common.io import atomic_open

    scn = eval_scenario(scenario, agents)
    path = cache_dir() / f"{scn.task_obj.name}-{_key(scn, episodes)}.json"
    if cache and path.is_file():
        try:
            d = json.loads(path.read_text())
            return References(float(d["zero"]), float(d["oracle"]), int(d["episodes"]), int(d["agents"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass                                       # unreadable: recompute and overwrite
    js = {}
    for ctl in ("zero", "oracle"):
        r = evaluate(scn.replace(policy=ctl), episodes=episodes, progress=False)
        js[ctl] = float(r.returns.mean())
    refs = References(js["zero"], js["oracle"], episodes, agents)
    if refs.oracle == refs.zero:
        raise DrakeMfcError(f"scenario {scenario.name or scenario.task}: the oracle and the zero controller have "
                            f"the same return ({refs.zero:.6g}), so no score can be normalised by them")
    if cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_open(path, "w") as f:
                json.dump({**refs.__dict__, "scenario": scn.to_dict()}, f, indent=1, default=str)
        except OSError:
            pass
    return refs


class Scorer:
    """Scores policy networks of one scenario: ``scorer(net, mode) -> (J, score)``."""

    def __init__(self, scenario: Scenario, episodes: int = EVAL_EPISODES, agents: int = EVAL_AGENTS):
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            from ..core.errors import ConfigError
            raise ConfigError("eval_episodes", episodes, "an integer >= 1")
        from ..core.errors import PolicyError

        self.scenario = eval_scenario(scenario, agents)
        self.episodes = episodes
        #: None when the task has no oracle to normalise by (then only J is measured)
        self.refs: References | None = None
        self.missing = ""
        try:
            self.refs = references(scenario, episodes, agents)
        except PolicyError as e:
            self.missing = str(e)

    def __call__(self, net, mode: str) -> tuple[float, float]:
        """(J, score) of a drake_mfc policy network acting with its mean."""
        from .policy import PolicyFile, network_header, space_header

        s = self.scenario
        header = {"mode": mode, "task": s.task_obj.name, "space": space_header(s.space), **network_header(net)}
        pf = PolicyFile(header, net, path="(the policy in training)")
        return self.controller_score(pf.controller)

    def controller_score(self, make) -> tuple[float, float]:
        """(J, score) of the closed-loop controller ``make(env)`` (e.g. another
        library's policy wrapped as a :class:`~drake_mfc.env.controllers.Controller`)."""
        from ..env.evaluate import evaluate

        r = evaluate(self.scenario, episodes=self.episodes, progress=False, controller=make)
        j = float(r.returns.mean())
        return j, self.refs.score(j) if self.refs is not None else math.nan
