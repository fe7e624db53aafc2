"""A training run in a folder: what ``drake-mfc train`` does.

``DIR/config.yaml`` (resolved scenario + PPO config + the command),
``DIR/progress.csv`` (one row per train batch), ``DIR/curve.png``,
``DIR/policy.safetensors`` (the latest policy, with its JSON header) and
``DIR/checkpoint.safetensors`` (everything needed to resume exactly) are all
written atomically, so an interrupted run leaves only complete files. Beside
them ``DIR/events.out.tfevents.*`` holds the same columns as TensorBoard
scalars (``tensorboard --logdir DIR``; tags ``train/<column>`` and
``eval/score``, ``eval/return``; the step is the environment step).
"""
from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from pathlib import Path

import yaml
from tqdm.auto import tqdm

from ..core.errors import ConfigError, DrakeMfcError
from ..common.io import atomic_open, write_figure
from ..scenario import Scenario
from .config import PPOConfig
from .policy import read_safetensors, save_policy, space_header
from .ppo import BatchStats, Trainer
from .score import EVAL_EPISODES, Scorer

COLUMNS = ("iteration", "steps", "episodes", "mean_return", "kl", "kl_coeff", "entropy", "value_loss",
           "policy_loss", "steps_per_s", "wall_s", "elapsed_s", "eval_return", "score")
#: columns a log written before they existed lacks (read as nan)
_LATER = ("elapsed_s", "eval_return", "score")
#: ``train --eval-every`` default: environment steps between evaluations of the score
EVAL_EVERY = 50_000
#: seconds between redraws of curve.png during a run (always drawn after cloning and at the end)
CURVE_EVERY_S = 30.0


def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, math.nan) for k in COLUMNS})
    with atomic_open(path, "w") as f:
        f.write(buf.getvalue())


def read_progress(path: str | Path) -> list[dict]:
    """The rows of a progress.csv (numbers; columns a log predates read as nan)."""
    with open(path, newline="") as f:
        rows = [{k: (float(v) if k not in ("iteration", "steps", "episodes") else int(v)) for k, v in r.items()}
                for r in csv.DictReader(f)]
    for r in rows:
        for k in _LATER:
            r.setdefault(k, math.nan)
    return rows


def first_reaching(rows: list[dict], threshold: float) -> dict | None:
    """The first row whose evaluated score is at least ``threshold`` (None: never)."""
    for r in rows:
        if r.get("score", math.nan) >= threshold:
            return r
    return None


#: progress.csv columns -> TensorBoard tags (not iteration/steps: the step is the x axis)
TB_TAGS = {"mean_return": "train/mean_return", "kl": "train/kl", "kl_coeff": "train/kl_coeff",
           "entropy": "train/entropy", "value_loss": "train/value_loss", "policy_loss": "train/policy_loss",
           "steps_per_s": "time/steps_per_s", "wall_s": "time/batch_s", "elapsed_s": "time/elapsed_s",
           "episodes": "train/episodes", "eval_return": "eval/return", "score": "eval/score"}


