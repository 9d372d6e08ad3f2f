"""Bandwidth traces and the interactive node-sharing protocol (paper §III-C, Algorithm 1).

Everything here works on the current-frame embeddings of ONE pair; batch with `jax.vmap`
at the call site. Nothing here jits itself.

Protocol (see docs/sharing.md for the diagram and the choices made):

* round 0: ego and collaborator exchange their graph embeddings z;
* rounds 1..R alternate senders, the collaborator first (odd rounds: collaborator, even
  rounds: ego). The sender scores its valid, not-yet-sent nodes and sends the top k_r.

Budgets are int arrays `k [R]` with `0 <= k_r <= k_max`: `lax.top_k` runs with the static
`k_max` and a rank mask `rank < k_r` keeps the first k_r, so one compiled function serves
every budget.

Trace helpers (`constant_budgets`, `budgets_from_list`, `budgets_from_bandwidth`,
`synthetic_bandwidth`) are host-side NumPy: they build the budget arrays fed to the device.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

POLICIES = ("ours", "ours_ne", "random")
LAMBDA = 0.9  # the supplement's λ (Eq. 12)
POS_FLOATS = 3  # a shared node carries its position (x, y, z) in the sender's frame
COL, EGO = 0, 1  # sender index: the collaborator sends in rounds 1, 3, 5, ...


class Embeddings(NamedTuple):
    """Current-frame embeddings of one vehicle (one pair side)."""

    m: jax.Array  # [O, D] float, L2-normalised node embeddings of the current-frame slots
    mask: jax.Array  # [O] bool, valid current-frame slots
    z: jax.Array  # [D] float, graph embedding
    obj: jax.Array  # [O] int32 ground-truth object id, -1 = none (metrics only)


class PairEmbeddings(NamedTuple):
    """One (ego, collaborator) pair; a leading batch axis on every leaf when batched."""

    ego: Embeddings
    col: Embeddings


class Geometry(NamedTuple):
    """Similarities the protocol needs, computed once per pair (they do not change per round).

    Stacked by sender: index 0 = collaborator rows, index 1 = ego rows.
    """

    node_sim: jax.Array  # [2, O, O] exp(-‖m_i − m'_j‖): sender node i vs other-side node j
    graph_sim: jax.Array  # [2, O] exp(-‖m_i − z'‖): sender node i vs the other side's z
    mask: jax.Array  # [2, O] bool valid nodes of each side


class ShareResult(NamedTuple):
    """Sets after EVERY round, so every interaction count 1..R comes from one pass."""

    sent_col: jax.Array  # [R, O] bool collaborator nodes the ego holds after round r (cumul.)
    sent_ego: jax.Array  # [R, O] bool ego nodes the collaborator holds after round r (cumul.)
    count_col: jax.Array  # [R] int32 nodes the collaborator sent in round r (0 in ego rounds)
    count_ego: jax.Array  # [R] int32 nodes the ego sent in round r (0 in collaborator rounds)
    bytes_sent: jax.Array  # [R] int32 link bytes through round r, round 0's z exchange included
    #   (a node: its embedding and its position, `node_bytes`; a z: `embedding_bytes`)


class BudgetTrace(NamedTuple):
    """Per-frame, per-round node budgets derived from a bandwidth series (host side)."""

    budgets: np.ndarray  # [T, R] int32 nodes per round, 0 <= k <= k_max
    capacity: np.ndarray  # [T, R] int32 nodes the channel allowed before the k_max clip
    bytes_per_frame: np.ndarray  # [T] float bytes available to one frame's exchange


# --------------------------------------------------------------------------- traces (host)


def constant_budgets(k: int, rounds: int, k_max: int) -> np.ndarray:
    """`[R]` int32, k nodes in every round."""
    return budgets_from_list([k] * rounds, k_max)


def budgets_from_list(ks, k_max: int) -> np.ndarray:
    """`[R]` int32 from a per-round list; raises on negatives or k_r > k_max (never silent)."""
    arr = np.asarray(ks)
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"per-round budgets must be a non-empty list of ints, got {ks!r}")
    if (arr < 0).any() or (arr > k_max).any():
        raise ValueError(f"budgets must lie in 0..k_max={k_max}, got {arr.tolist()}")
    return arr.astype(np.int32)


def embedding_bytes(dim: int, itemsize: int = 4) -> int:
    """Bytes of one embedding on the wire: D float32s = 4·D bytes (a graph embedding z)."""
    return int(dim) * int(itemsize)


def node_bytes(dim: int, itemsize: int = 4, pos_floats: int = POS_FLOATS) -> int:
    """Bytes of one shared node on the wire: its embedding and its position in the
    sender's frame, (D + pos_floats)·itemsize (4·(D + 3) by default; the receiver needs
    the position to place the object, docs/pose.md). `pos_floats=0`: embeddings only."""
    if pos_floats < 0:
        raise ValueError(f"pos_floats must be >= 0, got {pos_floats}")
    return (int(dim) + int(pos_floats)) * int(itemsize)


def budgets_from_bandwidth(
    bytes_per_s,
    *,
    fps: float,
    dim: int,
    rounds: int,
    k_max: int,
    resend_z: bool = True,
    itemsize: int = 4,
    pos_floats: int = POS_FLOATS,
) -> BudgetTrace:
    """Convert a bandwidth series (bytes/s, one value per frame) to node budgets `[T, R]`.

    One frame's exchange may use `bytes_per_s / fps` bytes. Round 0 costs two graph
    embeddings z (`embedding_bytes`); each sending round costs k_r nodes (`node_bytes`:
    embedding + `pos_floats` position floats) plus, with `resend_z` (Algorithm 1, line 9),
    the sender's z. What is left after the z overhead is floor-divided into nodes, spread
    over the R rounds (earlier rounds get the remainder), then clipped to k_max;
    `capacity` keeps the unclipped value so a clip is visible.
    """
    bps = np.asarray(bytes_per_s, dtype=np.float64).reshape(-1)
    if fps <= 0 or dim <= 0 or rounds <= 0:
        raise ValueError("fps, dim and rounds must be positive")
    if (bps < 0).any() or not np.isfinite(bps).all():
        raise ValueError("bandwidth must be finite and non-negative")
    per_frame = bps / fps
    overhead = (2 + (rounds if resend_z else 0)) * embedding_bytes(dim, itemsize)
    node = node_bytes(dim, itemsize, pos_floats)
    total = np.floor(np.maximum(per_frame - overhead, 0.0) / node).astype(np.int64)
    r = np.arange(rounds)
    cap = total[:, None] // rounds + (r[None, :] < (total[:, None] % rounds))
    return BudgetTrace(
        budgets=np.minimum(cap, k_max).astype(np.int32),
        capacity=cap.astype(np.int32),
        bytes_per_frame=per_frame,
    )


def synthetic_bandwidth(
    n_frames: int,
    *,
    seed: int = 0,
    mean_bps: float = 80_000.0,
    fade_period: float = 120.0,
    fade_depth: float = 0.6,
    shadow_sigma: float = 0.25,
    drop_rate: float = 0.01,
    drop_len: float = 8.0,
) -> np.ndarray:
    """A synthetic V2X bandwidth series `[T]` in bytes/s, one value per frame.

    Slow periodic fade (depth `fade_depth`), log-normal shadowing (an AR(1) in log space)
    and outages from a two-state Markov chain: a drop starts with probability `drop_rate`
    per frame and lasts `drop_len` frames on average, with zero bandwidth.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)
    fade = 1.0 - fade_depth * 0.5 * (1.0 - np.cos(2.0 * np.pi * t / fade_period))
    shadow = np.empty(n_frames)
    x = 0.0
    for i in range(n_frames):  # AR(1): correlated over ~10 frames
        x = 0.9 * x + np.sqrt(1 - 0.81) * rng.normal()
        shadow[i] = x
    up = np.ones(n_frames, dtype=bool)
    state = True
    for i in range(n_frames):
        state = rng.random() >= drop_rate if state else rng.random() < 1.0 / drop_len
        up[i] = state
    return mean_bps * fade * np.exp(shadow_sigma * shadow) * up


