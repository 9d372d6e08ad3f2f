"""CoID metrics (paper §IV-A; DESIGN "Metrics"); definitions in full in docs/sharing.md.

Directions: index 0 = collaborator → ego (the ego receives the collaborator's nodes and
predicts; the paper's "query" side is the collaborator), index 1 = ego → collaborator,
index 2 = both (pooled).

Per pair and direction (`PairCounts`, a trailing axis of 2):

* tp — predicted correspondences (received node j, own node i*) with equal object ids >= 0;
* pred — predicted correspondences (matched received nodes);
* gt — ground-truth correspondences: valid current-frame slot pairs with equal id >= 0,
  over ALL of the sender's nodes, not only the received ones (so sharing limits recall);
* sent — nodes the sender has sent so far (= #Interact · #Shared);
* interact — the sender's sending rounds so far (#Interact);
* query — the sender's valid current-frame slots (#Query);
* covis — the sender's covisible nodes (their id is valid on the receiver's current frame);
* covis_sent — covisible nodes among those sent.

Dataset metrics (`summarize`): precision = Σtp/Σpred, recall = Σtp/Σgt (sums over the set,
not means of per-pair ratios), F1 = 2PR/(P+R); BIS = recall_pair · #Query / (#Interact ·
#Shared) per pair, then averaged over the pairs where it is defined (gt > 0 and the sender
had a sending round), NaN where no pair defines it; BIS = 0 when a sender had rounds but
sent nothing. "both" pools the
sums of the two directions (its recall equals the mean of the two recalls, since gt is
symmetric) and averages BIS over every defined (pair, direction).
Covisible retrieval: precision = Σcovis_sent/Σsent, recall = Σcovis_sent/Σcovis.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from acoid_jax.graph import same_object
from acoid_jax.matching import Match, coid
from acoid_jax.sharing import PairEmbeddings, ShareResult

DIRECTIONS = ("col_to_ego", "ego_to_col", "both")


class PairCounts(NamedTuple):
    """Counts for one pair; direction-wise fields end in an axis of 2 (col→ego, ego→col)."""

    tp: jax.Array  # [..., 2] int32 correct predicted correspondences
    pred: jax.Array  # [..., 2] int32 predicted correspondences
    gt: jax.Array  # [..., 2] int32 ground-truth correspondences
    sent: jax.Array  # [..., 2] int32 nodes the sender has sent
    interact: jax.Array  # [..., 2] int32 the sender's sending rounds
    query: jax.Array  # [..., 2] int32 the sender's valid current-frame slots
    covis: jax.Array  # [..., 2] int32 the sender's covisible nodes
    covis_sent: jax.Array  # [..., 2] int32 covisible nodes among the sent ones
    bytes_sent: jax.Array  # [...] int32 link bytes (both senders, round 0 included; a node
    #   carries its position, sharing.node_bytes)


class Metrics(NamedTuple):
    """Dataset metrics; every field ends in an axis of 3 = DIRECTIONS except bytes."""

    precision: jax.Array  # [..., 3]
    recall: jax.Array  # [..., 3]
    f1: jax.Array  # [..., 3]
    bis: jax.Array  # [..., 3]
    covis_precision: jax.Array  # [..., 3] covisible share of the sent nodes
    covis_recall: jax.Array  # [..., 3] sent share of the covisible nodes
    sent_per_pair: jax.Array  # [..., 3] mean nodes sent per pair (both = sum of the two)
    bytes_per_pair: jax.Array  # [...] mean link bytes per pair


def safe_ratio(a, b):
    """a / b with 0 where b == 0 (double where: no NaN, no inf)."""
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    return jnp.where(b > 0, a / jnp.where(b > 0, b, 1.0), 0.0)


def f1_score(p, r):
    """2PR / (P + R), 0 where both are 0."""
    return safe_ratio(2.0 * p * r, p + r)


def direction_counts(recv_obj, recv_mask, send_obj, send_mask, sent, m: Match):
    """Counts for one direction sender → receiver (ids `[O]`, masks `[O]`, `sent [O]`).

    Returns (tp, pred, gt, sent, query, covis, covis_sent) as int32 scalars.
    """
    same = same_object(recv_obj, recv_mask, send_obj, send_mask)  # [O_recv, O_send]
    hit = jnp.take_along_axis(same, m.best[None, :], axis=0)[0]  # [O_send]
    covisible = same.any(0)
    sent = sent & send_mask
    i32 = lambda x: x.sum(dtype=jnp.int32)  # noqa: E731
    return (
        i32(m.matched & hit),
        i32(m.matched),
        i32(same),
        i32(sent),
        i32(send_mask),
        i32(covisible),
        i32(sent & covisible),
    )


def interactions(rounds: int) -> jax.Array:
    """`[R, 2]` sending rounds of (collaborator, ego) within the first n = 1..R rounds."""
    n = jnp.arange(1, rounds + 1)
    return jnp.stack([(n + 1) // 2, n // 2], axis=-1).astype(jnp.int32)


def counts_from_matches(
    pair: PairEmbeddings, sent_col, sent_ego, c2e: Match, e2c: Match, interact, bytes_sent
) -> PairCounts:
    """PairCounts for one pair at one interaction count (scalars / `[2]`)."""
    ego, col = pair.ego, pair.col
    a = direction_counts(ego.obj, ego.mask, col.obj, col.mask, sent_col, c2e)
    b = direction_counts(col.obj, col.mask, ego.obj, ego.mask, sent_ego, e2c)
    tp, pred, gt, sent, query, covis, covis_sent = (
        jnp.stack([x, y]) for x, y in zip(a, b, strict=True)
    )
    return PairCounts(tp, pred, gt, sent, interact, query, covis, covis_sent, bytes_sent)


def pair_counts(pair: PairEmbeddings, res: ShareResult, tau, **match_kw) -> PairCounts:
    """Counts `[R, 2]` for one pair after every round 1..R (matching per round)."""

    def one(sc, se, inter, by):
        c = coid(pair, sc, se, tau, **match_kw)
        return counts_from_matches(pair, sc, se, c.col_to_ego, c.ego_to_col, inter, by)

    rounds = res.sent_col.shape[0]
    return jax.vmap(one)(res.sent_col, res.sent_ego, interactions(rounds), res.bytes_sent)


def _with_both(x2, both):
    return jnp.concatenate([x2, both[..., None]], axis=-1)


def _bis(c: PairCounts):
    """Per-pair BIS `[P, ..., 2]` and where it is defined."""
    defined = (c.gt > 0) & (c.interact > 0)
    value = safe_ratio(c.tp, c.gt) * safe_ratio(c.query, c.sent)
    return jnp.where(defined, value, 0.0), defined


def _mean_defined(total, n):
    """Mean over defined instances; NaN where none is defined (e.g. the ego after 1 round)."""
    return jnp.where(n > 0, safe_ratio(total, n), jnp.nan)


def summarize(c: PairCounts) -> Metrics:
    """Reduce over the leading pair axis: `PairCounts [P, ..., 2]` -> `Metrics [..., 3]`."""
    s = jax.tree.map(lambda x: x.sum(0), c)
    # pool the two directions (bytes have no direction axis and are left as they are)
    both = jax.tree.map(lambda x: x.sum(-1), s._replace(bytes_sent=s.tp))
    p2, r2 = safe_ratio(s.tp, s.pred), safe_ratio(s.tp, s.gt)
    pb, rb = safe_ratio(both.tp, both.pred), safe_ratio(both.tp, both.gt)
    bis, defined = _bis(c)
    bis_sum, n_def = bis.sum(0), defined.sum(0)
    n_pairs = c.tp.shape[0]
    return Metrics(
        precision=_with_both(p2, pb),
        recall=_with_both(r2, rb),
        f1=_with_both(f1_score(p2, r2), f1_score(pb, rb)),
        bis=_with_both(
            _mean_defined(bis_sum, n_def), _mean_defined(bis_sum.sum(-1), n_def.sum(-1))
        ),
        covis_precision=_with_both(
            safe_ratio(s.covis_sent, s.sent), safe_ratio(both.covis_sent, both.sent)
        ),
        covis_recall=_with_both(
            safe_ratio(s.covis_sent, s.covis), safe_ratio(both.covis_sent, both.covis)
        ),
        sent_per_pair=_with_both(s.sent / n_pairs, both.sent / n_pairs),
        bytes_per_pair=s.bytes_sent / n_pairs,
    )
