import pytest
import torch

from drake_mfc.scenario import Scenario

torch.set_default_dtype(torch.float64)


@pytest.fixture
def small():
    """A factory of small scenarios for fast tests."""
    def make(task="aggregation", agents=20, steps=5, **kw):
        return Scenario(task=task, agents=agents, steps=steps, name=task, **kw)
    return make
