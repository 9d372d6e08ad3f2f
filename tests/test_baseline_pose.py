"""Pose and fusion of the baselines under the bandwidth protocol (acoid_jax.baselines.pose).

The synthetic pairs of test_pose_eval (known global poses, detections = the true
positions in each vehicle's frame, 4 shared objects per pair); an oracle module whose
probabilities are the ground-truth correspondences matches every received covisible node
to the right ego node, so the pose is exact once 3 of them have arrived.
"""

import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_pose_eval import O, P, _dataset

from acoid_jax import graph, pose_eval
from acoid_jax.baselines import pose as bpose
from acoid_jax.baselines import protocol
from acoid_jax.pose_eval import PoseOptions


def _oracle_probs(params, pair, received, cfg, *, key=None):
    """All mass on the true correspondence of each received node (none if not covisible)."""
    corr = graph.correspondence(pair).astype(jnp.float32)
    return jnp.where(received[None, :], corr, 0.0)


ORACLE = types.SimpleNamespace(probs=_oracle_probs)


class _NoisyCfg(NamedTuple):
    noise: float = 2.0


def _noisy_probs(params, pair, received, cfg, *, key=None):
    """The oracle's logits (scaled by params) plus key-drawn noise, softmax over the ego's
    valid rows: wrong matches, probabilities that depend on params, cfg and τ."""
    corr = graph.correspondence(pair).astype(jnp.float32)
    logits = params["scale"] * corr + cfg.noise * jax.random.normal(key, corr.shape)
    logits = jnp.where(pair.ego.mask[-1][:, None], logits, jnp.finfo(logits.dtype).min)
    y = jax.nn.softmax(logits, axis=0)
    return jnp.where(pair.ego.mask[-1][:, None] & received[None, :], y, 0.0)


@pytest.fixture(scope="module")
def ds():
    return _dataset()


def test_oracle_recovers_the_exact_pose_and_fuses_every_shared_object(ds):
    full = bpose.pose_metrics(ORACLE, None, None, ds, [O, O, O], 0.5, k_max=O)
    assert full["success_rate"] == 1.0 and full["no_estimate_rate"] == 0.0
    assert full["median_t_err_m"] < 1e-3 and full["median_yaw_err_deg"] < 1e-2
    assert full["correspondences_per_pair"] == 4.0 == full["inliers_per_pair"]
    assert full["success_by_rounds"] == [1.0, 1.0, 1.0]
    f = full["fusion"]
    assert f["n_merged"] == f["n_merged_correct"] == 4 * P and f["duplicates"] == 0
    assert f["n_added"] == f["gained"] == P and f["n_fused"] == (O + 1) * P
    assert f["merged_err_m"] < 1e-3
    none = bpose.pose_metrics(ORACLE, None, None, ds, [0, 0, 0], 0.5, k_max=O)
    assert none["success_rate"] == 0.0 and none["no_estimate_rate"] == 1.0
    assert none["median_t_err_m"] is None and none["fusion"]["n_fused"] == O * P
    # RANSAC's settings are arguments of the same program: 4 correspondences, >= 5 wanted
    before = bpose.n_traces()
    five = bpose.pose_metrics(ORACLE, None, None, ds, [O, O, O], 0.5, k_max=O,
                              options=PoseOptions(min_inliers=5))  # fmt: skip
    assert bpose.n_traces() == before and five["no_estimate_rate"] == 1.0
    # "received" putatives: τ above every probability leaves CoID no match, and RANSAC still
    # places the collaborator from the received nodes (the oracle gives the others 0: none
    # of them is a putative); the fused list merges CoID's matches only
    strict = bpose.pose_metrics(ORACLE, None, None, ds, [O, O, O], 1.5, k_max=O,
                                options=PoseOptions(putative="matched"))  # fmt: skip
    recv = bpose.pose_metrics(ORACLE, None, None, ds, [O, O, O], 1.5, k_max=O,
                              options=PoseOptions(putative="received"))  # fmt: skip
    assert strict["no_estimate_rate"] == 1.0 and strict["correspondences_per_pair"] == 0.0
    assert recv["success_rate"] == 1.0 and recv["correspondences_per_pair"] == 4.0
    assert recv["fusion"]["n_merged"] == 0 and recv["median_t_err_m"] < 1e-3


