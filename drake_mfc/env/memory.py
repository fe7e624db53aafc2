"""Whether a swarm fits in memory, checked before it is built (evaluation,
the mean-field limit, training, the CLI)."""
from __future__ import annotations

from ..core.errors import ConfigError


#: bytes a swarm needs per agent while it is stepped (positions, targets, moves,
#: velocities, bins, draws and the kernels' scratch), measured as about 10 float64
#: vectors of D numbers plus index arrays; with avoidance the substep arrays double it
BYTES_PER_AGENT_DIM = 8 * 16


def memory_estimate(agents: int, batch: int, dim: int = 2, avoidance: bool = False) -> int:
    return int(agents) * int(batch) * dim * BYTES_PER_AGENT_DIM * (2 if avoidance else 1)


def available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import os
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(agents: int, batch: int, dim: int = 2, avoidance: bool = False, what: str = "swarm") -> None:
    """Refuse up front a swarm that would not fit in memory, with the estimate."""
    need = memory_estimate(agents, batch, dim, avoidance)
    have = available_memory()
    if have is not None and need > 0.8 * have:
        raise ConfigError("agents", agents, f"a {what} that fits in memory: {agents:,} agents x {batch} swarm(s) "
                          f"need about {need / 2**30:.1f} GiB, {have / 2**30:.1f} GiB are available; use fewer "
                          "agents or a smaller batch")
