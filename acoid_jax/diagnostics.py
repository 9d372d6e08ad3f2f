"""Learning-free references and budget-free diagnostics of current-frame embeddings.

A trained model is only worth reporting next to what its inputs give without learning.
The references turn a dataset's raw appearance descriptors into `PairEmbeddings`, so
that every protocol (sharing rounds, matching, metrics, sweeps) scores them exactly as
it scores a model:

* ``appearance``: m = the L2-normalised appearance descriptor of the current frame;
* ``appearance_mean``: m = the L2-normalised mean of a slot's appearance over the valid
  frames of its window (the temporal cue, without learning);

and z = the L2-normalised mean of the valid m of the graph, in both.

Two diagnostics that need no budget and no threshold:

* node accuracy: the share of collaborator nodes with a true match on the ego whose
  argmax_i m_i . m'_j over the valid ego nodes is that match (`losses.node_match_accuracy`);
* covisibility retrieval AUC: how well cos(m_i, z') ranks a vehicle's covisible nodes
  (those the other one also sees) above the rest -- the graph term the sender ranks by
  (Eq. 11). Pooled over both directions and every pair; ties count one half.
  `retrieval_ceilings` scores the same nodes against other queries (the mean of the
  other side's nodes, the mean of its covisible ones, the best single node) to tell
  whether a low AUC is the graph embedding's or the node embeddings'; `match_contrast`
  measures how far true matches stand out of the non-match cosines (the crosstalk in
  a mean-like z).

Host-side NumPy over whole splits, except the per-pair accuracy (vmapped).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax.losses import node_match_accuracy
from acoid_jax.sharing import Embeddings, PairEmbeddings

REFERENCES = ("appearance", "appearance_mean")
REFERENCE_TITLES = {
    "appearance": "raw appearance, current frame",
    "appearance_mean": "raw appearance, temporal mean",
}


def appearance_dim(feat_dim: int, features: str) -> int:
    """How many leading node features are the appearance descriptor.

    features: the dataset's `data.features` ("appearance" or "appearance+class+size",
    whose class one-hot and 3 log sizes follow the descriptor).
    """
    if features == "appearance":
        return int(feat_dim)
    from acoid_jax.sim.sensor import CLASS_NAMES

    dim = int(feat_dim) - len(CLASS_NAMES) - 3
    if dim <= 0:
        raise ValueError(f"features {features!r} with F={feat_dim} leave no appearance part")
    return dim


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


def reference_side(feat, mask, obj, kind: str, dim: int) -> Embeddings:
    """Reference embeddings of a batch of windows.

    feat: [P, T, O, F], mask: [P, T, O] bool, obj: [P, T, O] int; kind in REFERENCES;
    dim: the appearance part feat[..., :dim].
    returns: Embeddings with m [P, O, dim], mask [P, O], z [P, dim], obj [P, O]
    """
    app = np.asarray(feat, np.float32)[..., :dim]
    mask = np.asarray(mask, bool)
    cur = mask[:, -1]
    if kind == "appearance":
        m = app[:, -1]
    elif kind == "appearance_mean":
        w = mask[..., None].astype(np.float32)
        m = (app * w).sum(1) / np.maximum(w.sum(1), 1.0)
    else:
        raise ValueError(f"unknown reference {kind!r}; allowed: {', '.join(REFERENCES)}")
    m = np.where(cur[..., None], _unit(m), 0.0).astype(np.float32)
    cnt = np.maximum(cur.sum(-1, keepdims=True), 1).astype(np.float32)
    z = _unit(m.sum(1) / cnt).astype(np.float32)
    o = np.where(cur, np.asarray(obj)[:, -1], -1).astype(np.int32)
    return Embeddings(m=jnp.asarray(m), mask=jnp.asarray(cur), z=jnp.asarray(z), obj=jnp.asarray(o))


def reference_embeddings(data, kind: str, features: str) -> PairEmbeddings:
    """The reference `kind` for every pair of `data` (a `data.PairData`); `features` is
    the dataset's `data.features` (it locates the appearance part)."""
    dim = appearance_dim(data.ego.feat.shape[-1], features)
    side = lambda g: reference_side(g.feat, g.mask, g.obj, kind, dim)  # noqa: E731
    return PairEmbeddings(ego=side(data.ego), col=side(data.collab))


# --------------------------------------------------------------------------- diagnostics


def _matches(pairs: PairEmbeddings) -> jax.Array:
    """[P, O_ego, O_col] bool: valid slots with equal object ids >= 0."""
    e, c = pairs.ego, pairs.col
    same = (e.obj[:, :, None] == c.obj[:, None, :]) & (e.obj[:, :, None] >= 0)
    return same & e.mask[:, :, None] & c.mask[:, None, :]


def node_accuracy(pairs: PairEmbeddings) -> float:
    """Share of collaborator nodes with a true ego match whose argmax is that match."""
    e, c = pairs.ego, pairs.col
    hits, count = jax.vmap(node_match_accuracy)(e.m, e.mask, c.m, c.mask, _matches(pairs))
    n = float(jnp.sum(count))
    return float(jnp.sum(hits)) / n if n else float("nan")


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC AUC (Mann-Whitney U / (n_pos n_neg)), ties counted one half; NaN if a class
    is empty. scores: [N] float, labels: [N] bool."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="stable")
    s = scores[order]
    ranks = np.empty(len(s), np.float64)
    # average rank over each run of equal scores
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    ends = np.r_[starts[1:], len(s)]
    avg = (starts + ends + 1) / 2.0  # 1-based mean rank of the run
    ranks[order] = np.repeat(avg, ends - starts)
    u = ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def retrieval_auc(pairs: PairEmbeddings) -> float:
    """AUC of cos(m_i, z') for "node i is covisible" over every valid node of both sides
    (each side's nodes scored against the other side's z)."""
    return _pooled_auc(pairs, _query_score("z"))


