"""Atomic file output: write to a temporary file beside the target, then rename,
so a crash or a bad input never leaves half a file behind."""
from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..core.errors import ConfigError


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[Any]:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())           # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_json(path: str | Path, data: Any) -> None:
    """JSON with non-finite numbers written as null."""
    with atomic_open(path, "w") as f:
        json.dump(_jsonable(data), f, indent=2, allow_nan=False)
        f.write("\n")


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def write_figure(path: str | Path, fig) -> None:
    path = Path(path)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110, bbox_inches="tight")


#: the kinds of file the package ships a default of: a relative path that does not exist here
#: (``flight/arena.yaml``) is the shipped copy, a scenario may be named (``formation``)
SHIPPED_KINDS = ("scenario", "fleet", "arena", "fleet template")


def load_yaml(path: str | Path, what: str) -> Any:
    """A YAML file's data; a missing or unparsable file raises :class:`ConfigError`
    naming ``what`` (scenario, sweep, fleet, arena) and the path. For the kinds in
    :data:`SHIPPED_KINDS`, a path that does not exist is looked up among the shipped
    files (:func:`drake_mfc.common.shipped.find_file`)."""
    import yaml

    from .shipped import find_file, shipped_scenarios

    p = find_file(path, scenario=what == "scenario") if what in SHIPPED_KINDS else Path(path)
    if not p.is_file():
        if what == "scenario":
            raise ConfigError(what, str(p), "the path of an existing scenario YAML file or a shipped scenario's name ("
                              + ", ".join(shipped_scenarios()) + ")")
        raise ConfigError(what, str(p), f"the path of an existing {what} YAML file")
    try:
        return yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(what, str(p), f"valid YAML ({e})") from None


def write_csv(path: str | Path, header: list[str], rows) -> None:
    """A CSV file with a header row, written atomically."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    with atomic_open(path, "w") as f:
        f.write(buf.getvalue())
