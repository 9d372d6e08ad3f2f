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

from acoid_jax import data as data_lib
from acoid_jax import model, tracing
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


def embed_split(params, model_cfg, data: data_lib.PairData, batch: int = 64) -> PairEmbeddings:
    """Current-frame embeddings of every pair of `data` (PairData with P pairs).

    Chunks of a fixed size min(batch, next power of two >= P), the last one padded by
    repeating the last pair, so one program serves every chunk (and every split of at
    least `batch` pairs). Returns PairEmbeddings with m [P, O, D], mask [P, O], z [P, D],
    obj [P, O] (-1 on invalid slots).
    """
    n = data.size
    if n == 0:
        raise ValueError("no pairs to embed (empty split)")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    _check_feat_dim(params, data)
    chunk = min(int(batch), 1 << (n - 1).bit_length())
    fn = _embed_program(model_cfg)
    outs = []
    for c in padded_chunks(n, chunk):
        part = data.take(c.index)
        outs.append(fn(params, part.ego, part.collab))  # dispatched async; gathered below
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:n], *outs)
