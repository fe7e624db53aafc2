"""The Drake diagram's shell: ``builder`` (``build_diagram``, ``simulate``),
``systems/`` (one LeafSystem a file: a new system goes there), ``export``
(a simulated rollout as MCAP and a Meshcat replay).

``from drake_mfc.diagram import build_diagram, simulate`` imports pydrake."""
from .builder import Rollout, SwarmDiagram, build_diagram, simulate  # noqa: F401
