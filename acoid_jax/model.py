"""Heterogeneous spatiotemporal attention network with ASAP pooling (paper §III-A, §III-B).

For ONE graph (batch with ``jax.vmap`` at the call site; nothing here jits itself):

    params = init(key, cfg, feat_dim)
    m, z, beta = embed(params, graph, cfg)   # m: [T, O, D], z: [D], beta: [2] (spat, temp)

The grid is the graph: spatial attention runs over axis O within each frame, temporal
attention over axis T within each slot, so no N x N matrix over N = T*O nodes is built.
Equations as implemented, and every choice the paper leaves open, are in docs/model.md.

Per layer l (input x, Din -> width = H*d, heads-first [G, H, M, d] inside):
    q_i = W_q x_i,  k_j = W_k x_j + e_ij w_e,  v_j = W_v x_j + e_ij w_e
    alpha_ij = softmax_j (q_i . k_j / sqrt d)  over the neighbours j != i of type Psi
    h_i^Psi = act(W_skip x_i + sum_j alpha_ij v_j)            (heads concatenated)
    beta_l = softmax_Psi( mean_{i in V^Psi} q_l^T tanh(W_b h_i^Psi + b) )
    x <- sum_Psi beta_l^Psi h^Psi                              (input of layer l+1)
The last layer's sum is m, its beta is the returned beta. The scalar edge attribute is
factored out (never an [M, M, d] edge tensor): q_i . (e_ij w_e) = e_ij (q_i . w_e) and
sum_j alpha_ij e_ij w_e = (sum_j alpha_ij e_ij) w_e. Eq. 1's h = W_v v is linear and
feeds only layer 1, so W_v is folded into layer 1's projections (same map, fewer FLOPs).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from acoid_jax import config, nn
from acoid_jax import graph as graph_lib

__all__ = [
    "ModelConfig",
    "init",
    "embed",
    "edge_inputs",
    "edge_attention",
    "asap_clusters",
    "asap_readout",
]

Params = dict[str, Any]
EDGE_TYPES = ("spat", "temp")

ModelConfig = config.ModelConfig  # re-exported: embed accepts any object with its fields


# ---------------------------------------------------------------------------- init


def _attention_init(key: Array, fan_in: int, width: int) -> Params:
    """One TransformerConv-style layer of one edge type: Din -> width (= H*d)."""
    kq, kk, kv, ks, ke = jax.random.split(key, 5)
    # Glorot with fan_in 1 (a Linear(1, width)), as PyG's lin_edge: no bias.
    a = math.sqrt(6.0 / (1 + width))
    return {
        "W_q": nn.dense_init(kq, fan_in, width),
        "W_k": nn.dense_init(kk, fan_in, width),
        "W_v": nn.dense_init(kv, fan_in, width),
        "W_skip": nn.dense_init(ks, fan_in, width),
        "w_e": jax.random.uniform(ke, (width,), jnp.float32, -a, a),
    }


def _semantic_init(key: Array, width: int) -> Params:
    """HAN semantic attention: W_b [width, width] + b, q [width] (supplement sizes)."""
    kb, kq = jax.random.split(key)
    a = math.sqrt(6.0 / (width + 1))
    return {
        "W_b": nn.dense_init(kb, width, width),
        "q": jax.random.uniform(kq, (width,), jnp.float32, -a, a),
    }


def _pool_init(key: Array, dim: int) -> Params:
    """ASAP pooling of one edge type: lin (master query), att, LEConv(dim -> 1)."""
    kl, ka, k1, k2, k3 = jax.random.split(key, 5)
    att = nn.dense_init(ka, 2 * dim, 1)  # att([x_q || x_j]) split into its two halves
    return {
        "lin": nn.dense_init(kl, dim, dim),
        "att_q": att["w"][:dim, 0],
        "att_x": att["w"][dim:, 0],
        "att_b": att["b"][0],
        "le_1": nn.dense_init(k1, dim, 1),
        "le_2": nn.dense_init(k2, dim, 1, bias=False),
        "le_3": nn.dense_init(k3, dim, 1),
    }


def init(key: Array, cfg: Any, feat_dim: int | None = None) -> Params:
    """Parameters of the network, a nested dict of float32 arrays.

    cfg: any object with ModelConfig's fields (in_proj, width, heads, layers, ...).
    feat_dim: F, the node feature size (defaults to ``cfg.feat_dim`` if it has one).
    returns: {"proj": W_v, "layers": [{"spat", "temp", "sem"}] * L, "pool": {"spat", "temp"}}
    """
    feat_dim = feat_dim if feat_dim is not None else getattr(cfg, "feat_dim", None)
    if feat_dim is None:
        raise ValueError("init needs feat_dim (the F of graph.feat [T, O, F])")
    if cfg.width % cfg.heads:
        raise ValueError(f"width {cfg.width} is not a multiple of heads {cfg.heads}")
    if cfg.layers < 1:
        raise ValueError(f"layers must be >= 1, got {cfg.layers}")
    kp, kl, kpool = jax.random.split(key, 3)
    layers = []
    fan_in = cfg.in_proj
    for k in jax.random.split(kl, cfg.layers):
        ks, kt, kb = jax.random.split(k, 3)
        layers.append(
            {
                "spat": _attention_init(ks, fan_in, cfg.width),
                "temp": _attention_init(kt, fan_in, cfg.width),
                "sem": _semantic_init(kb, cfg.width),
            }
        )
        fan_in = cfg.width
    kps, kpt = jax.random.split(kpool)
    return {
        "proj": nn.dense_init(kp, feat_dim, cfg.in_proj, bias=False),  # Eq. 1 has no bias
        "layers": layers,
        "pool": {"spat": _pool_init(kps, cfg.width), "temp": _pool_init(kpt, cfg.width)},
    }


# ---------------------------------------------------------------- attention layer


def _heads_first(x: Array, heads: int, slot_major: bool = False) -> Array:
    """[G, M, H*d] -> [G, H, M, d]; slot_major: [T, O, H*d] -> [O, H, T, d] (groups
    are the slots of a frame-major grid, moved in the same copy as the heads)."""
    g, m, hd = x.shape
    return x.reshape(g, m, heads, hd // heads).transpose(
        (1, 2, 0, 3) if slot_major else (0, 2, 1, 3)
    )


def _attend(q: Array, k: Array, v: Array, w_e: Array, attr: Array, emask: Array) -> Array:
    """Attention core of one edge type on groups, heads first, scalar edge attribute.

    q (already scaled by 1/sqrt d), k, v: [G, H, M, d]; w_e: [H, d];
    attr: [G, M, M] float, emask: [G, M, M] bool (edge i <- j)
    returns: sum_j alpha_ij (v_j + e_ij w_e), [G, H, M, d]; 0 for a node without edges
    """
    attr = jnp.where(emask, attr, 0.0)[:, None]  # [G, 1, M, M]
    q_e = jnp.einsum("ghmd,hd->ghm", q, w_e)  # q_i . w_e: the edge part of q_i . k_ij
    logits = q @ k.swapaxes(-1, -2) + attr * q_e[..., None]  # [G, H, M, M]
    alpha = nn.masked_softmax(logits, emask[:, None], axis=-1)
    e_bar = jnp.sum(alpha * attr, axis=-1)  # sum_j alpha_ij e_ij, [G, H, M]
    return alpha @ v + e_bar[..., None] * w_e[None, :, None, :]


def _project(p: Params, x: Array, proj: Array | None, scale: float = 1.0) -> Array:
    """scale * (x @ (proj @ w) + b): a dense layer with Eq. 1's W_v optionally folded in.

    There is no bias and no activation between Eq. 1 and the first layer, so
    W (W_v v) = (W_v W) v: the first layer reads the F-dim features directly instead of
    the in_proj-dim h (4x fewer per-node FLOPs at F=64 -> 256; the weight product is
    paid once per call, not per graph, under vmap). 1/sqrt(d) is folded the same way.
    x: [..., Din] -> [..., width]
    """
    w = p["w"] * scale
    if proj is not None:
        w = proj @ w
    return x @ w + p["b"] * scale


def edge_attention(
    p: Params,
    x: Array,
    attr: Array,
    emask: Array,
    heads: int,
    act,
    proj: Array | None = None,
    *,
    slot_major: bool = False,
) -> Array:
    """TransformerConv with a scalar edge attribute and root weight, on groups.

    Each group g (a frame for spatial edges, a slot for temporal ones) is a small
    graph of M nodes; edge (g, i) <- (g, j) exists where emask[g, i, j].
    x: [G, M, Din], attr: [G, M, M] float, emask: [G, M, M] bool
    slot_major: x is the frame-major grid [T, O, Din] and the groups are its slots
        (attr, emask [O, T, T]); the output stays [T, O, H*d]
    proj: optional [F, Din] W_v folded into the projections (x is then [G, M, F])
    returns: [G, M, H*d], act(W_skip x_i + sum_j alpha_ij (W_v x_j + e_ij w_e))
    """
    g, m, _ = x.shape
    width = p["W_q"]["w"].shape[1]
    scale = 1.0 / math.sqrt(width // heads)  # folded into W_q
    # Four separate matmuls measured faster than one fused [Din, 4 * width] (slicing
    # the fused output costs more than it saves).
    q = _heads_first(_project(p["W_q"], x, proj, scale), heads, slot_major)  # [G, H, M, d]
    k = _heads_first(_project(p["W_k"], x, proj), heads, slot_major)
    v = _heads_first(_project(p["W_v"], x, proj), heads, slot_major)
    out = _attend(q, k, v, p["w_e"].reshape(heads, -1), attr, emask)
    out = out.transpose((2, 0, 1, 3) if slot_major else (0, 2, 1, 3)).reshape(g, m, width)
    return act(_project(p["W_skip"], x, proj) + out)


def _semantic_weights(p: Params, hs: Array, ht: Array, inc: Array) -> Array:
    """HAN semantic attention over the two edge types.

    hs, ht: [T, O, D] embeddings per edge type; inc: [2, T, O] bool, nodes incident to
    at least one edge of that type (a type with no edge scores 0).
    returns: beta [2] (spat, temp), summing to 1
    """
    h = jnp.stack([hs, ht])  # [2, T, O, D]
    score = jnp.tanh(nn.dense(p["W_b"], h)) @ p["q"]  # [2, T, O]
    w = nn.masked_mean(score, inc, axis=(1, 2))  # [2]
    # The paper's Eqs. 6-7 write exp(a + b) in the denominator: a typo for a softmax.
    return jax.nn.softmax(w)


# ------------------------------------------------------------------- ASAP pooling


def asap_clusters(p: Params, x: Array, mask: Array) -> tuple[Array, Array]:
    """ASAP's cluster step on groups whose neighbourhood (with self-loops) is a clique.

    The spatial graph of a frame and the temporal graph of a slot are both complete on
    their valid nodes, so every valid node i of group g has the neighbourhood
    N(i) = {valid j in g}: the master query max_{j in N(i)} x_j, the attention over
    N(i), the cluster c_i and its LEConv fitness are the same for every i in g. They
    are computed once per group (exactly PyG ASAPooling on this graph).
    x: [G, M, D], mask: [G, M] bool
    returns: (cluster [G, D], fitness [G] in (0, 1)); zeros/0.5 for an empty group
    """
    x_q = nn.dense(p["lin"], nn.masked_max(x, mask[..., None], axis=1))  # [G, D]
    score = (x_q @ p["att_q"])[:, None] + x @ p["att_x"] + p["att_b"]  # [G, M]
    score = jax.nn.leaky_relu(score, 0.2)
    alpha = nn.masked_softmax(score, mask, axis=-1)  # [G, M]
    c = jnp.einsum("gm,gmd->gd", alpha, x)  # [G, D]
    # LEConv over N(i) with unit edge weights: lin3 c_i + sum_j (lin1 c_i - lin2 c_j),
    # and c_j = c_i inside a group, so the sum is n_g (lin1 c - lin2 c).
    n = jnp.sum(mask, axis=-1, dtype=x.dtype)  # [G]
    le = nn.dense(p["le_3"], c) + n[:, None] * (nn.dense(p["le_1"], c) - nn.dense(p["le_2"], c))
    return c, jax.nn.sigmoid(le[:, 0])


def asap_readout(c: Array, fitness: Array, mask: Array, ratio: float) -> Array:
    """Top ceil(ratio * n_valid) clusters scaled by fitness, mean readout.

    Node (g, i) carries cluster c_g with fitness phi_g; top-k over the valid nodes with a
    static K_max = ceil(ratio * G * M) and a rank mask rank < k.
    c: [G, D], fitness: [G], mask: [G, M] bool
    returns: [D] (zeros when no node is valid)
    """
    g, m = mask.shape
    k_max = max(1, min(g * m, math.ceil(ratio * g * m)))
    node_fit = jnp.where(mask, fitness[:, None], -1.0).reshape(-1)  # fitness in (0, 1)
    _, idx = jax.lax.top_k(node_fit, k_max)
    n_valid = jnp.sum(mask)
    # ceil in float32; the 1e-4 keeps an exact product (0.2 * 10) from rounding up.
    k = jnp.clip(jnp.ceil(ratio * n_valid - 1e-4), 1, k_max).astype(jnp.int32)
    keep = (jnp.arange(k_max) < k) & mask.reshape(-1)[idx]  # [K_max]
    group = idx // m
    vals = c[group] * fitness[group][:, None]  # [K_max, D]
    return nn.masked_mean(vals, keep[:, None], axis=0)


def _pool(p: Params, x: Array, mask: Array, ratio: float) -> Array:
    """z^Psi for one edge type. x: [G, M, D], mask: [G, M] -> [D]"""
    c, fit = asap_clusters(p, x, mask)
    return asap_readout(c, fit, mask, ratio)


# ---------------------------------------------------------------------- embed


def _layer(
    p: Params, x: Array, edges: tuple, heads: int, act, proj: Array | None = None
) -> tuple[Array, Array]:
    """One heterogeneous layer: both edge types from x, combined by beta.

    x: [T, O, Din] (F with `proj`, the folded W_v) -> ([T, O, width], beta [2])
    """
    s_attr, s_mask, t_attr, t_mask, inc, node_mask = edges
    hs = edge_attention(p["spat"], x, s_attr, s_mask, heads, act, proj)  # over O per frame
    # Temporal groups are slots. Moving the slot axis inside the heads-first relayout (a
    # copy either way) instead of transposing the input and the output gives the same
    # bits and a 1.26x faster embedding forward (benchmarks/README.md, session 20).
    ht = edge_attention(p["temp"], x, t_attr, t_mask, heads, act, proj, slot_major=True)
    beta = _semantic_weights(p["sem"], hs, ht, inc)
    h = beta[0] * hs + beta[1] * ht
    # Re-zero padded cells so nothing downstream can read their root terms.
    return jnp.where(node_mask[..., None], h, 0.0), beta


def edge_inputs(g: graph_lib.STGraph, cfg: Any) -> tuple:
    """What every layer reads of the graph's edges (computed once per graph).

    returns (s_attr [T, O, O], s_mask [T, O, O], t_attr [O, T, T], t_mask [O, T, T],
    inc [2, T, O] nodes with at least one edge of each type, node_mask [T, O])
    """
    s_mask, t_mask = graph_lib.spatial_mask(g), graph_lib.temporal_mask(g)
    inc = jnp.stack([jnp.any(s_mask, axis=-1), jnp.any(t_mask, axis=-1).T])
    # Distances in metres would swamp the features (e_ij w_e is ~10x a feature at 50 m):
    # the attribute is d_ij / distance_scale.
    s_attr = graph_lib.spatial_attr(g) / cfg.distance_scale
    return s_attr, s_mask, graph_lib.temporal_attr(g), t_mask, inc, g.mask


def embed(params: Params, g: graph_lib.STGraph, cfg: Any) -> tuple[Array, Array, Array]:
    """Node embeddings m, graph embedding z and semantic weights beta of one graph.

    g: STGraph with feat [T, O, F], pos [T, O, 3], mask [T, O]
    cfg: ModelConfig-like (heads, pool_ratio, activation, normalize, distance_scale,
         optionally last_activation)
    returns: m [T, O, D] (zeros on padded cells), z [D], beta [2] = (spat, temp)
    """
    act = nn.activation(cfg.activation)
    node_mask = g.mask
    edges = edge_inputs(g, cfg)
    # Zero padded features first: garbage (even NaN) times a zero weight is still NaN.
    x = jnp.where(node_mask[..., None], g.feat, 0.0)
    w_proj = params["proj"]["w"]  # Eq. 1, h = W_v v: folded into the first layer
    fold = x.shape[-1] <= w_proj.shape[1]  # static; when F > in_proj project first
    if not fold:
        x = x @ w_proj
    beta = None
    last = len(params["layers"]) - 1
    for i, layer in enumerate(params["layers"]):
        # The paper's sigma on the last layer too, or (last_activation off) a linear last
        # layer, so that m is not confined to the positive orthant (docs/model.md).
        a = act if i < last or getattr(cfg, "last_activation", True) else (lambda h: h)
        x, beta = _layer(layer, x, edges, cfg.heads, a, w_proj if fold and i == 0 else None)
    m = nn.l2_normalize(x) if cfg.normalize else x
    m = jnp.where(node_mask[..., None], m, 0.0)
    zs = _pool(params["pool"]["spat"], m, node_mask, cfg.pool_ratio)
    zt = _pool(params["pool"]["temp"], m.swapaxes(0, 1), node_mask.T, cfg.pool_ratio)
    z = beta[0] * zs + beta[1] * zt
    z = nn.l2_normalize(z) if cfg.normalize else z
    return m, z, beta
