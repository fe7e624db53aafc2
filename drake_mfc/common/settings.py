"""Settings defined once: a dataclass field carries its default, the kind of value
it takes (the check, the words of the error, the command line's parser), its help
and its command-line option; one generic round trip turns a dataclass with
nested sections into the YAML mapping and back.

    @dataclass(frozen=True)
    class ClosedLoop:
        rate: float = setting(100.0, number(lambda v: 50 <= v <= 1000, "Hz in [50, 1000]"))

    @dataclass(frozen=True)
    class Arena:
        closed_loop: ClosedLoop = section(ClosedLoop)
        def __post_init__(self):
            validate(self)        # every field, named by its path: "closed_loop.rate"

A new setting is one field; its check, its error, its key in the file (and for
PPO its ``--option`` and help) follow from it. The ``argparse`` types the
command line uses for plain numbers live here too, so a bound is written once.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable

from ..core.errors import ConfigError


# -- argparse types ------------------------------------------------------------
def int_at_least(low: int):
    """argparse type: an integer >= low."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{v} is not allowed; give an integer >= {low}")
        return v
    return parse


positive_int, nonneg_int = int_at_least(1), int_at_least(0)


def nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a finite number >= 0")
    return v


def positive_float(text: str) -> float:
    v = nonneg_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a number > 0")
    return v


def unit_float(text: str) -> float:
    v = nonneg_float(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a number in [0, 1]")
    return v


def parse_bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "yes", "1", "on"):
        return True
    if t in ("false", "no", "0", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r}: give true or false")


# -- kinds of value --------------------------------------------------------------
@dataclass(frozen=True)
class Kind:
    """What a setting accepts: ``check(value) -> bool``, ``allowed`` (the error's
    words) and ``parse`` (the argparse type of its command-line option)."""

    check: Callable[[Any], bool]
    allowed: str
    parse: Callable[[str], Any] = str
    #: a list of this many numbers (each element's error is named ``key[i]``)
    length: int | None = None


def _is_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def _is_int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, int)


def number(ok: Callable[[float], bool] = lambda v: True, allowed: str = "a finite number",
           parse: Callable[[str], Any] = float) -> Kind:
    """A finite int or float (not a bool) with ``ok(value)``."""
    return Kind(lambda v: _is_number(v) and ok(v), allowed, parse)


def integer(low: int, allowed: str | None = None) -> Kind:
    return Kind(lambda v: _is_int(v) and v >= low, allowed or f"an integer >= {low}", int_at_least(low))


def choice(options: tuple[str, ...], allowed: str | None = None) -> Kind:
    return Kind(lambda v: v in options, allowed or ", ".join(options))


def optional(kind: Kind, allowed: str) -> Kind:
    """``kind`` or None (YAML null)."""
    return Kind(lambda v: v is None or kind.check(v), allowed, kind.parse)


BOOL = Kind(lambda v: isinstance(v, bool), "true or false", parse_bool)
POSITIVE = number(lambda v: v > 0, "a finite number > 0", positive_float)
NONNEG = number(lambda v: v >= 0, "a finite number >= 0", nonneg_float)
UNIT = number(lambda v: 0 <= v <= 1, "a number in [0, 1]", unit_float)


def vector(n: int) -> Kind:
    """A list of n finite numbers (stored as a tuple)."""
    return Kind(lambda v: isinstance(v, (list, tuple)) and len(v) == n and all(_is_number(x) for x in v),
                f"a list of {n} numbers", length=n)


# -- fields ------------------------------------------------------------------------
def setting(default, kind: Kind | None = None, *, help: str = "", option: str | None = None,
            parse: Callable[[str], Any] | None = None):
    """A dataclass field that knows how to check itself; ``option`` and ``help``
    make it a command-line option (``parse``: its argparse type, default the
    kind's)."""
    return field(default=default, metadata={"kind": kind, "help": help, "option": option,
                                            "parse": parse or (kind.parse if kind else str)})


def section(cls):
    """A nested section (its own dataclass), a mapping in the file."""
    return field(default_factory=cls, metadata={"section": cls})


def _fields(obj_or_cls):
    return [f for f in dataclasses.fields(obj_or_cls) if f.init and f.name != "source"]


def validate(obj, prefix: str = "") -> None:
    """Check every setting of ``obj`` and of its sections, in field order; the
    first bad one raises :class:`ConfigError` naming its path (``closed_loop.rate``)."""
    for f in _fields(obj):
        v = getattr(obj, f.name)
        if "section" in f.metadata:
            validate(v, f"{prefix}{f.name}.")
            continue
        kind = f.metadata.get("kind")
        if kind is None:
            continue
        if kind.length is not None and isinstance(v, (list, tuple)) and len(v) == kind.length:
            for i, x in enumerate(v):
                if not _is_number(x):
                    raise ConfigError(f"{prefix}{f.name}[{i}]", x, "a finite number")
        if not kind.check(v):
            raise ConfigError(f"{prefix}{f.name}", v, kind.allowed)
        if kind.length is not None:
            object.__setattr__(obj, f.name, tuple(float(x) for x in v))     # frozen dataclasses too


def to_dict(obj) -> dict:
    """The file's mapping: sections as nested mappings, tuples as lists."""
    out = {}
    for f in _fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = to_dict(v) if "section" in f.metadata else list(v) if isinstance(v, tuple) else v
    return out


def from_dict(cls, data: Any, prefix: str = "", top_allowed: str = "one of the keys ", **extra):
    """``cls`` from a file's mapping: unknown keys refused (naming the keys there
    are), sections built from nested mappings; every value is then checked by
    ``cls`` itself."""
    fs = {f.name: f for f in _fields(cls)}
    if prefix:
        if not isinstance(data, dict) or set(data) - set(fs):
            raise ConfigError(prefix.rstrip("."), data, "a mapping with the keys " + ", ".join(fs))
    else:
        unknown = sorted(set(data) - set(fs))
        if unknown:
            raise ConfigError(unknown[0], data[unknown[0]], top_allowed + ", ".join(sorted(fs)))
    kw = {}
    for name, v in data.items():
        f = fs[name]
        if "section" in f.metadata:
            if v is not None:
                kw[name] = from_dict(f.metadata["section"], v, f"{prefix}{name}.")
        else:
            kw[name] = v
    return cls(**kw, **extra)


def merged(obj, changes: dict, **extra):
    """A copy of ``obj`` with ``changes`` (a nested mapping, as in the file) applied and checked."""
    def merge(a: dict, b: dict) -> dict:
        return {**a, **{k: merge(a[k], v) if isinstance(v, dict) and isinstance(a.get(k), dict) else v
                        for k, v in b.items()}}
    return from_dict(type(obj), merge(to_dict(obj), changes), **extra)


def options(cls) -> list[tuple[str, dataclasses.Field]]:
    """``(--option, field)`` for every field of ``cls`` that has one, in field order."""
    return [(f.metadata["option"], f) for f in dataclasses.fields(cls) if f.metadata.get("option")]
