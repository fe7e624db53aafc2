"""Plans for a hundred: the pair checks as one compiled pass, every drone fitted in
one solve, no second fit where the first failed only on separation (issue 33, 2)."""
from pathlib import Path

import numpy as np
import pytest

from drake_mfc.core.errors import PlanError
from drake_mfc.flight.config import Arena, Fleet
from drake_mfc.flight.planning.pairs import closest_series
from drake_mfc.flight.planning.plan import closest_pair, make_plan
from drake_mfc.flight.planning.poly import fit_piecewise
from drake_mfc.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
ARENA = Arena.load(ROOT / "flight/arena.yaml")
FLEET = Fleet.load(ROOT / "flight/crazyflies.yaml")
FLIGHT = ROOT / "diagrams/moving_gaussian_flight.yaml"


def test_closest_series_is_the_brute_force_minimum_on_the_ellipsoid():
    rng = np.random.default_rng(3)
    P = rng.uniform(-2, 2, (200, 9, 3))
    P[50, 4] = P[50, 7] + [0.0, 0.0, 0.5]                   # vertically close: the ellipsoid's long axis
    iu, ju = np.triu_indices(9, 1)
    d = ARENA.ellipsoid_distance(P[:, iu] - P[:, ju])
    got, i, j = closest_series(ARENA, P)
    np.testing.assert_allclose(got, d.min(axis=1), rtol=1e-12)
    k = d.argmin(axis=1)
    assert (i == iu[k]).all() and (j == ju[k]).all()
    assert got[50] == pytest.approx(0.3 * 0.5 / 0.9)
    v, g, pair = closest_pair(ARENA, P, [f"d{n}" for n in range(9)])
    assert g == int(np.argmin(d.min(axis=1))) and v == pytest.approx(d.min())
    assert pair == f"d{iu[d[g].argmin()]}-d{ju[d[g].argmin()]}"
    with pytest.raises(ValueError, match="at least 2"):
        closest_series(ARENA, P[:, :1])


def test_one_solve_fits_every_drone_as_its_own_solve_would():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 6, 301)
    y = np.cumsum(rng.normal(0, 0.01, (301, 6)), axis=0)
    D = np.full(3, 2.0)
    together = fit_piecewise(t, y, D, smoothing=1e-3, continuity=3)
    for a in range(6):
        alone = fit_piecewise(t, y[:, a:a + 1], D, smoothing=1e-3, continuity=3)
        np.testing.assert_allclose(together[:, a:a + 1], alone, atol=1e-9)


def test_a_plan_failing_only_on_separation_is_not_fitted_twice():
    """``fit_continuity: auto`` tries the acceleration-continuous fit only where a
    check the fit decides failed; separation is the simulation's."""
    wide = ARENA.merged({"separation": {"horizontal": 0.47, "vertical": 1.0}, "closed_loop": {"enabled": False}})
    with pytest.raises(PlanError) as e:
        make_plan(Scenario.load(FLIGHT), wide, FLEET, epochs=12)
    failed = {c.name for c in e.value.plan.checks if not c.ok}
    assert "separation" in failed and not failed & {"fit_error", "tracking"}
    assert e.value.plan.continuity_reason == "continuous through jerk"
    assert "fit" in e.value.plan.timings and e.value.plan.arena.fit_continuity == "jerk"


def test_the_fast_pose_encoder_writes_the_dynamic_encoders_bytes():
    """Plan files write their poses through ``encode_pose_stamped``; a reader sees
    exactly what mcap-ros2-support's encoder would have written (every frame-name
    length around the 8-byte alignment, times up to the int32 seconds' end)."""
    from mcap_ros2._dynamic import serialize_dynamic

    from drake_mfc.common.ros_msgs import POSE_STAMPED, POSE_STAMPED_DEF, encode_pose_stamped, pose_stamped

    enc = serialize_dynamic(POSE_STAMPED, POSE_STAMPED_DEF)[POSE_STAMPED]
    rng = np.random.default_rng(1)
    for frame in ("", "a", "abc", "abcd", "world", "abcdefg", "abcdefgh", "ninechars"):
        for ns in (0, 1, 999_999_999, 123_456_789_012, (2 ** 31 - 1) * 10 ** 9):
            m = pose_stamped(ns, frame, *rng.normal(size=3))
            assert encode_pose_stamped(m) == enc(m), (frame, ns)
