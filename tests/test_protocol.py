"""The baselines' bandwidth protocol: random query nodes, one metrics code path."""

import dataclasses
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import data, graph, metrics, sharing
from acoid_jax.baselines import bdgm, protocol
from acoid_jax.matching import choose_threshold


def _oracle_probs(params, pair, received, cfg, *, key=None):
    """A perfect matcher: all mass on the true correspondence (none if not covisible)."""
    corr = graph.correspondence(pair).astype(jnp.float32)
    return jnp.where(received[None, :], corr, 0.0)


ORACLE = types.SimpleNamespace(probs=_oracle_probs)


class _SimCfg(NamedTuple):
    noise: float = 0.5  # scale of the key-drawn logit noise


def _similarity_probs(params, pair, received, cfg, *, key=None):
    """Softmax over valid ego rows of scaled feature similarity plus key-drawn noise: a
    matcher whose probabilities are not 0/1 and that reads params, cfg and key."""
    key = jax.random.key(0) if key is None else key
    e, c = pair.ego, pair.collab
    logits = params["scale"] * (e.feat[-1] @ c.feat[-1].T)
    logits = logits + cfg.noise * jax.random.normal(key, logits.shape)
    logits = jnp.where(e.mask[-1][:, None], logits, jnp.finfo(logits.dtype).min)
    y = jax.nn.softmax(logits, axis=0)
    return jnp.where(e.mask[-1][:, None] & received[None, :], y, 0.0)


def _similarity():
    """A fresh module object: a fresh entry of the protocol's program cache."""
    return types.SimpleNamespace(probs=_similarity_probs)


@pytest.fixture(scope="module")
def pairs():
    d = data.synthetic_pairs(12, window=2, slots=6, feat_dim=4, seed=3)
    return d.pair


def test_everything_sent_gives_perfect_scores(pairs):
    met, counts = protocol.evaluate(ORACLE, None, None, pairs, np.array([6]), 0.5, k_max=6)
    assert float(met.precision[-1, 0]) == 1.0 and float(met.recall[-1, 0]) == 1.0
    sent = np.asarray(counts.sent)[:, -1, 0]
    np.testing.assert_array_equal(sent, np.asarray(pairs.collab.mask[:, -1].sum(-1)))


def test_budget_respected_and_recall_grows_with_rounds(pairs):
    budgets = np.array([1, 1, 1, 1])
    met, counts = protocol.evaluate(ORACLE, None, None, pairs, budgets, 0.5, k_max=6)
    sent = np.asarray(counts.sent)[..., 0]  # [P, R] collaborator's sends (rounds 1, 3)
    assert (np.diff(sent, axis=1) >= 0).all() and (sent <= 2).all()
    recall = np.asarray(met.recall)[:, 0]
    assert recall[-1] >= recall[0] and recall[-1] < 1.0
    assert float(met.precision[-1, 0]) == 1.0  # the oracle never predicts wrong


def test_given_sets_are_used(pairs):
    n, o = pairs.ego.mask.shape[0], pairs.ego.mask.shape[-1]
    nothing = jnp.zeros((n, 1, o), bool)
    res = sharing.ShareResult(
        nothing,
        nothing,
        jnp.zeros((n, 1), jnp.int32),
        jnp.zeros((n, 1), jnp.int32),
        jnp.zeros((n, 1), jnp.int32),
    )
    met, _ = protocol.evaluate(ORACLE, None, None, pairs, np.array([4]), 0.5, sent=res)
    assert float(met.recall[-1, 0]) == 0.0
    everything = jnp.broadcast_to(pairs.collab.mask[:, -1][:, None], (n, 1, o))
    res = res._replace(sent_col=everything)
    met, _ = protocol.evaluate(ORACLE, None, None, pairs, np.array([4]), 0.5, sent=res)
    assert float(met.recall[-1, 0]) == 1.0


def test_choose_tau_in_unit_interval(pairs):
    tau = protocol.choose_tau(ORACLE, None, None, pairs, np.array([3, 3]), k_max=6, batch=5)
    assert 0.0 <= tau <= 1.0
    jax.block_until_ready(jnp.zeros(()))


