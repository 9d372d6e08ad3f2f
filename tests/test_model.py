"""The heterogeneous attention model: shapes, masking, permutation, dense reference."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import model
from acoid_jax.config import ModelConfig
from acoid_jax.graph import STGraph

T, O, F = 3, 6, 8
CFG = ModelConfig(in_proj=24, width=16, heads=4, layers=2, pool_ratio=0.3)
CFG1 = ModelConfig(in_proj=24, width=16, heads=4, layers=1, pool_ratio=0.3)  # eager tests


def init(seed, cfg, f):
    """Parameters with model.init's structure, random NumPy values (biases non-zero).

    Compiling model.init costs seconds per config; the structure is what matters here.
    """
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda k: model.init(k, cfg, f), jax.random.key(0))

    def fill(s):
        scale = np.sqrt(s.shape[0] if len(s.shape) == 2 else 10)
        return jnp.asarray(rng.standard_normal(s.shape) / scale, jnp.float32)

    return jax.tree.map(fill, shapes)


# Test data from NumPy: eager jax.random would compile a kernel per new shape.
def random_graph(seed, t=T, o=O, f=F, p_valid=0.7):
    rng = np.random.default_rng(seed)
    mask = rng.random((t, o)) < p_valid
    mask[-1, 0] = mask[-2, 0] = True  # at least one temporal edge
    feat = rng.standard_normal((t, o, f), np.float32)
    pos = rng.standard_normal((t, o, 3), np.float32) * 5.0
    obj = np.where(mask, np.arange(o)[None], -1).astype(np.int32)
    return STGraph(jnp.asarray(feat), jnp.asarray(pos), jnp.asarray(mask), jnp.asarray(obj))


def garbage_like(seed, g: STGraph) -> STGraph:
    """Random large features and positions on every masked cell."""
    rng = np.random.default_rng(seed)
    mask = np.asarray(g.mask)[..., None]
    feat = np.where(mask, g.feat, 1e3 * rng.standard_normal(g.feat.shape)).astype(np.float32)
    pos = np.where(mask, g.pos, 1e3 * rng.standard_normal(g.pos.shape)).astype(np.float32)
    return g._replace(feat=jnp.asarray(feat), pos=jnp.asarray(pos))


@pytest.fixture(scope="module")
def params():
    return init(1, CFG, F)


def embed(params, g, cfg=CFG):
    return model.embed(params, g, cfg)


# Compiled once per input shape and shared by the tests (eager dispatch of every
# primitive costs more than one compile on CPU); test_jit_equals_eager runs eagerly.
jembed = jax.jit(embed, static_argnums=2)


def test_eval_shape_and_param_paths(params):
    g = random_graph(0)
    m, z, beta = jax.eval_shape(embed, params, g)
    assert (m.shape, z.shape, beta.shape) == ((T, O, CFG.width), (CFG.width,), (2,))
    assert m.dtype == z.dtype == beta.dtype == jnp.float32
    assert params["layers"][0]["spat"]["W_q"]["w"].shape == (CFG.in_proj, CFG.width)
    assert params["layers"][1]["temp"]["W_skip"]["w"].shape == (CFG.width, CFG.width)
    assert len(params["layers"]) == CFG.layers
    with pytest.raises(ValueError, match="feat_dim"):
        model.init(jax.random.key(0), CFG)
    with pytest.raises(ValueError, match="multiple of heads"):
        model.init(jax.random.key(0), ModelConfig(width=10, heads=4), F)


def test_jit_equals_eager_and_vmap():
    # One layer: eager mode compiles every primitive once, which is the slow part.
    p1 = init(1, CFG1, F)
    gs = [random_graph(i) for i in range(2)]
    eager = [model.embed(p1, g, CFG1) for g in gs]  # un-jitted
    batch = jax.tree.map(lambda *a: jnp.stack(a), *gs)
    jitted = jax.jit(jax.vmap(model.embed, in_axes=(None, 0, None)), static_argnums=2)
    out = jitted(p1, batch, CFG1)
    for i, ref in enumerate(eager):
        for a, b in zip(ref, out, strict=True):
            assert np.all(np.isfinite(np.asarray(a)))
            np.testing.assert_allclose(a, b[i], atol=2e-6)
    # Unnormalised outputs (eager again: same primitives, nothing new to compile).
    raw_m, _, _ = model.embed(p1, gs[0], ModelConfig(**{**vars(CFG1), "normalize": False}))
    valid = np.asarray(gs[0].mask)
    assert not np.allclose(np.linalg.norm(np.asarray(raw_m)[valid], axis=-1), 1.0)
    np.testing.assert_allclose(
        np.asarray(raw_m)[valid] / np.linalg.norm(np.asarray(raw_m)[valid], axis=-1)[:, None],
        np.asarray(eager[0][0])[valid],
        atol=1e-5,
    )


def test_outputs_normalised_and_zero_on_padding(params):
    g = random_graph(2)
    m, z, beta = jembed(params, g)
    norms = np.linalg.norm(np.asarray(m), axis=-1)
    np.testing.assert_allclose(norms[np.asarray(g.mask)], 1.0, rtol=1e-5)
    assert np.all(norms[~np.asarray(g.mask)] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(z), 1.0, rtol=1e-5)
    np.testing.assert_allclose(float(jnp.sum(beta)), 1.0, rtol=1e-6)


def test_garbage_on_masked_cells_changes_nothing(params):
    g = random_graph(3, p_valid=0.5)
    ref = jembed(params, g)
    for seed in range(3):
        out = jembed(params, garbage_like(10 + seed, g))
        for a, b in zip(ref, out, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)


def test_nan_features_on_masked_cells_stay_out(params):
    g = random_graph(4, p_valid=0.5)
    bad = g._replace(feat=jnp.where(g.mask[..., None], g.feat, jnp.nan))
    for a, b in zip(jembed(params, g), jembed(params, bad), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_extra_masked_slots_and_frames_change_nothing(params):
    g = random_graph(5)
    m, z, beta = jembed(params, g)
    # 4 more slots at the end and 2 more frames in front (the current frame stays last).
    big = STGraph(
        jnp.zeros((T + 2, O + 4, F)).at[2:, :O].set(g.feat),
        jnp.zeros((T + 2, O + 4, 3)).at[2:, :O].set(g.pos),
        jnp.zeros((T + 2, O + 4), bool).at[2:, :O].set(g.mask),
        jnp.full((T + 2, O + 4), -1, jnp.int32).at[2:, :O].set(g.obj),
    )
    m2, z2, beta2 = jembed(params, garbage_like(6, big))
    np.testing.assert_allclose(m2[2:, :O], m, atol=1e-6)
    np.testing.assert_allclose(z2, z, atol=1e-6)
    np.testing.assert_allclose(beta2, beta, atol=1e-6)


def test_permuting_slots_permutes_m_only(params):
    g = random_graph(7)
    m, z, beta = jembed(params, g)
    perm = np.random.default_rng(0).permutation(O)
    gp = STGraph(g.feat[:, perm], g.pos[:, perm], g.mask[:, perm], g.obj[:, perm])
    mp, zp, betap = jembed(params, gp)
    np.testing.assert_allclose(mp, m[:, perm], atol=1e-6)
    np.testing.assert_allclose(zp, z, atol=1e-6)
    np.testing.assert_allclose(betap, beta, atol=1e-6)


def test_empty_and_single_node_graphs_are_finite(params):
    g = random_graph(8)
    empty = g._replace(mask=jnp.zeros_like(g.mask))
    m, z, beta = jembed(params, empty)
    assert np.all(np.asarray(m) == 0) and np.all(np.asarray(z) == 0)
    np.testing.assert_allclose(beta, [0.5, 0.5])
    one = g._replace(mask=jnp.zeros_like(g.mask).at[-1, 2].set(True))
    m, z, beta = jembed(params, one)
    assert np.all(np.isfinite(np.asarray(m))) and np.all(np.isfinite(np.asarray(z)))
    np.testing.assert_allclose(np.linalg.norm(m[-1, 2]), 1.0, rtol=1e-5)


# ------------------------------------------------------------- dense N x N reference


def _np(p):
    return jax.tree.map(lambda a: np.asarray(a, np.float64), p)


def _lin(p, x):
    return x @ p["w"] + p.get("b", 0.0)


def _softmax_rows(logits, adj):
    out = np.zeros_like(logits)
    for i in range(logits.shape[-2]):
        js = adj[i]
        if js.any():
            e = np.exp(logits[..., i, js] - logits[..., i, js].max(-1, keepdims=True))
            out[..., i, js] = e / e.sum(-1, keepdims=True)
    return out


def dense_attention(p, x, adj, attr, heads, relu=True):
    """TransformerConv with an explicit [N, N, width] edge-feature tensor (and a ReLU
    unless `relu` is off: the linear last layer of `model.last_activation = false`).

    x: [N, Din], adj: [N, N] bool (i <- j), attr: [N, N]
    """
    n = x.shape[0]
    width = p["W_q"]["w"].shape[1]
    d = width // heads
    edge = attr[:, :, None] * p["w_e"][None, None, :]  # [N, N, width] W_e e_ij
    q = _lin(p["W_q"], x).reshape(n, heads, d)
    k = _lin(p["W_k"], x)[None, :, :] + edge  # [i, j, width]
    v = _lin(p["W_v"], x)[None, :, :] + edge
    k, v = k.reshape(n, n, heads, d), v.reshape(n, n, heads, d)
    logits = np.einsum("ihd,ijhd->hij", q, k) / math.sqrt(d)
    alpha = _softmax_rows(logits, adj)  # [H, N, N]
    out = np.einsum("hij,ijhd->ihd", alpha, v).reshape(n, width)
    h = _lin(p["W_skip"], x) + out
    return np.maximum(h, 0.0) if relu else h


def dense_asap(p, x, adj_loops, valid, ratio):
    """PyG ASAPooling + mean readout on an N x N adjacency with self-loops (i <- j)."""
    big = -np.inf
    xq = np.where(adj_loops[:, :, None], x[None, :, :], big).max(1)  # max over N(i)
    xq = np.where(valid[:, None], xq, 0.0)
    xq = _lin(p["lin"], xq)
    score = (xq @ p["att_q"])[:, None] + (x @ p["att_x"])[None, :] + p["att_b"]
    score = np.where(score > 0, score, 0.2 * score)
    alpha = _softmax_rows(score, adj_loops)
    c = alpha @ x
    a, b = _lin(p["le_1"], c)[:, 0], _lin(p["le_2"], c)[:, 0]
    le = _lin(p["le_3"], c)[:, 0] + (adj_loops * (a[:, None] - b[None, :])).sum(1)
    fit = 1 / (1 + np.exp(-le))
    idx = np.flatnonzero(valid)
    k = math.ceil(ratio * len(idx) - 1e-9)
    top = idx[np.argsort(-fit[idx], kind="stable")[:k]]
    return (c[top] * fit[top, None]).mean(0)


def dense_embed(params, g: STGraph, cfg):
    """The whole model on the flattened N = T*O node set, with N x N adjacencies."""
    p = _np(params)
    t, o = g.mask.shape
    valid = np.asarray(g.mask).reshape(-1)
    tt, oo = np.meshgrid(np.arange(t), np.arange(o), indexing="ij")
    tt, oo = tt.reshape(-1), oo.reshape(-1)
    pos = np.asarray(g.pos, np.float64).reshape(-1, 3)
    both = valid[:, None] & valid[None, :]
    eye = np.eye(t * o, dtype=bool)
    spat = both & (tt[:, None] == tt[None, :])
    temp = both & (oo[:, None] == oo[None, :])
    s_attr = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1) / cfg.distance_scale
    t_attr = (tt[None, :] - tt[:, None]).astype(np.float64)  # t_j - t_i
    x = np.where(valid[:, None], np.asarray(g.feat, np.float64).reshape(t * o, -1), 0.0)
    x = _lin(p["proj"], x)
    for i, layer in enumerate(p["layers"]):
        relu = i < len(p["layers"]) - 1 or cfg.last_activation
        hs = dense_attention(layer["spat"], x, spat & ~eye, s_attr, cfg.heads, relu)
        ht = dense_attention(layer["temp"], x, temp & ~eye, t_attr, cfg.heads, relu)
        w = []
        for h, adj in ((hs, spat & ~eye), (ht, temp & ~eye)):
            inc = adj.any(1)
            s = np.tanh(_lin(layer["sem"]["W_b"], h)) @ layer["sem"]["q"]
            w.append(s[inc].mean() if inc.any() else 0.0)
        beta = np.exp(w) / np.exp(w).sum()
        x = np.where(valid[:, None], beta[0] * hs + beta[1] * ht, 0.0)
    m = np.where(valid[:, None], x / np.linalg.norm(x, axis=-1, keepdims=True).clip(1e-6), 0.0)
    zs = dense_asap(p["pool"]["spat"], m, spat, valid, cfg.pool_ratio)
    zt = dense_asap(p["pool"]["temp"], m, temp, valid, cfg.pool_ratio)
    z = beta[0] * zs + beta[1] * zt
    return m.reshape(t, o, -1), z / np.linalg.norm(z), beta


@pytest.mark.parametrize("seed,last_activation", [(0, False), (1, False), (2, True)])
def test_grid_model_matches_dense_reference(params, seed, last_activation):
    g = random_graph(20 + seed, p_valid=0.6)
    cfg = dataclasses.replace(CFG, last_activation=last_activation)
    m, z, beta = jembed(params, g, cfg)
    m_ref, z_ref, beta_ref = dense_embed(params, g, cfg)
    np.testing.assert_allclose(beta, beta_ref, atol=1e-5)
    np.testing.assert_allclose(m, m_ref, atol=1e-5)
    np.testing.assert_allclose(z, z_ref, atol=1e-5)


def test_slot_major_temporal_attention_is_the_transposed_one(params):
    """The temporal layer reads the frame-major grid (`slot_major`): the same values as
    attention on the transposed input, transposed back, and the same gradient."""
    g = random_graph(32, p_valid=0.7)
    from acoid_jax import graph as graph_lib

    p = params["layers"][0]["temp"]
    x = jnp.asarray(np.random.default_rng(33).standard_normal((T, O, CFG.in_proj), np.float32))
    attr, emask = graph_lib.temporal_attr(g), graph_lib.temporal_mask(g)

    def transposed(p, x):
        return model.edge_attention(p, x.swapaxes(0, 1), attr, emask, CFG.heads, jnp.tanh).swapaxes(
            0, 1
        )

    def slot_major(p, x):
        return model.edge_attention(p, x, attr, emask, CFG.heads, jnp.tanh, slot_major=True)

    np.testing.assert_allclose(slot_major(p, x), transposed(p, x), rtol=1e-6, atol=1e-6)
    grads = [jax.grad(lambda p, x, f=f: jnp.sum(f(p, x) ** 2), argnums=(0, 1))(p, x)
             for f in (slot_major, transposed)]  # fmt: skip
    for a, b in zip(*map(jax.tree.leaves, grads), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_edge_attention_matches_dense_layer(params):
    """One attention layer alone, both edge types, with large edge attributes."""
    g = random_graph(30, p_valid=0.8)
    from acoid_jax import graph as graph_lib

    p = params["layers"][0]
    x = jnp.asarray(np.random.default_rng(31).standard_normal((T, O, CFG.in_proj), np.float32))
    hs = model.edge_attention(
        p["spat"], x, graph_lib.spatial_attr(g), graph_lib.spatial_mask(g), CFG.heads, jax.nn.relu
    )
    ht = model.edge_attention(
        p["temp"],
        x.swapaxes(0, 1),
        graph_lib.temporal_attr(g),
        graph_lib.temporal_mask(g),
        CFG.heads,
        jax.nn.relu,
    ).swapaxes(0, 1)
    valid = np.asarray(g.mask).reshape(-1)
    tt = np.repeat(np.arange(T), O)
    oo = np.tile(np.arange(O), T)
    both = valid[:, None] & valid[None, :] & ~np.eye(T * O, dtype=bool)
    pos = np.asarray(g.pos, np.float64).reshape(-1, 3)
    s_attr = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
    t_attr = (tt[None, :] - tt[:, None]).astype(np.float64)
    xn = np.asarray(x, np.float64).reshape(T * O, -1)
    pn = _np(p)
    ref_s = dense_attention(pn["spat"], xn, both & (tt[:, None] == tt[None, :]), s_attr, CFG.heads)
    ref_t = dense_attention(pn["temp"], xn, both & (oo[:, None] == oo[None, :]), t_attr, CFG.heads)
    np.testing.assert_allclose(np.asarray(hs).reshape(T * O, -1), ref_s, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(ht).reshape(T * O, -1), ref_t, rtol=1e-4, atol=1e-4)


def test_distance_scale_divides_the_spatial_attribute(params):
    """Positions x s with distance_scale x s embed exactly as the unscaled graph."""
    import dataclasses

    g = random_graph(11)
    far = g._replace(pos=g.pos * 8.0)
    cfg8 = dataclasses.replace(CFG, distance_scale=CFG.distance_scale * 8.0)
    fn = jax.jit(embed, static_argnums=2)
    m, z, beta = fn(params, g, CFG)
    m8, z8, beta8 = fn(params, far, cfg8)
    np.testing.assert_allclose(m8, m, atol=1e-5)
    np.testing.assert_allclose(z8, z, atol=1e-5)
    np.testing.assert_allclose(beta8, beta, atol=1e-6)
    # and the scale matters: the same far graph at the default scale embeds differently
    m_far, _, _ = fn(params, far, CFG)
    assert not np.allclose(m_far, m, atol=1e-3)
