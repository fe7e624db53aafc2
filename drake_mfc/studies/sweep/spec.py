"""A sweep file: the scenario, the grid of cells, their ids (docs/studies.md)."""
from __future__ import annotations

import functools
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path

from ...core.errors import ConfigError
from ...common.io import load_yaml

KINDS = ("evaluate", "train")


@functools.lru_cache(maxsize=64)
def _file_sha1(path: str, mtime_ns: int, size: int) -> str:
    """SHA-1 of a file, read once per (path, modification time, size): cell ids
    of a sweep's many cells share one read of their policy file."""
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


EVAL_KEYS = ("policy", "agents", "c_rep", "max_speed", "control", "seed", "limit")
TRAIN_KEYS = ("seed", "mode", "agents", "steps", "preset", "lr", "gamma", "lam", "kl_coeff", "kl_target", "clip",
              "vf_clip", "vf_coeff", "entropy_coeff", "train_batch", "minibatch", "sgd_iters", "num_envs",
              "target_samples", "obs_scale", "init", "init_episodes", "init_epochs", "init_std",
              "init_rounds", "init_occupied_only", "bc_coeff", "network", "init_log_std",
              "lr_schedule", "reward_scale", "eval_every")
EVAL_SETTINGS = ("limit_agents", "limit_replicas", "limit_grid", "batch_size")
RECORD_VERSION = 1


@dataclass
class SweepSpec:
    scenario: str
    grid: dict[str, list]
    kind: str = "evaluate"
    episodes: int = 20
    seed: int = 0
    settings: dict = field(default_factory=dict)
    source: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError("kind", self.kind, ", ".join(KINDS))
        allowed = EVAL_KEYS if self.kind == "evaluate" else TRAIN_KEYS
        if not isinstance(self.grid, dict) or not self.grid:
            raise ConfigError("grid", self.grid, "a mapping of option names to lists of values")
        for k, v in self.grid.items():
            if k not in allowed:
                raise ConfigError(f"grid.{k}", v, f"one of {', '.join(allowed)} ({self.kind} cells)")
            if not isinstance(v, list) or not v:
                raise ConfigError(f"grid.{k}", v, "a non-empty list of values")
        for name in ("episodes", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "episodes" else 0):
                raise ConfigError(name, v, f"an integer >= {1 if name == 'episodes' else 0}")
        if not isinstance(self.settings, dict):
            raise ConfigError("settings", self.settings, "a mapping")
        allowed_s = EVAL_SETTINGS if self.kind == "evaluate" else TRAIN_KEYS
        for k in self.settings:
            if k not in allowed_s:
                raise ConfigError(f"settings.{k}", self.settings[k], f"one of {', '.join(allowed_s)}")
        self.scenario_obj()                                   # validate the scenario now

    def scenario_obj(self):
        from ...scenario import Scenario

        p = Path(self.scenario)
        if not p.is_absolute() and self.source and not p.exists():
            q = Path(self.source).parent / p
            if q.exists():
                p = q
        return Scenario.load(p)

    def cells(self) -> list[dict]:
        keys = list(self.grid)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(self.grid[k] for k in keys))]

    def cell_id(self, cell: dict) -> str:
        scn = self.scenario_obj()
        doc = {"kind": self.kind, "scenario": scn.to_dict(), "cell": cell,
               "episodes": self.episodes, "seed": self.seed, "settings": self.settings, "version": RECORD_VERSION}
        if self.kind == "evaluate":
            # a policy file's content, not only its name: retraining a policy reruns its cells
            from ...common.shipped import policy_path

            f = policy_path(str(cell.get("policy", scn.policy)))
            if f is not None and f.is_dir():
                f = f / "policy.safetensors"
            if f is not None and f.is_file():
                st = f.stat()
                doc["policy_sha1"] = _file_sha1(str(f.resolve()), st.st_mtime_ns, st.st_size)
        return hashlib.sha1(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]

    @classmethod
    def load(cls, path: str | Path) -> "SweepSpec":
        p = Path(path)
        d = load_yaml(p, "sweep")
        if not isinstance(d, dict):
            raise ConfigError("sweep", type(d).__name__, "a mapping with scenario and grid")
        known = {"scenario", "grid", "kind", "episodes", "seed", "settings"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(unknown[0], d[unknown[0]], "one of the keys " + ", ".join(sorted(known)))
        if "scenario" not in d or "grid" not in d:
            raise ConfigError("scenario" if "scenario" not in d else "grid", None, "a required key")
        return cls(scenario=str(d["scenario"]), grid=d["grid"], kind=d.get("kind", "evaluate"),
                   episodes=d.get("episodes", 20), seed=d.get("seed", 0), settings=d.get("settings") or {},
                   source=str(p))
