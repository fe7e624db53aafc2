"""Policy files: safetensors weights plus a JSON header of what they expect.

A file holds the policy network's tensors (``net.<i>.weight`` / ``net.<i>.bias``)
and one metadata entry ``drake_mfc``, a JSON document::

    {"format": "drake_mfc.policy", "version": 1, "mode": "mfc" | "marl",
     "task": ..., "obs_dim": ..., "act_dim": ..., "hidden": [256, 256],
     "activation": "tanh", "obs_scale": 1.0, "space": {...}, "agents": ...,
     "steps": ..., "scenario": ..., "command": ...,
     "network": "mlp" | "binwise", "slots": [slots_at, count],
     "task_params": {...}, "swarm_sizes": [5, 10, ...], "prior_agents": N0,
     "observer": {...}}

``swarm_sizes`` (absent: ``agents`` only) are the swarm sizes the episodes of
training took in turn (``train --swarm-sizes``). ``prior_agents`` (absent or
null: 0) is the mean-field observer's N0 the policy decides with in closed
loop (:mod:`drake_mfc.env.observer`; a scenario's ``prior_agents`` overrides
it); ``observer`` how it was chosen (:mod:`drake_mfc.learn.calibrate`).

``task_params`` (absent in older files) are the task parameters of the
training scenario; a scenario with other values gets a notice, not a refusal
(:meth:`PolicyFile.task_params_differ`; older files are compared with the
``config.yaml`` beside them, where there is one).

``network`` (absent: ``mlp``) names the policy network: ``mlp`` is RLlib's
fully connected model (tensors ``net.<i>.*`` of the layers obs_dim -> hidden
-> 2 act_dim); ``binwise`` (:class:`~drake_mfc.learn.networks.BinwisePolicy`)
is one network shared by the bins (``net.<i>.*`` of in_dim -> hidden -> 4 D,
plus ``centres [M, D]``, the bin centres of ``space``), reading ``count``
point slots from observation index ``slots_at`` (``slots``; binwise only).

Loading never executes code from the file (safetensors holds only tensors and
strings); anything malformed or not fitting the scenario is a PolicyError that
says what was expected and what was found.
"""
from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..env.controllers import Controller
from ..env.swarm import Moves, SwarmEnv
from ..core.errors import DrakeMfcError, PolicyError
from ..common.io import atomic_open
from ..core.rules import DecisionRules, draw_agent_moves
from .networks import DTYPE, NETWORKS, BinwisePolicy, GaussianPolicy

FORMAT = "drake_mfc.policy"
VERSION = 1


def space_header(space) -> dict[str, Any]:
    return {"low": list(space.low), "high": list(space.high), "u_max": space.u_max, "bins": space.bins}


def expected_dims(env: SwarmEnv, mode: str) -> tuple[int, int]:
    """(observation size, action size) a policy of ``mode`` needs on ``env``."""
    if mode == "mfc":
        return env.obs_dim, DecisionRules.raw_size(env.space)
    return env.obs_dim + env.space.dim, 2 * env.space.dim


def binwise_slots(env: SwarmEnv) -> tuple[int, int]:
    """``(slots_at, count)`` of the point slots in ``env``'s MFC observation
    (what a binwise policy reads), or a PolicyError naming the tasks that have them."""
    ps = env.task.point_slots(env.space)
    if ps is None:
        raise PolicyError(f"network binwise needs an observation with point slots (task_allocation with "
                          f"task_params.observe_slots: true); scenario "
                          f"{env.scenario.name or env.scenario.task} has none: use network mlp")
    return env.space.num_bins + ps[0], ps[1]


def new_policy_net(network: str, env: SwarmEnv, obs_dim: int, act_dim: int, hidden, generator,
                   obs_scale: float = 1.0):
    """A freshly initialised policy network of kind ``network`` for ``env``."""
    if network == "mlp":
        return GaussianPolicy(obs_dim, act_dim, tuple(hidden), generator, obs_scale)
    if network == "binwise":
        at, k = binwise_slots(env)
        return BinwisePolicy(obs_dim, act_dim, tuple(hidden), generator, env.space.bin_centers(DTYPE), at, k,
                             obs_scale)
    raise PolicyError(f"network {network!r}; expected one of {', '.join(NETWORKS)}")