def test_ours_and_the_oracle_baseline_agree_when_everything_is_shared(ds):
    """The same pairs through ours' path (perfect embeddings) and the baseline path
    (oracle probabilities): identical metrics when every node is shared."""
    from test_pose_eval import MATCH, TAU, _perfect

    opts = PoseOptions(putative="matched")  # the oracle gives non-covisible nodes 0: no putative
    ours = pose_eval.pose_metrics(ds, _perfect(ds), [O, O], "random", TAU, seed=2, options=opts,
                                  **MATCH)  # fmt: skip
    base = bpose.pose_metrics(ORACLE, None, None, ds, [O, O], TAU, seed=2, k_max=O, options=opts)
    for k in ("success_rate", "no_estimate_rate", "correspondences_per_pair", "fusion"):
        assert ours[k] == pytest.approx(base[k], abs=1e-4), k


def test_held_sets_are_the_protocols_and_success_follows_three_arrivals(ds):
    """One node per round: the correspondences after each round are the true positives
    of `protocol.evaluate` with the same seed (the same random query nodes), and a pair's
    pose is exact exactly when 3 of them have arrived (else no estimate)."""
    budgets = np.array([1, 1, 1, 1, 1])
    out = bpose.pose_outputs(ORACLE, None, None, ds, budgets[None], 0.5, seed=4, k_max=O, batch=4)
    _, counts = protocol.evaluate(ORACLE, None, None, ds.pair, budgets, 0.5, seed=4, k_max=O)
    tp = np.asarray(counts.tp)[:, :, 0]  # [P, R] collaborator -> ego
    np.testing.assert_array_equal(out.n_corr[:, 0], tp)
    assert tp.min() < 3 <= tp.max()  # the rounds do cross the threshold
    enough = tp >= 3
    np.testing.assert_array_equal(out.ok[:, 0], enough)
    assert (out.t_err[:, 0][enough] < 1e-3).all()
    g = bpose.grid_from_outputs(out, budgets[None], PoseOptions())
    np.testing.assert_allclose(g.success_rate[0], enough.mean(0))


def test_one_program_for_budgets_tau_and_params_of_one_shape(ds):
    mod, cfg = types.SimpleNamespace(probs=_noisy_probs), _NoisyCfg()
    before = bpose.n_traces()
    seen = set()
    for scale in (1.0, 6.0):
        for b in ([[1, 1, 1]], [[2, 3, 1]], [[6, 6, 6]]):
            for tau in (0.0, 0.6):
                g = bpose.pose_grid(
                    mod, {"scale": jnp.float32(scale)}, cfg, ds, b, 3, tau, k_max=O, batch=4
                )
                seen.add((round(float(g.fusion["n_corr"][0, -1])), float(g.success_rate[0, -1])))
    assert bpose.n_traces() - before == 1  # 2 params x 3 budgets x 2 τ: one program
    assert len(seen) > 3  # and the arguments do change the results
    bpose.pose_grid(mod, {"scale": jnp.float32(1.0)}, cfg, ds, [2, 4], 3, 0.5, k_max=O, batch=4)
    assert bpose.n_traces() - before == 2  # two budget rows: a new shape
    opts = pose_eval.PoseOptions(iters=16)
    kw = dict(k_max=O, batch=4, options=opts)
    bpose.pose_grid(mod, {"scale": jnp.float32(1.0)}, cfg, ds, [[2, 2, 2]], 3, 0.5, **kw)
    assert bpose.n_traces() - before == 3  # new (static) pose options: their own program


def test_padding_chunks_change_nothing(ds):
    mod, cfg = types.SimpleNamespace(probs=_noisy_probs), _NoisyCfg()
    params, b = {"scale": jnp.float32(3.0)}, np.array([[2, 2, 2]])
    outs = [
        bpose.pose_outputs(mod, params, cfg, ds, b, 0.3, seed=1, k_max=O, batch=n)
        for n in (4, P, 64)
    ]
    for o in outs[1:]:
        jax.tree.map(np.testing.assert_array_equal, o, outs[0])


def test_bad_budgets_are_refused(ds):
    with pytest.raises(ValueError, match="rounds"):
        bpose.pose_grid(ORACLE, None, None, ds, [[1, 1]], 3, 0.5, k_max=O)
    with pytest.raises(ValueError, match=r"\[B_k, R\]"):
        bpose.pose_outputs(ORACLE, None, None, ds, [1, 1], 0.5, k_max=O)
