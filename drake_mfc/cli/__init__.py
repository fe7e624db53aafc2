"""The ``drake-mfc`` command line: one module per command.

    drake-mfc evaluate diagrams/formation.yaml --policy oracle --episodes 100 --out runs/formation

Each command is a module of this package with ``register(sub)`` (its argparse
subparser, ``func=run``) and ``run(args) -> int``, a thin shell over the
library's functions; adding a command means adding a module and naming it in
:data:`COMMANDS`. Modules import only the standard library at the top, so
``--help`` starts at once; what a command needs is imported when it runs.
Library errors become one line on stderr and exit code 2, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from ..core.errors import DrakeMfcError

#: the commands in the order ``drake-mfc --help`` lists them (each a module here)
COMMANDS = ("evaluate", "simulate", "graph", "info", "plan", "check", "export", "sweep", "reproduce", "fleet",
            "upload", "fly", "emulate", "train", "calibrate")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    p = argparse.ArgumentParser(
        prog="drake-mfc",
        description="Learned mean-field control of robot swarms: train policies, evaluate them on the "
                    "batched environment, simulate and draw the Drake diagram, plan and upload Crazyflie "
                    "flights.")
    p.add_argument("--version", action="version", version=f"drake-mfc {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except DrakeMfcError as e:
        print(f"drake-mfc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drake-mfc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader of our output went away (drake-mfc info --json | head): not an error of ours;
        # point stdout at devnull so the interpreter's final flush does not fail again
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