def _assert_same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_traced_arguments_give_the_results_of_baked_in_constants(pairs):
    """The cached program takes params, budgets and τ as arguments; the protocol used to
    build a jit per call with them as constants. Same seeds -> bitwise the same results,
    also at a τ equal to a probability (`>=` at the boundary)."""
    mod, cfg, params, k_max = _similarity(), _SimCfg(), {"scale": jnp.float32(0.7)}, 6
    n = pairs.ego.mask.shape[0]
    keys = jax.random.split(jax.random.key(0), n)  # evaluate's default seed 0, one per pair
    budgets = np.array([2, 1, 2])

    def baked(per_pair):  # the former protocol: a new jit closing over every constant
        return jax.jit(jax.vmap(per_pair))

    cand = baked(lambda p, k: protocol._candidates(mod, params, cfg, p, budgets, k, k_max))
    prob, _, unc, _ = cand(pairs, keys)
    assert not np.asarray(unc).any()  # a module that does not reject: no uncertainty
    pos = np.sort(np.asarray(prob)[np.asarray(prob) > 0])
    edge = float(pos[len(pos) // 2])  # exactly a last-round probability
    above = float(np.nextafter(np.float32(edge), np.float32(1)))
    preds = []
    for tau in (edge, above):  # a probability and the float just above it
        ref = baked(
            lambda p, k, t=tau: protocol.pair_counts(mod, params, cfg, p, budgets, k, t, k_max)
        )
        want = ref(pairs, keys)
        met, got = protocol.evaluate(mod, params, cfg, pairs, budgets, tau, k_max=k_max, batch=n)
        _assert_same(got, want)
        _assert_same(met, metrics.summarize(want))
        preds.append(int(np.asarray(got.pred)[:, -1].sum()))
    assert preds[0] > preds[1]  # the boundary is exercised: prob == τ is a prediction

    held = jax.jit(  # compiled: op by op, a vmapped exchange is hundreds of small programs
        jax.vmap(
            lambda p, k: sharing.share(
                protocol._stub_embeddings(p), jnp.asarray(budgets), policy="random", key=k,
                k_max=k_max,
            )
        )
    )(pairs, jax.random.split(jax.random.key(5), n))  # fmt: skip
    ref = baked(lambda p, k, r: protocol.counts_given_sent(mod, params, cfg, p, r, k, edge))
    met, got = protocol.evaluate(mod, params, cfg, pairs, budgets, edge, batch=n, sent=held)
    _assert_same(got, ref(pairs, keys, held))

    vkeys = jax.random.split(jax.random.key(1), n)  # choose_tau's default seed 1
    p, c, _, g = cand(pairs, vkeys)
    want = float(choose_threshold(p, c, int(g.sum())).tau)
    assert protocol.choose_tau(mod, params, cfg, pairs, budgets, k_max=k_max, batch=n) == want


def test_one_program_for_budgets_tau_and_params_of_one_shape(pairs):
    mod, cfg = _similarity(), _SimCfg()
    before = protocol.n_traces()
    f1 = set()
    for scale in (0.7, 1.3):
        for b in ([1, 1, 1], [2, 3, 1], [4, 4, 4]):
            for tau in (0.2, 0.6):
                met, _ = protocol.evaluate(
                    mod, {"scale": jnp.float32(scale)}, cfg, pairs, np.array(b), tau, k_max=6
                )
                f1.add(round(float(met.f1[-1, 0]), 6))
    assert protocol.n_traces() - before == 1  # 2 params x 3 budgets x 2 τ: one program
    assert len(f1) > 3  # and the arguments do change the results
    protocol.evaluate(mod, {"scale": jnp.float32(1.0)}, cfg, pairs, np.array([2, 2]), 0.5, k_max=6)
    assert protocol.n_traces() - before == 2  # a new number of rounds is a new shape
    protocol.evaluate(
        mod, {"scale": jnp.float32(1.0)}, _SimCfg(0.1), pairs, np.array([2]), 0.5, k_max=6
    )
    assert protocol.n_traces() - before == 3  # a new (static) module config: its own program
    for b in ([1, 2], [3, 3]):
        protocol.choose_tau(mod, {"scale": jnp.float32(1.0)}, cfg, pairs, np.array(b), k_max=6)
    assert protocol.n_traces() - before == 4  # choose_tau: one program for both budgets


def test_node_accuracy_is_ours_diagnostic_for_a_baseline():
    """A baseline's node accuracy counts what ours' does (`losses.node_match_accuracy`):
    the oracle scores 1; a matcher whose probabilities are ours' similarities m_i . m'_j
    scores exactly ours' hits / count; batching (padded last chunk) changes nothing."""
    from acoid_jax import losses

    d = data.synthetic_pairs(11, window=3, slots=6, feat_dim=4, seed=3)
    pairs = d.pair
    assert protocol.node_accuracy(ORACLE, None, None, pairs, batch=4) == 1.0

    def sim_probs(params, pair, received, cfg, *, key=None):
        s = pair.ego.feat[-1] @ pair.collab.feat[-1].T
        return jax.nn.softmax(jnp.where(pair.ego.mask[-1][:, None], s, -1e9), axis=0)

    sim = types.SimpleNamespace(probs=sim_probs)

    def ours(pair):
        g = graph.correspondence(pair)
        e, c = pair.ego, pair.collab
        return losses.node_match_accuracy(e.feat[-1], e.mask[-1], c.feat[-1], c.mask[-1], g)

    hits, count = (float(jnp.sum(x)) for x in jax.vmap(ours)(pairs))
    assert 0 < hits < count
    for batch in (4, 11, 64):
        got = protocol.node_accuracy(sim, None, None, pairs, batch=batch)
        assert got == pytest.approx(hits / count, abs=1e-7)


def test_choose_reject_searches_rejection_and_tau_jointly(pairs):
    """BDGM's rejection threshold and τ chosen together: each grid point agrees with
    choose_tau of the module rejecting inside `probs` at that threshold, and the best
    of the grid is kept (ties: the first, least rejecting). The threshold is an argument
    of the program: every threshold runs the one compiled program."""
    cfg = bdgm.Config(width=8, kernel_size=3, dropout=0.2, mc_samples=3)
    params = jax.jit(bdgm.init, static_argnums=(1, 2))(jax.random.key(2), cfg, 4)
    budgets, n = np.array([2, 2]), int(pairs.ego.mask.shape[0])
    kw = {"k_max": 6, "batch": n}
    f1s = []
    protocol.choose_tau(bdgm, params, cfg, pairs, budgets, **kw)
    before = protocol.n_traces()
    for u in (1.0, 0.9, 0.8):
        u_got, tau, f1 = protocol.choose_reject(bdgm, params, cfg, pairs, budgets, grid=(u,), **kw)
        inside = dataclasses.replace(cfg, reject_threshold=u)
        assert u_got == u
        assert tau == protocol.choose_tau(bdgm, params, inside, pairs, budgets, **kw)
        f1s.append(f1)
    assert protocol.n_traces() == before  # no threshold traced a program of its own
    assert len(set(f1s)) > 1  # rejection changed what is predicted
    u, _, f1 = protocol.choose_reject(bdgm, params, cfg, pairs, budgets, grid=(1.0, 0.9, 0.8), **kw)
    assert f1 == max(f1s) and u == (1.0, 0.9, 0.8)[f1s.index(max(f1s))]


def test_node_accuracy_of_a_rejecting_module_is_taken_before_rejection(pairs):
    """BDGM's rejection is a threshold like τ: node accuracy does not see it."""
    cfg = bdgm.Config(width=8, kernel_size=3, dropout=0.2, mc_samples=3)
    params = jax.jit(bdgm.init, static_argnums=(1, 2))(jax.random.key(2), cfg, 4)
    keep = protocol.node_accuracy(bdgm, params, cfg, pairs, batch=6)
    strict = dataclasses.replace(cfg, reject_threshold=0.0)  # rejects every query
    assert protocol.node_accuracy(bdgm, params, strict, pairs, batch=6) == keep > 0
