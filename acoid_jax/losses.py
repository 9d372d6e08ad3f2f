"""Circle losses for CoID training (paper §III-C, Eqs. 14-15) and a matching metric.

For ONE pair, on the current-frame (t = T-1) embeddings of both vehicles; batch with
``jax.vmap`` at the call site. Embeddings are expected L2-normalised (the model's
default), so distances lie in [0, 2] and similarities in [-1, 1].

Paper loss (kind="paper"), for an anchor a with positives P(a) and negatives N(a):
    l(a) = log(1 + sum_{p in P} exp[gamma (D_ap - delta_p)^2]
                 + sum_{n in N} exp[gamma (delta_n - D_an)^2])
computed as logsumexp over {0} and the masked logits (gamma (D - delta)^2 reaches
40 * 1.8^2 = 130, past float32's exp overflow at 88.7).
    L = 1/4 (L_{G->G'}(D^node) + L_{G'->G}(D^node) + L_{G->G'}(D^graph) + L_{G'->G}(D^graph))
- L_{G'->G}(D^node): anchors = valid collaborator nodes i; positives = ego nodes j with
  corr[j, i]; negatives = the other valid ego nodes.
- L_{G'->G}(D^graph): one anchor, the collaborator's z'; positives = the covisible
  ego nodes (D_j = ||m_j - z'||), negatives = the valid ego nodes that are not covisible.
  (The ego scores exactly this distance when it chooses what to share, Eq. 11.)
The other direction swaps the roles. Which choice and why: docs/model.md.

Sun et al.'s circle loss (kind="sun"), on similarities s (cosine), margin m:
    l(a) = log(1 + sum_n exp[gamma a_n (s_n - m)] * sum_p exp[-gamma a_p (s_p - 1 + m)]),
    a_p = [1 + m - s_p]_+, a_n = [s_n + m]_+ (no gradient through a_p, a_n, as Sun et al.).
An anchor without a positive or without a negative contributes 0 in Sun's form.

Contrastive form (`contrastive_loss`, kind="contrastive"; ours, not the paper's), on
cosine similarities s with a temperature t:
    node term, per anchor a with positives P(a) among the other side's valid nodes V:
        l(a) = logsumexp_{v in V} s_av / t - logsumexp_{p in P} s_ap / t
    (softmax cross-entropy of the true match; InfoNCE), both directions;
    covisibility term, per valid node i against the other side's graph embedding z':
        BCE(sigmoid(s(m_i, z') / t), covisible_i), both directions.
    L = mean over node anchors + covis_weight * mean over covisibility nodes
        (+ spread_weight * sum of squared non-match cosines / valid nodes, `spread_term`).
Unlike Eq. 14 it does not ask z to lie within delta_p of every covisible node: only on
the positive side of a logistic boundary, which a mean embedding can satisfy; and the
node term is the softmax the matcher (Eq. 13) applies at test time.

Paper node term + covisibility (`paper_covis_loss`, kind="paper_covis"; ours): Eq. 14's
node-node terms (both directions, averaged over the valid anchors) plus the logistic
covisibility term above in place of Eq. 14's node-graph terms.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from acoid_jax import nn

__all__ = [
    "coid_loss",
    "circle_terms",
    "contrastive_loss",
    "covisibility_term",
    "spread_term",
    "paper_covis_loss",
    "pair_loss",
    "node_match_accuracy",
    "pairwise_distance",
]

CIRCLE_KINDS = ("paper", "sun")
KINDS = (*CIRCLE_KINDS, "contrastive", "paper_covis")


def pairwise_distance(a: Array, b: Array) -> Array:
    """Euclidean distances with a finite gradient at 0 (double-where sqrt).

    a: [N, D], b: [M, D] -> [N, M]
    """
    sq = jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * (a @ b.T)
    sq = jnp.maximum(sq, 0.0)  # cancellation can leave tiny negatives
    pos = sq > 0
    # `sq * 0` rather than 0: a NaN embedding must give a NaN distance (and loss) so that
    # training stops on it, instead of silently reading as distance 0.
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), sq * 0.0)


_masked_lse = nn.masked_logsumexp


def _paper_terms(dist: Array, pos: Array, neg: Array, *, gamma, delta_p, delta_n, hinge):
    """Eq. 14 per anchor: log(1 + sum_p exp[g(D-dp)^2] + sum_n exp[g(dn-D)^2]).

    dist, pos, neg: [A, N] -> [A]
    """
    dp, dn = dist - delta_p, delta_n - dist
    if hinge:  # the Predator/GeoTransformer form this loss descends from
        dp, dn = jnp.maximum(dp, 0.0), jnp.maximum(dn, 0.0)
    logits = jnp.where(pos, gamma * dp * dp, gamma * dn * dn)
    valid = pos | neg
    lse, any_ = _masked_lse(logits, valid)
    # log(1 + e^lse) = softplus(lse); 0 when the anchor has no candidate at all.
    return jnp.where(any_, jax.nn.softplus(lse), 0.0)


def _sun_terms(sim: Array, pos: Array, neg: Array, *, gamma, margin):
    """Sun et al. (2020) circle loss per anchor. sim, pos, neg: [A, N] -> [A]"""
    a_p = jax.lax.stop_gradient(jnp.maximum(1.0 + margin - sim, 0.0))
    a_n = jax.lax.stop_gradient(jnp.maximum(sim + margin, 0.0))
    lse_p, has_p = _masked_lse(-gamma * a_p * (sim - (1.0 - margin)), pos)
    lse_n, has_n = _masked_lse(gamma * a_n * (sim - margin), neg)
    both = has_p & has_n
    return jnp.where(both, jax.nn.softplus(jnp.where(both, lse_p + lse_n, 0.0)), 0.0)


def circle_terms(
    anchors: Array,
    anchor_mask: Array,
    cands: Array,
    pos: Array,
    neg: Array,
    *,
    kind: str = "paper",
    gamma: float = 40.0,
    delta_p: float = 0.2,
    delta_n: float = 1.4,
    margin: float = 0.25,
    hinge: bool = False,
) -> Array:
    """Sum over valid anchors of the per-anchor circle loss.

    anchors: [A, D], anchor_mask: [A] bool, cands: [N, D], pos/neg: [A, N] bool
    returns: scalar
    """
    pos, neg = pos & anchor_mask[:, None], neg & anchor_mask[:, None]
    if kind == "paper":
        dist = pairwise_distance(anchors, cands)
        terms = _paper_terms(
            dist, pos, neg, gamma=gamma, delta_p=delta_p, delta_n=delta_n, hinge=hinge
        )
    elif kind == "sun":
        terms = _sun_terms(anchors @ cands.T, pos, neg, gamma=gamma, margin=margin)
    else:
        raise ValueError(f"unknown circle loss {kind!r}; allowed: {', '.join(CIRCLE_KINDS)}")
    return jnp.sum(jnp.where(anchor_mask, terms, 0.0))


def coid_loss(
    m_ego: Array,
    mask_ego: Array,
    z_ego: Array,
    m_col: Array,
    mask_col: Array,
    z_col: Array,
    corr: Array,
    cov_ego: Array,
    cov_col: Array,
    *,
    kind: str = "paper",
    gamma: float = 40.0,
    delta_p: float = 0.2,
    delta_n: float = 1.4,
    margin: float = 0.25,
    hinge: bool = False,
) -> Array:
    """The paper's Eq. 15: a quarter of node-node and node-graph losses, both directions.

    m_ego: [O, D] ego current-frame node embeddings, mask_ego: [O] bool, z_ego: [D]
    m_col, mask_col, z_col: the same for the collaborator
    corr: [O_ego, O_col] bool ground-truth correspondences (graph.correspondence)
    cov_ego: [O_ego], cov_col: [O_col] bool covisible nodes (graph.covisible)
    kind: "paper" (Eq. 14 on distances; gamma, delta_p, delta_n, hinge) or
          "sun" (Sun et al. on similarities; gamma, margin)
    returns: scalar loss (summed over anchors, as Eq. 14)
    """
    kw = dict(kind=kind, gamma=gamma, delta_p=delta_p, delta_n=delta_n, margin=margin, hinge=hinge)
    corr = corr & mask_ego[:, None] & mask_col[None, :]
    cov_ego, cov_col = cov_ego & mask_ego, cov_col & mask_col
    # Node-node: anchors of one graph against the valid nodes of the other.
    col_to_ego = circle_terms(m_col, mask_col, m_ego, corr.T, mask_ego[None] & ~corr.T, **kw)
    ego_to_col = circle_terms(m_ego, mask_ego, m_col, corr, mask_col[None] & ~corr, **kw)
    # Node-graph: the other graph's z as the single anchor against this graph's nodes.
    has_col, has_ego = jnp.any(mask_col)[None], jnp.any(mask_ego)[None]
    neg_ego, neg_col = (mask_ego & ~cov_ego)[None], (mask_col & ~cov_col)[None]
    g_col_to_ego = circle_terms(z_col[None], has_col, m_ego, cov_ego[None], neg_ego, **kw)
    g_ego_to_col = circle_terms(z_ego[None], has_ego, m_col, cov_col[None], neg_col, **kw)
    return 0.25 * (col_to_ego + ego_to_col + g_col_to_ego + g_ego_to_col)


def _info_nce(sim: Array, pos: Array, valid: Array) -> tuple[Array, Array]:
    """Per-anchor softmax cross-entropy of the positives among the valid candidates.

    sim: [A, N] logits, pos: [A, N] bool (subset of valid), valid: [A, N] bool
    returns: (loss [A], has_positive [A] bool); 0 where an anchor has no positive.
    """
    lse_all, _ = _masked_lse(sim, valid)
    lse_pos, has = _masked_lse(sim, pos & valid)
    return jnp.where(has, lse_all - lse_pos, 0.0), has


def _bce_logits(logit: Array, label: Array) -> Array:
    """Binary cross-entropy of sigmoid(logit) against a bool label, stable form."""
    return jax.nn.softplus(logit) - jnp.where(label, logit, 0.0)


def contrastive_loss(
    m_ego: Array,
    mask_ego: Array,
    z_ego: Array,
    m_col: Array,
    mask_col: Array,
    z_col: Array,
    corr: Array,
    cov_ego: Array,
    cov_col: Array,
    *,
    temperature: float = 0.1,
    covis_weight: float = 1.0,
    spread_weight: float = 0.0,
) -> Array:
    """Softmax cross-entropy of the true matches (both directions) plus a logistic
    covisibility term on cos(m_i, z') (both directions), plus `spread_weight` times
    the decorrelation term `spread_term`; see the module docstring.

    Arguments as `coid_loss`. Returns a scalar: the mean over node anchors that have a
    match, plus `covis_weight` times the mean over valid nodes, plus `spread_weight`
    times the squared non-match cosines per valid node; 0 for an empty pair.
    """
    corr = corr & mask_ego[:, None] & mask_col[None, :]
    cov_ego, cov_col = cov_ego & mask_ego, cov_col & mask_col
    cos = m_ego @ m_col.T  # [O_ego, O_col]
    sim = cos / temperature
    valid = mask_ego[:, None] & mask_col[None, :]
    e2c, has_e = _info_nce(sim, corr, valid)  # ego anchors over collaborator nodes
    c2e, has_c = _info_nce(sim.T, corr.T, valid.T)
    n_anchor = jnp.sum(has_e) + jnp.sum(has_c)
    node = (jnp.sum(e2c) + jnp.sum(c2e)) / jnp.maximum(n_anchor, 1).astype(sim.dtype)
    covis = covisibility_term(m_ego, mask_ego, z_ego, m_col, mask_col, z_col, cov_ego, cov_col,
                              temperature=temperature)  # fmt: skip
    spread = spread_term(cos, valid & ~corr, mask_ego, mask_col)
    return node + covis_weight * covis + spread_weight * spread


def spread_term(sim: Array, negative: Array, mask_ego: Array, mask_col: Array) -> Array:
    """Sum of squared cosines over the non-matching valid cross pairs, per valid node
    of both sides (0 for an empty pair).

    Why: the receiver ranks its nodes by cos(m'_j, z) with z a weighted mean of the
    sender's nodes, so every non-match cosine adds crosstalk to that score; InfoNCE
    only asks the match to beat them, not for them to be near 0 (docs/model.md).
    sim: [O_ego, O_col] cosines, negative: [O_ego, O_col] bool
    """
    total = jnp.sum(jnp.where(negative, sim * sim, 0.0))
    n_node = jnp.sum(mask_ego) + jnp.sum(mask_col)
    return total / jnp.maximum(n_node, 1).astype(sim.dtype)


def covisibility_term(m_ego, mask_ego, z_ego, m_col, mask_col, z_col, cov_ego, cov_col, *,
                      temperature: float = 0.1) -> Array:  # fmt: skip
    """Mean over the valid nodes of both sides of BCE(sigmoid(cos(m_i, z') / t),
    covisible_i), z' the other side's graph embedding; 0 for an empty pair."""
    cov_ego, cov_col = cov_ego & mask_ego, cov_col & mask_col
    logit_e = (m_ego @ z_col) / temperature  # ego node i vs the collaborator's z'
    logit_c = (m_col @ z_ego) / temperature
    bce = jnp.sum(jnp.where(mask_ego, _bce_logits(logit_e, cov_ego), 0.0)) + jnp.sum(
        jnp.where(mask_col, _bce_logits(logit_c, cov_col), 0.0)
    )
    n_node = jnp.sum(mask_ego) + jnp.sum(mask_col)
    return bce / jnp.maximum(n_node, 1).astype(logit_e.dtype)


def paper_covis_loss(
    m_ego: Array,
    mask_ego: Array,
    z_ego: Array,
    m_col: Array,
    mask_col: Array,
    z_col: Array,
    corr: Array,
    cov_ego: Array,
    cov_col: Array,
    *,
    gamma: float = 40.0,
    delta_p: float = 0.2,
    delta_n: float = 1.4,
    hinge: bool = False,
    temperature: float = 0.1,
    covis_weight: float = 1.0,
) -> Array:
    """The paper's node-node term (Eq. 14 on D^node, both directions, averaged over the
    valid anchors) plus the logistic covisibility term of `contrastive_loss` in place of
    the paper's node-graph term. Arguments as `coid_loss`; a scalar, 0 for an empty pair.

    Why: Eq. 14's absolute margins (positives within delta_p, every negative beyond
    delta_n) make a node without a match far from all candidates, which a global match
    threshold τ can use; the node-graph part of Eq. 14 asks one z to lie within delta_p of
    every covisible node, which the logistic term does not (docs/model.md).
    """
    kw = dict(kind="paper", gamma=gamma, delta_p=delta_p, delta_n=delta_n, hinge=hinge)
    corr = corr & mask_ego[:, None] & mask_col[None, :]
    col_to_ego = circle_terms(m_col, mask_col, m_ego, corr.T, mask_ego[None] & ~corr.T, **kw)
    ego_to_col = circle_terms(m_ego, mask_ego, m_col, corr, mask_col[None] & ~corr, **kw)
    n_anchor = jnp.sum(mask_ego) + jnp.sum(mask_col)
    node = (col_to_ego + ego_to_col) / jnp.maximum(n_anchor, 1).astype(m_ego.dtype)
    covis = covisibility_term(m_ego, mask_ego, z_ego, m_col, mask_col, z_col, cov_ego, cov_col,
                              temperature=temperature)  # fmt: skip
    return node + covis_weight * covis


def pair_loss(kind: str, *args: Array, **opts) -> Array:
    """The training loss `kind` (one of KINDS) of one pair; arguments as `coid_loss`.

    opts: gamma, delta_p, delta_n, margin, hinge for the circle forms; temperature,
    covis_weight for "contrastive" (options of the other forms are ignored).
    """
    if kind == "contrastive":
        keep = ("temperature", "covis_weight", "spread_weight")
        return contrastive_loss(*args, **{k: v for k, v in opts.items() if k in keep})
    if kind == "paper_covis":
        keep = ("gamma", "delta_p", "delta_n", "hinge", "temperature", "covis_weight")
        return paper_covis_loss(*args, **{k: v for k, v in opts.items() if k in keep})
    if kind not in CIRCLE_KINDS:
        raise ValueError(f"unknown loss kind {kind!r}; allowed: {', '.join(KINDS)}")
    keep = ("gamma", "delta_p", "delta_n", "margin", "hinge")
    return coid_loss(*args, kind=kind, **{k: v for k, v in opts.items() if k in keep})


def node_match_accuracy(
    m_ego: Array, mask_ego: Array, m_col: Array, mask_col: Array, corr: Array
) -> tuple[Array, Array]:
    """Hits and count of collaborator covisible nodes whose best ego match is right.

    For each valid collaborator node j with a correspondence, the ego node
    argmax_i m_i . m'_j over valid ego nodes (Eq. 13's A) is checked against corr.
    m_ego: [O, D], mask_ego: [O], m_col: [O, D], mask_col: [O], corr: [O_ego, O_col]
    returns: (hits, count) float32 scalars; sum them over a batch, then divide.
    """
    corr = corr & mask_ego[:, None] & mask_col[None, :]
    sim = jnp.where(mask_ego[:, None], m_ego @ m_col.T, jnp.finfo(m_ego.dtype).min)
    best = jnp.argmax(sim, axis=0)  # [O_col]
    hit = jnp.take_along_axis(corr, best[None], axis=0)[0]
    query = jnp.any(corr, axis=0)
    return jnp.sum(hit & query, dtype=jnp.float32), jnp.sum(query, dtype=jnp.float32)
