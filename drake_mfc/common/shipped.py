"""What the package ships and where a name points: the shipped policies (``policies/<task>``
inside the package), the shipped scenarios (``diagrams/<name>.yaml``) and the lab's files
(``flight/arena.yaml``, ``flight/crazyflies.yaml``). Paths only; below everything that loads
or runs them.

From a checkout (an editable install) the scenarios and lab files are the top-level
``diagrams/`` and ``flight/`` folders; an installed wheel carries copies of them in
``drake_mfc/data/`` (setup.py). A path that exists is always taken as given, so a user's
own files, and a checkout's folders from its root, come first.
"""
from __future__ import annotations

from pathlib import Path

#: the installed package (drake_mfc/), where the shipped policies are
PACKAGE_DIR = Path(__file__).resolve().parents[1]
#: the folders a name may be looked up in, each holding ``diagrams/`` and ``flight/``: the
#: wheel's copies, then the checkout the package runs from
SHIPPED_ROOTS = (PACKAGE_DIR / "data", PACKAGE_DIR.parent)
SCENARIO_DIR = "diagrams"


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


def shipped_file(relative: str | Path) -> Path | None:
    """The shipped copy of ``diagrams/...`` or ``flight/...`` (a path relative to a
    checkout's root), or None."""
    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts or rel.parts[:1] not in (("diagrams",), ("flight",)):
        return None
    for root in SHIPPED_ROOTS:
        if (root / rel).is_file():
            return root / rel
    return None


def shipped_scenarios() -> list[str]:
    """The names of the shipped scenarios (``formation``, ``moving_gaussian_flight``, ...)."""
    for root in SHIPPED_ROOTS:
        d = root / SCENARIO_DIR
        if d.is_dir() and any(d.glob("*.yaml")):
            return sorted(f.stem for f in d.glob("*.yaml"))
    return []


def find_file(path: str | Path, scenario: bool = False) -> Path:
    """Where a file argument points: the path itself where it exists; else, for a path
    relative to a checkout's root (``flight/arena.yaml``, ``diagrams/formation.yaml``), the
    shipped copy; for a scenario also a bare name (``formation``: ``diagrams/formation.yaml``).
    Unchanged where none exists, so the loader's error names what was given."""
    p = Path(path)
    candidates = [p]
    if scenario and len(p.parts) == 1:
        candidates.append(Path(SCENARIO_DIR) / (p.name if p.suffix in (".yaml", ".yml") else f"{p.name}.yaml"))
    for c in candidates:
        found = c if c.exists() else shipped_file(c)
        if found is not None:
            return found
    return p
