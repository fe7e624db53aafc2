"""Names of the curve runs that scripts/train_curves.sh writes, read by
learning_curves.py and policy_scores.py: ``mfc``, ``marl_N<n>`` (the 200k-step
MARL sweep) and ``marl_N<n>_steps<S>`` (a longer MARL run, e.g. the MFC budget)."""
from __future__ import annotations

import re

RUN = r"mfc|marl_N(\d+)(?:_steps(\d+))?"


def parse_run(name: str) -> tuple[int, int] | None:
    """(N, steps) of a MARL run name, (0, 0) for ``mfc`` (sorts first), None for
    anything else; steps is 0 for the short sweep."""
    m = re.fullmatch(RUN, name)
    if not m:
        return None
    return (0, 0) if name == "mfc" else (int(m.group(1)), int(m.group(2) or 0))


def run_label(name: str) -> str:
    n, steps = parse_run(name)
    if name == "mfc":
        return "MFC (PPO, N = 300)"
    return f"MARL N = {n}" + (f" ({steps / 1e6:g}M steps)" if steps else "")
