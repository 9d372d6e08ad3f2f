"""The interactive sharing protocol and the bandwidth traces (acoid_jax.sharing)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acoid_jax.matching import coid
from acoid_jax.sharing import (
    Embeddings,
    PairEmbeddings,
    budgets_from_bandwidth,
    budgets_from_list,
    constant_budgets,
    embedding_bytes,
    node_bytes,
    senders,
    share,
    synthetic_bandwidth,
)

O, D, R = 6, 3, 4


def _unit(x):
    x = np.asarray(x, np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _side(m, mask, z, obj):
    return Embeddings(
        jnp.asarray(_unit(m)), jnp.asarray(mask, bool), jnp.asarray(_unit(z)), jnp.asarray(obj)
    )


def _random_pair(seed):
    rng = np.random.default_rng(seed)
    sides = []
    for _ in range(2):
        mask = rng.random(O) < 0.7
        # padded slots get garbage embeddings on purpose: they must never be sent
        sides.append(_side(rng.normal(size=(O, D)), mask, rng.normal(size=D), np.arange(O)))
    return PairEmbeddings(ego=sides[0], col=sides[1])


_SHARE = {
    pol: jax.jit(lambda p, b, k, pol=pol: share(p, b, policy=pol, key=k))
    for pol in ("ours", "ours_ne", "random")
}
# `share` compiled once per setting, for the tests that call it in loops (op by op, each
# call dispatches hundreds of small programs)
_jit_share = jax.jit(share, static_argnames=("policy", "k_max", "lam", "resend_z", "pos_floats"))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    budgets=st.lists(st.integers(0, O + 2), min_size=R, max_size=R),
    policy=st.sampled_from(["ours", "ours_ne", "random"]),
)
def test_budget_respected_no_repeat_no_padding(seed, budgets, policy):
    pair = _random_pair(seed)
    res = _SHARE[policy](pair, jnp.asarray(budgets), jax.random.key(seed))
    sent = {0: np.asarray(res.sent_col), 1: np.asarray(res.sent_ego)}
    masks = {0: np.asarray(pair.col.mask), 1: np.asarray(pair.ego.mask)}
    counts = {0: np.asarray(res.count_col), 1: np.asarray(res.count_ego)}
    who = senders(R)
    prev = {0: np.zeros(O, bool), 1: np.zeros(O, bool)}
    for r in range(R):
        s = int(who[r])
        new = sent[s][r] & ~prev[s]
        assert (prev[s] <= sent[s][r]).all()  # cumulative: nothing is ever unsent
        assert new.sum() == counts[s][r] <= budgets[r]
        # full use of the budget: min(k_r, what is left)
        assert counts[s][r] == min(budgets[r], int((masks[s] & ~prev[s]).sum()))
        assert (sent[s][r] <= masks[s]).all()  # never a padded slot
        assert (sent[1 - s][r] == prev[1 - s]).all()  # the other side sends nothing
        assert counts[1 - s][r] == 0
        prev = {**prev, s: sent[s][r]}


@pytest.mark.parametrize("policy", ["ours", "ours_ne", "random"])
def test_large_budget_sends_everything_once(policy):
    pair = _random_pair(3)
    res = _SHARE[policy](pair, jnp.full(R, 2 * O), jax.random.key(0))
    # the collaborator sends all in round 1, the ego all in round 2, nothing afterwards
    assert (np.asarray(res.sent_col[-1]) == np.asarray(pair.col.mask)).all()
    assert (np.asarray(res.sent_ego[-1]) == np.asarray(pair.ego.mask)).all()
    assert int(res.count_col.sum()) == int(pair.col.mask.sum())
    assert int(res.count_ego.sum()) == int(pair.ego.mask.sum())
    assert np.asarray(res.count_col[2:]).sum() == 0 and np.asarray(res.count_ego[2:]).sum() == 0


def _hand_pair():
    """Four slots a side, D = 6, basis vectors e0..e5.

    ego:  slots [e0, e1, e2, e3], objects [10, 11, 12, 13], z_ego = 0.8 e0 + 0.6 e1
    col:  slots [e1, e4, e0, e5], objects [11, 20, 10, 21], z_col = 0.6 e1 + 0.8 e4
    Covisible: objects 10 (ego 0, col 2) and 11 (ego 1, col 0).
    """
    e = np.eye(6, dtype=np.float32)
    ego = _side(e[[0, 1, 2, 3]], [1, 1, 1, 1], 0.8 * e[0] + 0.6 * e[1], [10, 11, 12, 13])
    col = _side(e[[1, 4, 0, 5]], [1, 1, 1, 1], 0.6 * e[1] + 0.8 * e[4], [11, 20, 10, 21])
    return PairEmbeddings(ego=ego, col=col)


def test_hand_checked_protocol():
    """k = 1 per round, 3 rounds, policy ours (λ = 0.9); the numbers worked out by hand.

    Round 1, collaborator, nothing received: graph term exp(-‖m_j − z_ego‖) only.
      ‖e1 − z_ego‖² = 0.64 + 0.16 = 0.8  (d 0.894)
      ‖e4 − z_ego‖² = 0.64 + 0.36 + 1 = 2 (d 1.414)
      ‖e0 − z_ego‖² = 0.04 + 0.36 = 0.4  (d 0.632)  <- smallest distance: col slot 2 (obj 10)
      ‖e5 − z_ego‖² = 2
    Round 2, ego, has received {e0}: s = 0.9·exp(-‖m − z_col‖) + 0.1·exp(-‖m − e0‖)
      e0: 0.9·exp(-√2) + 0.1·exp(0)   = 0.2188 + 0.1    = 0.3188
      e1: 0.9·exp(-√0.8) + 0.1·exp(-√2) = 0.3680 + 0.0243 = 0.3923  <- ego slot 1 (obj 11)
      e2, e3: 0.9·exp(-√2) + 0.1·exp(-√2) = 0.2431
    Round 3, collaborator, has received {e1}; left: slots 0 (e1), 1 (e4), 3 (e5)
      e1: 0.9·exp(-√0.8) + 0.1·exp(0) = 0.3680 + 0.1 = 0.4680  <- col slot 0 (obj 11)
      e4, e5: 0.9·exp(-√2) + 0.1·exp(-√2) = 0.2431
    Matching (softmax over own nodes of A = m m'ᵀ, τ = 0.4): a received basis vector equal to
    one own node gets e/(e + 3) = 0.4754 there and 1/(e + 3) = 0.1749 elsewhere.
      ego receives col 2 (e0) -> ego 0 (0.4754, obj 10 = 10), col 0 (e1) -> ego 1 (obj 11)
      col receives ego 1 (e1) -> col 0 (0.4754, obj 11 = 11)
    With τ = 0.5 > 0.4754 nothing matches.
    """
    pair = _hand_pair()
    res = share(pair, constant_budgets(1, 3, k_max=4), policy="ours")
    sent_col = np.asarray(res.sent_col)
    sent_ego = np.asarray(res.sent_ego)
    assert sent_col.tolist() == [[0, 0, 1, 0], [0, 0, 1, 0], [1, 0, 1, 0]]
    assert sent_ego.tolist() == [[0, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0]]
    assert res.count_col.tolist() == [1, 0, 1] and res.count_ego.tolist() == [0, 1, 0]
    # bytes: round 0 two z's (4·D each), then every round its k = 1 node (4·(D + 3): the
    # embedding and the position) + the sender's z
    z, node = 4 * 6, 4 * (6 + 3)  # D = 6
    assert res.bytes_sent.tolist() == [3 * z + node, 4 * z + 2 * node, 5 * z + 3 * node]

    c = coid(pair, res.sent_col[-1], res.sent_ego[-1], 0.4)
    assert np.asarray(c.col_to_ego.matched).tolist() == [True, False, True, False]
    assert np.asarray(c.col_to_ego.best)[[0, 2]].tolist() == [1, 0]
    np.testing.assert_allclose(c.col_to_ego.prob[0], np.e / (np.e + 3), rtol=1e-6)
    assert np.asarray(c.ego_to_col.matched).tolist() == [False, True, False, False]
    assert int(c.ego_to_col.best[1]) == 0
    assert not np.asarray(
        coid(pair, res.sent_col[-1], res.sent_ego[-1], 0.5).col_to_ego.matched
    ).any()


def test_ours_ne_uses_node_term_after_first_round():
    """ours_ne in the hand example: round 1 is random (nothing received yet); in round 2 the
    ego sends the node nearest to what it received: col slot 0 (e1) -> ego 1, col slot 2 (e0)
    -> ego 0, a private col node (e4 / e5, at √2 from every ego node) -> a tie, slot 0."""
    nearest_ego = {0: 1, 1: 0, 2: 0, 3: 0}
    firsts = set()
    for seed in range(12):
        res = _jit_share(
            _hand_pair(),
            constant_budgets(1, 2, k_max=4),
            policy="ours_ne",
            key=jax.random.key(seed),
        )
        (j,) = np.flatnonzero(np.asarray(res.sent_col[0]))
        (i,) = np.flatnonzero(np.asarray(res.sent_ego[1]))
        assert i == nearest_ego[int(j)]
        firsts.add(int(j))
    assert len(firsts) > 1  # round 1 really is random


def test_random_needs_a_key_and_unknown_policy_fails():
    with pytest.raises(ValueError, match="key"):
        share(_hand_pair(), jnp.ones(2, jnp.int32), policy="random")
    with pytest.raises(ValueError, match="unknown policy"):
        share(_hand_pair(), jnp.ones(2, jnp.int32), policy="greedy")


def test_budgets_from_bandwidth_by_hand():
    # D = 128: a z is 4·128 = 512 bytes, a node 4·(128 + 3) = 524; 10 fps; R = 3, so the
    # z overhead of a frame is (2 + R)·512 bytes and the rest is whole nodes
    z, node = 512, 524
    frame = 5 * z + 10 * node  # exactly 10 nodes after the overhead
    bps = 10 * np.array([frame, frame + node - 1, 0.0, 5 * z + 95 * node])
    tr = budgets_from_bandwidth(bps, fps=10, dim=128, rounds=3, k_max=8)
    assert tr.budgets.tolist() == [[4, 3, 3], [4, 3, 3], [0, 0, 0], [8, 8, 8]]
    assert tr.capacity[3].tolist() == [32, 32, 31]  # 95 nodes over 3 rounds, clip visible
    no_z = budgets_from_bandwidth(bps[:1], fps=10, dim=128, rounds=3, k_max=8, resend_z=False)
    assert no_z.budgets.sum() == (3 * z + 10 * node) // node  # only round 0's 2 z's
    # pos_floats=0: embeddings only, the rule before positions travelled (15 slots - 5)
    old = budgets_from_bandwidth([10 * 512 * 15], fps=10, dim=128, rounds=3, k_max=8, pos_floats=0)
    assert old.budgets.tolist() == [[4, 3, 3]]
    with pytest.raises(ValueError):
        budgets_from_bandwidth([-1.0], fps=10, dim=128, rounds=3, k_max=8)


@pytest.mark.parametrize("resend_z", [True, False])
@pytest.mark.parametrize("pos_floats", [0, 3])
def test_bytes_rule_nodes_carry_positions(resend_z, pos_floats):
    """bytes after round r = (2 + r·resend_z)·4D (the z's) + Σ sent·4(D + pos_floats) (each
    node: embedding + position), and a bandwidth budget's exchange fits its frame's bytes
    with no room for one more node."""
    assert embedding_bytes(D) == 4 * D and node_bytes(D) == 4 * (D + 3)
    assert node_bytes(D, itemsize=2, pos_floats=0) == embedding_bytes(D, itemsize=2)
    with pytest.raises(ValueError):
        node_bytes(D, pos_floats=-1)
    z, node = embedding_bytes(D), node_bytes(D, pos_floats=pos_floats)
    for seed in range(3):
        pair = _random_pair(seed)
        budgets = jnp.asarray([2, 0, 3, 1])
        res = _jit_share(pair, budgets, policy="ours", resend_z=resend_z, pos_floats=pos_floats)
        sent = np.cumsum(np.asarray(res.count_col) + np.asarray(res.count_ego))
        n_z = 2 + (np.arange(1, R + 1) if resend_z else 0)
        np.testing.assert_array_equal(res.bytes_sent, n_z * z + sent * node)
    # a budget from bandwidth fills its frame: no room for one more node (no clip here:
    # k_max = 2 per round, and the hand pair has 4 valid nodes a side, so all are sent)
    z6, node6 = embedding_bytes(6), node_bytes(6, pos_floats=pos_floats)
    overhead = (5 if resend_z else 2) * z6
    kw = dict(resend_z=resend_z, pos_floats=pos_floats)
    for n_nodes in range(7):
        for extra in (0, node6 - 1):
            frame = overhead + n_nodes * node6 + extra
            tr = budgets_from_bandwidth([10.0 * frame], fps=10, dim=6, rounds=3, k_max=2, **kw)
            assert tr.budgets.sum() == n_nodes
            used = int(_jit_share(_hand_pair(), tr.budgets[0], **kw).bytes_sent[-1])
            assert used <= frame < used + node6


def test_budget_lists_and_synthetic_trace():
    assert budgets_from_list([4, 2, 0], k_max=4).tolist() == [4, 2, 0]
    with pytest.raises(ValueError, match="k_max"):
        budgets_from_list([5], k_max=4)
    with pytest.raises(ValueError):
        budgets_from_list([1.5], k_max=4)
    a = synthetic_bandwidth(500, seed=1)
    assert a.shape == (500,) and (a >= 0).all()
    assert (a == 0).any() and (a > 0).mean() > 0.5  # drops happen but are the exception
    np.testing.assert_array_equal(a, synthetic_bandwidth(500, seed=1))  # seeded


def test_jit_matches_eager():
    pair = _random_pair(7)
    b = jnp.asarray([2, 1, 3, 0])
    eager = share(pair, b, policy="ours")
    jitted = _SHARE["ours"](pair, b, jax.random.key(0))
    for a, j in zip(eager, jitted, strict=True):
        np.testing.assert_array_equal(a, j)