# --------------------------------------------------------------------------- protocol


def _exp_neg_dist(a: jax.Array, b: jax.Array) -> jax.Array:
    """exp(-‖a_i − b_j‖) for a [N, D], b [M, D] -> [N, M], via the Gram form (no [N, M, D])."""
    sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T
    return jnp.exp(-jnp.sqrt(jnp.maximum(sq, 0.0)))


def pair_geometry(pair: PairEmbeddings) -> Geometry:
    """The per-pair similarities of Eq. 11, stacked by sender (0 = collaborator, 1 = ego)."""
    ego, col = pair.ego, pair.col
    sim = _exp_neg_dist(ego.m, col.m)  # [O_ego, O_col]
    g_col = _exp_neg_dist(col.m, ego.z[None, :])[:, 0]
    g_ego = _exp_neg_dist(ego.m, col.z[None, :])[:, 0]
    return Geometry(
        node_sim=jnp.stack([sim.T, sim]),
        graph_sim=jnp.stack([g_col, g_ego]),
        mask=jnp.stack([col.mask, ego.mask]),
    )


def _scores(policy: str, graph_sim, node_sim, received, key, lam: float) -> jax.Array:
    """Scores `[O]` of the sender's nodes given the other side's received set `[O]`."""
    # exp(-d) > 0, so 0 is a neutral element for the masked max.
    node_term = jnp.max(jnp.where(received[None, :], node_sim, 0.0), axis=1)
    got_any = received.any()
    if policy == "ours":
        return jnp.where(got_any, lam * graph_sim + (1.0 - lam) * node_term, graph_sim)
    noise = jax.random.uniform(key, graph_sim.shape)
    if policy == "ours_ne":
        return jnp.where(got_any, node_term, noise)
    return noise


