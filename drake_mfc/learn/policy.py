"""Policy files: safetensors weights plus a JSON header of what they expect.

A file holds the policy network's tensors (``net.<i>.weight`` / ``net.<i>.bias``)
and one metadata entry ``drake_mfc``, a JSON document::

    {"format": "drake_mfc.policy", "version": 1, "mode": "mfc" | "marl",
     "task": ..., "obs_dim": ..., "act_dim": ..., "hidden": [256, 256],
     "activation": "tanh", "space": {...}, "agents": ..., "steps": ...,
     "scenario": ..., "command": ...}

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

from ..controllers import Controller
from ..env import Moves, SwarmEnv
from ..errors import PolicyError
from ..io import atomic_open
from ..rules import DecisionRules, draw_agent_moves
from .networks import DTYPE, GaussianPolicy

FORMAT = "drake_mfc.policy"
VERSION = 1


def space_header(space) -> dict[str, Any]:
    return {"low": list(space.low), "high": list(space.high), "u_max": space.u_max, "bins": space.bins}


def expected_dims(env: SwarmEnv, mode: str) -> tuple[int, int]:
    """(observation size, action size) a policy of ``mode`` needs on ``env``."""
    if mode == "mfc":
        return env.obs_dim, DecisionRules.raw_size(env.space)
    return env.obs_dim + env.space.dim, 2 * env.space.dim


@dataclass
class PolicyFile:
    header: dict[str, Any]
    net: GaussianPolicy
    path: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mode(self) -> str:
        return self.header["mode"]

    def controller(self, env: SwarmEnv) -> "LearnedPolicy":
        """This policy as a controller of ``env`` (checked to fit it)."""
        return LearnedPolicy(env, self)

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


def save_policy(path: str | Path, net: GaussianPolicy, header: dict[str, Any]) -> None:
    """Write the policy atomically (temporary file, then rename)."""
    from safetensors.torch import save

    h = {"format": FORMAT, "version": VERSION, "obs_dim": net.obs_dim, "act_dim": net.act_dim,
         "hidden": list(net.hidden), "activation": "tanh", "obs_scale": net.obs_scale, **header}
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
    net = GaussianPolicy(obs, act, tuple(hidden), torch.Generator().manual_seed(0), float(scale))
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if want != got:
        raise PolicyError(f"policy file {str(p)!r}: tensors {got} do not match the header's network {want}")
    if not all(torch.isfinite(v).all() for v in tensors.values()):
        raise PolicyError(f"policy file {str(p)!r}: weights contain NaN or infinity")
    net.load_state_dict({k: v.to(DTYPE) for k, v in tensors.items()})
    net.eval()
    return PolicyFile(h, net, str(p))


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
    from ..evaluate import policy_path, shipped_policies

    p = policy_path(str(path_or_name))
    if p is None:
        raise PolicyError(f"policy {str(path_or_name)!r} is neither an existing file nor a shipped policy "
                          f"({', '.join(shipped_policies()) or 'none'})")
    return load_policy(p)