def network_header(net) -> dict[str, Any]:
    """The header fields that describe ``net`` (sizes, kind, slots)."""
    h = {"obs_dim": net.obs_dim, "act_dim": net.act_dim, "hidden": list(net.hidden), "activation": "tanh",
         "obs_scale": net.obs_scale, "network": net.architecture}
    if net.architecture == "binwise":
        h["slots"] = [net.slots_at, net.num_slots]
    return h


@dataclass
class PolicyFile:
    header: dict[str, Any]
    net: GaussianPolicy | BinwisePolicy
    path: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mode(self) -> str:
        return self.header["mode"]

    def controller(self, env: SwarmEnv, observe: bool = True) -> Controller:
        """This policy as a controller of ``env`` (checked to fit it), deciding as evaluation and the
        diagram make it decide: through the mean-field observer where its prior agents (the scenario's,
        else the header's) are > 0 (``observe=False``: the network on the measured histogram alone)."""
        ctl = LearnedPolicy(env, self)
        if not observe:
            return ctl
        from ..env.observer import observed

        return observed(env, ctl)

    def trained_task_params(self) -> dict[str, Any] | None:
        """The task parameters the policy was trained with: the header's, else
        those of the run's ``config.yaml`` beside the file (shipped policies and
        run folders have one), else None (not known)."""
        if isinstance(self.header.get("task_params"), dict):
            return self.header["task_params"]
        cfg = Path(self.path).parent / "config.yaml" if self.path else None
        if cfg is None or not cfg.is_file():
            return None
        import yaml

        try:
            saved = (yaml.safe_load(cfg.read_text()) or {}).get("scenario") or {}
        except (yaml.YAMLError, OSError, AttributeError):
            return None
        if saved.get("task") not in (self.header.get("task"), None) and ":" not in str(saved.get("task")):
            return None
        tp = saved.get("task_params")
        return tp if isinstance(tp, dict) else None

    def task_params_differ(self, env: SwarmEnv) -> list[str]:
        """``key: trained -> here`` for every task parameter of ``env``'s scenario
        that differs from the training scenario's (the task's measurement
        parameters, such as formation's target samples, left out); [] if equal
        or not known."""
        trained = self.trained_task_params()
        if trained is None:
            return []
        here = env.scenario.to_dict().get("task_params") or {}
        skip = set(getattr(env.task, "measurement_params", ()))
        return [f"{k}: {trained.get(k, '(default)')!r} -> {here.get(k, '(default)')!r}"
                for k in sorted(set(trained) | set(here))
                if k not in skip and json.dumps(trained.get(k)) != json.dumps(here.get(k))]

    def check_fits(self, env: SwarmEnv) -> None:
        """Refuse a policy made for another task, observation or action size."""
        h = self.header
        obs, act = expected_dims(env, h["mode"])
        want = f"task {env.task.name}, observation {obs}, action {act}"
        got = f"task {h['task']}, observation {h['obs_dim']}, action {h['act_dim']}"
        if h["task"] != env.task.name or h["obs_dim"] != obs or h["act_dim"] != act:
            raise PolicyError(f"policy {self.path!r} ({h['mode']}) does not fit scenario "
                              f"{env.scenario.name or env.scenario.task}: the scenario needs {want}; "
                              f"the policy has {got}")
        if h.get("space") and h["space"] != space_header(env.space):
            raise PolicyError(f"policy {self.path!r} was trained on the space {h['space']}; "
                              f"the scenario's is {space_header(env.space)}")
        if h.get("network", "mlp") == "binwise":
            if h["mode"] != "mfc":
                raise PolicyError(f"policy {self.path!r}: a binwise network acts only in mfc mode")
            want_slots = list(binwise_slots(env))
            if want_slots != h.get("slots"):
                raise PolicyError(f"policy {self.path!r} reads point slots {h.get('slots')} "
                                  f"([slots_at, count]); the scenario's are {want_slots}")


