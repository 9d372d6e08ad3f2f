"""Bandwidth × interaction sweeps and dynamic-bandwidth traces over per-pair embeddings.

Core: `sweep_embeddings(pairs, budgets, rounds, policy, key, tau)` gives the metrics of
every (budget, interaction count): `vmap` over budgets and over pairs, the round axis from
the protocol's `lax.scan` (the sets after every round are kept). `make_sweep_fn` returns
it jitted; budgets and τ are traced, so every budget list of one length shares one
compiled program. The embeddings do not depend on the budget and are computed once per
pair by the caller (`evaluate.embed_split` from a checkpoint and a dataset, or
`sweep_inputs.load_embeddings` from a precomputed .npz).

This module is pure core: JAX over arrays, no files, no command line. The command
`python -m acoid_jax.sweep` lives in `acoid_jax._sweep_cli` (imported only when this
file runs as a script, so imports run one way: core <- library <- commands):

    python -m acoid_jax.sweep --checkpoint RUN/checkpoint.npz --data DATASET \\
        --policy all --budgets 1:32 --rounds 8 --out runs/sweep
    python -m acoid_jax.sweep --checkpoint RUN --data DATASET --trace synthetic --rounds 3
    python -m acoid_jax.sweep --embeddings E.npz --policy ours,random --tau 0.1
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from acoid_jax import tracing
from acoid_jax.graph import same_object
from acoid_jax.matching import Match, ThresholdChoice, choose_threshold, coid
from acoid_jax.metrics import (
    Metrics,
    PairCounts,
    counts_from_matches,
    f1_score,
    interactions,
    safe_ratio,
    summarize,
)
from acoid_jax.sharing import (
    LAMBDA,
    POLICIES,
    POS_FLOATS,
    PairEmbeddings,
    pair_geometry,
    share_from_geometry,
)


class SweepResult(NamedTuple):
    metrics: Metrics  # fields [B_k, R, 3] (bytes_per_pair [B_k, R])
    budgets: jax.Array  # [B_k, R] int32 the per-round budgets swept
    totals: PairCounts  # [B_k, R, 2] integer counts summed over pairs (exact; for pooling)


class TraceResult(NamedTuple):
    budget: jax.Array  # [T] int32 nodes the trace allowed per frame (sum over rounds)
    sent: jax.Array  # [T] int32 nodes actually sent per frame (both senders)
    bytes_sent: jax.Array  # [T] int32 link bytes per frame
    precision: jax.Array  # [T, 3] over a trailing window of frames
    recall: jax.Array  # [T, 3]
    f1: jax.Array  # [T, 3]
    counts: PairCounts  # [T, 2] per-frame counts after the last round


# --------------------------------------------------------------------------- core


def _counts_one_budget(pair, geom, full: Match | None, budgets, key, tau, cfg) -> PairCounts:
    """PairCounts `[R, 2]` for one pair and one per-round budget `[R]`."""
    res = share_from_geometry(
        geom,
        budgets,
        policy=cfg["policy"],
        key=key,
        k_max=cfg["k_max"],
        lam=cfg["lam"],
        dim=pair.ego.m.shape[-1],
        itemsize=pair.ego.m.dtype.itemsize,
        resend_z=cfg["resend_z"],
        pos_floats=cfg["pos_floats"],
    )
    kw = cfg["match_kw"]

    def one(sc, se, inter, by):
        if full is None:  # Sinkhorn couples the received columns: match per round
            c = coid(pair, sc, se, tau, **kw)
            c2e, e2c = c.col_to_ego, c.ego_to_col
        else:  # the column softmax does not: mask the all-nodes match (identical numbers)
            c2e, e2c = (_restrict(m, s) for m, s in zip(full, (sc, se), strict=True))
        return counts_from_matches(pair, sc, se, c2e, e2c, inter, by)

    rounds = budgets.shape[0]
    return jax.vmap(one)(res.sent_col, res.sent_ego, interactions(rounds), res.bytes_sent)


def _restrict(m: Match, received) -> Match:
    return Match(m.best, jnp.where(received, m.prob, 0.0), m.matched & received)


def _pair_sweep(pair, budgets, key, tau, cfg) -> PairCounts:
    """PairCounts `[B_k, R, 2]` for one pair; geometry and softmax match computed once."""
    geom = pair_geometry(pair)
    full = None
    if cfg["match_kw"].get("method", "softmax") == "softmax":
        full = tuple(coid(pair, pair.col.mask, pair.ego.mask, tau, **cfg["match_kw"]))
    # the same key for every budget: common random numbers make budgets comparable
    return jax.vmap(lambda b: _counts_one_budget(pair, geom, full, b, key, tau, cfg))(budgets)


def _config(policy, k_max, lam, resend_z, match_kw, pos_floats=POS_FLOATS):
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {POLICIES}")
    return dict(
        policy=policy,
        k_max=k_max,
        lam=lam,
        resend_z=resend_z,
        pos_floats=pos_floats,
        match_kw=match_kw,
    )


def _as_round_budgets(budgets, rounds: int) -> jax.Array:
    b = jnp.asarray(budgets, jnp.int32)
    return jnp.broadcast_to(b[:, None], (b.shape[0], rounds)) if b.ndim == 1 else b


def sweep_embeddings(
    pairs: PairEmbeddings,
    budgets: jax.Array,
    rounds: int,
    policy: str,
    key: jax.Array,
    tau: float | jax.Array,
    *,
    k_max: int | None = None,
    lam: float = LAMBDA,
    resend_z: bool = True,
    pos_floats: int = POS_FLOATS,
    pair_batch: int | None = None,
    **match_kw,
) -> SweepResult:
    """Metrics for every (budget, interaction count).

    pairs: PairEmbeddings with a leading pair axis P; budgets: [B_k] int (k per round) or
    [B_k, R]; rounds: static R; key: one PRNG key (split per pair); tau: threshold.
    pair_batch: map over pairs in chunks of this size (memory) instead of one vmap.
    resend_z, pos_floats: the byte count (`sharing.share_from_geometry`).
    match_kw: `method`, `scale`, `dustbin`, `iters` of `matching.correspondence_probs`.
    Returns Metrics with fields [B_k, R, 3]: index r is "after r + 1 rounds".
    """
    cfg = _config(policy, k_max, lam, resend_z, match_kw, pos_floats)
    b = _as_round_budgets(budgets, rounds)
    n_pairs = pairs.ego.m.shape[0]
    keys = jax.random.split(key, n_pairs)
    per_pair = lambda pk: _pair_sweep(pk[0], b, pk[1], tau, cfg)  # noqa: E731
    if pair_batch is None:
        counts = jax.vmap(per_pair)((pairs, keys))
    else:
        counts = jax.lax.map(per_pair, (pairs, keys), batch_size=pair_batch)
    totals = jax.tree.map(lambda x: x.sum(0), counts)
    return SweepResult(summarize(counts), b, totals)


def make_sweep_fn(rounds: int, policy: str, **kw):
    """`jit(sweep_embeddings)` with static rounds/policy/options: fn(pairs, budgets, key,
    tau) -> SweepResult. `fn.n_traces()` counts how often it was traced (one per shape)."""
    name = ("sweep", object())  # this function's own counter

    def run(pairs, budgets, key, tau):
        tracing.count(name)
        return sweep_embeddings(pairs, budgets, rounds, policy, key, tau, **kw)

    fn = jax.jit(run)
    fn.n_traces = lambda: tracing.traces(name)
    return fn


def _windowed(x, window: int):
    """Trailing-window sums over axis 0 of `[T, ...]`."""
    c = jnp.cumsum(x, axis=0)
    shifted = jnp.concatenate([jnp.zeros_like(c[:window]), c[:-window]], axis=0)[: x.shape[0]]
    return c - shifted


def trace_embeddings(
    pairs: PairEmbeddings,
    budgets: jax.Array,
    policy: str,
    key: jax.Array,
    tau: float | jax.Array,
    *,
    window: int = 10,
    k_max: int | None = None,
    lam: float = LAMBDA,
    resend_z: bool = True,
    pos_floats: int = POS_FLOATS,
    **match_kw,
) -> TraceResult:
    """Dynamic bandwidth: one pair per frame `[T, ...]`, budgets `[T, R]` per frame.

    P/R/F1 at each frame pool the counts of the last `window` frames (one pair per frame
    is too noisy to plot); the counts of every frame are returned as they are.
    """
    cfg = _config(policy, k_max, lam, resend_z, match_kw, pos_floats)
    budgets = jnp.asarray(budgets, jnp.int32)
    keys = jax.random.split(key, pairs.ego.m.shape[0])

    def per_frame(pair, b, k):
        c = _pair_sweep(pair, b[None], k, tau, cfg)
        return jax.tree.map(lambda x: x[0, -1], c)  # the one budget, after the last round

    c = jax.vmap(per_frame)(pairs, budgets, keys)
    w = jax.tree.map(lambda x: _windowed(x, window), c._replace(bytes_sent=c.tp))
    p2, r2 = safe_ratio(w.tp, w.pred), safe_ratio(w.tp, w.gt)
    tb, pb, gb = w.tp.sum(-1), w.pred.sum(-1), w.gt.sum(-1)
    pb, rb = safe_ratio(tb, pb), safe_ratio(tb, gb)
    cat = lambda a, x: jnp.concatenate([a, x[:, None]], axis=-1)  # noqa: E731
    return TraceResult(
        budget=budgets.sum(-1),
        sent=c.sent.sum(-1),
        bytes_sent=c.bytes_sent,
        precision=cat(p2, pb),
        recall=cat(r2, rb),
        f1=cat(f1_score(p2, r2), f1_score(pb, rb)),
        counts=c,
    )


def make_trace_fn(policy: str, **kw):
    """`jit(trace_embeddings)`: fn(pairs, budgets [T, R], key, tau) -> TraceResult."""

    def run(pairs, budgets, key, tau):
        return trace_embeddings(pairs, budgets, policy, key, tau, **kw)

    return jax.jit(run)


def threshold_candidates(pairs, budgets, policy, key, *, lam=LAMBDA, k_max=None, **match_kw):
    """Validation candidates after the last round of `budgets [R]`:
    (prob [P, 2, O], correct [P, 2, O] bool, n_gt int) for `choose_threshold`."""

    def one(pair, k):
        res = share_from_geometry(
            pair_geometry(pair), budgets, policy=policy, key=k, k_max=k_max, lam=lam
        )
        c = coid(pair, res.sent_col[-1], res.sent_ego[-1], 0.0, **match_kw)
        out = []
        for m, recv, send in (
            (c.col_to_ego, pair.ego, pair.col),
            (c.ego_to_col, pair.col, pair.ego),
        ):
            same = same_object(recv.obj, recv.mask, send.obj, send.mask)
            hit = jnp.take_along_axis(same, m.best[None, :], axis=0)[0]
            out.append((m.prob, hit & (m.prob > 0), same.sum()))
        return tuple(jnp.stack(x) for x in zip(*out, strict=True))

    prob, correct, gt = jax.vmap(one)(pairs, jax.random.split(key, pairs.ego.m.shape[0]))
    return prob, correct, gt.sum()


def validation_threshold(pairs, budgets, policy, key, taus=None, **kw) -> ThresholdChoice:
    """τ with the best pooled F1 (both directions) on validation pairs at `budgets [R]`."""
    prob, correct, n_gt = threshold_candidates(
        pairs, jnp.asarray(budgets, jnp.int32), policy, key, **kw
    )
    return choose_threshold(prob, correct, n_gt, taus)


if __name__ == "__main__":  # `python -m acoid_jax.sweep`: the command lives in _sweep_cli
    from acoid_jax._sweep_cli import main

    raise SystemExit(main())
