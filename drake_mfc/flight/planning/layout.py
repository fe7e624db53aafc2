"""A fleet laid out for the swarm: take-off spots, radios, and the arena that holds them.

``drake-mfc fleet`` (``drake_mfc/cli/fleet.py``) is the shell; this module
is the rules:

- **spots** (:func:`grid_spots`): a grid centred on the arena's origin, on the
  floor, ``ceil(sqrt(N))`` columns, at a spacing the separation budget admits
  (:func:`budget_spacing`: the separation radius, plus twice the closed-loop
  check's largest allowed tracking error, plus what a late start moves a drone,
  ``flight.max_start_spread`` x ``v_max``: 0.5 m on the shipped arena, the
  default fleet's spacing);
- **radios** (:func:`radio_uris`): drones in contiguous, balanced blocks, one
  Crazyradio (dongle) per block, each on its own channel (10 apart from 80:
  80, 90, 100, 110, 120, then 70, 60, ... down), at most ``per_radio`` drones
  a radio (15 by default: Crazyswarm flew 49 on 3), every address unique across
  the fleet (``E7E7E7E7`` + the drone's number, Crazyswarm2's convention);
  emulated fleets get ``udp://127.0.0.R:PORT``, one loopback host per radio
  (the emulator's radio, :func:`.lab.radio.radio_of`);
- **the arena** (:func:`scaled_arena`): where the grid does not fit the swarm's
  box as the arena maps it, the box is mapped onto a larger floor (metres per
  unit and the bounds scaled by one factor, seconds per unit too, so speeds
  stay what the arena allows), refused where that floor is larger than the
  room the lab gives (``--floor``);
- **checks** (:func:`check_fleet`): duplicate addresses, radios over the
  limit, two dongles on one channel, two motion-capture drones of a radio
  whose addresses end in the same byte (the firmware's packed-pose id),
  spots closer than the separation or outside the arena's bounds and the
  swarm's box; each problem named.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from urllib.parse import urlparse

import numpy as np

from ...core.errors import ConfigError

#: drones a Crazyradio serves by default (Crazyswarm: 49 Crazyflies on 3 radios)
PER_RADIO = 15
#: at most this many (the CLI's bound: beyond it a radio's packet rate leaves nothing for the watch)
PER_RADIO_MAX = 50
#: the channels radios get, in order (2-Mbit/s links use 2 MHz: 10 apart leaves room)
CHANNELS = (80, 90, 100, 110, 120, 70, 60, 50, 40, 30, 20, 10, 0)
DATA_RATE = "2M"
ADDRESS_BASE = 0xE7E7E7E700
#: the swarm's box in swarm units (the shipped scenarios' space: -2 .. 2)
SWARM_BOX = ((-2.0, -2.0), (2.0, 2.0))
#: metres kept between the outermost spots and the edge of the swarm's box as flown
EDGE_MARGIN = 0.25


def budget_spacing(arena) -> float:
    """The grid spacing (m) the separation budget admits for drones that stand
    still: the horizontal radius + 2 x ``closed_loop.max_tracking_error`` +
    ``flight.max_start_spread`` x ``v_max``, rounded up to the centimetre."""
    need = (arena.separation.horizontal + 2 * arena.closed_loop.max_tracking_error
            + arena.flight.max_start_spread * arena.v_max)
    return math.ceil(round(need * 100, 6)) / 100


def grid_shape(n: int) -> tuple[int, int]:
    cols = math.ceil(math.sqrt(n))
    return math.ceil(n / cols), cols


def grid_spots(n: int, spacing: float, arena, z: float | None = None) -> np.ndarray:
    """``[n, 3]`` take-off spots: rows of ``ceil(sqrt(n))``, ``spacing`` apart,
    centred on the arena's origin, on the floor (the bounds' low z)."""
    if n < 1:
        raise ConfigError("drones", n, "a count >= 1")
    rows, cols = grid_shape(n)
    z = arena.bounds.low[2] if z is None else z
    out = np.empty((n, 3))
    for k in range(n):
        r, c = divmod(k, cols)
        out[k] = (arena.origin[0] + (c - (cols - 1) / 2) * spacing,
                  arena.origin[1] + (r - (rows - 1) / 2) * spacing, z)
    return np.round(out, 4)


def radio_blocks(n: int, radios: int, per_radio: int = PER_RADIO) -> list[int]:
    """The radio (0-based) of each of ``n`` drones: contiguous blocks, sizes within one."""
    if radios < 1:
        raise ConfigError("radios", radios, "a count >= 1")
    if radios > len(CHANNELS):
        raise ConfigError("radios", radios, f"at most {len(CHANNELS)} (one channel each: {list(CHANNELS)})")
    if not 1 <= per_radio <= PER_RADIO_MAX:
        raise ConfigError("per_radio", per_radio, f"a count in [1, {PER_RADIO_MAX}]")
    if n > radios * per_radio:
        need = math.ceil(n / per_radio)
        raise ConfigError("radios", radios, f"at least {need} for {n} drones at {per_radio} a radio "
                                             f"(--per-radio raises the limit, up to {PER_RADIO_MAX})")
    base, extra = divmod(n, radios)
    out = []
    for r in range(radios):
        out += [r] * (base + (1 if r < extra else 0))
    return out


def radio_uris(n: int, radios: int, per_radio: int = PER_RADIO, channels: tuple[int, ...] | None = None,
               emulated: bool = False, base_port: int = 19850) -> list[str]:
    """Each drone's cflib URI: ``radio://R/CH/2M/ADDRESS`` (dongle R on its own
    channel) or, ``emulated``, ``udp://127.0.0.(R+1):PORT`` (one loopback host a
    radio, consecutive ports from ``base_port``)."""
    chans = tuple(CHANNELS if channels is None else channels)
    if len(set(chans)) != len(chans) or any(not 0 <= c <= 125 for c in chans):
        raise ConfigError("channels", list(chans), "distinct channels in [0, 125]")
    if len(chans) < radios:
        raise ConfigError("channels", list(chans), f"one for each of the {radios} radios")
    block = radio_blocks(n, radios, per_radio)
    if emulated:
        if not 1024 <= base_port <= 65535 - n:
            raise ConfigError("base_port", base_port, f"a UDP port in [1024, {65535 - n}]")
        return [f"udp://127.0.0.{r + 1}:{base_port + i}" for i, r in enumerate(block)]
    return [f"radio://{r}/{chans[r]}/{DATA_RATE}/{ADDRESS_BASE + i + 1:010X}" for i, r in enumerate(block)]


def swarm_box_metres(arena) -> tuple[np.ndarray, np.ndarray]:
    """The swarm's box as the arena flies it (m, x y)."""
    lo, hi = np.array(SWARM_BOX[0]), np.array(SWARM_BOX[1])
    o = np.asarray(arena.origin, dtype=float)
    return o + arena.metres_per_unit * lo, o + arena.metres_per_unit * hi


