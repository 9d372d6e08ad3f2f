"""The receiver's final correspondence identification (paper Eq. 13, Algorithm 1 line 12).

For one direction: the receiver holds its own current-frame nodes `m [O, D]` (valid
`mask [O]`) and the nodes received from the other side, `m_recv [O', D]` of which
`received [O']` are actually held. A = m m_recvᵀ; Y = softmax over the receiver's own
nodes for every received node (a column softmax, masked with `finfo.min`); received node
j is matched to i* = argmax_i Y_ij when Y_i*j >= τ. A received node yields at most one
correspondence; two received nodes may pick the same own node (no one-to-one constraint,
as in the paper).

`method="sinkhorn"` replaces the column softmax by a log-domain Sinkhorn with a dustbin
row and column (SuperGlue style); its dustbin score may be a fixed float or a learned
array.

Written for one pair and one direction; `coid` runs both directions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from acoid_jax import nn
from acoid_jax.sharing import PairEmbeddings

METHODS = ("softmax", "sinkhorn")


class Match(NamedTuple):
    """Per received node j: its best own node and probability."""

    best: jax.Array  # [O'] int32 index of the receiver's own node i* = argmax_i Y_ij
    prob: jax.Array  # [O'] float Y_i*j (0 for nodes not received)
    matched: jax.Array  # [O'] bool received & prob >= tau


class CoID(NamedTuple):
    """Both directions of one pair."""

    col_to_ego: Match  # the ego receives collaborator nodes (arrays over collaborator slots)
    ego_to_col: Match  # the collaborator receives ego nodes (arrays over ego slots)


class ThresholdChoice(NamedTuple):
    tau: jax.Array  # [] the τ with the best F1 on the grid (the smallest one on ties)
    f1: jax.Array  # [] that F1
    taus: jax.Array  # [G] the grid
    f1_grid: jax.Array  # [G] F1 at every τ


def _column_softmax(logits: jax.Array, mask: jax.Array) -> jax.Array:
    """Softmax over axis 0 restricted to `mask [O]`; an all-masked column gives zeros."""
    return nn.masked_softmax(logits, mask[:, None], axis=0)


def _masked_lse(x: jax.Array, mask: jax.Array, axis: int) -> jax.Array:
    """logsumexp over `mask`ed entries; 0 where a row/column has none (keeps NaN away)."""
    return nn.masked_logsumexp(x, mask, axis)[0]


def sinkhorn_probs(
    logits: jax.Array,
    row_mask: jax.Array,
    col_mask: jax.Array,
    dustbin: float | jax.Array = 1.0,
    iters: int = 20,
) -> jax.Array:
    """Log-domain Sinkhorn with a dustbin row and column.

    logits: [N, M]; row_mask [N], col_mask [M] bool. Marginals as in SuperGlue: every valid
    row and column has mass 1, the dustbin row mass m = #valid columns and the dustbin
    column mass n = #valid rows. Returns `[N+1, M+1]` probabilities in which every valid
    column sums to 1 (the last row/column is the dustbin); masked cells are 0.
    """
    n_rows, n_cols = logits.shape
    n = row_mask.sum().astype(logits.dtype)
    m = col_mask.sum().astype(logits.dtype)
    alpha = jnp.asarray(dustbin, logits.dtype)
    z = jnp.full((n_rows + 1, n_cols + 1), alpha).at[:n_rows, :n_cols].set(logits)
    rm = jnp.concatenate([row_mask, (m > 0)[None]])
    cm = jnp.concatenate([col_mask, (n > 0)[None]])
    valid = rm[:, None] & cm[None, :]
    norm = -jnp.log(jnp.maximum(n + m, 1.0))
    safe_log = lambda v: jnp.log(jnp.maximum(v, 1.0))  # noqa: E731  masses are >= 1 if used
    log_mu = jnp.concatenate([jnp.zeros(n_rows), safe_log(m)[None]]) + norm
    log_nu = jnp.concatenate([jnp.zeros(n_cols), safe_log(n)[None]]) + norm

    def body(_, uv):
        u, v = uv
        u = jnp.where(rm, log_mu - _masked_lse(z + v[None, :], valid, 1), 0.0)
        v = jnp.where(cm, log_nu - _masked_lse(z + u[:, None], valid, 0), 0.0)
        return u, v

    u0 = jnp.zeros(n_rows + 1, logits.dtype)
    v0 = jnp.zeros(n_cols + 1, logits.dtype)
    u, v = lax.fori_loop(0, iters, body, (u0, v0))
    logp = jnp.where(valid, z + u[:, None] + v[None, :] - norm, jnp.finfo(z.dtype).min)
    return jnp.where(valid, jnp.exp(logp), 0.0)


def correspondence_probs(
    m: jax.Array,
    mask: jax.Array,
    m_recv: jax.Array,
    received: jax.Array,
    *,
    method: str = "softmax",
    scale: float = 1.0,
    dustbin: float | jax.Array = 1.0,
    iters: int = 20,
) -> jax.Array:
    """Y `[O, O']` over own nodes (rows) for every received node (columns); 0 elsewhere.

    scale: inverse temperature on A (the paper's Y = SoftMax(A) is scale = 1).
    """
    logits = scale * (m @ m_recv.T)
    if method == "softmax":
        return jnp.where(received[None, :], _column_softmax(logits, mask), 0.0)
    if method == "sinkhorn":
        return sinkhorn_probs(logits, mask, received, dustbin, iters)[:-1, :-1]
    raise ValueError(f"unknown matching method {method!r}; choose one of {METHODS}")


def match(
    m: jax.Array,
    mask: jax.Array,
    m_recv: jax.Array,
    received: jax.Array,
    tau: float | jax.Array,
    **kw,
) -> Match:
    """One direction: the receiver's own `m [O, D]`, `mask [O]`; received `m_recv [O', D]`,
    `received [O']` bool; threshold τ. Keyword options as `correspondence_probs`."""
    y = correspondence_probs(m, mask, m_recv, received, **kw)
    best = jnp.argmax(y, axis=0).astype(jnp.int32)
    prob = jnp.max(y, axis=0)
    # prob > 0: with no valid own node every probability is 0 and nothing can match
    return Match(best, prob, received & (prob >= tau) & (prob > 0))


def coid(
    pair: PairEmbeddings,
    sent_col: jax.Array,
    sent_ego: jax.Array,
    tau: float | jax.Array,
    **kw,
) -> CoID:
    """Both directions after some round: `sent_col [O]`, `sent_ego [O]` bool held sets."""
    ego, col = pair.ego, pair.col
    return CoID(
        col_to_ego=match(ego.m, ego.mask, col.m, sent_col, tau, **kw),
        ego_to_col=match(col.m, col.mask, ego.m, sent_ego, tau, **kw),
    )


def default_taus(n: int = 101) -> jax.Array:
    """`[G]` an even grid over [0, 1] (probabilities)."""
    return jnp.linspace(0.0, 1.0, n)


def choose_threshold(
    prob: jax.Array,
    correct: jax.Array,
    n_gt: jax.Array | int,
    taus: jax.Array | None = None,
) -> ThresholdChoice:
    """Pick τ for the best F1 on validation candidates, vectorised over a grid.

    prob: [N] best probability of every received node on the validation set (flattened);
    correct: [N] bool whether its best own node is a true correspondence (False for padded
    entries, whose prob must be 0 or the entries excluded); n_gt: total ground-truth
    correspondences. Candidates with prob >= τ are predictions (prob > 0 is required, so
    τ = 0 does not count nodes that were never received).
    """
    taus = default_taus() if taus is None else jnp.asarray(taus, jnp.float32)
    prob = jnp.asarray(prob).reshape(-1)
    correct = jnp.asarray(correct, bool).reshape(-1)
    pred = (prob[None, :] >= taus[:, None]) & (prob[None, :] > 0)  # [G, N]
    n_pred = pred.sum(1)
    tp = (pred & correct[None, :]).sum(1)
    p = jnp.where(n_pred > 0, tp / jnp.maximum(n_pred, 1), 0.0)
    r = tp / jnp.maximum(jnp.asarray(n_gt), 1)
    f1 = jnp.where(p + r > 0, 2 * p * r / jnp.where(p + r > 0, p + r, 1.0), 0.0)
    i = jnp.argmax(f1)
    return ThresholdChoice(taus[i], f1[i], taus, f1)
