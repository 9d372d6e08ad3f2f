"""Circle losses: against naive formulas, masking, empty cases, finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import losses, model
from acoid_jax.config import ModelConfig
from acoid_jax.graph import Pair, STGraph, correspondence, covisible

O, D = 6, 8
STATIC = ("kind", "gamma", "delta_p", "delta_n", "margin", "hinge")
# Jitted once per keyword set and shared (eager dispatch compiles every primitive).
loss_jit = jax.jit(losses.coid_loss, static_argnames=STATIC)
loss_grad = jax.jit(
    jax.value_and_grad(losses.coid_loss, argnums=(0, 2, 3, 5)), static_argnames=STATIC
)


def unit(x):
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


def random_pair(seed, o=O, d=D):
    """Normalised embeddings; ego slots 0..3 match collaborator slots 3..0."""
    rng = np.random.default_rng(seed)
    m_ego, m_col = (unit(jnp.asarray(rng.standard_normal((o, d)), jnp.float32)) for _ in "ab")
    z_ego, z_col = (unit(jnp.asarray(rng.standard_normal(d), jnp.float32)) for _ in "ab")
    mask_ego = jnp.arange(o) < o - 1
    mask_col = jnp.arange(o) < o - 2
    corr = jnp.zeros((o, o), bool).at[jnp.arange(4), 3 - jnp.arange(4)].set(True)
    cov_ego, cov_col = jnp.any(corr, 1), jnp.any(corr, 0)
    return m_ego, mask_ego, z_ego, m_col, mask_col, z_col, corr, cov_ego, cov_col


def naive_paper(anchors, amask, cands, pos, neg, gamma, dp, dn):
    """Eq. 14 literally, in float64 NumPy (gamma small enough not to overflow)."""
    a, c = np.asarray(anchors, np.float64), np.asarray(cands, np.float64)
    dist = np.linalg.norm(a[:, None] - c[None], axis=-1)
    total = 0.0
    for i in np.flatnonzero(np.asarray(amask)):
        s = 1.0
        s += np.exp(gamma * (dist[i] - dp) ** 2)[np.asarray(pos[i])].sum()
        s += np.exp(gamma * (dn - dist[i]) ** 2)[np.asarray(neg[i])].sum()
        total += np.log(s)
    return total


def naive_coid(batch, gamma, dp=0.2, dn=1.4):
    m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c = (np.asarray(a) for a in batch)
    corr = corr & k_e[:, None] & k_c[None]
    terms = [
        naive_paper(m_c, k_c, m_e, corr.T, k_e[None] & ~corr.T, gamma, dp, dn),
        naive_paper(m_e, k_e, m_c, corr, k_c[None] & ~corr, gamma, dp, dn),
        naive_paper(z_c[None], [k_c.any()], m_e, cov_e[None], (k_e & ~cov_e)[None], gamma, dp, dn),
        naive_paper(z_e[None], [k_e.any()], m_c, cov_c[None], (k_c & ~cov_c)[None], gamma, dp, dn),
    ]
    return 0.25 * sum(terms)


def naive_sun(anchors, amask, cands, pos, neg, gamma, m):
    a, c = np.asarray(anchors, np.float64), np.asarray(cands, np.float64)
    sim = a @ c.T
    total = 0.0
    for i in np.flatnonzero(np.asarray(amask)):
        sp, sn = sim[i][np.asarray(pos[i])], sim[i][np.asarray(neg[i])]
        if len(sp) and len(sn):
            ap, an = np.maximum(1 + m - sp, 0), np.maximum(sn + m, 0)
            lp = np.exp(-gamma * ap * (sp - 1 + m)).sum()
            ln = np.exp(gamma * an * (sn - m)).sum()
            total += np.log1p(lp * ln)
    return total


@pytest.mark.parametrize("jit", [False, True])
def test_paper_loss_matches_naive_formula(jit):
    batch = random_pair(0)
    f = loss_jit if jit else losses.coid_loss
    got = f(*batch, gamma=2.0)
    np.testing.assert_allclose(float(got), naive_coid(batch, 2.0), rtol=1e-5)


def test_paper_loss_finite_at_gamma_40_and_gradients_finite():
    batch = random_pair(1)
    # Antipodal negatives: gamma (delta_n - 2)^2 ~ 14, positives far: 40 * 1.8^2 = 130.
    m_ego, *rest = batch
    m_col = -m_ego
    batch = (m_ego, *rest[:2], m_col, *rest[3:])
    loss, grads = loss_grad(*batch)
    assert np.isfinite(float(loss)) and float(loss) > 50  # log of exp(130) stays finite
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_sun_loss_matches_naive_formula():
    batch = random_pair(2)
    m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c = batch
    g, mg = 8.0, 0.25
    got = loss_jit(*batch, kind="sun", gamma=g, margin=mg)
    corr_np = np.asarray(corr & k_e[:, None] & k_c[None])
    ke, kc = np.asarray(k_e), np.asarray(k_c)
    ce, cc = np.asarray(cov_e) & ke, np.asarray(cov_c) & kc
    want = 0.25 * (
        naive_sun(m_c, kc, m_e, corr_np.T, ke[None] & ~corr_np.T, g, mg)
        + naive_sun(m_e, ke, m_c, corr_np, kc[None] & ~corr_np, g, mg)
        + naive_sun(z_c[None], [True], m_e, ce[None], (ke & ~ce)[None], g, mg)
        + naive_sun(z_e[None], [True], m_c, cc[None], (kc & ~cc)[None], g, mg)
    )
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    _, grads = loss_grad(*batch, kind="sun")
    assert all(np.all(np.isfinite(np.asarray(x))) for x in grads)


@pytest.mark.parametrize("kind", ["paper", "sun"])
def test_loss_finite_with_no_positives_and_empty_graphs(kind):
    m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c = random_pair(3)
    none = jnp.zeros_like(corr)
    no_cov = jnp.zeros_like(cov_e)
    f = loss_grad
    loss, grads = f(m_e, k_e, z_e, m_c, k_c, z_c, none, no_cov, no_cov, kind=kind)
    assert np.isfinite(float(loss))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    if kind == "paper":  # negatives alone still give a loss (and a push apart)
        assert float(loss) > 0
    empty = jnp.zeros_like(k_e)
    zeros = jnp.zeros_like(m_e)
    loss, grads = f(zeros, empty, z_e * 0, zeros, empty, z_c * 0, corr, cov_e, cov_c, kind=kind)
    assert float(loss) == 0.0
    assert all(np.all(np.asarray(g) == 0) for g in grads)


def test_masked_nodes_do_not_count():
    batch = list(random_pair(4))
    ref = loss_jit(*batch)
    k_e, k_c = np.asarray(batch[1]), np.asarray(batch[4])
    noise = jnp.asarray(np.random.default_rng(5).standard_normal((O, D)), jnp.float32) * 100
    batch[0] = jnp.where(k_e[:, None], batch[0], noise)
    batch[3] = jnp.where(k_c[:, None], batch[3], -noise)
    np.testing.assert_allclose(float(loss_jit(*batch)), float(ref), rtol=1e-6)


def test_aligned_embeddings_score_lower_and_match_perfectly():
    m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c = random_pair(6)
    # Build a "perfect" collaborator: its node j copies the corresponding ego node.
    eye = jnp.eye(D)
    m_e = eye[:O]
    m_c = jnp.where(jnp.any(corr, 0)[:, None], corr.T.astype(jnp.float32) @ m_e, eye[O : O + 1])
    rnd = random_pair(7)
    good = loss_jit(m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c)
    bad = loss_jit(*rnd)
    assert float(good) < float(bad)
    hits, count = losses.node_match_accuracy(m_e, k_e, m_c, k_c, corr)
    assert float(count) == 4 - 0 and float(hits) == float(count)  # collab 0..3 all valid
    hits, count = losses.node_match_accuracy(m_e, k_e, m_c[::-1], k_c, corr)
    assert float(hits) < float(count)


def test_node_match_accuracy_ignores_masked_ego_nodes():
    corr = jnp.zeros((3, 2), bool).at[0, 0].set(True)
    m_e = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    m_c = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    mask_e = jnp.array([True, True, True])
    hits, count = losses.node_match_accuracy(m_e, mask_e, m_c, jnp.ones(2, bool), corr)
    assert (float(hits), float(count)) == (1.0, 1.0)
    # Masked ego node 0 can neither be predicted nor be a correspondence.
    hits, count = losses.node_match_accuracy(
        m_e.at[0].set([5.0, 0.0]), mask_e.at[0].set(False), m_c, jnp.ones(2, bool), corr
    )
    assert (float(hits), float(count)) == (0.0, 0.0)


def test_unknown_kind_raises():
    with pytest.raises(ValueError, match="allowed: paper, sun"):
        losses.coid_loss(*random_pair(8), kind="triplet")
    with pytest.raises(ValueError, match="allowed: paper, sun, contrastive, paper_covis"):
        losses.pair_loss("triplet", *random_pair(8))


# ------------------------------------------------------------------ contrastive form

contrastive_jit = jax.jit(
    losses.contrastive_loss, static_argnames=("temperature", "covis_weight", "spread_weight")
)


def naive_contrastive(batch, t=0.1, w=1.0, spread=0.0):
    """The contrastive loss written out per anchor, in float64 NumPy."""
    m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c = (np.asarray(a, np.float64) for a in batch)
    k_e, k_c, corr = k_e.astype(bool), k_c.astype(bool), corr.astype(bool)
    cov_e, cov_c = cov_e.astype(bool) & k_e, cov_c.astype(bool) & k_c
    corr = corr & k_e[:, None] & k_c[None]
    sim = m_e @ m_c.T / t
    node_terms = []
    for s, c, own, other in ((sim, corr, k_e, k_c), (sim.T, corr.T, k_c, k_e)):
        for a in np.flatnonzero(own):
            if not c[a].any():
                continue
            lse_all = np.log(np.exp(s[a][other]).sum())
            lse_pos = np.log(np.exp(s[a][c[a]]).sum())
            node_terms.append(lse_all - lse_pos)
    bce = []
    for m, k, z, cov in ((m_e, k_e, z_c, cov_e), (m_c, k_c, z_e, cov_c)):
        for i in np.flatnonzero(k):
            p = 1.0 / (1.0 + np.exp(-(m[i] @ z) / t))
            bce.append(-np.log(p) if cov[i] else -np.log(1.0 - p))
    cos = m_e @ m_c.T
    squares = [
        cos[i, j] ** 2 for i in np.flatnonzero(k_e) for j in np.flatnonzero(k_c) if not corr[i, j]
    ]
    decorrelation = np.sum(squares) / (k_e.sum() + k_c.sum())
    return np.mean(node_terms) + w * np.mean(bce) + spread * decorrelation


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contrastive_loss_matches_dense_numpy(seed):
    batch = random_pair(seed)
    for t, w, spread in ((0.1, 1.0, 0.0), (0.5, 0.3, 0.0), (0.2, 1.0, 2.5)):
        got = float(contrastive_jit(*batch, temperature=t, covis_weight=w, spread_weight=spread))
        np.testing.assert_allclose(got, naive_contrastive(batch, t, w, spread), rtol=2e-5)
    assert float(losses.pair_loss("contrastive", *batch, temperature=0.1)) == pytest.approx(
        float(contrastive_jit(*batch)), rel=1e-6
    )


def test_contrastive_loss_ignores_padding_and_is_zero_when_empty():
    batch = list(random_pair(3))
    base = float(contrastive_jit(*batch))
    # garbage in the masked slots (ego slot O-1, collaborator slots O-2, O-1) changes nothing
    m_e, m_c = np.array(batch[0]), np.array(batch[3])
    m_e[-1], m_c[-2:] = 7.0, -3.0
    batch[0], batch[3] = jnp.asarray(m_e), jnp.asarray(m_c)
    assert float(contrastive_jit(*batch)) == pytest.approx(base, rel=1e-6)
    empty = list(batch)
    empty[1], empty[4] = jnp.zeros(O, bool), jnp.zeros(O, bool)
    val, grads = jax.value_and_grad(losses.contrastive_loss, argnums=(0, 3))(*empty)
    assert float(val) == 0.0
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_spread_term_is_zero_for_orthogonal_non_matches_and_ignores_matches():
    eye = jnp.eye(4)
    mask = jnp.array([True, True, True, False])
    corr = jnp.eye(4, dtype=bool)
    # matches coincide, every other pair is orthogonal: nothing to decorrelate
    assert float(losses.spread_term(eye @ eye.T, ~corr, mask, mask)) == 0.0
    # one non-match pair at cosine 0.6 (valid), one in a padded slot (ignored)
    sim = (eye @ eye.T).at[1, 2].set(0.6).at[3, 1].set(0.9)
    negative = ~corr & mask[:, None] & mask[None, :]
    assert float(losses.spread_term(sim, negative, mask, mask)) == pytest.approx(0.36 / 6)


def test_contrastive_loss_prefers_aligned_embeddings():
    batch = list(random_pair(4))
    aligned = np.array(batch[3])
    aligned[3 - np.arange(4)] = np.asarray(batch[0])[np.arange(4)]  # matches coincide
    better = list(batch)
    better[3] = jnp.asarray(aligned)
    assert float(contrastive_jit(*better)) < float(contrastive_jit(*batch)) - 0.5


def test_contrastive_gradient_matches_central_differences(x64):
    batch = [jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a for a in random_pair(5)]

    def f(m_e, z_e, m_c, z_c):
        return losses.contrastive_loss(
            m_e,
            batch[1],
            z_e,
            m_c,
            batch[4],
            z_c,
            *batch[6:],
            temperature=0.3,
            covis_weight=0.7,
            spread_weight=1.5,
        )

    from jax.test_util import check_grads

    check_grads(f, (batch[0], batch[2], batch[3], batch[5]), order=1, modes=["rev"], eps=1e-6)


# ---------------------------------------------------- model + loss, finite differences


@pytest.fixture
def x64():
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)


def _graph(seed, t, o, f):
    """Random float64 graph with garbage (large random) features and positions on padding."""
    rng = np.random.default_rng(seed)
    mask = rng.random((t, o)) < 0.7
    mask[-1, :-1], mask[-1, -1] = True, False
    obj = np.where(mask, rng.permutation(o)[None], -1).astype(np.int32)
    big = 1e3 * rng.standard_normal((t, o, f + 3))
    feat = np.where(mask[..., None], rng.standard_normal((t, o, f)), big[..., :f])
    pos = np.where(mask[..., None], 3 * rng.standard_normal((t, o, 3)), big[..., f:])
    return STGraph(*(jnp.asarray(a) for a in (feat, pos, mask, obj)))


def test_loss_gradient_matches_central_differences(x64):
    """Paper loss only: Sun's form stops the gradient through its weights a_p, a_n,
    so its gradient is by design not the derivative of its value."""
    kind = "paper"
    cfg = ModelConfig(in_proj=8, width=8, heads=2, layers=2, pool_ratio=0.5)
    t, o, f = 3, 4, 5
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(lambda k: model.init(k, cfg, f), jax.random.key(0))  # structure
    params = jax.tree.map(lambda s: jnp.asarray(0.5 * rng.standard_normal(s.shape)), shapes)
    ego, col = (_graph(i, t, o, f) for i in (1, 2))
    pair = Pair(ego, col)
    corr = correspondence(pair)
    cov_e, cov_c = covisible(pair)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), ego, col)

    def loss_fn(p):
        # Both graphs through one vmapped embed: traced (and compiled) once, not twice.
        m, z, _ = jax.vmap(model.embed, in_axes=(None, 0, None))(p, both, cfg)
        return losses.coid_loss(
            m[0, -1], ego.mask[-1], z[0], m[1, -1], col.mask[-1], z[1],
            corr, cov_e, cov_c, kind=kind, gamma=4.0,
        )  # fmt: skip

    # One compiled function for the gradient and every finite-difference evaluation.
    value_and_grad = jax.jit(jax.value_and_grad(loss_fn))
    loss, grads = value_and_grad(params)
    assert loss.dtype == jnp.float64 and np.isfinite(float(loss))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["layers"][0]["temp"]["w_e"]).sum()) > 0  # edge attr reached
    paths = [
        ("proj", "w"),
        ("layers", 0, "spat", "W_q", "w"),
        ("layers", 0, "temp", "w_e"),
        ("layers", 1, "sem", "q"),
        ("pool", "spat", "le_1", "w"),
        ("pool", "temp", "att_x"),
    ]
    rng = np.random.default_rng(0)
    eps = 1e-6
    for path in paths:
        leaf = params
        g = grads
        for k in path:
            leaf, g = leaf[k], g[k]
        direction = rng.standard_normal(leaf.shape)
        direction /= np.linalg.norm(direction)

        def shifted(s, path=path, direction=direction):
            def set_in(tree, keys):
                if len(keys) == 1:
                    out = type(tree)(tree) if isinstance(tree, dict) else list(tree)
                    out[keys[0]] = tree[keys[0]] + s * direction
                    return out
                out = dict(tree) if isinstance(tree, dict) else list(tree)
                out[keys[0]] = set_in(tree[keys[0]], keys[1:])
                return out

            return float(value_and_grad(set_in(params, list(path)))[0])

        fd = (shifted(eps) - shifted(-eps)) / (2 * eps)
        an = float(np.sum(np.asarray(g) * direction))
        np.testing.assert_allclose(an, fd, rtol=1e-5, atol=1e-8, err_msg=str(path))


# ------------------------------------------------- paper node term + covisibility


def naive_paper_covis(batch, gamma, t=0.1, w=1.0, dp=0.2, dn=1.4):
    """Eq. 14's node-node terms over the valid anchors of both sides (mean), plus the
    logistic covisibility term written out, in float64 NumPy."""
    m_e, k_e, z_e, m_c, k_c, z_c, corr, cov_e, cov_c = (np.asarray(a) for a in batch)
    corr = corr & k_e[:, None] & k_c[None]
    node = naive_paper(m_c, k_c, m_e, corr.T, k_e[None] & ~corr.T, gamma, dp, dn)
    node += naive_paper(m_e, k_e, m_c, corr, k_c[None] & ~corr, gamma, dp, dn)
    bce = []
    for m, k, z, cov in ((m_e, k_e, z_c, cov_e & k_e), (m_c, k_c, z_e, cov_c & k_c)):
        for i in np.flatnonzero(k):
            p = 1.0 / (1.0 + np.exp(-(np.float64(m[i]) @ np.float64(z)) / t))
            bce.append(-np.log(p) if cov[i] else -np.log(1.0 - p))
    return node / (k_e.sum() + k_c.sum()) + w * np.mean(bce)


@pytest.mark.parametrize("seed", [0, 1])
def test_paper_covis_matches_dense_numpy(seed):
    batch = random_pair(seed)
    for gamma, t, w in ((4.0, 0.1, 1.0), (40.0, 0.5, 0.3)):
        got = losses.pair_loss("paper_covis", *batch, gamma=gamma, temperature=t, covis_weight=w)
        np.testing.assert_allclose(float(got), naive_paper_covis(batch, gamma, t, w), rtol=2e-5)


def test_paper_covis_ignores_padding_is_zero_when_empty_and_has_true_gradients(x64):
    batch = list(random_pair(3))
    base = float(losses.paper_covis_loss(*batch))
    m_e, m_c = np.array(batch[0]), np.array(batch[3])
    m_e[-1], m_c[-2:] = 7.0, -3.0  # garbage in the masked slots
    padded = [jnp.asarray(m_e), *batch[1:3], jnp.asarray(m_c), *batch[4:]]
    assert float(losses.paper_covis_loss(*padded)) == pytest.approx(base, rel=1e-6)
    empty = list(batch)
    empty[1], empty[4] = jnp.zeros(O, bool), jnp.zeros(O, bool)
    val, grads = jax.value_and_grad(losses.paper_covis_loss, argnums=(0, 3))(*empty)
    assert float(val) == 0.0 and all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    b64 = [jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a for a in random_pair(5)]

    def f(m_e, z_e, m_c, z_c):
        return losses.paper_covis_loss(
            m_e, b64[1], z_e, m_c, b64[4], z_c, *b64[6:], gamma=4.0, temperature=0.3
        )

    from jax.test_util import check_grads

    check_grads(f, (b64[0], b64[2], b64[3], b64[5]), order=1, modes=["rev"], eps=1e-6)
