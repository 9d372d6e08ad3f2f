"""chunked_vmap: the values of the plain vmap, for any batch size and chunk."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import model
from acoid_jax.chunking import chunked_vmap
from acoid_jax.config import ModelConfig
from acoid_jax.data import synthetic_pairs


@pytest.mark.parametrize("b, chunk", [(7, 3), (6, 3), (2, 3), (5, 0), (4, 1)])
def test_equals_vmap_on_pytrees(b, chunk):
    rng = np.random.default_rng(b)
    x = {"a": jnp.asarray(rng.normal(size=(b, 4, 3))), "b": jnp.arange(b)}

    def fn(t):
        return {"s": jnp.sum(t["a"] ** 2, -1) + t["b"], "m": t["a"].max()}

    want = jax.jit(jax.vmap(fn))(x)
    got = jax.jit(chunked_vmap(fn, chunk))(x)
    for k in want:
        assert got[k].shape == want[k].shape
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6)


def test_model_embed_in_chunks_equals_the_batched_embed():
    cfg = ModelConfig(in_proj=16, width=16, heads=2, layers=1)
    d = synthetic_pairs(5, window=3, slots=6, feat_dim=8, seed=0)
    params = model.init(jax.random.key(0), cfg, 8)
    one = lambda g: model.embed(params, g, cfg)  # noqa: E731
    want = jax.jit(jax.vmap(one))(d.ego)
    got = jax.jit(chunked_vmap(one, 2))(d.ego)
    for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-6)


def test_embed_split_in_big_batches_equals_small_ones():
    """embed_split(batch=256) runs chunks of CHUNK graphs inside one program: the same
    embeddings as host-side chunks of 64 (a different program)."""
    from acoid_jax import embedding

    # a config of its own: embed_traces counts per config, other tests count theirs
    cfg = ModelConfig(in_proj=16, width=8, heads=2, layers=1)
    d = synthetic_pairs(150, window=3, slots=6, feat_dim=8, seed=1)
    params = model.init(jax.random.key(0), cfg, 8)
    small = embedding.embed_split(params, cfg, d, batch=64)
    big = embedding.embed_split(params, cfg, d, batch=256)
    assert big.ego.m.shape == small.ego.m.shape == (150, 6, 8)
    for a, b in zip(jax.tree.leaves(small), jax.tree.leaves(big), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
