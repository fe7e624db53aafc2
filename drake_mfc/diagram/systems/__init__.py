"""Drake LeafSystems over the swarm core (one per file), composed by
:func:`drake_mfc.diagram.builder.build_diagram`."""
from .controller import OpenLoopController, PolicyController
from .potential_field import PotentialFieldAvoidance
from .reward_meter import RewardMeter
from .swarm_plant import SwarmPlant
from .task_source import TaskSource

__all__ = ["SwarmPlant", "PolicyController", "OpenLoopController", "PotentialFieldAvoidance",
           "TaskSource", "RewardMeter"]
