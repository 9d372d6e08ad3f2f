"""Slot capacities per batch: a batch costs the objects its scenes hold, not O = data.slots.

`graph.slot_window` fills slots from 0 (tracks ranked into the first slots), so a pair
whose windows use n slots is unchanged when its grids are cut to any capacity >= n: the
cut slots are masked padding, which the model, the losses and the matchers ignore. A few
static capacities (`capacities`, e.g. 16, 24, 32) each compile once; every pair goes to
the smallest that holds it, and the compiled programs see only those shapes (one trace
per capacity, never one per batch).

Host side (NumPy): the occupancy of a split, the batches of one epoch grouped by
capacity (`epoch_batches`, a pure function of (seed, epoch) like
`training.batch_indices`), the groups of a whole split for evaluation (`groups`), and
the cut itself (`cut`). Measured gains: benchmarks/README.md (issue 13).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from acoid_jax import graph as graph_lib

CANDIDATES = (16, 24, 32, 48)  # capacities tried below the data's own O (issue 13)


def capacities(slots: int, candidates=CANDIDATES) -> tuple[int, ...]:
    """The candidate capacities below `slots`, then `slots` itself (the full grid)."""
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    bad = [c for c in candidates if int(c) < 1]
    if bad:
        raise ValueError(f"capacities must be >= 1, got {bad}")
    return tuple(sorted({int(c) for c in candidates if c < slots} | {int(slots)}))


def parse(text: str, slots: int) -> tuple[int, ...]:
    """`capacities` from a config string: "" or "off" -> (slots,) (no bucketing), "auto"
    -> CANDIDATES, else comma-separated integers ("16,24")."""
    text = str(text).strip().lower()
    if text in ("", "off", "0", "none"):
        return (int(slots),)
    if text == "auto":
        return capacities(slots)
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(
            f"capacities must be 'off', 'auto' or integers like '16,24', got {text!r}"
        ) from None
    return capacities(slots, values)


def occupancy(mask: np.ndarray) -> np.ndarray:
    """Slots used: one past the last slot valid in any frame.

    mask: [..., T, O] bool -> [...] int (0 for an empty grid)
    """
    used = np.asarray(mask).any(axis=-2)  # [..., O]
    o = used.shape[-1]
    last = o - np.argmax(used[..., ::-1], axis=-1)
    return np.where(used.any(axis=-1), last, 0).astype(np.int64)


def pair_occupancy(pair: graph_lib.Pair) -> np.ndarray:
    """Slots a pair needs: the larger of its two windows'. [N] int for [N, T, O] masks."""
    return np.maximum(occupancy(pair.ego.mask), occupancy(pair.collab.mask))


def capacity_of(occ: np.ndarray, caps: tuple[int, ...]) -> np.ndarray:
    """The smallest capacity of `caps` (ascending) holding each occupancy. [N] -> [N]."""
    occ = np.asarray(occ)
    if occ.size and occ.max() > caps[-1]:
        raise ValueError(
            f"a grid uses {occ.max()} slots, more than the largest capacity {caps[-1]}"
        )
    return np.asarray(caps)[np.searchsorted(np.asarray(caps), occ, side="left")]


def cut(g: graph_lib.STGraph, o: int) -> graph_lib.STGraph:
    """The first `o` slots of a graph or a batch of graphs [..., T, O, ...] (NumPy: a view)."""
    axis = g.mask.ndim - 1
    sl = (slice(None),) * axis + (slice(0, o),)
    return graph_lib.STGraph(*(a[sl] for a in g))


def cut_pair(p: graph_lib.Pair, o: int) -> graph_lib.Pair:
    return graph_lib.Pair(cut(p.ego, o), cut(p.collab, o))


class Batch(NamedTuple):
    index: np.ndarray  # [batch] pair indices
    capacity: int  # slots every pair of the batch fits in


def epoch_batches(cap: np.ndarray, batch: int, epoch: int, seed: int) -> list[Batch]:
    """The batches of one epoch over pairs with capacities `cap` [N], in a seeded order.

    A seeded permutation of the pairs, grouped by capacity (within a group in permutation
    order) and cut into full batches; a group's remainder (< batch) moves up to the next
    capacity, where it fits, so an epoch holds floor(N / batch) batches (at least one: a
    split smaller than `batch` repeats itself, as `training.batch_indices` does), every
    pair at most once, and the batches' order is itself seeded. Pure in (cap, seed, epoch).
    """
    cap = np.asarray(cap)
    n = cap.size
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    if n < batch:
        return [Batch(np.resize(perm, batch), int(cap.max()))]
    out, carry = [], np.zeros(0, np.int64)
    for c in np.unique(cap):
        idx = np.concatenate([carry, perm[cap[perm] == c]])
        full = len(idx) // batch
        out += [Batch(idx[k * batch : (k + 1) * batch], int(c)) for k in range(full)]
        carry = idx[full * batch :]
    order = np.random.default_rng([seed, epoch, 1]).permutation(len(out))
    return [out[i] for i in order]


def sampler(cap: np.ndarray, batch: int, seed: int) -> Callable[[int], Batch]:
    """step -> the run's batch number `step`: epochs of `epoch_batches` (the current
    epoch's batches are kept, so a step costs an index, not a permutation)."""
    cap = np.asarray(cap)
    per_epoch = max(cap.size // batch, 1)
    epoch_of = functools.lru_cache(maxsize=2)(lambda e: epoch_batches(cap, batch, e, seed))

    def batch_at(step: int) -> Batch:
        epoch, i = divmod(int(step), per_epoch)
        return epoch_of(epoch)[i]

    return batch_at


def groups(cap: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """[(capacity, indices of the pairs at that capacity, ascending)] for a whole split."""
    cap = np.asarray(cap)
    return [(int(c), np.flatnonzero(cap == c)) for c in np.unique(cap)]
