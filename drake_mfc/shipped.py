"""Where policy names point: a file path, or a shipped policy ``policies/<task>``
inside the package (paths only; below everything that loads or runs a policy)."""
from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def policy_path(policy: str) -> Path | None:
    """The file a policy name refers to: an existing path, or a shipped policy
    named ``policies/<task>`` (or a file under it) inside the package."""
    p = Path(policy)
    if p.exists():
        return p
    if p.parts and p.parts[0] == "policies":
        q = PACKAGE_DIR / p
        if q.is_dir():
            q = q / "policy.safetensors"
        if q.exists():
            return q
    return None


def shipped_policies() -> list[str]:
    d = PACKAGE_DIR / "policies"
    return sorted(f"policies/{q.name}" for q in d.iterdir() if (q / "policy.safetensors").is_file()) if d.is_dir() else []
