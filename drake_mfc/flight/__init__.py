"""Flight: open-loop plans from the Drake diagram, Crazyflie Poly4D pieces,
checks, MCAP plan files, a loopback Crazyflie emulator and an all-or-nothing
cflib upload (docs/architecture.md, "Flight"). The third shell over the core: it calls the
diagram and never re-implements the swarm model."""
from .config import Arena, Fleet, Robot
from .plan import Check, Plan, make_plan
from .poly import PiecewisePoly, fit_piecewise

__all__ = ["Arena", "Fleet", "Robot", "Check", "Plan", "make_plan", "PiecewisePoly", "fit_piecewise"]
