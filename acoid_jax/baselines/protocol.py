"""The baselines under the same bandwidth protocol and metrics as our method.

As in the paper, the baselines receive *randomly selected* query nodes: the exchange of
`acoid_jax.sharing` runs with ``policy="random"`` (same budgets, same alternation of
senders, same sets after every round), and each receiver matches the nodes it holds
with the baseline's own correspondence distribution (`module.probs`). Counts and
metrics are those of `acoid_jax.metrics`, so every method is scored by one code path.

`choose_tau` and `evaluate` run one compiled, vmapped program per (module, module config,
k_max, kind), cached here: params, budgets, τ, keys, pairs and a rejecting module's
rejection threshold are its arguments, so a sweep over budgets of one length, over τ,
over rejection thresholds or over trained params compiles once (a new number of rounds,
pair shape or batch size is a new shape and traces once more).
`n_traces()` counts the traces (tests).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import metrics, sharing, tracing
from acoid_jax.baselines.common import swap
from acoid_jax.batching import padded_chunks
from acoid_jax.graph import Pair, correspondence, same_object
from acoid_jax.matching import Match, choose_threshold


def _stub_embeddings(pair: Pair) -> sharing.PairEmbeddings:
    """Masks and ids of the current frames; the random policy never reads m or z."""

    def side(g):
        o = g.mask.shape[-1]
        obj = jnp.where(g.mask[-1], g.obj[-1], -1)
        return sharing.Embeddings(jnp.zeros((o, 1)), g.mask[-1], jnp.zeros((1,)), obj)

    return sharing.PairEmbeddings(side(pair.ego), side(pair.collab))


def _match(y: jax.Array, received: jax.Array, tau) -> Match:
    """Best own node per received node from probabilities `y [O_recv_own, O_sent]`."""
    best = jnp.argmax(y, axis=0).astype(jnp.int32)
    prob = jnp.max(y, axis=0)
    # τ in prob's dtype, as a Python float constant was converted: a traced τ keeps `>=`
    tau = jnp.asarray(tau, prob.dtype)
    return Match(best, prob, received & (prob >= tau) & (prob > 0))


def counts_given_sent(
    module, params, cfg, pair: Pair, res: sharing.ShareResult, key: jax.Array, tau
) -> metrics.PairCounts:
    """`PairCounts [R, 2]` when the held sets after every round are given (`res`): the
    baseline is then only the matcher, whatever chose the nodes (e.g. our retrieval)."""
    emb = _stub_embeddings(pair)
    back = swap(pair)

    def one(sc, se, inter, by):
        c2e = _match(module.probs(params, pair, sc, cfg, key=key), sc, tau)
        e2c = _match(module.probs(params, back, se, cfg, key=key), se, tau)
        return metrics.counts_from_matches(emb, sc, se, c2e, e2c, inter, by)

    rounds = res.sent_col.shape[0]
    return jax.vmap(one)(res.sent_col, res.sent_ego, metrics.interactions(rounds), res.bytes_sent)


def pair_counts(
    module, params, cfg, pair: Pair, budgets: jax.Array, key: jax.Array, tau, k_max: int
) -> metrics.PairCounts:
    """`PairCounts [R, 2]` of one pair after every round, random query nodes."""
    k_share, k_prob = jax.random.split(key)
    res = sharing.share(_stub_embeddings(pair), budgets, policy="random", key=k_share, k_max=k_max)
    return counts_given_sent(module, params, cfg, pair, res, k_prob, tau)


def _probs_and_uncertainty(module, params, pair: Pair, held, cfg, key):
    """(`module.probs` [O_own, O_sent], uncertainty [O_sent]): a module that rejects
    uncertain columns (BDGM's `predict` / `reject`) gives its uncertainty, others 0."""
    if not hasattr(module, "predict"):
        y = module.probs(params, pair, held, cfg, key=key)
        return y, jnp.zeros(y.shape[1], y.dtype)
    mean, unc = module.predict(params, pair, held, cfg, key=key)
    return module.reject(mean, unc, cfg.reject_threshold), unc


def _candidates(module, params, cfg, pair: Pair, budgets, key, k_max: int):
    """Validation candidates after the last round: (prob [2, O], correct [2, O],
    uncertainty [2, O], n_gt)."""
    emb = _stub_embeddings(pair)
    k_share, k_prob = jax.random.split(key)
    res = sharing.share(emb, budgets, policy="random", key=k_share, k_max=k_max)
    sc, se = res.sent_col[-1], res.sent_ego[-1]
    probs, correct, uncs = [], [], []
    for p, held, recv, send in ((pair, sc, emb.ego, emb.col), (swap(pair), se, emb.col, emb.ego)):
        y, unc = _probs_and_uncertainty(module, params, p, held, cfg, k_prob)
        m = _match(y, held, 0.0)
        same = same_object(recv.obj, recv.mask, send.obj, send.mask)
        hit = jnp.take_along_axis(same, m.best[None, :], axis=0)[0]
        probs.append(jnp.where(held, m.prob, 0.0))
        correct.append(held & hit)
        uncs.append(jnp.where(held, unc, 0.0))
    n_gt = 2 * jnp.sum(same_object(emb.ego.obj, emb.ego.mask, emb.col.obj, emb.col.mask))
    return jnp.stack(probs), jnp.stack(correct), jnp.stack(uncs), n_gt


def node_hits(module, params, cfg, pair: Pair, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(hits, count) of the node accuracy, the diagnostic ours reports
    (`losses.node_match_accuracy`): every valid collaborator node received, each
    covisible one is a hit when the argmax of its column of `module.probs` over the ego
    nodes is its true match. No budget, no τ, and no rejection: a module that rejects
    uncertain queries (BDGM) is scored on its prediction before it rejects, since the
    rejection is a second threshold like τ."""
    received = pair.collab.mask[-1]
    if hasattr(module, "predict"):
        y, _ = module.predict(params, pair, received, cfg, key=key)
    else:
        y = module.probs(params, pair, received, cfg, key=key)  # [O_ego, O_col]
    corr = correspondence(pair) & pair.ego.mask[-1][:, None] & received[None, :]
    best = jnp.argmax(jnp.where(pair.ego.mask[-1][:, None], y, -1.0), axis=0)
    hit = jnp.take_along_axis(corr, best[None], axis=0)[0]
    query = jnp.any(corr, axis=0)
    return jnp.sum(hit & query, dtype=jnp.float32), jnp.sum(query, dtype=jnp.float32)


_PROGRAMS: dict = {}


def _static_key(x):
    """`x` where hashable (frozen configs: equal configs share a program), else its id;
    the cache holds such an object, so its id cannot be reused while the entry lives."""
    try:
        hash(x)
    except TypeError:
        return ("id", id(x))
    return x


def split_threshold(cfg) -> tuple[Any, jax.Array]:
    """(`cfg` with its rejection threshold at 1.0, the threshold as a traced scalar): a
    module config with a `reject_threshold` (BDGM's, chosen on validation) keys one
    program for every threshold; other configs are returned as they are, with 1.0."""
    if not hasattr(cfg, "reject_threshold"):
        return cfg, _tau(1.0)
    return dataclasses.replace(cfg, reject_threshold=1.0), _tau(cfg.reject_threshold)


def with_threshold(cfg, threshold):
    """`cfg` with the (traced) rejection threshold put back, inside a program."""
    if not hasattr(cfg, "reject_threshold"):
        return cfg
    return dataclasses.replace(cfg, reject_threshold=threshold)


def _program(kind: str, module, cfg, k_max: int) -> Callable:
    """The jitted, vmapped program `fn(params, pairs [P], keys [P], x, tau)` of one kind:

    * "candidates": x = budgets [R] -> `_candidates` per pair (τ unused);
    * "random": x = budgets [R] -> `pair_counts` per pair;
    * "given": x = ShareResult [P, R, ...] -> `counts_given_sent` per pair;
    * "node_acc": x, τ unused -> `node_hits` per pair.

    module and cfg are closed over (cfg is static: shapes and Python branches of
    `module.probs` read it), but for its rejection threshold (`split_threshold`), which
    the returned function passes as an argument; everything that changes within a sweep
    is an argument."""
    static, threshold = split_threshold(cfg)
    key = (kind, _static_key(module), _static_key(static), k_max)
    if key not in _PROGRAMS:
        if kind == "candidates":

            def one(cfg, params, pair, k, budgets, tau):
                return _candidates(module, params, cfg, pair, budgets, k, k_max)

        elif kind == "random":

            def one(cfg, params, pair, k, budgets, tau):
                return pair_counts(module, params, cfg, pair, budgets, k, tau, k_max)

        elif kind == "given":

            def one(cfg, params, pair, k, res, tau):
                return counts_given_sent(module, params, cfg, pair, res, k, tau)

        elif kind == "node_acc":

            def one(cfg, params, pair, k, _, tau):
                return node_hits(module, params, cfg, pair, k)

        else:
            raise ValueError(f"unknown program kind {kind!r}")
        x_axis = 0 if kind == "given" else None

        def run(params, pairs, keys, x, tau, threshold):
            tracing.count(("protocol", kind))
            per_pair = functools.partial(one, with_threshold(static, threshold))
            axes = (None, 0, 0, x_axis, None)
            return jax.vmap(per_pair, in_axes=axes)(params, pairs, keys, x, tau)

        _PROGRAMS[key] = (jax.jit(run), module, static)  # module, cfg: pinned for their ids
    fn = _PROGRAMS[key][0]
    return lambda params, pairs, keys, x, tau: fn(params, pairs, keys, x, tau, threshold)


def n_traces() -> int:
    """How often a protocol program was traced, all programs together (tests)."""
    return tracing.total("protocol")


def _take(tree, index: np.ndarray):
    return jax.tree_util.tree_map(lambda a: a[index], tree)


def _tau(tau) -> jax.Array:
    """τ as a traced scalar of JAX's default float (float32 unless x64), as a Python float
    constant was; `_match` casts it to the probabilities' dtype."""
    return jnp.asarray(tau, float)


def _gather_candidates(module, params, cfg, pairs: Pair, budgets, seed, k_max, batch):
    """(prob, correct, uncertainty: [P, 2, O], n_gt) of validation pairs [P, ...]."""
    fn = _program("candidates", module, cfg, k_max)
    b = jnp.asarray(budgets, jnp.int32)
    n = int(pairs.ego.mask.shape[0])
    keys = jax.random.split(jax.random.key(seed), n)
    probs, correct, uncs, n_gt = [], [], [], 0
    for chunk in padded_chunks(n, batch):
        p, c, u, g = fn(params, _take(pairs, chunk.index), keys[chunk.index], b, _tau(0.0))
        w = jnp.asarray(chunk.real)
        probs.append(jnp.where(w[:, None, None], p, 0.0))
        correct.append(c & w[:, None, None])
        uncs.append(u)
        n_gt += int(jnp.sum(jnp.where(w, g, 0)))
    return jnp.concatenate(probs), jnp.concatenate(correct), jnp.concatenate(uncs), n_gt


def choose_tau(
    module, params, cfg, pairs: Pair, budgets, *, seed: int = 1, k_max: int = 32, batch: int = 64
) -> float:
    """τ with the best F1 on validation pairs (a batched Pair [P, ...])."""
    prob, correct, _, n_gt = _gather_candidates(
        module, params, cfg, pairs, budgets, seed, k_max, batch
    )
    return float(choose_threshold(prob, correct, n_gt).tau)


REJECT_GRID = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2)  # normalised uncertainty


def choose_reject(
    module,
    params,
    cfg,
    pairs: Pair,
    budgets,
    *,
    grid=REJECT_GRID,
    taus=None,
    seed: int = 1,
    k_max: int = 32,
    batch: int = 64,
) -> tuple[float, float, float]:
    """(rejection threshold, τ, F1): the pair of thresholds of a rejecting module (BDGM)
    with the best F1 on validation pairs, searched jointly over `grid` × τ from one
    pass of candidates (the same draws `choose_tau` makes); ties keep the earlier (by
    default: the larger, less rejecting) threshold. `taus`: the τ grid (e.g. one fixed
    τ), default `matching.choose_threshold`'s."""
    keep_all = dataclasses.replace(cfg, reject_threshold=1.0)
    prob, correct, unc, n_gt = _gather_candidates(
        module, params, keep_all, pairs, budgets, seed, k_max, batch
    )
    best = None
    for u in grid:
        kept = unc <= u
        ch = choose_threshold(jnp.where(kept, prob, 0.0), correct & kept, n_gt, taus)
        if best is None or float(ch.f1) > best[2]:
            best = (float(u), float(ch.tau), float(ch.f1))
    return best


def evaluate(
    module,
    params,
    cfg,
    pairs: Pair,
    budgets,
    tau: float,
    *,
    seed: int = 0,
    k_max: int = 32,
    batch: int = 64,
    sent: sharing.ShareResult | None = None,
) -> tuple[metrics.Metrics, Any]:
    """Dataset metrics `[R, 3]` after every round, threshold τ: random query nodes, or
    the held sets `sent` (a ShareResult with a leading pair axis) when given."""
    if sent is None:
        fn, x = _program("random", module, cfg, k_max), jnp.asarray(budgets, jnp.int32)
    else:
        fn = _program("given", module, cfg, k_max)
    t = _tau(tau)
    n = int(pairs.ego.mask.shape[0])
    keys = jax.random.split(jax.random.key(seed), n)
    parts = []
    for chunk in padded_chunks(n, batch):
        if sent is not None:
            x = _take(sent, chunk.index)
        counts = fn(params, _take(pairs, chunk.index), keys[chunk.index], x, t)
        keep = int(chunk.real.sum())
        parts.append(jax.tree_util.tree_map(lambda a, m=keep: a[:m], counts))
    counts = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)
    return metrics.summarize(counts), counts


def node_accuracy(module, params, cfg, pairs: Pair, *, seed: int = 0, batch: int = 64) -> float:
    """Node accuracy over a batched Pair [P, ...] (`node_hits` summed, then divided):
    the number Table I reports beside ours' and the references'."""
    fn = _program("node_acc", module, cfg, 0)
    n = int(pairs.ego.mask.shape[0])
    keys = jax.random.split(jax.random.key(seed), n)
    hits = count = 0.0
    for chunk in padded_chunks(n, batch):
        h, c = fn(params, _take(pairs, chunk.index), keys[chunk.index], jnp.zeros(()), _tau(0.0))
        hits += float(jnp.sum(jnp.where(chunk.real, h, 0.0)))
        count += float(jnp.sum(jnp.where(chunk.real, c, 0.0)))
    return hits / max(count, 1.0)
