"""Current-frame embeddings of a split: `embed_split(params, model_cfg, data)`.

What every evaluation needs first (`evaluate`, `python -m acoid_jax.sweep`, the Foxglove
scene, `train.py`'s end-of-training report): the model's node embeddings m, graph
embedding z, mask and object ids of the current frame t = T-1 of both sides of every
pair, as `sharing.PairEmbeddings`. One jitted program per model config over host chunks
of one fixed size (the last one padded), so a split of any length compiles once; inside
it the graphs are vmapped CHUNK at a time (`chunking.chunked_vmap`), which keeps the
attention's working set in cache (1.3-1.7x the graphs/s of one vmap over 64 or 256
graphs on the Intel Xeon; benchmarks/README.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import buckets, model, tracing
from acoid_jax import data as data_lib
from acoid_jax.batching import padded_chunks
from acoid_jax.chunking import chunked_vmap
from acoid_jax.sharing import Embeddings, PairEmbeddings

CHUNK = 16  # graphs per vmapped chunk inside one program (benchmarks/README.md: fastest of 4-64)


@functools.lru_cache(maxsize=8)
def _embed_program(model_cfg):
    """jit(vmap(embed)) for both sides of a chunk of pairs; one per (hashable) model config."""

    def side(params, g):
        m, z, _ = model.embed(params, g, model_cfg)
        mask = g.mask[-1]  # the current frame t = T-1 holds the shareable nodes
        obj = jnp.where(mask, g.obj[-1], -1).astype(jnp.int32)
        return Embeddings(m=m[-1], mask=mask, z=z, obj=obj)

    def run(params, ego, col):
        tracing.count(("embed", model_cfg))
        # past CHUNK graphs a plain vmap runs from memory, not cache (issue 13)
        f = chunked_vmap(lambda g: side(params, g), CHUNK)
        return PairEmbeddings(ego=f(ego), col=f(col))

    return jax.jit(run)


def embed_traces(model_cfg) -> int:
    """How often `embed_split`'s program for `model_cfg` was traced (tests: compiled once)."""
    return tracing.traces(("embed", model_cfg))


def _check_feat_dim(params, data: data_lib.PairData, what: str = "the data") -> None:
    f_model = int(np.shape(params["proj"]["w"])[0])
    f_data = int(data.ego.feat.shape[-1])
    if f_data != f_model:
        raise ValueError(
            f"feature size mismatch: the model expects F={f_model} node features, {what} has "
            f"F={f_data} (a dataset built with other data.features?)"
        )


def embed_split(
    params, model_cfg, data: data_lib.PairData, batch: int = 64, capacities=None
) -> PairEmbeddings:
    """Current-frame embeddings of every pair of `data` (PairData with P pairs).

    Chunks of a fixed size min(batch, next power of two >= P), the last one padded by
    repeating the last pair, so one program serves every chunk (and every split of at
    least `batch` pairs). Returns PairEmbeddings with m [P, O, D], mask [P, O], z [P, D],
    obj [P, O] (-1 on invalid slots).

    `capacities` (ascending slot counts, the last = O; `buckets.capacities`): pairs are
    embedded in groups cut to the smallest capacity that holds them (one program per
    capacity and chunk size) and padded back to O; the same embeddings as the full grid
    up to float rounding (tested), at the cost of the slots the scenes use.
    """
    n = data.size
    if n == 0:
        raise ValueError("no pairs to embed (empty split)")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    _check_feat_dim(params, data)
    slots = int(data.ego.mask.shape[-1])
    if capacities is None or len(capacities) < 2:
        return _embed_all(params, model_cfg, data, batch)
    cap = buckets.capacity_of(buckets.pair_occupancy(data.pair), tuple(capacities))
    parts = [
        (idx, _pad_slots(_embed_all(params, model_cfg, data.take(idx), batch, c), slots))
        for c, idx in buckets.groups(cap)
    ]
    return _scatter(parts)


def _embed_all(params, model_cfg, data, batch: int, slots: int | None = None) -> PairEmbeddings:
    """embed_split over the whole of `data`, its grids cut to `slots` (None: as they are)."""
    n = data.size
    chunk = min(int(batch), 1 << (n - 1).bit_length())
    fn = _embed_program(model_cfg)
    outs = []
    for c in padded_chunks(n, chunk):
        part = data.take(c.index).pair
        if slots is not None:
            part = buckets.cut_pair(part, slots)
        outs.append(fn(params, part.ego, part.collab))  # dispatched async; gathered below
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:n], *outs)


def _pad_slots(e: PairEmbeddings, slots: int) -> PairEmbeddings:
    """Slot axis of m [P, o, D], mask and obj [P, o] padded to `slots` (masked, obj -1)."""

    def side(s: Embeddings) -> Embeddings:
        extra = slots - s.mask.shape[1]
        return Embeddings(
            m=jnp.pad(s.m, ((0, 0), (0, extra), (0, 0))),
            mask=jnp.pad(s.mask, ((0, 0), (0, extra))),
            z=s.z,
            obj=jnp.pad(s.obj, ((0, 0), (0, extra)), constant_values=-1),
        )

    return PairEmbeddings(ego=side(e.ego), col=side(e.col))


def _scatter(parts) -> PairEmbeddings:
    """The groups' embeddings [(indices, PairEmbeddings)] put back in split order."""
    index = np.concatenate([idx for idx, _ in parts])
    order = np.argsort(index, kind="stable")
    joined = jax.tree.map(lambda *x: jnp.concatenate(x), *(e for _, e in parts))
    return jax.tree.map(lambda a: a[order], joined)
