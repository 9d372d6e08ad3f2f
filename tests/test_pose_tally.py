"""The host reduction of per-pair pose outputs (`pose_tally`), shared by ours and the
baselines, against a hand-made case."""

import numpy as np
import pytest

from acoid_jax.fusion import FusionQuality
from acoid_jax.pose_eval import PairPose, PoseOptions
from acoid_jax.pose_tally import grid_from_outputs, metrics_from_grid, round_budgets


def _outputs() -> PairPose:
    """3 pairs, 1 budget, 2 rounds ([P, B_k, R] = [3, 1, 2]). Round 1: only pair 0 has
    an estimate (a success). Round 2: pairs 0, 1 succeed, pair 2's estimate is 2 m off."""
    t = np.array([[[0.2, 0.1]], [[9.0, 0.5]], [[9.0, 2.0]]])
    yaw = np.radians(np.array([[[1.0, 1.0]], [[0.0, 3.0]], [[0.0, 1.0]]]))
    ok = np.array([[[True, True]], [[False, True]], [[False, True]]])
    ints = lambda *v: np.array(v, np.int32).reshape(3, 1, 1).repeat(2, -1)  # noqa: E731
    fusion = FusionQuality(
        n_fused=ints(5, 6, 7),
        n_added=ints(1, 0, 2),
        duplicates=ints(0, 1, 0),
        gained=ints(1, 0, 1),
        n_merged=ints(2, 2, 1),
        n_merged_correct=ints(2, 1, 1),
        merged_err_sum=np.array([0.5, 1.0, 1.5]).reshape(3, 1, 1).repeat(2, -1),
        n_merged_rows=ints(1, 1, 0),
        merged_err_mean=np.zeros((3, 1, 2)),
    )
    return PairPose(t, yaw, ok, ints(3, 4, 5), ints(3, 3, 4), fusion)


def test_grid_and_metrics_of_a_hand_made_case():
    g = grid_from_outputs(_outputs(), [[4, 4]], PoseOptions())
    np.testing.assert_allclose(g.success_rate, [[1 / 3, 2 / 3]])
    np.testing.assert_allclose(g.no_estimate_rate, [[2 / 3, 0.0]])
    np.testing.assert_allclose(g.median_t_err, [[0.2, 0.5]])
    np.testing.assert_allclose(g.median_yaw_err_deg, [[1.0, 1.0]])
    m = metrics_from_grid(g, PoseOptions())
    assert m["pairs"] == 3 and m["success_rate"] == pytest.approx(2 / 3)
    assert m["success_by_rounds"] == pytest.approx([1 / 3, 2 / 3])
    assert m["correspondences_per_pair"] == pytest.approx(4.0)
    assert m["inliers_per_pair"] == pytest.approx(10 / 3)
    assert m["fusion"]["n_fused"] == 18 and m["fusion"]["duplicates"] == 1
    assert m["fusion"]["merged_err_m"] == pytest.approx(3.0 / 2)  # Σ errors / merged rows
    loose = grid_from_outputs(_outputs(), [[4, 4]], PoseOptions(t_thresh=3.0))
    assert loose.success_rate[0, 1] == pytest.approx(1.0)  # the thresholds are the options'


def test_no_estimate_anywhere_gives_none_not_nan():
    out = _outputs()._replace(ok=np.zeros((3, 1, 2), bool))
    m = metrics_from_grid(grid_from_outputs(out, [[4, 4]], PoseOptions()), PoseOptions())
    assert m["success_rate"] == 0.0 and m["no_estimate_rate"] == 1.0
    assert m["median_t_err_m"] is None and m["median_yaw_err_deg"] is None


def test_round_budgets():
    np.testing.assert_array_equal(round_budgets([2, 4], 3), [[2, 2, 2], [4, 4, 4]])
    with pytest.raises(ValueError, match="2 rounds, expected 3"):
        round_budgets([[1, 2]], 3)
