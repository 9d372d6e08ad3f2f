"""Small pure layers: dense (init, apply) pairs and masked reductions.

Parameters are nested dicts of arrays; hyperparameters stay out of them.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array

_INITS = ("glorot", "he")


def dense_init(
    key: Array, fan_in: int, fan_out: int, *, init: str = "glorot", bias: bool = True
) -> dict[str, Array]:
    """Weights of one dense layer.

    glorot: uniform(-a, a), a = sqrt(6 / (fan_in + fan_out)) (Glorot & Bengio 2010).
    he:     normal(0, sqrt(2 / fan_in)) (He et al. 2015), for ReLU stacks.
    returns: {"w": [fan_in, fan_out], "b": [fan_out]} ("b" only with bias)
    """
    if init == "glorot":
        a = math.sqrt(6.0 / (fan_in + fan_out))
        w = jax.random.uniform(key, (fan_in, fan_out), jnp.float32, -a, a)
    elif init == "he":
        w = jax.random.normal(key, (fan_in, fan_out), jnp.float32) * math.sqrt(2.0 / fan_in)
    else:
        raise ValueError(f"unknown init {init!r}; allowed: {', '.join(_INITS)}")
    params = {"w": w}
    if bias:
        params["b"] = jnp.zeros((fan_out,), jnp.float32)
    return params


def dense(params: dict[str, Array], x: Array) -> Array:
    """x: [..., fan_in] -> [..., fan_out]"""
    y = x @ params["w"]
    if "b" in params:
        y = y + params["b"]
    return y


def masked_logits(logits: Array, mask: Array) -> Array:
    """Replace masked logits by the dtype's minimum (not -inf, which breeds NaN)."""
    return jnp.where(mask, logits, jnp.finfo(logits.dtype).min)


def masked_softmax(logits: Array, mask: Array, axis: int = -1) -> Array:
    """Softmax over the valid entries of `axis`; exact zeros on masked entries.

    A row with no valid entry returns all zeros (not NaN), and its gradient is zero.
    logits: [..., N], mask: broadcastable to logits.
    """
    mask = jnp.broadcast_to(mask, logits.shape)
    shifted = masked_logits(logits, mask)
    shifted = shifted - jax.lax.stop_gradient(jnp.max(shifted, axis=axis, keepdims=True))
    e = jnp.where(mask, jnp.exp(shifted), 0.0)
    total = jnp.sum(e, axis=axis, keepdims=True)
    return e / jnp.where(total > 0, total, 1.0)


def masked_logsumexp(x: Array, mask: Array, axis: int = -1) -> tuple[Array, Array]:
    """log sum_{mask} exp(x) along `axis`, and whether any entry is valid.

    A row with no valid entry returns 0 (flagged False) and a zero gradient; the max
    shift is held constant in the backward (it cancels mathematically).
    x: [..., N], mask: broadcastable to x; returns two arrays of x's shape without `axis`.
    """
    mask = jnp.broadcast_to(mask, x.shape)
    low = jnp.finfo(x.dtype).min
    xm = jnp.where(mask, x, low)
    mx = jax.lax.stop_gradient(jnp.max(xm, axis=axis, keepdims=True))
    any_ = jnp.any(mask, axis=axis)
    mx = jnp.where(jnp.any(mask, axis=axis, keepdims=True), mx, 0.0)
    s = jnp.sum(jnp.where(mask, jnp.exp(xm - mx), 0.0), axis=axis)
    lse = jnp.log(jnp.where(any_, s, 1.0)) + jnp.squeeze(mx, axis)
    return jnp.where(any_, lse, 0.0), any_


def masked_sum(x: Array, mask: Array, axis: int | tuple[int, ...]) -> Array:
    """Sum of x over the valid entries of `axis` (mask broadcast against x)."""
    return jnp.sum(jnp.where(mask, x, 0.0), axis=axis)


def masked_mean(x: Array, mask: Array, axis: int | tuple[int, ...]) -> Array:
    """Mean over the valid entries; 0 where none is valid."""
    mask = jnp.broadcast_to(mask, x.shape)
    count = jnp.sum(mask, axis=axis, dtype=x.dtype)
    return masked_sum(x, mask, axis) / jnp.where(count > 0, count, 1.0)


def masked_max(x: Array, mask: Array, axis: int | tuple[int, ...]) -> Array:
    """Max over the valid entries; 0 where none is valid."""
    mask = jnp.broadcast_to(mask, x.shape)
    low = jnp.finfo(x.dtype).min
    best = jnp.max(jnp.where(mask, x, low), axis=axis)
    return jnp.where(jnp.any(mask, axis=axis), best, 0.0)


def l2_normalize(x: Array, axis: int = -1, eps: float = 1e-12) -> Array:
    """x / ||x|| with a finite gradient at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(sq, eps))


ACTIVATIONS = {
    "relu": jax.nn.relu,
    "gelu": jax.nn.gelu,
    "elu": jax.nn.elu,
    "leaky_relu": jax.nn.leaky_relu,
    "tanh": jnp.tanh,
}


def activation(name: str):
    """The activation function called `name`."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; allowed: {', '.join(ACTIVATIONS)}"
        ) from None
