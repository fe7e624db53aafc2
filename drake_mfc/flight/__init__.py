"""Flight: the third shell over the core (docs/architecture.md, "Flight"). It calls
the Drake diagram and never re-implements the swarm model; only :mod:`.lab`
imports cflib.

=================  ==============================================================
``config``         the arena (``flight/arena.yaml``) and the fleet (Crazyswarm2's
                   ``crazyflies.yaml``): what planning, the lab and the twin share
``timeline``       take-off, hover, trajectory, hover, land: the one timeline the
                   closed-loop check, the watcher and the Crazyswarm2 script keep
``planning/``      offline: ``plan`` (diagram -> arena -> fitted pieces -> checks),
                   ``poly`` (Poly4D pieces), ``compressed`` (the firmware's
                   compressed format), ``closedloop`` (the quadrotor-model check)
``formats/``       files: ``planfile`` (the plan and flown-log MCAP),
                   ``crazyswarm2`` (Crazyswarm2's CSV and launch files)
``lab/``           live: ``radio`` (the seam: a drone link, broadcasts, a
                   backend and its clock), ``link`` (the cflib backend: connect,
                   TOC cache, broadcasts), ``setup``, ``preflight``, ``upload``
                   (all-or-nothing), ``fly`` (arm, take off, start, watch, land)
``twin/``          ``emulator``: the firmware's twin on loopback UDP, for tests
                   and ``--emulate``
=================  ==============================================================

The modules lived flat in this package until 0.1; their old paths
(``drake_mfc.flight.planfile``, ...) still import, with a DeprecationWarning.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

from .config import Arena, Fleet, Robot
from .planning.plan import Check, Plan, make_plan
from .planning.poly import PiecewisePoly, fit_piecewise

__all__ = ["Arena", "Fleet", "Robot", "Check", "Plan", "make_plan", "PiecewisePoly", "fit_piecewise"]

#: old flat module -> where it lives now (``drake_mfc.flight.<old>`` still imports, deprecated)
MOVED = {"plan": "planning.plan", "poly": "planning.poly", "compressed": "planning.compressed",
         "closedloop": "planning.closedloop", "planfile": "formats.planfile", "crazyswarm2": "formats.crazyswarm2",
         "link": "lab.link", "setup": "lab.setup", "preflight": "lab.preflight", "upload": "lab.upload",
         "fly": "lab.phases", "emulator": "twin.emulator"}


class _MovedModule(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import drake_mfc.flight.planfile`` gives the module now at
    ``drake_mfc.flight.formats.planfile`` itself (one module object, so a patch on
    either name reaches both) and warns that the path is deprecated."""

    def __init__(self):
        self._own_spec: dict = {}

    def find_spec(self, fullname, path=None, target=None):
        head, _, tail = fullname.rpartition(".")
        if head != __name__ or tail not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = f"{__name__}.{MOVED[spec.name.rpartition('.')[2]]}"
        warnings.warn(f"{spec.name} moved to {new}; the old path will be removed", DeprecationWarning, stacklevel=2)
        module = importlib.import_module(new)
        self._own_spec[spec.name] = module.__spec__
        return module

    def exec_module(self, module):
        # the import system has just given the module the alias's spec; it keeps its own
        module.__spec__ = self._own_spec.pop(module.__spec__.name)


if not any(isinstance(f, _MovedModule) for f in sys.meta_path):
    sys.meta_path.append(_MovedModule())
