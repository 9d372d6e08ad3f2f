"""A dense, masked SplineCNN (Fey et al. 2018) and the initialisers of the baselines.

Continuous degree-1 B-spline kernels over pseudo-coordinates of the spatial neighbours
within a radius (`geometry`, `spline_conv`, `spline_net`), the layer initialisers in our
layout and PyG's (`linear_init`, `spline_conv_init`), and dropout masks. Written for one
frame; batching is `jax.vmap` at the call site.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from acoid_jax import nn

PSEUDO = ("cartesian", "cartesian_max", "polar", "distance")


class Geometry(NamedTuple):
    """Edges of one frame and their B-spline basis.

    basis:   [O, O, P] float, B_p(u_ij) for edge j -> i (0 where there is no edge),
             P = kernel_size ** dim
    inv_deg: [O] float, 1 / #neighbours (0 for a node without neighbours)
    """

    basis: Array
    inv_deg: Array


def pseudo_dim(pseudo: str) -> int:
    """Dimension of the pseudo-coordinates."""
    if pseudo not in PSEUDO:
        raise ValueError(f"unknown pseudo-coordinates {pseudo!r}; allowed: {', '.join(PSEUDO)}")
    return 1 if pseudo == "distance" else 2


def n_basis(pseudo: str, kernel_size: int) -> int:
    """Number of B-spline kernel weights P = kernel_size ** dim."""
    return kernel_size ** pseudo_dim(pseudo)


def _hat(v: Array, k: int, closed: bool) -> Array:
    """Degree-1 B-spline basis at v (already scaled to knot units): [..., k]."""
    d = jnp.abs(v[..., None] - jnp.arange(k, dtype=v.dtype))
    if closed:
        d = jnp.minimum(d, k - d)
    return jax.nn.relu(1.0 - d)


def geometry(pos: Array, mask: Array, *, pseudo: str, radius: float, kernel_size: int) -> Geometry:
    """Spatial edges j -> i (both valid, i != j, ‖p_j - p_i‖ <= radius) and their basis.

    Pseudo-coordinates u_ij in [0, 1]^dim of the offset p_j - p_i in the vehicle's frame:
      cartesian: offset / (2 radius) + 1/2 per axis (PyG's `Cartesian(max_value=radius)`:
                 the fixed radius in place of the per-graph maximum, so a node's u does
                 not depend on which other nodes are present); open splines.
      cartesian_max: offset / (2 m) + 1/2, m the largest |offset| coordinate over the
                 frame's edges (PyG's `Cartesian()` default, as DGMC's examples use it).
      polar:     (‖offset‖ / radius, atan2 / 2π mod 1) (PyG's `Polar`); the angle on a
                 closed (periodic) spline.
      distance:  ‖offset‖ / radius alone: invariant to the vehicle's heading.
    pos: [O, 2], mask: [O] bool.
    """
    dim = pseudo_dim(pseudo)
    o = mask.shape[0]
    off = pos[None, :, :] - pos[:, None, :]  # [i, j] -> p_j - p_i
    sq = jnp.sum(off * off, -1)
    dist = jnp.sqrt(jnp.where(sq > 0, sq, 1.0)) * (sq > 0)
    edge = mask[:, None] & mask[None, :] & ~jnp.eye(o, dtype=bool) & (dist <= radius)
    k = kernel_size
    rho = jnp.clip(dist / radius, 0.0, 1.0)
    if pseudo in ("cartesian", "cartesian_max"):
        if pseudo == "cartesian":
            scale = 2.0 * radius
        else:  # PyG's `Cartesian()` default: the largest |offset| over the graph's edges
            top = jnp.max(jnp.where(edge[..., None], jnp.abs(off), 0.0))
            scale = 2.0 * jnp.where(top > 0, top, 1.0)
        u = jnp.clip(off / scale + 0.5, 0.0, 1.0)
        parts = [_hat(u[..., 0] * (k - 1), k, False), _hat(u[..., 1] * (k - 1), k, False)]
    elif pseudo == "polar":
        theta = jnp.arctan2(off[..., 1], off[..., 0]) / (2 * math.pi)
        theta = jnp.where(theta < 0, theta + 1.0, theta)
        parts = [_hat(rho * (k - 1), k, False), _hat(theta * k, k, True)]
    else:
        parts = [_hat(rho * (k - 1), k, False)]
    basis = parts[0]  # kernel index p = sum_d i_d * k**d, as torch_spline_conv
    for extra in parts[1:]:
        basis = (extra[..., :, None] * basis[..., None, :]).reshape(o, o, -1)
    assert basis.shape[-1] == k**dim
    basis = jnp.where(edge[..., None], basis, 0.0)
    deg = jnp.sum(edge, -1).astype(jnp.float32)
    inv_deg = jnp.where(deg > 0, 1.0 / jnp.where(deg > 0, deg, 1.0), 0.0)
    return Geometry(basis, inv_deg)


# Random draws are made flat and reshaped: on jax 0.10 CPU (partitionable threefry) a
# multi-dimensional draw compiles several times slower than the same draw in 1-D.


def uniform(key: Array, shape: tuple[int, ...], low: float, high: float) -> Array:
    """jax.random.uniform drawn flat, then reshaped (same distribution, faster compile)."""
    return jax.random.uniform(key, (math.prod(shape),), jnp.float32, low, high).reshape(shape)


def normal(key: Array, shape: tuple[int, ...]) -> Array:
    """Standard normal draws, flat then reshaped."""
    return jax.random.normal(key, (math.prod(shape),), jnp.float32).reshape(shape)


INITS = ("glorot", "pyg")


def dense_init(key: Array, fan_in: int, fan_out: int) -> dict[str, Array]:
    """Glorot-uniform dense layer {"w": [fan_in, fan_out], "b": [fan_out]} (as nn.dense_init)."""
    a = math.sqrt(6.0 / (fan_in + fan_out))
    return {"w": uniform(key, (fan_in, fan_out), -a, a), "b": jnp.zeros((fan_out,), jnp.float32)}


def torch_linear_init(key: Array, fan_in: int, fan_out: int) -> dict[str, Array]:
    """`torch.nn.Linear`'s default init in our layout: w [fan_in, fan_out] and b [fan_out]
    both U(±1/sqrt(fan_in)) (kaiming-uniform with a = sqrt(5)). DGMC's final linear of
    every SplineCNN and its consensus MLP are such layers."""
    k_w, k_b = jax.random.split(key)
    a = 1.0 / math.sqrt(fan_in)
    return {"w": uniform(k_w, (fan_in, fan_out), -a, a), "b": uniform(k_b, (fan_out,), -a, a)}


def linear_init(key: Array, fan_in: int, fan_out: int, init: str = "glorot") -> dict[str, Array]:
    """A dense layer drawn as `init` says: "glorot" (`dense_init`) or "pyg" (torch's)."""
    _check_init(init)
    return (torch_linear_init if init == "pyg" else dense_init)(key, fan_in, fan_out)


def _check_init(init: str) -> None:
    if init not in INITS:
        raise ValueError(f"unknown init {init!r}; allowed: {', '.join(INITS)}")


def spline_conv_init(
    key: Array, c_in: int, c_out: int, p: int, init: str = "glorot"
) -> dict[str, Array]:
    """SplineConv weights: kernel [P, C_in, C_out], root [C_in, C_out], bias [C_out] = 0.

    init="glorot": Glorot-uniform per kernel weight and root (fan C_in + C_out).
    init="pyg": PyG's `SplineConv.reset_parameters`: kernel U(±1/sqrt(P C_in)), root
    U(±1/sqrt(C_in)) (its root `Linear(weight_initializer="uniform")`). At P = 25,
    C_in = C_out = 64 the Glorot kernel is 8.7x wider.
    """
    _check_init(init)
    k_w, k_r = jax.random.split(key)
    if init == "pyg":
        a_w, a_r = 1.0 / math.sqrt(p * c_in), 1.0 / math.sqrt(c_in)
        w, root = uniform(k_w, (p, c_in, c_out), -a_w, a_w), uniform(k_r, (c_in, c_out), -a_r, a_r)
        return {"w": w, "root": root, "b": jnp.zeros((c_out,), jnp.float32)}
    a = math.sqrt(6.0 / (c_in + c_out))
    root = dense_init(k_r, c_in, c_out)
    return {"w": uniform(k_w, (p, c_in, c_out), -a, a), "root": root["w"], "b": root["b"]}


def spline_conv(params: dict[str, Array], x: Array, geom: Geometry) -> Array:
    """x'_i = x_i W_root + mean_{j in N(i)} Σ_p B_p(u_ij) x_j W_p + b (PyG SplineConv,
    aggr="mean", degree 1). x: [O, C_in] -> [O, C_out]."""
    o = x.shape[0]
    p, c_in, c_out = params["w"].shape
    agg = jnp.einsum("ijp,jc->ipc", geom.basis, x).reshape(o, p * c_in)
    msg = (agg @ params["w"].reshape(p * c_in, c_out)) * geom.inv_deg[:, None]
    return msg + x @ params["root"] + params["b"]


def spline_net_init(
    key: Array, c_in: int, width: int, layers: int, p: int, *, cat: bool, init: str = "glorot"
) -> dict[str, Any]:
    """DGMC's `SplineCNN(c_in, width, dim, layers, cat, lin=True)`: `layers` SplineConvs
    with ReLU, optionally the concatenation [x, h_1, ..., h_L], then a final linear.
    init: "glorot" (every layer Glorot-uniform) or "pyg" (PyG's SplineConv and torch's
    Linear defaults, as the reference draws them)."""
    keys = jax.random.split(key, layers + 1)
    convs, c = [], c_in
    for l in range(layers):
        convs.append(spline_conv_init(keys[l], c, width, p, init))
        c = width
    final_in = c_in + layers * width if cat else width
    return {"convs": convs, "final": linear_init(keys[-1], final_in, width, init)}


def spline_net(
    params: dict[str, Any],
    x: Array,
    geom: Geometry,
    mask: Array,
    *,
    cat: bool,
    drop: Sequence[Array | None] | None = None,
) -> Array:
    """Node embeddings [O, width]; rows of invalid nodes are 0.

    drop: optional dropout multipliers, one per site: after each conv (len(convs) sites)
    and before the final linear (the last site); None entries skip a site. Each is a
    0 / (1/keep) array broadcastable to that site's [O, C] (see `dropout_masks`).
    """
    convs = params["convs"]
    drop = list(drop) if drop is not None else [None] * (len(convs) + 1)
    xs, h = [x], x
    for l, conv in enumerate(convs):
        h = jnp.where(mask[:, None], jax.nn.relu(spline_conv(conv, h, geom)), 0.0)
        if drop[l] is not None:
            h = h * drop[l]
        xs.append(h)
    z = jnp.concatenate(xs, -1) if cat else xs[-1]
    if drop[-1] is not None:
        z = z * drop[-1]
    return jnp.where(mask[:, None], nn.dense(params["final"], z), 0.0)


def spline_net_sites(params: dict[str, Any], c_in: int, *, cat: bool) -> list[int]:
    """Channel count of every dropout site of `spline_net` (convs..., final)."""
    widths = [conv["w"].shape[-1] for conv in params["convs"]]
    final = params["final"]["w"].shape[0]
    assert final == (c_in + sum(widths) if cat else widths[-1])
    return widths + [final]


def dropout_masks(
    key: Array, sites: Sequence[int], rates: Sequence[float], lead: tuple[int, ...] = ()
) -> list[Array | None]:
    """Inverted-dropout multipliers of shape lead + (C,) per site; None where rate = 0.

    lead = (O,) drops each node's channels independently (standard dropout); lead = ()
    shares one mask over all nodes of a graph, i.e. one sample of the weights
    (Gal & Ghahramani 2016), which keeps a pass equivariant to slot order and padding.
    """
    keys = jax.random.split(key, len(sites))
    out: list[Array | None] = []
    for k, c, rate in zip(keys, sites, rates, strict=True):
        if rate <= 0:
            out.append(None)
            continue
        shape = lead + (c,)
        keep = jax.random.bernoulli(k, 1.0 - rate, (math.prod(shape),)).reshape(shape)
        out.append(keep.astype(jnp.float32) / (1.0 - rate))
    return out
