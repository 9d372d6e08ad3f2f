"""The evaluation's protocol, pair by pair: what was sent each round, what was matched.

`protocol_outcome(pairs, budgets, tau)` runs `acoid_jax.sharing` and `matching` on
PairEmbeddings exactly as the evaluation does (the random policies with one key per
pair, as `sweep.sweep_embeddings` splits them) and returns the sets and matches as NumPy
(`Outcome`); `pair_links` sorts one pair's matches into right, wrong and missed
correspondences against the ground truth, and `pair_counts` counts them. What the
Foxglove scene (`acoid_jax.io.coid_scene`) draws.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from acoid_jax.graph import same_object

DIRECTIONS = ("col_to_ego", "ego_to_col")


class Outcome(NamedTuple):
    """The protocol at one operating point, per pair (NumPy; O = current-frame slots).

    sent_col / sent_ego: [P, R, O] bool, the sender's nodes the receiver holds after
    round r (cumulative); best_* [P, O] int the receiver's node each received node was
    matched to (the ``col_to_ego`` arrays are over collaborator slots), matched_* [P, O]
    bool; prob_* [P, O] float."""

    sent_col: np.ndarray
    sent_ego: np.ndarray
    best_c2e: np.ndarray
    matched_c2e: np.ndarray
    prob_c2e: np.ndarray
    best_e2c: np.ndarray
    matched_e2c: np.ndarray
    prob_e2c: np.ndarray


def protocol_outcome(
    pairs,
    budgets,
    tau: float,
    *,
    policy: str = "ours",
    seed: int = 0,
    k_max: int | None = None,
    lam: float = 0.9,
    **match_kw,
) -> Outcome:
    """Sets after every round and the final matches, per pair, for PairEmbeddings
    ``pairs`` (leading pair axis). The random policies use ``split(key(seed), P)``, one
    key per pair, as ``sweep.sweep_embeddings`` does, so this is the evaluation's own
    outcome at that operating point."""
    import jax
    import jax.numpy as jnp

    from acoid_jax.matching import coid
    from acoid_jax.sharing import share

    b = jnp.asarray(budgets, jnp.int32)

    def one(pair, key):
        res = share(pair, b, policy=policy, key=key, k_max=k_max, lam=lam)
        c = coid(pair, res.sent_col[-1], res.sent_ego[-1], tau, **match_kw)
        m1, m2 = c.col_to_ego, c.ego_to_col
        return (res.sent_col, res.sent_ego, m1.best, m1.matched, m1.prob) + (
            m2.best,
            m2.matched,
            m2.prob,
        )

    keys = jax.random.split(jax.random.key(seed), pairs.ego.m.shape[0])
    out = jax.jit(jax.vmap(one))(pairs, keys)
    return Outcome(*(np.asarray(x) for x in out))


def pair_counts(data, out: Outcome) -> dict[str, np.ndarray]:
    """{direction: [P, 3] int} right / wrong / missed per pair (what the scene colours)."""
    return {
        d: np.array(
            [[len(v) for v in pair_links(data, out, p, d)] for p in range(data.size)], np.int64
        ).reshape(-1, 3)
        for d in DIRECTIONS
    }


def pair_links(data, out: Outcome, p: int, direction: str) -> tuple[list, list, list]:
    """(right, wrong, missed) lists of (receiver slot i, sender slot j) for pair p."""
    ego_obj, ego_ok = data.ego.obj[p, -1], data.ego.mask[p, -1]
    col_obj, col_ok = data.collab.obj[p, -1], data.collab.mask[p, -1]
    if direction == "col_to_ego":
        r_obj, r_ok, s_obj, s_ok = ego_obj, ego_ok, col_obj, col_ok
        best, matched = out.best_c2e[p], out.matched_c2e[p]
    else:
        r_obj, r_ok, s_obj, s_ok = col_obj, col_ok, ego_obj, ego_ok
        best, matched = out.best_e2c[p], out.matched_e2c[p]
    right, wrong, found = [], [], set()
    for j in np.flatnonzero(matched & s_ok):
        i = int(best[j])
        if r_ok[i] and s_obj[j] >= 0 and r_obj[i] == s_obj[j]:
            right.append((i, int(j)))
            found.add((i, int(j)))
        else:
            wrong.append((i, int(j)))
    same = np.asarray(same_object(r_obj, r_ok, s_obj, s_ok))
    missed = [(int(i), int(j)) for i, j in zip(*np.nonzero(same), strict=True)]
    missed = [ij for ij in missed if ij not in found]
    return right, wrong, missed
