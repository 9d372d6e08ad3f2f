"""STGraph edge attributes against a dense N x N reference, padding and permutation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acoid_jax import graph as G


def random_graph(rng, t=4, o=5, f=3, p_valid=0.7):
    mask = rng.random((t, o)) < p_valid
    feat = rng.normal(size=(t, o, f)).astype(np.float32)
    pos = rng.normal(scale=10.0, size=(t, o, 3)).astype(np.float32)
    obj = np.where(mask, rng.integers(0, 50, size=(t, o)), -1).astype(np.int32)
    return G.STGraph(feat, pos, mask, obj)


def dense_reference(g):
    """Edge attributes over all N = T*O nodes, built the obvious way."""
    t, o = g.mask.shape
    n = t * o
    spat = np.zeros((n, n), np.float32)
    temp = np.zeros((n, n), np.float32)
    spat_edge = np.zeros((n, n), bool)
    temp_edge = np.zeros((n, n), bool)
    for a in range(n):
        ta, oa = divmod(a, o)
        for b in range(n):
            tb, ob = divmod(b, o)
            if a == b or not (g.mask[ta, oa] and g.mask[tb, ob]):
                continue
            if ta == tb:
                spat_edge[a, b] = True
                spat[a, b] = np.linalg.norm(g.pos[ta, oa] - g.pos[tb, ob])
            if oa == ob:
                temp_edge[a, b] = True
                temp[a, b] = tb - ta
    return spat, spat_edge, temp, temp_edge


def grid_to_dense(g):
    t, o = g.mask.shape
    n = t * o
    spat = np.zeros((n, n), np.float32)
    temp = np.zeros((n, n), np.float32)
    spat_edge = np.zeros((n, n), bool)
    temp_edge = np.zeros((n, n), bool)
    sa, sm = np.asarray(G.spatial_attr(g)), np.asarray(G.spatial_mask(g))
    ta_, tm = np.asarray(G.temporal_attr(g)), np.asarray(G.temporal_mask(g))
    for tt in range(t):
        idx = tt * o + np.arange(o)
        spat[np.ix_(idx, idx)] = sa[tt]
        spat_edge[np.ix_(idx, idx)] = sm[tt]
    for oo in range(o):
        idx = np.arange(t) * o + oo
        temp[np.ix_(idx, idx)] = ta_[oo]
        temp_edge[np.ix_(idx, idx)] = tm[oo]
    return spat, spat_edge, temp, temp_edge


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), t=st.integers(1, 5), o=st.integers(1, 6))
def test_edges_equal_dense_reference(seed, t, o):
    g = random_graph(np.random.default_rng(seed), t, o)
    ref = dense_reference(g)
    got = grid_to_dense(g)
    for r, x in zip(ref, got, strict=True):
        np.testing.assert_allclose(x, r, rtol=1e-5, atol=1e-4)


def test_padding_leaves_valid_attributes_unchanged():
    rng = np.random.default_rng(0)
    g = random_graph(rng, 3, 4)
    padded = G.pad_graph(g, 5, 7)
    # garbage in padded cells must not matter
    junk = rng.normal(scale=100, size=padded.pos.shape).astype(np.float32)
    pos = np.where(padded.mask[..., None], padded.pos, junk)
    padded = padded._replace(pos=pos)
    sa, pa = np.asarray(G.spatial_attr(g)), np.asarray(G.spatial_attr(padded))
    np.testing.assert_allclose(pa[2:, :4, :4], sa, rtol=1e-6)
    assert not pa[:2].any() and not pa[:, 4:].any() and not pa[:, :, 4:].any()
    ta, tp = np.asarray(G.temporal_attr(g)), np.asarray(G.temporal_attr(padded))
    np.testing.assert_array_equal(tp[:4, 2:, 2:], ta)
    assert not tp[4:].any()
    np.testing.assert_array_equal(
        np.asarray(G.temporal_mask(padded))[:4, 2:, 2:], G.temporal_mask(g)
    )
    assert not np.asarray(G.spatial_mask(padded))[:, 4:].any()


def test_slot_permutation_permutes_attributes():
    rng = np.random.default_rng(1)
    g = random_graph(rng, 4, 6)
    perm = rng.permutation(6)
    gp = G.STGraph(g.feat[:, perm], g.pos[:, perm], g.mask[:, perm], g.obj[:, perm])
    np.testing.assert_allclose(
        G.spatial_attr(gp), np.asarray(G.spatial_attr(g))[:, perm][:, :, perm], rtol=1e-6
    )
    np.testing.assert_array_equal(G.temporal_attr(gp), np.asarray(G.temporal_attr(g))[perm])


def test_temporal_sign_and_values():
    mask = np.array([[True], [False], [True]])
    g = G.STGraph(np.zeros((3, 1, 1)), np.zeros((3, 1, 3)), mask, np.zeros((3, 1), np.int32))
    ta = np.asarray(G.temporal_attr(g))[0]
    assert ta[0, 2] == 2.0 and ta[2, 0] == -2.0
    assert not G.temporal_mask(g)[0, 0, 1] and not G.temporal_mask(g)[0, 0, 0]


def test_spatial_attr_gradient_finite_for_coincident_points():
    mask = np.ones((1, 2), bool)

    def f(pos):
        g = G.STGraph(jnp.zeros((1, 2, 1)), pos, mask, jnp.zeros((1, 2), jnp.int32))
        return jnp.sum(G.spatial_attr(g))

    grad = jax.grad(f)(jnp.zeros((1, 2, 3)))
    assert np.isfinite(np.asarray(grad)).all()


def test_jit_equals_eager():
    g = random_graph(np.random.default_rng(2))
    for fn in (G.spatial_attr, G.temporal_attr, G.spatial_degree, G.temporal_degree):
        np.testing.assert_allclose(jax.jit(fn)(g), fn(g))


def test_correspondence_and_covisible():
    t, o = 2, 4
    mask = np.ones((t, o), bool)
    ego_obj = np.array([[9, 9, 9, 9], [1, 2, 3, -1]], np.int32)
    col_obj = np.array([[0, 0, 0, 0], [3, 7, 1, -1]], np.int32)
    col_mask = mask.copy()
    col_mask[1, 2] = False  # object 1 seen by collab but its cell is masked
    z = np.zeros((t, o, 1), np.float32)
    p3 = np.zeros((t, o, 3), np.float32)
    pair = G.Pair(G.STGraph(z, p3, mask, ego_obj), G.STGraph(z, p3, col_mask, col_obj))
    corr = np.asarray(G.correspondence(pair))
    expected = np.zeros((o, o), bool)
    expected[2, 0] = True  # object 3
    np.testing.assert_array_equal(corr, expected)
    ec, cc = G.covisible(pair)
    np.testing.assert_array_equal(ec, [False, False, True, False])
    np.testing.assert_array_equal(cc, [True, False, False, False])


def det(tracks, dists, f=2):
    tracks = np.asarray(tracks)
    pos = np.zeros((len(tracks), 3), np.float32)
    pos[:, 0] = dists
    feat = np.tile(tracks[:, None].astype(np.float32), (1, f))
    return G.Detections(tracks, feat, pos, tracks * 10)


def test_slot_window_same_slot_every_frame_and_front_padding():
    frames = [det([5, 7], [3.0, 4.0]), det([7, 5, 8], [4.0, 3.0, 1.0])]
    out = G.slot_window(frames, t_max=3, o_max=4)
    g = out.graph
    assert out.dropped_tracks == 0 and out.dropped_nodes == 0
    assert not g.mask[0].any()  # front padding
    # current frame ranks: 8 (1 m), 5 (3 m), 7 (4 m)
    np.testing.assert_array_equal(g.obj[2, :3], [80, 50, 70])
    np.testing.assert_array_equal(g.obj[1, :3], [-1, 50, 70])
    np.testing.assert_array_equal(g.mask[:, 3], [False, False, False])
    assert g.feat[1, 1, 0] == 5.0


def test_slot_window_overflow_keeps_nearest_and_counts_drops():
    frames = [det([1, 2, 3], [9.0, 1.0, 2.0]), det([1, 2, 3, 4], [9.0, 1.0, 2.0, 0.5])]
    out = G.slot_window(frames, t_max=2, o_max=2)
    assert out.dropped_tracks == 2 and out.dropped_nodes == 4
    np.testing.assert_array_equal(out.graph.obj[1], [40, 20])


def test_slot_window_order_invariant():
    a = [det([1, 2, 3], [5.0, 1.0, 2.0])]
    b = [det([3, 1, 2], [2.0, 5.0, 1.0])]
    ga, gb = G.slot_window(a, 1, 4).graph, G.slot_window(b, 1, 4).graph
    for x, y in zip(ga, gb, strict=True):
        np.testing.assert_array_equal(x, y)


def test_bad_inputs():
    with pytest.raises(ValueError, match="at least one frame"):
        G.slot_window([], 3, 3)
    with pytest.raises(ValueError, match="more than T"):
        G.slot_window([det([1], [1.0])] * 3, 2, 3)
    g = random_graph(np.random.default_rng(0), 3, 4)
    with pytest.raises(ValueError, match="does not fit"):
        G.pad_graph(g, 2, 4)
    with pytest.raises(ValueError, match="differ in shape"):
        G.stack_graphs([g, G.pad_graph(g, 3, 5)])


def test_stack_graphs_adds_batch_axis():
    rng = np.random.default_rng(3)
    gs = [random_graph(rng, 2, 3) for _ in range(4)]
    b = G.stack_graphs(gs)
    assert b.feat.shape == (4, 2, 3, 3) and b.mask.shape == (4, 2, 3)
    batched = jax.vmap(G.spatial_attr)(b)
    np.testing.assert_allclose(batched[2], G.spatial_attr(gs[2]), rtol=1e-6)


def test_same_object_is_the_one_ground_truth():
    """`same_object` is what `correspondence` uses: equal ids >= 0 on valid slots only."""
    recv_obj = jnp.array([3, 5, -1, 7, 5])
    recv_ok = jnp.array([True, True, True, False, True])
    send_obj = jnp.array([5, -1, 7, 3])
    send_ok = jnp.array([True, True, True, True])
    got = np.asarray(G.same_object(recv_obj, recv_ok, send_obj, send_ok))
    want = np.zeros((5, 4), bool)
    want[0, 3] = want[1, 0] = want[4, 0] = True  # slot 3 (id 7) is invalid; -1 never matches
    np.testing.assert_array_equal(got, want)
