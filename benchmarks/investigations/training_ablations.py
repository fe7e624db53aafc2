"""The training ablations the README quotes, rerun: one PPO run per setting, the
final training return (sampled actions, the last train batch's finished episodes).

    python benchmarks/investigations/training_ablations.py [--only NAME ...]

Runs (seed 0, preset shipped unless changed; about 10 minutes on 2 cores):
- aggregation, 600k steps: lr 3e-4 (shipped) against lr 1e-3;
- aggregation, 400k steps: vf_clip 10 (Table I) against 10000 (unclamped);
- task allocation, 400k steps: lambda 1 against 0.95 (shipped), and with lambda 0.95:
  vf_clip 1000, obs_scale 36, kl_target 0.05.
Writes benchmarks/results/training_ablations.md.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from drake_mfc.learn import PPOConfig
from drake_mfc.learn.config import preset_settings
from drake_mfc.learn.run import read_progress, train
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
RUNS = [  # (name, task, steps, changes)
    ("aggregation lr 3e-4", "aggregation", 600_000, {}),
    ("aggregation lr 1e-3", "aggregation", 600_000, {"lr": 1e-3}),
    ("aggregation vf_clip 10", "aggregation", 400_000, {}),
    ("aggregation vf_clip 10000", "aggregation", 400_000, {"vf_clip": 10000.0}),
    ("task_allocation lambda 1", "task_allocation", 400_000, {"lam": 1.0}),
    ("task_allocation lambda 0.95", "task_allocation", 400_000, {}),
    ("task_allocation vf_clip 1000", "task_allocation", 400_000, {"vf_clip": 1000.0}),
    ("task_allocation obs_scale 36", "task_allocation", 400_000, {"obs_scale": 36.0}),
    ("task_allocation kl_target 0.05", "task_allocation", 400_000, {"kl_target": 0.05}),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", help="run only these names (substring match)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/training_ablations.md"))
    a = ap.parse_args()
    rows = ["| run | steps | final training return | final KL coefficient | wall s |", "|---|---|---|---|---|"]
    print("\n".join(rows), flush=True)
    for name, task, steps, changes in RUNS:
        if a.only and not any(o in name for o in a.only):
            continue
        s = Scenario.load(ROOT / "diagrams" / f"{task}.yaml")
        # the ablations were measured from RLlib's initialisation (before --init rules)
        kw = {**{k: v for k, v in preset_settings("shipped", task).items() if not k.startswith("init")}, **changes}
        cfg = PPOConfig(steps=steps, checkpoint_every=0, **kw)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            train(s, cfg, Path(tmp) / "run", progress=False)
            wall = time.perf_counter() - t0
            prog = read_progress(Path(tmp) / "run" / "progress.csv")
        done = [r for r in prog if r["mean_return"] == r["mean_return"]]
        rows.append(f"| {name} | {steps:,} | {done[-1]['mean_return']:.2f} | {prog[-1]['kl_coeff']:.3g} | {wall:.0f} |")
        print(rows[-1], flush=True)
    text = ("# Training ablations\n\n`python benchmarks/investigations/training_ablations.py` (seed 0; preset shipped "
            "unless the row changes it)\n\n" + "\n".join(rows) + "\n")
    Path(a.out).write_text(text)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
