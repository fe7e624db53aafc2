import numpy as np
import pytest
import torch

from drake_mfc.core.errors import ConfigError
from drake_mfc.core.rules import DecisionRules, draw_moves
from drake_mfc.core.space import Space, project_disk

SP = Space()


def test_histogram_matches_numpy_histogram2d_order():
    x = SP.uniform(torch.rand(1, 500, 2))
    h = SP.histogram(x)[0].numpy()
    ref, _, _ = np.histogram2d(x[0, :, 0].numpy(), x[0, :, 1].numpy(), bins=6, range=[[-2, 2], [-2, 2]])
    assert np.allclose(h, ref.ravel() / 500)
    assert h.sum() == pytest.approx(1.0)


def test_histogram_edges_and_outside_points():
    x = torch.tensor([[[2.0, 2.0], [-2.0, -2.0], [5.0, -9.0], [2.0, -2.0], [-2 + 4 / 6, 0.0]]])
    b = SP.bin_index(x)[0].tolist()
    assert b[0] == 35          # upper corner belongs to the last bin
    assert b[1] == 0
    assert b[2] == 5 * 6 + 0   # clipped to (2, -2)
    assert b[3] == 30
    assert b[4] == 1 * 6 + 3   # on an inner edge: the upper bin
    assert SP.histogram(x)[0].sum() == pytest.approx(1.0)


def test_bin_centres_lie_in_their_bins():
    c = SP.bin_centers()
    assert torch.equal(SP.bin_index(c[None])[0], torch.arange(36))


def test_disk_projection():
    u = torch.tensor([[0.3, 0.4], [0.1, 0.0], [0.0, 0.0], [-3.0, 0.0]])
    p = project_disk(u, 0.2)
    assert torch.allclose(p[0], torch.tensor([0.12, 0.16]))
    assert torch.equal(p[1], u[1]) and torch.equal(p[2], u[2])
    assert torch.allclose(p[3], torch.tensor([-0.2, 0.0]))


def test_raw_rule_mapping_and_clip():
    raw = torch.zeros(1, 144)
    raw[0, 0:4] = torch.tensor([1.0, -0.5, -1.0, 3.0])   # bin 0: clipped to 1
    r = DecisionRules.from_raw(raw, SP)
    assert torch.allclose(r.means[0, 0], torch.tensor([0.2, -0.1]))
    assert torch.allclose(r.variances[0, 0], torch.tensor([1e-6, 0.25]))
    assert torch.allclose(r.variances[0, 1], torch.tensor([0.125, 0.125]))
    assert torch.allclose(r.to_raw(SP)[0, 4:8], torch.zeros(4))
    with pytest.raises(ValueError):
        DecisionRules.from_raw(torch.zeros(1, 143), SP)


def test_moves_follow_the_rule_of_each_bin():
    means = torch.zeros(1, 36, 2)
    means[0, 35] = torch.tensor([0.05, -0.05])
    rules = DecisionRules(means, torch.zeros(1, 36, 2))
    x = torch.tensor([[[1.9, 1.9], [-1.9, -1.9]]])
    u = draw_moves(rules, x, torch.tensor([0]), 0, SP)
    assert torch.allclose(u[0, 0], torch.tensor([0.05, -0.05])) and torch.equal(u[0, 1], torch.zeros(2))
    big = DecisionRules(torch.zeros(1, 36, 2), torch.full((1, 36, 2), 0.25))
    u = draw_moves(big, SP.uniform(torch.rand(1, 2000, 2)), torch.tensor([1]), 0, SP)
    assert float(torch.linalg.vector_norm(u, dim=-1).max()) <= 0.2 + 1e-12


@pytest.mark.parametrize("kw", [dict(low=(0, 0), high=(0, 1)), dict(u_max=0), dict(bins=0),
                                dict(low=(0,), high=(1,)), dict(low=("a", 0))])
def test_bad_space(kw):
    with pytest.raises(ConfigError):
        Space(**kw)


def test_bin_kernel_matches_torch_reference_and_numpy():
    g = torch.Generator().manual_seed(3)
    x = torch.rand((4, 400, 2), generator=g) * 5 - 2.5          # some outside X
    e = torch.tensor(SP.edges(0))
    x[0, :7, 0] = e                                             # exactly on every edge
    x[1, :7, 1] = e
    bins, hist = SP.bins_and_histogram(x)
    assert torch.equal(bins, SP.bin_index_reference(x))
    for b in range(4):
        c = SP.clip(x[b]).numpy()
        ref, _, _ = np.histogram2d(c[:, 0], c[:, 1], bins=[SP.edges(0), SP.edges(1)])
        assert np.allclose(hist[b].numpy(), ref.ravel() / 400)


def test_move_kernel_matches_torch_reference():
    from drake_mfc.core import rng
    from drake_mfc.core.rules import draw_moves_reference
    g = torch.Generator().manual_seed(4)
    raw = torch.rand((3, 144), generator=g) * 2.4 - 1.2
    rules = DecisionRules.from_raw(raw, SP)
    x = SP.uniform(torch.rand((3, 500, 2), generator=g))
    seeds = rng.as_seeds([0, 5, 9])
    fast = draw_moves(rules, x, seeds, 7, SP)
    ref = draw_moves_reference(rules, SP.bin_index(x), seeds, 7, SP)
    assert torch.allclose(fast, ref, rtol=0, atol=1e-14)
    shared = DecisionRules(rules.means[:1], rules.variances[:1])        # batch-1 rules are broadcast
    ref1 = draw_moves_reference(shared, SP.bin_index(x), seeds, 7, SP)
    assert torch.allclose(draw_moves(shared, x, seeds, 7, SP), ref1, rtol=0, atol=1e-14)


def test_move_kernel_clip_kernel_match_torch():
    from drake_mfc.core import dynamics
    x = SP.uniform(torch.rand((3, 100, 2)))
    u = (torch.rand((3, 100, 2)) - 0.5) * 2          # some moves leave X
    assert torch.equal(dynamics.targets(x, u, torch.tensor([0, 1, 2]), 0, SP), SP.clip(x + u))