def save_policy(path: str | Path, net: GaussianPolicy | BinwisePolicy, header: dict[str, Any]) -> None:
    """Write the policy atomically (temporary file, then rename)."""
    from safetensors.torch import save

    h = {"format": FORMAT, "version": VERSION, **network_header(net), **header}
    tensors = {k: v.detach().to(DTYPE).contiguous().clone() for k, v in net.state_dict().items()}
    data = save(tensors, metadata={"drake_mfc": json.dumps(h, sort_keys=True)})
    with atomic_open(path, "wb") as f:
        f.write(data)


def read_safetensors(raw: bytes) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and the string metadata of safetensors bytes (only tensors and
    JSON are read). Raises SafetensorError / ValueError on malformed input."""
    from safetensors.torch import load

    tensors = load(raw)
    n = int.from_bytes(raw[:8], "little")
    return tensors, json.loads(raw[8:8 + n]).get("__metadata__") or {}


def _need(h: dict, key: str, kind, path: str):
    v = h.get(key)
    if not isinstance(v, kind) or isinstance(v, bool):
        raise PolicyError(f"policy {path!r}: header field {key!r} is {v!r}; expected {kind.__name__}")
    return v


def load_policy(path: str | Path) -> PolicyFile:
    """Read and check a policy file (never unpickles)."""
    from safetensors import SafetensorError

    p = Path(path)
    if not p.is_file():
        raise PolicyError(f"policy file {str(p)!r} does not exist")
    try:
        tensors, meta = read_safetensors(p.read_bytes())
    except (SafetensorError, ValueError, json.JSONDecodeError, UnicodeDecodeError, OverflowError) as e:
        raise PolicyError(f"policy file {str(p)!r} is not a readable safetensors file ({e})") from None
    if "drake_mfc" not in meta:
        raise PolicyError(f"policy file {str(p)!r} has no drake_mfc header: not a drake-mfc policy")
    try:
        h = json.loads(meta["drake_mfc"])
    except json.JSONDecodeError as e:
        raise PolicyError(f"policy file {str(p)!r}: its drake_mfc header is not JSON ({e})") from None
    if not isinstance(h, dict) or h.get("format") != FORMAT:
        raise PolicyError(f"policy file {str(p)!r}: header format is {h.get('format') if isinstance(h, dict) else h!r}; "
                          f"expected {FORMAT!r}")
    if h.get("version") != VERSION:
        raise PolicyError(f"policy file {str(p)!r}: version {h.get('version')!r}; this drake-mfc reads {VERSION}")
    if h.get("mode") not in ("mfc", "marl"):
        raise PolicyError(f"policy file {str(p)!r}: mode {h.get('mode')!r}; expected 'mfc' or 'marl'")
    if h.get("activation") != "tanh":
        raise PolicyError(f"policy file {str(p)!r}: activation {h.get('activation')!r}; expected 'tanh'")
    _need(h, "task", str, str(p))
    obs, act = _need(h, "obs_dim", int, str(p)), _need(h, "act_dim", int, str(p))
    hidden = _need(h, "hidden", list, str(p))
    if not hidden or not all(isinstance(x, int) and x > 0 for x in hidden) or obs < 1 or act < 1:
        raise PolicyError(f"policy file {str(p)!r}: bad sizes obs_dim={obs}, act_dim={act}, hidden={hidden}")
    scale = h.get("obs_scale", 1.0)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not 0 < scale < float("inf"):
        raise PolicyError(f"policy file {str(p)!r}: obs_scale {scale!r}; expected a finite number > 0")
    n0 = h.get("prior_agents")
    if n0 is not None and (not isinstance(n0, (int, float)) or isinstance(n0, bool) or not 0 <= n0 < float("inf")):
        raise PolicyError(f"policy file {str(p)!r}: prior_agents {n0!r}; expected null or a finite number >= 0")
    net = _header_net(h, obs, act, tuple(hidden), float(scale), str(p))
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if want != got:
        raise PolicyError(f"policy file {str(p)!r}: tensors {got} do not match the header's network {want}")
    if not all(torch.isfinite(v).all() for v in tensors.values()):
        raise PolicyError(f"policy file {str(p)!r}: weights contain NaN or infinity")
    if net.architecture == "binwise" and not torch.allclose(tensors["centres"].to(DTYPE), net.centres):
        raise PolicyError(f"policy file {str(p)!r}: its bin centres are not those of its space {h['space']}")
    net.load_state_dict({k: v.to(DTYPE) for k, v in tensors.items()})
    net.eval()
    return PolicyFile(h, net, str(p))


def _header_net(h: dict, obs: int, act: int, hidden: tuple[int, ...], scale: float, path: str):
    """The (uninitialised-weight) network a header describes, or a PolicyError."""
    from ..core.space import Space

    network = h.get("network", "mlp")
    gen = torch.Generator().manual_seed(0)
    if network == "mlp":
        return GaussianPolicy(obs, act, hidden, gen, scale)
    if network != "binwise":
        raise PolicyError(f"policy file {path!r}: network {network!r}; expected one of {', '.join(NETWORKS)}")
    slots, sp = h.get("slots"), h.get("space")
    if not (isinstance(slots, list) and len(slots) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                                 and x >= 1 for x in slots)):
        raise PolicyError(f"policy file {path!r}: binwise header field 'slots' is {slots!r}; "
                          "expected [slots_at, count], two integers >= 1")
    try:
        space = Space(tuple(sp["low"]), tuple(sp["high"]), sp["u_max"], sp["bins"])
        return BinwisePolicy(obs, act, hidden, gen, space.bin_centers(DTYPE), slots[0], slots[1], scale)
    except (TypeError, KeyError, ValueError, DrakeMfcError) as e:
        raise PolicyError(f"policy file {path!r}: binwise header does not describe a network "
                          f"(space {sp!r}, slots {slots!r}: {e})") from None


class LearnedPolicy(Controller):
    """A trained policy as a controller. It acts with the mean of its Gaussian
    (deterministic decision rules; the agents' moves stay random draws from
    them). MFC policies give decision rules (so they run open loop); MARL
    policies give each agent's own Gaussian.

    The network runs in float64 here, so its outputs do not depend on how many
    swarms are evaluated together (float32 matrix products differ in the last
    bits between batch shapes); evaluation, the Drake diagram and open-loop
    rollouts then agree to ~1e-15.
    """

    def __init__(self, env: SwarmEnv, policy: PolicyFile):
        super().__init__(env)
        policy.check_fits(env)
        self.policy = policy
        self.name = policy.path
        self.has_decision_rules = policy.mode == "mfc"
        self.net = copy.deepcopy(policy.net).to(torch.float64)

    @torch.no_grad()
    def raw(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean raw action for observations ``[..., obs_dim]`` (float64)."""
        return self.net(obs.to(torch.float64))[0]

    def act(self, env: SwarmEnv):
        if self.policy.mode == "mfc":
            return DecisionRules.from_raw(self.raw(env.observation()).to(env.dtype), env.space)
        mean = self.raw(env.agent_observation())
        return Moves(draw_agent_moves(mean.to(env.dtype), env.seeds, env.t, env.space))


def load_policy_named(path_or_name: str) -> "PolicyFile":
    """:func:`load_policy` of a file path or a shipped policy name (``policies/<task>``)."""
    from ..common.shipped import policy_path, shipped_policies

    p = policy_path(str(path_or_name))
    if p is None:
        raise PolicyError(f"policy {str(path_or_name)!r} is neither an existing file nor a shipped policy "
                          f"({', '.join(shipped_policies()) or 'none'})")
    return load_policy(p)