def scale_needed(arena, spots: np.ndarray) -> float:
    """The factor (>= 1) the arena's map must grow by so that ``spots`` stand
    inside the swarm's box, ``EDGE_MARGIN`` from its edge."""
    lo, hi = swarm_box_metres(arena)
    o = np.asarray(arena.origin, dtype=float)
    reach = np.abs(spots[:, :2] - o).max(axis=0) + EDGE_MARGIN            # m from the origin, x y
    half = (hi - lo) / 2
    return float(max(1.0, *(reach / half)))


def scaled_arena(arena, spots: np.ndarray, floor: tuple[float, float] | None = None):
    """``(arena, factor)``: the arena whose swarm box holds ``spots`` (unchanged,
    factor 1, where it already does): metres per unit, the bounds' x and y and
    seconds per unit times the factor, so speeds and accelerations stay within
    the same limits. ``floor`` (m, x y): the room the lab has, centred on the
    origin; a fleet whose bounds would not fit it is refused."""
    f = scale_needed(arena, spots)
    f = math.ceil(f * 100) / 100 if f > 1 else 1.0
    low, high = np.array(arena.bounds.low, dtype=float), np.array(arena.bounds.high, dtype=float)
    o = np.asarray(arena.origin, dtype=float)
    low[:2], high[:2] = o + (low[:2] - o) * f, o + (high[:2] - o) * f
    if floor is not None:
        fx, fy = floor
        if fx <= 0 or fy <= 0:
            raise ConfigError("floor", list(floor), "two lengths > 0 (m, x y)")
        size = high[:2] - low[:2]
        if size[0] > fx + 1e-9 or size[1] > fy + 1e-9:
            n = len(spots)
            raise ConfigError("floor", list(floor),
                              f"at least {size[0]:.2f} x {size[1]:.2f} m: {n} drones at their spacing need the swarm's "
                              f"box mapped {f:g}x larger (bounds {np.round(low[:2], 2).tolist()} .. "
                              f"{np.round(high[:2], 2).tolist()}); fly fewer drones, a smaller spacing "
                              "(down to the separation budget's) or a larger room")
    if f == 1.0:
        return arena, 1.0
    return arena.merged({"metres_per_unit": arena.metres_per_unit * f, "seconds_per_unit": arena.seconds_per_unit * f,
                         "bounds": {"low": low.round(3).tolist(), "high": high.round(3).tolist()}}), f


