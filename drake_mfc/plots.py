"""Pictures of a rollout (matplotlib, no display needed)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .space import Space  # noqa: E402

SNAPSHOT_EPOCHS = (0, 5, 10, 50)


def snapshot_epochs(horizon: int, wanted=SNAPSHOT_EPOCHS) -> list[int]:
    ts = [t for t in wanted if t <= horizon]
    return ts if len(ts) == len(wanted) else sorted({int(round(f * horizon)) for f in (0, 0.1, 0.25, 1.0)})


def snapshots(rollout: dict[str, np.ndarray], space: Space, title: str = "", epochs=None):
    """Swarm positions at a few epochs (the paper's formation figure), with the
    target samples or the active tasks of that epoch where the task has them."""
    pos = rollout["positions"]
    T = pos.shape[0] - 1
    ts = list(epochs) if epochs is not None else snapshot_epochs(T)
    fig, axes = plt.subplots(1, len(ts), figsize=(3.2 * len(ts), 3.4), squeeze=False)
    for ax, t in zip(axes[0], ts):
        k = min(t, T - 1)
        if "target_samples" in rollout:
            y = rollout["target_samples"][k]
            ax.scatter(y[:, 0], y[:, 1], s=4, c="tab:red", alpha=0.25, label="target samples")
        if "tasks" in rollout:
            tk = rollout["tasks"][k]
            act = tk[:, 3] > 0
            ax.scatter(tk[act, 0], tk[act, 1], s=40 + 30 * tk[act, 2], marker="X", c="tab:orange",
                       edgecolors="k", label="tasks")
        ax.scatter(pos[t][:, 0], pos[t][:, 1], s=6, c="tab:blue", label="agents")
        ax.set_xlim(space.low[0], space.high[0])
        ax.set_ylim(space.low[1], space.high[1])
        ax.set_aspect("equal")
        ax.set_title(f"t = {t}")
        ax.tick_params(labelsize=7)
    axes[0][0].legend(loc="lower left", fontsize=6)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
