"""Slot capacities per batch (acoid_jax.buckets): the cut changes no result, the sampler
covers an epoch, and training and evaluation compile once per capacity."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from acoid_jax import buckets, config, data, embedding, model, training
from acoid_jax import graph as graph_lib

O = 16
MODEL = config.ModelConfig(in_proj=16, width=16, heads=2, layers=2)
# one layer where a test compiles many shapes (each capacity is its own program); the
# two-layer model is kept where padding could leak from one layer into the next
SMALL = config.ModelConfig(in_proj=8, width=8, heads=1, layers=1)


def _padded(d: data.PairData, o: int) -> data.PairData:
    """`d` with its slot axis padded to `o` (masked slots at the end)."""

    def pad(g):
        t, have = g.mask.shape[1:]
        return graph_lib.STGraph(
            *(
                np.pad(a, ((0, 0), (0, 0), (0, o - have)) + ((0, 0),) * (a.ndim - 3),
                       constant_values=fill)
                for a, fill in zip(g, (0.0, 0.0, False, -1), strict=True)
            )
        )  # fmt: skip

    return d._replace(ego=pad(d.ego), collab=pad(d.collab))


def _concat(parts: list[data.PairData]) -> data.PairData:
    def cat(*xs):
        return np.concatenate(xs)

    return data.PairData(
        graph_lib.STGraph(*map(cat, *(p.ego for p in parts))),
        graph_lib.STGraph(*map(cat, *(p.collab for p in parts))),
        np.concatenate([p.run for p in parts]),
        np.concatenate([p.step for p in parts]).astype(np.int32),
    )


@pytest.fixture(scope="module")
def mixed() -> data.PairData:
    """Pairs using 3..16 of O = 16 slots, shuffled, so every capacity has members."""
    parts = [
        _padded(data.synthetic_pairs(6, slots=k, feat_dim=8, seed=k), O) for k in (4, 6, 10, 16)
    ]
    d = _concat(parts)
    return d.take(np.random.default_rng(0).permutation(d.size))


def test_occupancy_capacities_and_parse():
    mask = np.zeros((3, 2, 8), bool)
    mask[0, 1, 2] = True  # slot 2 in the last frame -> 3 slots
    mask[1, 0, [0, 6]] = True  # slot 6 in an earlier frame -> 7
    np.testing.assert_array_equal(buckets.occupancy(mask), [3, 7, 0])
    assert buckets.capacities(32) == (16, 24, 32)
    assert buckets.capacities(48) == (16, 24, 32, 48)
    assert buckets.capacities(12) == (12,)
    assert buckets.parse("off", 32) == (32,) and buckets.parse("", 32) == (32,)
    assert buckets.parse("auto", 32) == (16, 24, 32)
    assert buckets.parse("20, 28", 32) == (20, 28, 32)
    np.testing.assert_array_equal(buckets.capacity_of([0, 16, 17, 24, 25], (16, 24, 32)),
                                  [16, 16, 24, 24, 32])  # fmt: skip
    with pytest.raises(ValueError, match="more than the largest capacity"):
        buckets.capacity_of([33], (16, 32))
    for bad in ("x", "16,a", "0,16"):
        with pytest.raises(ValueError):
            buckets.parse(bad, 32)


def test_bad_buckets_config_is_a_clear_error():
    with pytest.raises(config.ConfigError, match="train.buckets"):
        config.apply_overrides(config.Config(), ["--train.buckets", "16,big"])


def test_epoch_batches_cover_the_epoch_once_and_fit_their_capacity(mixed):
    occ = buckets.pair_occupancy(mixed.pair)
    cap = buckets.capacity_of(occ, (6, 10, 16))
    for epoch in range(3):
        got = buckets.epoch_batches(cap, 4, epoch, seed=7)
        assert len(got) == mixed.size // 4
        seen = np.concatenate([b.index for b in got])
        assert len(np.unique(seen)) == seen.size  # every pair at most once
        for b in got:
            assert b.index.shape == (4,) and occ[b.index].max() <= b.capacity
            assert b.capacity in (6, 10, 16)
        again = buckets.epoch_batches(cap, 4, epoch, seed=7)
        assert all(np.array_equal(a.index, b.index) for a, b in zip(got, again, strict=True))
    other = buckets.epoch_batches(cap, 4, 0, seed=8)
    assert any(not np.array_equal(a.index, b.index) for a, b in zip(got, other, strict=True))
    # more than one capacity is used, and the sampler walks the epochs
    assert len({b.capacity for b in got}) > 1
    sample = buckets.sampler(cap, 4, seed=7)
    per_epoch = mixed.size // 4
    assert np.array_equal(sample(per_epoch + 2).index, buckets.epoch_batches(cap, 4, 1, 7)[2].index)
    tiny = buckets.epoch_batches(cap[:3], 4, 0, seed=0)  # smaller than a batch: repeats
    assert len(tiny) == 1 and tiny[0].index.shape == (4,) and tiny[0].capacity == cap[:3].max()


def test_cut_grids_embed_exactly_as_the_full_grid(mixed):
    params = model.init(jax.random.key(0), MODEL, 8)
    occ = buckets.pair_occupancy(mixed.pair)
    i = int(np.argmin(occ))
    g = jax.tree.map(lambda a: a[i], mixed.ego)
    small = buckets.cut(g, int(occ[i]))
    embed = jax.jit(model.embed, static_argnums=2)
    m_full, z_full, _ = embed(params, g, MODEL)
    m_cut, z_cut, _ = embed(params, small, MODEL)
    o = int(occ[i])
    np.testing.assert_allclose(np.asarray(m_cut), np.asarray(m_full)[:, :o], atol=1e-5)
    np.testing.assert_allclose(np.asarray(z_cut), np.asarray(z_full), atol=1e-5)
    np.testing.assert_allclose(np.asarray(m_full)[:, o:], 0.0)  # padding stays zero


def test_embed_split_with_capacities_matches_the_full_grid(mixed):
    # the one-layer model: what one layer's padding does to the next is the test above's
    params = model.init(jax.random.key(1), SMALL, 8)
    full = embedding.embed_split(params, SMALL, mixed, batch=8)
    bucketed = embedding.embed_split(params, SMALL, mixed, batch=8, capacities=(6, 10, 16))
    for name, a, b in zip(("m", "mask", "z", "obj") * 2, jax.tree.leaves(full),
                          jax.tree.leaves(bucketed), strict=True):  # fmt: skip
        assert a.shape == b.shape, name
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, err_msg=name)


def test_evaluate_split_with_buckets_matches_the_full_grid(mixed):
    params = model.init(jax.random.key(2), SMALL, 8)
    off = config.TrainConfig(batch=4)
    on = config.TrainConfig(batch=4, buckets="6,10")
    a = training.evaluate_split(params, mixed, 4, SMALL, off)
    b = training.evaluate_split(params, mixed, 4, SMALL, on)
    for k in ("loss", "node_acc", "retrieval_auc"):
        assert a[k] == pytest.approx(b[k], rel=1e-5, abs=1e-6), k


def test_gradient_of_a_cut_batch_is_the_full_grid_gradient(mixed):
    params = model.init(jax.random.key(3), SMALL, 8)
    tcfg = config.TrainConfig(batch=4, microbatch=0)
    occ = buckets.pair_occupancy(mixed.pair)
    idx = np.flatnonzero(occ <= 10)[:4]
    pairs = mixed.take(idx).pair
    grad = jax.jit(lambda p, x: training.batch_gradient(p, x, SMALL, tcfg))
    g_full, out_full = grad(params, pairs)
    g_cut, out_cut = grad(params, buckets.cut_pair(pairs, 10))
    np.testing.assert_allclose(float(out_cut.loss), float(out_full.loss), rtol=1e-5)
    assert int(out_cut.hits) == int(out_full.hits) and int(out_cut.count) == int(out_full.count)
    # Relative to the largest entry: the two grids sum their cells in different orders,
    # and these gradients are sums with cancellation (terms ~100x the result), so the
    # same values move by up to ~3e-4 of the largest entry between the two programs at
    # XLA's optimisation level 0 (tests/conftest.py), ~3e-7 at its default. A padded cell
    # that leaked into the sums would move them by O(1).
    scale = max(float(np.max(np.abs(a))) for a in jax.tree.leaves(g_full))
    for a, b in zip(jax.tree.leaves(g_full), jax.tree.leaves(g_cut), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-3 * scale)


def test_bucketed_training_compiles_once_per_capacity(mixed, tmp_path):
    cfg = config.Config(
        model=SMALL,
        train=config.TrainConfig(steps=8, batch=4, buckets="10", eval_every=8, lr=1e-3),
    )
    res = training.train(cfg, mixed, None, tmp_path / "run", quiet=True)
    assert res.stopped == "done" and res.step == 8
    batch_at, shapes = training.batches(cfg.train, mixed)
    assert shapes == 2  # one bucket and the full grid: two step programs, each compiled once
    caps = {batch_at(s).ego.mask.shape[-1] for s in range(8)}
    assert caps == {10, 16}
    # the same data without buckets: one shape, the full grid
    plain_at, one = training.batches(config.TrainConfig(batch=4), mixed)
    assert one == 1 and plain_at(0).ego.mask.shape[-1] == O
    assert all(np.isfinite(r["loss"]) for r in res.history)