@dataclass(frozen=True)
class Layout:
    """What ``drake-mfc fleet`` writes: names, URIs, spots, types, and the arena."""

    names: list[str]
    uris: list[str]
    spots: np.ndarray
    types: list[str]
    spacing: float
    arena: object
    factor: float


def layout(n: int, arena, *, radios: int = 1, per_radio: int = PER_RADIO, spacing: float | None = None,
           channels: tuple[int, ...] | None = None, emulated: bool = False, base_port: int = 19850,
           robot_type: str = "cf21", floor: tuple[float, float] | None = None) -> Layout:
    """``n`` drones on ``radios`` radios on a grid of ``spacing`` (default: the
    budget's, :func:`budget_spacing`) and the arena that holds them."""
    least = budget_spacing(arena)
    spacing = least if spacing is None else float(spacing)
    if not spacing >= arena.separation.horizontal:
        raise ConfigError("spacing", spacing, f"metres >= the separation radius {arena.separation.horizontal:g} "
                                              f"(the budget's spacing is {least:g})")
    uris = radio_uris(n, radios, per_radio, channels, emulated, base_port)
    spots = grid_spots(n, spacing, arena)
    a, f = scaled_arena(arena, spots, floor)
    width = max(3, len(str(n)))
    names = [f"cf{i + 1:0{width - 1 if n < 100 else width}d}" for i in range(n)]
    return Layout(names, uris, spots, [robot_type] * n, spacing, a, f)


def address(uri: str) -> str | None:
    """A radio URI's address (upper-case hex), or None for other links."""
    u = urlparse(uri)
    if u.scheme != "radio":
        return None
    parts = (u.netloc + u.path).strip("/").split("/")
    return parts[3].upper() if len(parts) > 3 else "E7E7E7E7E7"       # cflib's default address