class TensorBoardLog:
    """The rows of progress.csv as TensorBoard scalars in the run folder. A
    resumed run purges what the interrupted one logged after its checkpoint."""

    def __init__(self, out: Path, resume_step: int | None = None):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(out), purge_step=resume_step + 1 if resume_step is not None else None,
                                    flush_secs=30)

    def add(self, row: dict) -> None:
        step = int(row["steps"])
        for col, tag in TB_TAGS.items():
            v = row.get(col, math.nan)
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.writer.add_scalar(tag, float(v), step, walltime=None)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def curve_figure(rows: list[dict], title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    pts = [(r["steps"], r["mean_return"]) for r in rows if not math.isnan(r["mean_return"])]
    if pts:
        ax.plot([p[0] for p in pts], [p[1] for p in pts], lw=1.2, label="training episodes' return")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ev = [(r["steps"], r["score"]) for r in rows if not math.isnan(r.get("score", math.nan))]
    if ev:
        ax2 = ax.twinx()
        ax2.plot([p[0] for p in ev], [p[1] for p in ev], "o-", ms=3, lw=1.2, color="tab:orange",
                 label="score (deterministic policy, N = 300)")
        ax2.axhline(0.9, color="tab:orange", lw=0.6, ls=":")
        ax2.set_ylabel("normalised score (0 zero, 1 oracle)")
        lines = ax.get_lines()[:1] + ax2.get_lines()[:1]
        ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig


def draw_curve(rows: list[dict], title: str, path: Path) -> None:
    """Write the learning curve of ``rows`` to ``path`` (PNG, atomically) and free the figure."""
    fig = curve_figure(rows, title)             # selects the Agg backend before pyplot is imported
    write_figure(path, fig)
    import matplotlib.pyplot as plt
    plt.close(fig)


def _save_checkpoint(path: Path, trainer: Trainer) -> None:
    from safetensors.torch import save

    tensors, meta = trainer.state_tensors()
    data = save(tensors, metadata={"drake_mfc_checkpoint": json.dumps(meta)})
    with atomic_open(path, "wb") as f:
        f.write(data)


def _load_checkpoint(path: Path) -> tuple[dict, dict]:
    from safetensors import SafetensorError

    try:
        tensors, meta = read_safetensors(path.read_bytes())
        meta = json.loads(meta["drake_mfc_checkpoint"])
    except (SafetensorError, ValueError, KeyError, TypeError) as e:
        raise DrakeMfcError(f"checkpoint {str(path)!r} is not readable ({e}); start without --resume") from None
    return tensors, meta


RUN_FILES = ("policy.safetensors", "progress.csv", "checkpoint.safetensors", "config.yaml")


def existing_run(out: str | Path) -> list[str]:
    """The run files already in ``out`` (empty: nothing to lose). A folder with
    only the ``config.yaml`` of a run interrupted before it wrote anything else
    holds nothing to lose: a new run may start there."""
    out = Path(out)
    found = [n for n in RUN_FILES if (out / n).exists()]
    return [] if found == ["config.yaml"] else found


def resume_settings(out: str | Path) -> tuple[Scenario, PPOConfig]:
    """The scenario and PPO settings a run folder's checkpoint was made with."""
    out = Path(out)
    ckpt = out / "checkpoint.safetensors"
    if not ckpt.is_file():
        raise DrakeMfcError(f"--resume: no checkpoint at {str(ckpt)!r}" + (
            " (the run there stopped before its first checkpoint; start it again without --resume)"
            if (out / "config.yaml").is_file() else ""))
    _, meta = _load_checkpoint(ckpt)
    cfg = PPOConfig.from_dict(meta["config"])
    try:
        saved = yaml.safe_load((out / "config.yaml").read_text())["scenario"]
        scn = Scenario.from_dict({k: v for k, v in saved.items()}, name=saved.get("name") or "")
    except (OSError, KeyError, TypeError, yaml.YAMLError) as e:
        raise DrakeMfcError(f"--resume: {out / 'config.yaml'} is missing or unreadable ({e})") from None
    return scn, cfg


def _check_schedule(eval_every, stop_score) -> None:
    if isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 0:
        raise ConfigError("eval_every", eval_every, "an integer >= 0 (environment steps; 0: no evaluation)")
    if stop_score is not None and (not eval_every or isinstance(stop_score, bool)
                                   or not isinstance(stop_score, (int, float)) or not math.isfinite(stop_score)):
        raise ConfigError("stop_at_score", stop_score, "a finite number, with evaluations on (--eval-every > 0)")


def _open_trainer(scenario: Scenario, config: PPOConfig, out: Path, resume: bool,
                  overwrite: bool) -> tuple[Trainer, list[dict]]:
    """A fresh trainer, or (``resume``) the checkpoint's with the progress rows up
    to it; a folder holding another run is refused unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise DrakeMfcError(f"--out {out}: is a file; give a folder for the run")
    found = existing_run(out)
    if found and not resume and not overwrite:
        raise DrakeMfcError(f"--out {out} already holds a training run ({', '.join(found)}); continue it with "
                            "--resume, replace it with --overwrite, or give another --out")
    if not resume:
        return Trainer(scenario, config), []
    ckpt = out / "checkpoint.safetensors"
    if not ckpt.is_file():
        raise DrakeMfcError(f"--resume: no checkpoint at {str(ckpt)!r}" + (
            " (the run there stopped before its first checkpoint; start it again without --resume)"
            if (out / "config.yaml").is_file() else ""))
    tensors, meta = _load_checkpoint(ckpt)
    saved = PPOConfig.from_dict(meta["config"])
    if saved.replace(steps=config.steps, checkpoint_every=config.checkpoint_every) != config:
        diff = {k: (v, getattr(config, k)) for k, v in saved.to_dict().items()
                if k not in ("steps", "checkpoint_every") and config.to_dict()[k] != v}
        raise ConfigError("--resume", sorted(diff), f"the checkpoint's settings {diff} (only --steps, "
                          "--checkpoint-every, --eval-every and --eval-episodes may change on resume)")
    trainer = Trainer(scenario, config)
    trainer.load_state(tensors, meta)
    rows = []
    if (out / "progress.csv").is_file():
        rows = [r for r in read_progress(out / "progress.csv") if r["iteration"] <= trainer.iteration]
    if trainer.steps >= config.steps:
        raise DrakeMfcError(f"nothing to do: the checkpoint already has {trainer.steps} steps >= "
                            f"--steps {config.steps}; give a larger --steps to continue")
    return trainer, rows


def trained_for(header: dict) -> str:
    """What a policy header says it was trained for: ``N = 300`` or ``N in 5, 10, ..., 300``."""
    sizes = header.get("swarm_sizes")
    if sizes:
        return "N in " + ", ".join(str(n) for n in sizes)
    return f"N = {header.get('agents', '?')}"


class _RunFolder:
    """What a run writes as it goes: progress rows (with their scores and
    elapsed time), TensorBoard, the policy, the checkpoint and the curve."""

    def __init__(self, out: Path, scenario: Scenario, config: PPOConfig, trainer: Trainer, rows: list[dict],
                 scorer, command: str, resume: bool):
        self.out, self.trainer, self.rows, self.scorer = out, trainer, rows, scorer
        out.mkdir(parents=True, exist_ok=True)
        if not resume:                                   # a replaced run's TensorBoard events would mix with ours
            for old in out.glob("events.out.tfevents.*"):
                old.unlink()
        with atomic_open(out / "config.yaml", "w") as f:
            yaml.safe_dump({"command": command, "scenario": scenario.to_dict(), "ppo": config.to_dict()}, f,
                           sort_keys=False)
        self.header = {"mode": config.mode, "task": scenario.task_obj.name, "space": space_header(scenario.space),
                       "agents": scenario.agents, "scenario": scenario.name or scenario.task, "command": command,
                       "seed": config.seed, "task_params": scenario.to_dict()["task_params"]}
        if config.swarm_sizes is not None:
            self.header["swarm_sizes"] = list(config.swarm_sizes)
        self.title = f"{scenario.name or scenario.task}: PPO {config.mode}, {trained_for(self.header)}, seed {config.seed}"
        self.mode = config.mode
        # a resumed run continues its elapsed time
        clock0 = time.perf_counter() - (rows[-1]["elapsed_s"] if rows and not math.isnan(rows[-1]["elapsed_s"]) else 0.0)
        self.clock0 = clock0
        self.score_txt = ""
        self.drawn = -math.inf
        self.tb = TensorBoardLog(out, trainer.steps if resume else None)

    def add(self, row: dict, evaluate: bool) -> None:
        """A row of the log, scored first when ``evaluate``; its elapsed time set."""
        self.rows.append(row)
        if evaluate:
            j, sc = self.scorer(self.trainer.policy, self.mode)
            row["eval_return"], row["score"] = j, sc
            self.score_txt = f", score {sc:.3f}"
        row["elapsed_s"] = time.perf_counter() - self.clock0
        self.tb.add(row)

    def write_all(self, final: bool = False) -> None:
        _write_csv(self.out / "progress.csv", self.rows)
        self.tb.flush()
        save_policy(self.out / "policy.safetensors", self.trainer.policy, {**self.header, "steps": self.trainer.steps})
        _save_checkpoint(self.out / "checkpoint.safetensors", self.trainer)
        if final or time.perf_counter() - self.drawn >= CURVE_EVERY_S:
            # a redraw costs ~0.3 s (benchmarks/train_speed.py), 3-7% of a 10-batch checkpoint
            # interval on aggregation: redraw at most every CURVE_EVERY_S seconds, and at the end
            draw_curve(self.rows, self.title, self.out / "curve.png")
            self.drawn = time.perf_counter()

    def close(self) -> None:
        self.tb.close()


def _clone_rules(trainer: Trainer, run: _RunFolder, bar, config: PPOConfig) -> None:
    """The warm start: behaviour cloning of the rules controller, logged as row 0 and kept as a policy."""
    s0 = trainer.behaviour_clone()
    run.add(dict(s0.__dict__), evaluate=run.scorer is not None)
    bar.update(min(s0.steps, config.steps))
    bar.write(f"behaviour cloning of the rules controller: {s0.steps} samples from "
              f"{s0.episodes} episodes (last round's mean return {s0.mean_return:.2f}), policy MSE "
              f"{s0.policy_loss:.2e}, value MSE {s0.value_loss:.3g}"
              + (f", score {run.rows[-1]['score']:.3f}" if run.scorer is not None else "")
              + f" ({s0.wall_s:.1f} s)", file=sys.stderr)
    run.write_all(final=True)           # the clone is a usable policy: keep it if PPO is interrupted


def train(scenario: Scenario, config: PPOConfig, out: str | Path, resume: bool = False,
          progress: bool = True, command: str = "", eval_every: int = EVAL_EVERY, overwrite: bool = False,
          eval_episodes: int = EVAL_EPISODES, stop_score: float | None = None) -> Trainer:
    """Train (or continue with ``resume``) and write the run folder. A folder that
    already holds a run is refused unless ``resume`` or ``overwrite``.

    Every ``eval_every`` environment steps (0: never), after the cloning warm
    start and at the end, the deterministic policy is scored
    (:mod:`drake_mfc.learn.score`: ``eval_episodes`` fixed episodes at N = 300)
    and the row of that batch gets ``eval_return`` and ``score``;
    ``elapsed_s`` is the wall-clock time since the run started (evaluations
    included; a resumed run continues the count). With ``stop_score`` the run
    ends (writing everything) at the first evaluation whose score reaches it."""
    _check_schedule(eval_every, stop_score)
    out = Path(out)
    config.check_for(scenario)
    trainer, rows = _open_trainer(scenario, config, out, resume, overwrite)
    scorer = Scorer(scenario, eval_episodes) if eval_every else None
    if scorer is not None and scorer.refs is None:
        if stop_score is not None:
            raise ConfigError("stop_at_score", stop_score, f"none for this task: the score needs an oracle "
                              f"({scorer.missing})")
        print(f"notice: no normalised score for {scenario.name or scenario.task} ({scorer.missing}); progress.csv "
              "logs the evaluated return (eval_return) only", file=sys.stderr)
    bar = tqdm(total=config.steps, initial=min(trainer.steps, config.steps), unit="step", unit_scale=True,
               desc=f"train {scenario.name or scenario.task}", disable=None if progress else True,
               mininterval=1.0, dynamic_ncols=True)
    run = None

    def reached() -> bool:
        return stop_score is not None and bool(rows) and rows[-1].get("score", math.nan) >= stop_score

    try:
        run = _RunFolder(out, scenario, config, trainer, rows, scorer, command, resume)
        if config.init == "rules" and not resume:
            _clone_rules(trainer, run, bar, config)
        last = None
        while trainer.steps < config.steps and not reached():
            s: BatchStats = trainer.train_batch()
            if not math.isnan(s.mean_return):
                last = s.mean_return
            before = trainer.steps - config.fragment * config.num_envs
            done = trainer.steps >= config.steps
            run.add(dict(s.__dict__),
                    evaluate=scorer is not None and (done or trainer.steps // eval_every > before // eval_every))
            done = done or reached()
            bar.update(min(s.steps, config.steps) - bar.n)
            bar.set_postfix_str((f"return {last:.2f}" if last is not None else "return -") + run.score_txt,
                                refresh=False)
            if done or (config.checkpoint_every and s.iteration % config.checkpoint_every == 0):
                run.write_all(final=done)
    finally:
        bar.close()
        if run is not None:
            run.close()
    return trainer
