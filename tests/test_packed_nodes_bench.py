"""benchmarks/packed_nodes.py: its two variants of `model.embed` are the same function
(the packed dense layers at any capacity >= the valid count; the layout before session
20), values and gradients, on a small model; a capacity below the valid count differs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import config, model
from benchmarks import packed_nodes as P

CFG = config.ModelConfig(in_proj=16, width=16, heads=2, layers=2)


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(5)
    masks = P.occupancy(rng, 3)
    params = model.init(jax.random.key(2), CFG, P.F)
    return params, P.graphs(rng, masks), int(masks.sum((1, 2)).max())


def _embed(f, params, g):
    return jax.jit(jax.vmap(f, in_axes=(None, 0)))(params, g)


def test_variants_agree_with_the_library(case):
    params, g, most = case
    ref = _embed(lambda p, x: model.embed(p, x, CFG), params, g)
    for f in (lambda p, x: P.packed_embed(p, x, CFG, most),
              lambda p, x: P.packed_embed(p, x, CFG, P.T * P.O),
              lambda p, x: P.transposed_embed(p, x, CFG)):  # fmt: skip
        for a, b in zip(ref, _embed(f, params, g), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    target = jnp.asarray(np.random.default_rng(6).standard_normal((3, P.T, P.O, CFG.width)))
    g_ref = P._loss(lambda p, x: model.embed(p, x, CFG))(params, g, target)
    g_pack = P._loss(lambda p, x: P.packed_embed(p, x, CFG, most))(params, g, target)
    # relative to the largest entry; 2e-7 at XLA's default optimisation level, 4e-5 at
    # the suite's level 0 (tests/conftest.py), where the two layouts sum in other orders
    assert P._max_diff(g_ref, g_pack) < 2e-4


def test_a_capacity_below_the_valid_count_drops_nodes(case):
    params, g, most = case
    m_ref = _embed(lambda p, x: model.embed(p, x, CFG), params, g)[0]
    m_cut = _embed(lambda p, x: P.packed_embed(p, x, CFG, most - 8), params, g)[0]
    assert float(jnp.max(jnp.abs(m_ref - m_cut))) > 1e-3
