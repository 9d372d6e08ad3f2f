"""Dense init statistics, masked softmax and masked reductions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import nn


def test_dense_init_shapes_and_scale():
    key = jax.random.key(0)
    p = nn.dense_init(key, 400, 300)
    assert p["w"].shape == (400, 300) and p["b"].shape == (300,)
    bound = np.sqrt(6 / 700)
    assert float(jnp.max(jnp.abs(p["w"]))) <= bound
    np.testing.assert_allclose(float(jnp.std(p["w"])), bound / np.sqrt(3), rtol=0.02)
    he = nn.dense_init(key, 400, 300, init="he", bias=False)
    assert "b" not in he
    np.testing.assert_allclose(float(jnp.std(he["w"])), np.sqrt(2 / 400), rtol=0.02)
    with pytest.raises(ValueError, match="allowed: glorot, he"):
        nn.dense_init(key, 2, 2, init="xavier")


def test_dense_apply():
    p = {"w": jnp.eye(3) * 2, "b": jnp.ones(3)}
    np.testing.assert_allclose(nn.dense(p, jnp.ones((2, 3))), 3 * np.ones((2, 3)))


def test_masked_softmax_matches_softmax_on_valid_and_zero_elsewhere():
    x = jnp.array([[1.0, 2.0, 3.0, 4.0], [0.5, -1.0, 100.0, 2.0]])
    mask = jnp.array([[True, True, False, True], [False, False, False, False]])
    y = nn.masked_softmax(x, mask)
    np.testing.assert_allclose(y[0, [0, 1, 3]], jax.nn.softmax(x[0, [0, 1, 3]]), rtol=1e-6)
    assert y[0, 2] == 0.0
    np.testing.assert_array_equal(y[1], np.zeros(4))  # exact zeros, not NaN


def test_masked_softmax_gradient_finite_on_empty_rows():
    mask = jnp.array([[True, False], [False, False]])

    def f(x):
        return jnp.sum(nn.masked_softmax(x, mask) * jnp.array([[1.0, 2.0], [3.0, 4.0]]))

    g = jax.grad(f)(jnp.array([[1.0, 2.0], [3.0, 4.0]]))
    assert np.isfinite(np.asarray(g)).all()
    np.testing.assert_array_equal(g[1], [0.0, 0.0])


def test_masked_softmax_extreme_logits():
    x = jnp.array([1e30, -1e30, 3.0])
    y = nn.masked_softmax(x, jnp.array([False, True, True]))
    np.testing.assert_allclose(y, [0.0, 0.0, 1.0])


def test_masked_mean_and_max():
    x = jnp.array([[1.0, 5.0, -3.0], [2.0, 2.0, 2.0]])
    mask = jnp.array([[True, False, True], [False, False, False]])
    np.testing.assert_allclose(nn.masked_mean(x, mask, axis=1), [-1.0, 0.0])
    np.testing.assert_allclose(nn.masked_max(x, mask, axis=1), [1.0, 0.0])
    g = jax.grad(lambda v: jnp.sum(nn.masked_mean(v, mask, 1) + nn.masked_max(v, mask, 1)))(x)
    assert np.isfinite(np.asarray(g)).all()
    np.testing.assert_allclose(g[0], [1.5, 0.0, 0.5])


def test_l2_normalize_finite_at_zero():
    g = jax.grad(lambda v: jnp.sum(nn.l2_normalize(v)))(jnp.zeros(3))
    assert np.isfinite(np.asarray(g)).all()
    np.testing.assert_allclose(jnp.linalg.norm(nn.l2_normalize(jnp.array([3.0, 4.0]))), 1.0)


def test_activation_lookup():
    assert nn.activation("relu")(jnp.array(-1.0)) == 0.0
    with pytest.raises(ValueError, match="allowed"):
        nn.activation("swish2")


def test_masked_logsumexp_matches_the_dense_reference_and_is_safe_when_empty():
    from acoid_jax import nn as nn_lib

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(4, 6)) * 5, jnp.float32)
    mask = jnp.asarray(rng.random((4, 6)) < 0.6).at[2].set(False)
    lse, any_ = nn_lib.masked_logsumexp(x, mask, axis=-1)
    for i in range(4):
        row = np.asarray(x[i])[np.asarray(mask[i])]
        want = np.log(np.exp(row.astype(np.float64)).sum()) if row.size else 0.0
        assert bool(any_[i]) == bool(row.size)
        np.testing.assert_allclose(float(lse[i]), want, rtol=1e-5, atol=1e-6)
    g = jax.grad(lambda v: nn_lib.masked_logsumexp(v, mask, axis=-1)[0].sum())(x)
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g)[2] == 0)
    np.testing.assert_allclose(np.asarray(g).sum(-1), np.asarray(any_, np.float32), rtol=1e-5)