def _select(scores, eligible, k, k_max: int) -> jax.Array:
    """Bool `[O]`: the top-k eligible nodes (k traced, k_max static)."""
    masked = jnp.where(eligible, scores, jnp.finfo(scores.dtype).min)
    _, idx = lax.top_k(masked, k_max)
    take = (jnp.arange(k_max) < k) & eligible[idx]
    return jnp.zeros(eligible.shape, bool).at[idx].set(take)


def share_from_geometry(
    geom: Geometry,
    budgets: jax.Array,
    *,
    policy: str = "ours",
    key: jax.Array | None = None,
    k_max: int | None = None,
    lam: float = LAMBDA,
    dim: int = 0,
    itemsize: int = 4,
    resend_z: bool = True,
    pos_floats: int = POS_FLOATS,
) -> ShareResult:
    """Run rounds 1..R (R = len(budgets)) in one `lax.scan`.

    budgets: [R] int, nodes allowed in round r (0 <= k_r <= k_max).
    key: PRNG key, required by `random` and `ours_ne`; split once per round.
    dim: embedding width D for the byte count (0 counts no bytes at all); a sent node
    costs `node_bytes(dim, itemsize, pos_floats)`, a z `embedding_bytes(dim, itemsize)`.
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {POLICIES}")
    if key is None:
        if policy != "ours":
            raise ValueError(f"policy {policy!r} needs key=")
        key = jax.random.key(0)  # unused by `ours`
    n_slots = geom.mask.shape[1]
    k_max = n_slots if k_max is None else min(int(k_max), n_slots)
    budgets = jnp.asarray(budgets, jnp.int32)
    rounds = budgets.shape[0]
    emb = embedding_bytes(dim, itemsize)
    node = node_bytes(dim, itemsize, pos_floats) if dim else 0

    def step(sent, xs):
        r, k, rkey = xs
        s = r % 2  # 0: collaborator, 1: ego
        eligible = geom.mask[s] & ~sent[s]
        sc = _scores(policy, geom.graph_sim[s], geom.node_sim[s], sent[1 - s], rkey, lam)
        new = _select(sc, eligible, k, k_max)
        sent = sent.at[s].set(sent[s] | new)
        count = new.sum(dtype=jnp.int32)
        return sent, (sent, count, s)

    init = jnp.zeros(geom.mask.shape, bool)
    xs = (jnp.arange(rounds), budgets, jax.random.split(key, rounds))
    _, (sent, count, s) = lax.scan(step, init, xs)
    count_col = jnp.where(s == COL, count, 0)
    count_ego = jnp.where(s == EGO, count, 0)
    z_per_round = 1 if resend_z else 0
    z_bytes = emb * (2 + z_per_round * (jnp.arange(rounds) + 1))
    bytes_sent = (z_bytes + node * jnp.cumsum(count)).astype(jnp.int32)
    return ShareResult(sent[:, COL], sent[:, EGO], count_col, count_ego, bytes_sent)


def share(
    pair: PairEmbeddings,
    budgets: jax.Array,
    *,
    policy: str = "ours",
    key: jax.Array | None = None,
    k_max: int | None = None,
    lam: float = LAMBDA,
    resend_z: bool = True,
    pos_floats: int = POS_FLOATS,
) -> ShareResult:
    """The interactive protocol for one pair: budgets [R] int -> sets after every round.
    Bytes as `share_from_geometry` with D and the itemsize of `pair.ego.m`."""
    return share_from_geometry(
        pair_geometry(pair),
        budgets,
        policy=policy,
        key=key,
        k_max=k_max,
        lam=lam,
        dim=pair.ego.m.shape[-1],
        itemsize=pair.ego.m.dtype.itemsize,
        resend_z=resend_z,
        pos_floats=pos_floats,
    )


def senders(rounds: int) -> np.ndarray:
    """`[R]` int: who sends in round r (COL = 0 for rounds 1, 3, ..., EGO = 1 otherwise)."""
    return np.arange(rounds) % 2