def _sides(pairs: PairEmbeddings):
    """Per direction (own side, other side): NumPy (m, mask, covisible [P, O]) of the
    scored side and (m, mask, covisible, z) of the other; covisible = a valid slot whose
    object the other side also holds in a valid slot."""
    for own, other in ((pairs.col, pairs.ego), (pairs.ego, pairs.col)):
        m, mask, obj = (np.asarray(a) for a in (own.m, own.mask, own.obj))
        om, omask, oobj = (np.asarray(a) for a in (other.m, other.mask, other.obj))
        same = (obj[:, :, None] == oobj[:, None, :]) & (obj[:, :, None] >= 0)
        same &= mask[:, :, None] & omask[:, None, :]  # [P, O_own, O_other]
        yield (m, mask, same.any(2)), (om, omask, same.any(1), np.asarray(other.z))


def _pooled_auc(pairs: PairEmbeddings, score) -> float:
    """AUC of `score(own, other) -> [P, O]` for "covisible", pooled over both directions
    and every valid node, as `retrieval_auc`."""
    scores, labels = [], []
    for own, other in _sides(pairs):
        _, mask, covisible = own
        scores.append(score(own, other)[mask])
        labels.append(covisible[mask])
    return auc(np.concatenate(scores), np.concatenate(labels))


def _query_score(kind: str):
    def score(own, other):
        m, (om, omask, ocov, z) = own[0], other
        if kind == "any_node":
            sim = np.einsum("pod,pqd->poq", m, om)
            return np.where(omask[:, None, :], sim, -np.inf).max(-1)
        pick = {"mean": omask, "oracle": ocov}.get(kind)
        q = z if pick is None else _unit((om * pick[..., None]).sum(1))
        return np.einsum("pod,pd->po", m, q)

    return score


RETRIEVAL_QUERIES = ("z", "mean", "oracle", "any_node")


def covisible_share(pairs: PairEmbeddings) -> float:
    """Share of the valid nodes of both sides that are covisible (the AUC's positives)."""
    labels = [covisible[mask] for (_, mask, covisible), _ in _sides(pairs)]
    return float(np.concatenate(labels).mean())


def retrieval_ceilings(pairs: PairEmbeddings) -> dict[str, float]:
    """Covisibility retrieval AUC of the same node embeddings m under other queries than
    the other side's graph embedding z', to tell where the AUC is lost:

    * "z": cos(m_i, z'), the protocol's score (= `retrieval_auc`);
    * "mean": against the normalised mean of the other side's valid m' (a learning-free z');
    * "oracle": against the normalised mean of the other side's *covisible* m' (one
      vector that knows the answer);
    * "any_node": max_j cos(m_i, m'_j) over the other side's valid nodes (no single
      vector: what the node embeddings themselves hold).
    """
    return {k: _pooled_auc(pairs, _query_score(k)) for k in RETRIEVAL_QUERIES}


def match_contrast(pairs: PairEmbeddings) -> dict[str, float]:
    """How far the true matches stand out of the crosstalk, over the valid cross pairs
    (ego i, collaborator j) of every pair: the mean cosine of true matches, the mean and
    standard deviation of the other cosines, and `contrast` = match mean / non-match std.

    Why: the receiver's score cos(m'_j, z) with z a mean of ~n sender nodes is one
    match cosine plus ~n non-match ones, so the retrieval AUC falls with n and rises
    with the contrast (docs/model.md, session 11). NaN where a kind is absent.
    """
    e, c = pairs.ego, pairs.col
    sim = np.einsum("pod,pqd->poq", np.asarray(e.m, np.float64), np.asarray(c.m, np.float64))
    match = np.asarray(_matches(pairs))
    other = np.asarray(e.mask)[:, :, None] & np.asarray(c.mask)[:, None, :] & ~match
    pos, neg = sim[match], sim[other]
    nan = float("nan")
    out = {
        "match_mean": float(pos.mean()) if pos.size else nan,
        "nonmatch_mean": float(neg.mean()) if neg.size else nan,
        "nonmatch_std": float(neg.std()) if neg.size > 1 else nan,
    }
    out["contrast"] = out["match_mean"] / out["nonmatch_std"] if out["nonmatch_std"] > 0 else nan
    return out


def diagnose(pairs: PairEmbeddings) -> dict[str, float]:
    """{"node_acc", "retrieval_auc"} of a split's embeddings."""
    return {"node_acc": node_accuracy(pairs), "retrieval_auc": retrieval_auc(pairs)}


PLATEAU = 0.005  # node accuracy within which later evaluations count as no better


def plateau_step(rows: list[dict], key: str = "val_node_acc") -> int:
    """Where a learning curve stops improving: the first evaluated step after which no
    later evaluation beats its `key` (validation node accuracy, or e.g.
    "val_retrieval_auc") by more than PLATEAU (rows: training-log rows with "step" and
    `key`, in step order)."""
    rows = [r for r in rows if key in r]
    if not rows:
        raise ValueError(f"no evaluated rows ({key}) to find a plateau in")
    acc = [r[key] for r in rows]
    for i, a in enumerate(acc):
        if all(b <= a + PLATEAU for b in acc[i + 1 :]):
            return rows[i]["step"]
    return rows[-1]["step"]
