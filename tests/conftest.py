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


@pytest.fixture(autouse=True, scope="session")
def _score_cache(tmp_path_factory):
    """Training runs score their policies against cached references; keep that
    cache inside the test session rather than in the user's ~/.cache."""
    import os

    old = os.environ.get("DRAKE_MFC_SCORE_CACHE")
    os.environ["DRAKE_MFC_SCORE_CACHE"] = str(tmp_path_factory.mktemp("score_cache"))
    yield
    if old is None:
        os.environ.pop("DRAKE_MFC_SCORE_CACHE", None)
    else:
        os.environ["DRAKE_MFC_SCORE_CACHE"] = old