def check_fleet(fleet, arena, per_radio: int = PER_RADIO) -> list[str]:
    """Every problem of a fleet's layout, one line each (empty: none)."""
    from ..lab.radio import radio_of, shared_radio_ids

    out = []
    names, uris = fleet.names, [r.uri for r in fleet.robots]
    seen: dict[str, str] = {}
    for n, u in zip(names, uris):
        a = address(u)
        if a is None:
            continue
        if a in seen:
            out.append(f"{n}: address {a} is {seen[a]}'s too ({u}): every Crazyflie needs its own address")
        else:
            seen[a] = n
    groups: dict[tuple, list[str]] = {}
    for n, u in zip(names, uris):
        groups.setdefault(radio_of(u), []).append(n)
    for key, members in groups.items():
        if len(members) > per_radio:
            where = "/".join(str(k) for k in key[1:] if k)
            out.append(f"radio {where}: {len(members)} drones ({members[0]} .. {members[-1]}), over the "
                       f"{per_radio} a radio allows (more radios, or --per-radio)")
    tracked = [n for n in names if fleet.uses_mocap(n)]
    for key, clashes in shared_radio_ids(fleet, tracked).items():
        if key[0] != "radio":
            continue
        for i, ns in clashes:
            out.append(f"{', '.join(ns)}: addresses ending in the same byte 0x{i:02X} on radio "
                       f"{'/'.join(str(k) for k in key[1:] if k)}: the firmware takes packed motion capture by "
                       "that byte, so each would fly on the other's pose (give each its own last byte)")
    channel: dict[tuple, set] = {}
    for key in groups:
        if key[0] == "radio":
            channel.setdefault((key[2], key[3]), set()).add(key[1])
    for (ch, rate), dongles in sorted(channel.items()):
        if len(dongles) > 1:
            out.append(f"channel {ch} ({rate}): dongles {', '.join(sorted(dongles))} share it and would talk over "
                       "each other: one channel a radio")
    P = fleet.initial_positions
    lo, hi = np.array(arena.bounds.low), np.array(arena.bounds.high)
    blo, bhi = swarm_box_metres(arena)
    for n, p in zip(names, P):
        if np.any(p < lo) or np.any(p > hi):
            out.append(f"{n}: initial_position {p.round(3).tolist()} is outside the arena's bounds "
                       f"{lo.tolist()} .. {hi.tolist()}")
        elif np.any(p[:2] < blo) or np.any(p[:2] > bhi):
            out.append(f"{n}: initial_position {p.round(3).tolist()} is outside the swarm's box as the arena maps "
                       f"it ({blo.round(3).tolist()} .. {bhi.round(3).tolist()} m): scale the arena "
                       "(drake-mfc fleet --arena-out)")
    if len(P) > 1:
        d = arena.ellipsoid_distance(P[:, None, :] - P[None, :, :])
        iu, ju = np.triu_indices(len(P), 1)
        close = d[iu, ju] < arena.separation.horizontal
        for i, j in zip(iu[close], ju[close]):
            out.append(f"{names[i]}-{names[j]}: standing {np.linalg.norm(P[i] - P[j]):.3f} m apart, inside the "
                       f"separation ellipsoid (radii {arena.separation.horizontal:g} m horizontal, "
                       f"{arena.separation.vertical:g} m vertical)")
    return out


def fleet_document(lay: Layout, template: dict | None = None) -> dict:
    """The crazyflies.yaml of a layout: the template's ``robot_types``, ``all``
    and any other top-level section kept (Crazyswarm2 reads them), its first
    robot's type for every drone unless the template has none."""
    doc = {k: v for k, v in (template or {}).items() if k != "robots"}
    kind = lay.types[0]
    if template and isinstance(template.get("robots"), dict) and template["robots"]:
        first = next(iter(template["robots"].values()))
        if isinstance(first, dict) and first.get("type"):
            kind = str(first["type"])
    robots = {n: {"enabled": True, "uri": u, "initial_position": [float(x) for x in p], "type": kind}
              for n, u, p in zip(lay.names, lay.uris, lay.spots)}
    return {"robots": robots, **doc}


__all__ = ["Layout", "layout", "check_fleet", "fleet_document", "budget_spacing", "grid_spots", "radio_uris",
           "radio_blocks", "scaled_arena", "scale_needed", "PER_RADIO", "CHANNELS"]
