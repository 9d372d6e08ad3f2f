"""Specifications of acoid_jax.pose and acoid_jax.fusion (issue 15, items 1 and 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import fusion as F
from acoid_jax import pose as P
from acoid_jax.matching import Match
from acoid_jax.sim.sensor import to_local

TRUE = [(0.7, (5.0, -3.0)), (-2.9, (-40.0, 12.5)), (np.pi - 1e-3, (0.0, 0.0))]
RANSAC_KW = dict(iters=64, inlier_m=0.5, min_inliers=3)


@pytest.fixture(autouse=True)
def _strict_ranks():
    with jax.numpy_rank_promotion("raise"):
        yield


def _pose(yaw, t):
    return P.Pose2D(jnp.float32(yaw), jnp.asarray(t, jnp.float32), jnp.bool_(True))


def _clean(seed, n=20, yaw=0.7, t=(5.0, -3.0)):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-30, 30, (n, 2)).astype(np.float32)
    true = _pose(yaw, t)
    return src, np.asarray(P.apply(true, src)), true


def _with_outliers(seed, n=20, frac=0.4, **kw):
    src, dst, true = _clean(seed, n, **kw)
    rng = np.random.default_rng(seed + 100)
    n_out = int(round(frac * n))
    out = rng.permutation(n)[:n_out]
    dst = dst.copy()
    dst[out] += rng.uniform(5, 30, (n_out, 2)) * rng.choice([-1, 1], (n_out, 2))
    inl = np.ones(n, bool)
    inl[out] = False
    return src, dst, inl, true


_RANSAC_JIT = jax.jit(P.ransac_2d, static_argnames="iters")


def _ransac(src, dst, valid, seed=0, jit=True, **kw):
    """Jitted unless asked (eager dispatch of the vmapped hypotheses is slow on 2 cores)."""
    fn = _RANSAC_JIT if jit else P.ransac_2d
    kw = RANSAC_KW | kw
    # the thresholds as typed arrays: one compiled program per row count
    kw["inlier_m"], kw["min_inliers"] = np.float32(kw["inlier_m"]), np.int32(kw["min_inliers"])
    return fn(src, dst, valid, jax.random.key(seed), **kw)


def _close_pose(a, b, atol=1e-4):
    t_err, yaw_err = P.pose_error(a, b)
    assert float(t_err) < atol and float(yaw_err) < atol, (a, b)


# --------------------------------------------------------------------------- transforms


def test_apply_compose_invert_relative_pose_agree_with_the_sensor_frames():
    rng = np.random.default_rng(0)
    g = rng.uniform(-500, 500, (6, 2))  # global points
    ego, col = np.array([310.0, -42.0, 0, 2.4]), np.array([290.0, -10.0, 0, -1.1])
    e_loc, _ = to_local(g, np.zeros(6), ego)
    c_loc, _ = to_local(g, np.zeros(6), col)
    rel = P.relative_pose(ego[[0, 1, 3]], col[[0, 1, 3]])
    np.testing.assert_allclose(P.apply(rel, c_loc.astype(np.float32)), e_loc, atol=1e-3)
    back = P.apply(P.invert(rel), e_loc.astype(np.float32))
    np.testing.assert_allclose(back, c_loc, atol=1e-3)
    ident = P.compose(rel, P.invert(rel))
    _close_pose(ident, P.identity(), atol=1e-4)
    a, b = _pose(3.0, (1.0, 2.0)), _pose(0.5, (-4.0, 0.3))
    pts = jnp.asarray(c_loc, jnp.float32)
    np.testing.assert_allclose(
        P.apply(P.compose(a, b), pts), P.apply(a, P.apply(b, pts)), rtol=1e-5, atol=1e-3
    )


def test_pose_error_wraps_yaw_to_zero_pi():
    t_err, yaw_err = P.pose_error(_pose(np.pi - 0.1, (3.0, 4.0)), _pose(-np.pi + 0.1, (0, 0)))
    np.testing.assert_allclose([t_err, yaw_err], [5.0, 0.2], atol=1e-5)
    _, yaw_err = P.pose_error(_pose(np.pi / 2, (0, 0)), _pose(-np.pi / 2, (0, 0)))
    np.testing.assert_allclose(yaw_err, np.pi, atol=1e-6)


# --------------------------------------------------------------------------- kabsch


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize("yaw,t", TRUE)
def test_kabsch_recovers_a_known_transform_exactly(jit, yaw, t):
    src, dst, true = _clean(1, n=7, yaw=yaw, t=t)
    fn = jax.jit(P.kabsch_2d) if jit else P.kabsch_2d
    est = fn(src, dst, np.ones(7, np.float32))
    assert bool(est.ok)
    _close_pose(est, true)
    # two points are the minimum
    _close_pose(fn(src[:2], dst[:2], np.ones(2, np.float32)), true)


def test_kabsch_is_weighted_least_squares():
    """Rows with weight 0 are ignored, integer weights equal repeated rows."""
    src, dst, _ = _clean(2, n=6)
    dst = dst + np.random.default_rng(3).normal(0, 0.3, dst.shape).astype(np.float32)
    w = np.array([1, 0, 2, 1, 0, 3], np.float32)
    rep = np.repeat(np.arange(6), w.astype(int))
    a = P.kabsch_2d(src, dst, w)
    b = P.kabsch_2d(src[rep], dst[rep], np.ones(rep.size, np.float32))
    _close_pose(a, b, atol=1e-5)
    # the least-squares optimum: perturbing yaw or t raises the weighted squared residual
    cost = lambda p: float((w * ((P.apply(p, src) - dst) ** 2).sum(-1)).sum())  # noqa: E731
    c0 = cost(a)
    for dy, dt in [(1e-2, (0, 0)), (-1e-2, (0, 0)), (0, (1e-2, 0)), (0, (0, -1e-2))]:
        assert cost(P.Pose2D(a.yaw + dy, a.t + jnp.asarray(dt), a.ok)) > c0


def test_kabsch_padding_and_permutation_invariance():
    src, dst, _ = _clean(4, n=9)
    dst = dst + np.random.default_rng(5).normal(0, 0.2, dst.shape).astype(np.float32)
    w = np.ones(9, np.float32)
    ref = P.kabsch_2d(src, dst, w)
    junk = np.full((5, 2), np.nan, np.float32)
    junk[::2] = 1e6
    padded = P.kabsch_2d(
        np.concatenate([src, junk]), np.concatenate([dst, -junk]), np.r_[w, np.zeros(5)]
    )
    _close_pose(padded, ref, atol=1e-5)
    perm = np.random.default_rng(6).permutation(9)
    _close_pose(P.kabsch_2d(src[perm], dst[perm], w[perm]), ref, atol=1e-5)


def test_kabsch_gradients():
    from jax.test_util import check_grads

    src, dst, _ = _clean(15, n=6)
    dst = dst + np.random.default_rng(16).normal(0, 0.3, dst.shape).astype(np.float32)
    w = np.array([1.0, 0.5, 2.0, 1.0, 0.3, 1.5], np.float32)  # > 0: away from the kink

    def f(d, w):
        p = P.kabsch_2d(src, d, w)
        return p.yaw + p.t.sum()

    check_grads(
        f,
        (jnp.asarray(dst), jnp.asarray(w)),
        order=1,
        modes=["rev"],
        eps=1e-3,
        atol=1e-2,
        rtol=1e-2,
    )


def test_kabsch_degenerate_inputs_give_no_pose_with_finite_values_and_gradients():
    src, dst, _ = _clean(7, n=5)
    for w in [np.zeros(5), np.eye(5)[2]]:  # no point, one point
        est = P.kabsch_2d(src, dst, w.astype(np.float32))
        assert not bool(est.ok)
        assert np.isfinite(est.yaw) and np.isfinite(est.t).all()
        g = jax.grad(lambda s, w=w: P.kabsch_2d(s, dst, w).yaw + P.kabsch_2d(s, dst, w).t.sum())(
            jnp.asarray(src)
        )
        assert np.isfinite(g).all()
    same = np.repeat(src[:1], 5, 0)  # every source at one point: no rotation is defined
    assert not bool(P.kabsch_2d(same, dst, np.ones(5, np.float32)).ok)


# --------------------------------------------------------------------------- ransac


@pytest.mark.parametrize("seed,jit", [(0, False), (0, True), (1, True), (2, True)])
def test_ransac_recovers_the_transform_with_40_percent_outliers(jit, seed):
    src, dst, inl, true = _with_outliers(seed, n=20, frac=0.4)
    est = _ransac(src, dst, np.ones(20, bool), seed, jit=jit)
    assert bool(est.ok) and int(est.n_inliers) == inl.sum()
    np.testing.assert_array_equal(est.inliers, inl)
    _close_pose(est.pose, true)
    # control: plain least squares on the same data fails the success criterion
    plain = P.pose_error(P.kabsch_2d(src, dst, np.ones(20, np.float32)), true)
    assert not P.pose_success(*plain)


def test_minimal_samples_are_uniform_distinct_pairs_of_valid_rows():
    valid = jnp.asarray([1, 0, 1, 1, 0, 1, 0, 0], bool)
    pick = np.asarray(jax.jit(P._sample_pairs, static_argnums=2)(jax.random.key(1), valid, 24000))
    assert valid[pick].all() and (pick[:, 0] != pick[:, 1]).all()
    _, counts = np.unique(pick[:, 0] * 8 + pick[:, 1], return_counts=True)
    assert counts.size == 12  # every ordered pair of the 4 valid rows
    assert np.abs(counts / 2000 - 1).max() < 0.1  # 2000 each expected; 5 sigma is ~0.1


def test_ransac_samples_only_valid_rows():
    """Valid rows are clean; the invalid rows would form a larger consistent set if drawn."""
    src, dst, true = _clean(8, n=20)
    other = np.asarray(P.apply(_pose(-1.0, (9.0, 9.0)), src))
    valid = np.arange(20) < 5
    dst = np.where(valid[:, None], dst, other)
    est = _ransac(src, dst, valid)
    assert bool(est.ok) and int(est.n_inliers) == 5
    _close_pose(est.pose, true)
    np.testing.assert_array_equal(est.inliers, valid)


def test_ransac_ties_go_to_the_smaller_residual_sum():
    """Two sets of 3 rows, each consistent with its own transform: the exact one wins."""
    src, dst_a, true = _clean(16, n=6)
    dst_b = np.asarray(P.apply(_pose(2.0, (30.0, -20.0)), src))
    dst_b = dst_b + np.random.default_rng(17).normal(0, 0.1, dst_b.shape).astype(np.float32)
    group_a = np.arange(6) % 2 == 0
    dst = np.where(group_a[:, None], dst_a, dst_b)
    pad = lambda x: np.pad(x, ((0, 6), (0, 0)))  # noqa: E731
    for seed in range(3):
        est = _ransac(pad(src), pad(dst), np.arange(12) < 6, seed)
        assert int(est.n_inliers) == 3
        np.testing.assert_array_equal(est.inliers[:6], group_a)
        _close_pose(est.pose, true)


def test_ransac_padding_invariance():
    src, dst, inl, _ = _with_outliers(9, n=12, frac=0.4)
    dst = dst + np.random.default_rng(1).normal(0, 0.05, dst.shape).astype(np.float32)
    ref = _ransac(src, dst, np.ones(12, bool), 3)
    junk = np.random.default_rng(2).uniform(-1e4, 1e4, (8, 2)).astype(np.float32)
    junk[0] = np.nan
    est = _ransac(np.concatenate([src, junk]), np.concatenate([dst, junk]), np.arange(20) < 12, 3)
    assert int(est.n_inliers) == int(ref.n_inliers)
    np.testing.assert_array_equal(est.inliers[:12], ref.inliers)
    assert not est.inliers[12:].any()
    _close_pose(est.pose, ref.pose, atol=1e-5)


def test_ransac_refit_permutation_invariance_on_a_clean_case():
    src, dst, true = _clean(10, n=12)
    dst = dst + np.random.default_rng(4).normal(0, 0.05, dst.shape).astype(np.float32)
    ref = _ransac(src, dst, np.ones(12, bool), 0)
    assert bool(ref.inliers.all())
    perm = np.random.default_rng(5).permutation(12)
    for seed in (0, 7):
        est = _ransac(src[perm], dst[perm], np.ones(12, bool), seed)
        assert bool(est.inliers.all())
        _close_pose(est.pose, ref.pose, atol=1e-5)
    _close_pose(ref.pose, true, atol=0.1)


def test_no_estimate_below_min_inliers():
    src, dst, true = _clean(11, n=12)
    valid = np.arange(12) < 3
    ok3 = _ransac(src, dst, valid, min_inliers=3)
    assert bool(ok3.ok) and int(ok3.n_inliers) == 3
    _close_pose(ok3.pose, true)
    no = _ransac(src, dst, valid, min_inliers=4)
    assert not bool(no.ok) and not bool(no.pose.ok) and int(no.n_inliers) == 3
    assert float(no.pose.yaw) == 0.0 and not np.asarray(no.pose.t).any()  # the identity
    # traced min_inliers gives the same answers
    no_t = _ransac(src, dst, valid, min_inliers=jnp.int32(4))
    assert not bool(no_t.ok)
    # 40 % outliers among 5 valid rows: 3 inliers < 4
    s2, d2, _, _ = _with_outliers(12, n=5, frac=0.4)
    s2, d2 = np.pad(s2, ((0, 7), (0, 0))), np.pad(d2, ((0, 7), (0, 0)))
    assert not bool(_ransac(s2, d2, np.arange(12) < 5, min_inliers=4).ok)


@pytest.mark.parametrize("n_valid", [0, 1])
def test_all_invalid_input_is_finite(n_valid):
    rng = np.random.default_rng(13)
    src = rng.normal(size=(12, 2)).astype(np.float32)
    src[3] = np.nan
    dst = src[::-1].copy()
    valid = np.arange(12) < n_valid
    est = _ransac(src, dst, valid)
    assert not bool(est.ok) and int(est.n_inliers) == 0 and not est.inliers.any()
    assert np.isfinite(est.pose.yaw) and np.isfinite(est.pose.t).all()
    m = Match(jnp.zeros(12, jnp.int32), jnp.zeros(12), jnp.asarray(valid))
    fused = F.fuse(src, jnp.zeros(12, bool), dst, valid, m, est.pose)
    none = -jnp.ones(12, jnp.int32)
    q = F.fusion_quality(fused, src, none, none)
    assert not fused.mask.any() and np.isfinite(fused.pos).all()
    assert all(np.isfinite(np.asarray(v)).all() for v in q)


def test_shapes_by_eval_shape():
    n = 10
    sd = jax.ShapeDtypeStruct
    est = jax.eval_shape(
        lambda s, d, v: _ransac(s, d, v),
        sd((n, 2), jnp.float32),
        sd((n, 2), jnp.float32),
        sd((n,), bool),
    )
    assert est.pose.yaw.shape == () and est.pose.t.shape == (2,) and est.inliers.shape == (n,)
    assert est.n_inliers.dtype == jnp.int32 and est.ok.dtype == jnp.bool_


# --------------------------------------------------------------------------- correspondences


def test_correspondences_from_match():
    ego_pos = jnp.asarray([[1.0, 2.0, 0.5], [3.0, 4.0, 0.5], [5.0, 6.0, 0.5]])
    col_pos = jnp.asarray([[10.0, 20.0, 0.1], [30.0, 40.0, 0.1]])
    m = Match(jnp.asarray([2, 0], jnp.int32), jnp.asarray([0.9, 0.1]), jnp.asarray([True, False]))
    c = P.correspondences_from_match(ego_pos, col_pos, m)
    np.testing.assert_array_equal(c.src, [[10, 20], [0, 0]])
    np.testing.assert_array_equal(c.dst, [[5, 6], [0, 0]])
    np.testing.assert_array_equal(c.valid, [True, False])


# --------------------------------------------------------------------------- fusion


def _hand_case():
    """Ego sees ids 10, 11, 12 (slot 3 padding). Collaborator at pose yaw 90°, t (2, 1):
    ego = (2 − c_y, 1 + c_x). Its nodes (ego-frame truth in comments):
    j0 id 10 at (10.5, 0) matched to ego 0; j1 id 11 at (0, 5.2) not matched (duplicate);
    j2 id 20 at (30, 8) added (gained); j3 id 21 not received; j4 id 22 at (24, -4) matched
    wrongly to ego 2 (id 12); j5 clutter (id -1) at (-5, -5) added; j6 id 20 again at
    (30.3, 8) added (a duplicate; id 20 is gained once)."""
    ego_pos = np.array([[10, 0, 0], [0, 5, 0], [20, -4, 0], [np.nan, 7, 0]], np.float32)
    ego_mask = np.array([1, 1, 1, 0], bool)
    ego_obj = np.array([10, 11, 12, 99], np.int32)
    truth = np.array([[10.5, 0], [0, 5.2], [30, 8], [1, 1], [24, -4], [-5, -5], [30.3, 8]])
    col_pos = np.stack([truth[:, 1] - 1, 2 - truth[:, 0]], 1).astype(np.float32)
    col_obj = np.array([10, 11, 20, 21, 22, -1, 20], np.int32)
    received = np.array([1, 1, 1, 0, 1, 1, 1], bool)
    m = Match(
        best=jnp.asarray([0, 1, 0, 0, 2, 0, 0], jnp.int32),
        prob=jnp.asarray([0.9, 0.2, 0.1, 0.0, 0.8, 0.1, 0.1]),
        matched=jnp.asarray([1, 0, 0, 0, 1, 0, 0], bool),
    )
    return ego_pos, ego_mask, ego_obj, col_pos, col_obj, received, m, _pose(np.pi / 2, (2, 1))


@pytest.mark.parametrize("jit", [False, True])
def test_fusion_hand_made_case(jit):
    ego_pos, ego_mask, ego_obj, col_pos, col_obj, received, m, pose = _hand_case()
    fuse = jax.jit(F.fuse) if jit else F.fuse
    quality = jax.jit(F.fusion_quality) if jit else F.fusion_quality
    fu = fuse(ego_pos, ego_mask, col_pos, received, m, pose)
    want = np.zeros((11, 2))
    want[[0, 1, 2]] = [[10.25, 0], [0, 5], [22, -4]]
    want[[5, 6, 9, 10]] = [[0, 5.2], [30, 8], [-5, -5], [30.3, 8]]
    np.testing.assert_allclose(fu.pos, want, atol=1e-5)
    np.testing.assert_array_equal(fu.mask, [1, 1, 1, 0, 0, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(fu.n_sources, [2, 1, 2, 0, 0, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(fu.merged_into, [0, -1, -1, -1, 2, -1, -1])
    q = quality(fu, ego_pos, ego_obj, col_obj)
    assert int(q.n_fused) == 7 and int(q.n_added) == 4
    assert int(q.duplicates) == 2  # id 11 (missed merge) and the second id 20
    assert int(q.gained) == 1  # id 20
    assert int(q.n_merged) == 2 and int(q.n_merged_correct) == 1
    assert int(q.n_merged_rows) == 2
    np.testing.assert_allclose([q.merged_err_sum, q.merged_err_mean], [2.25, 1.125], atol=1e-5)


def test_fusion_gain_needs_the_right_place_and_a_pose():
    ego_pos, ego_mask, ego_obj, col_pos, col_obj, received, m, pose = _hand_case()
    fu = F.fuse(ego_pos, ego_mask, col_pos, received, m, pose)
    ref = np.array(P.apply(pose, col_pos))
    assert int(F.fusion_quality(fu, ego_pos, ego_obj, col_obj, col_ref=ref).gained) == 1
    # the first id-20 row is 4 m off, the second right: still gained once
    ref[2] += 4.0
    assert int(F.fusion_quality(fu, ego_pos, ego_obj, col_obj, col_ref=ref).gained) == 1
    ref[6] += 4.0
    assert int(F.fusion_quality(fu, ego_pos, ego_obj, col_obj, col_ref=ref).gained) == 0
    # no pose estimate: the fused list is the ego's own
    no = F.fuse(ego_pos, ego_mask, col_pos, received, m, pose._replace(ok=jnp.bool_(False)))
    np.testing.assert_array_equal(no.mask, np.r_[ego_mask, np.zeros(7, bool)])
    np.testing.assert_allclose(no.pos[:3], ego_pos[:3, :2])
    q = F.fusion_quality(no, ego_pos, ego_obj, col_obj)
    assert int(q.n_fused) == 3 and int(q.gained) == 0 and int(q.duplicates) == 0
    assert int(q.n_merged) == 0


# --------------------------------------------------------------------------- batching, tracing


def _pipeline(src, dst, valid, key, inlier_m, min_inliers):
    """One pair: RANSAC, then fusion of the matched set (rows as ego and collaborator)."""
    est = P.ransac_2d(src, dst, valid, key, iters=32, inlier_m=inlier_m, min_inliers=min_inliers)
    o = src.shape[0]
    m = Match(jnp.arange(o, dtype=jnp.int32), valid.astype(jnp.float32), valid)
    fused = F.fuse(dst, jnp.ones(o, bool), src, valid, m, est.pose)
    obj = jnp.arange(o, dtype=jnp.int32)
    return est, F.fusion_quality(fused, dst, obj, obj)


def _batch(b=5, n=12):
    rng = np.random.default_rng(14)
    items = []
    for i in range(b):
        yaw, t = rng.uniform(-np.pi, np.pi), rng.uniform(-20, 20, 2)
        src, dst, _, _ = _with_outliers(20 + i, n=n, frac=0.3, yaw=yaw, t=t)
        valid = rng.random(n) < 0.8
        items.append((src, dst, valid))
    src, dst, valid = (np.stack(x) for x in zip(*items, strict=True))
    keys = jax.random.split(jax.random.key(3), b)
    return src, dst, valid, keys


def test_vmap_over_pairs_agrees_with_a_python_loop():
    src, dst, valid, keys = _batch()
    inl_m = np.full(5, 0.5, np.float32)
    min_in = np.full(5, 3, np.int32)
    batched = jax.jit(jax.vmap(_pipeline))(src, dst, valid, keys, inl_m, min_in)
    single = jax.jit(_pipeline)
    for i in range(5):
        one = single(src[i], dst[i], valid[i], keys[i], 0.5, 3)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(np.asarray(b)[i], np.asarray(a), atol=1e-5)
    assert np.asarray(batched[0].ok).any()


def test_compiles_once_for_many_calls():
    traces = []

    def counted(*a):
        traces.append(1)
        return jax.vmap(_pipeline)(*a)

    fn = jax.jit(counted)
    src, dst, valid, keys = _batch()
    rng = np.random.default_rng(15)
    for i in range(4):
        s = src + rng.normal(0, 1, src.shape).astype(np.float32)
        inl_m = np.full(5, 0.3 + 0.2 * i, np.float32)
        min_in = np.full(5, 2 + i, np.int32)
        jax.block_until_ready(fn(s, dst, rng.random(valid.shape) < 0.7, keys, inl_m, min_in))
    assert len(traces) == 1


# --------------------------------------------------------------------------- host metrics


def test_pose_success_and_summary():
    t = np.array([0.5, 0.99, 1.2, 0.1, 0.2])
    yaw = np.radians([1.0, 4.9, 1.0, 6.0, 0.0])
    ok = np.array([True, True, True, True, False])
    np.testing.assert_array_equal(P.pose_success(t, yaw), [1, 1, 0, 0, 1])
    np.testing.assert_array_equal(P.pose_success(t, yaw, ok=ok), [1, 1, 0, 0, 0])
    np.testing.assert_array_equal(P.pose_success(t, yaw, 2.0, 10.0, ok), [1, 1, 1, 1, 0])
    s = P.pose_summary(t, yaw, ok)
    assert s.n_pairs == 5 and s.success_rate == pytest.approx(0.4)
    assert s.no_estimate_rate == pytest.approx(0.2)
    assert s.median_t_err == pytest.approx(np.median([0.5, 0.99, 1.2, 0.1]))
    assert s.median_yaw_err_deg == pytest.approx(np.median([1.0, 4.9, 1.0, 6.0]))
    none = P.pose_summary(t, yaw, np.zeros(5, bool))
    assert none.success_rate == 0.0 and none.no_estimate_rate == 1.0
    assert np.isnan(none.median_t_err)
