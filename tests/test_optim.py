"""Our optimizer against the published rule, jax.example_libraries, and its own past.

`_old_adam` is the update rule as it was before the optimizer became composable
transforms (acoid_jax/optim.py at c8ed897), frozen here: `optim.adam` must reproduce it
bit for bit, because every run made so far was made with it.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.example_libraries import optimizers as ref_opt

from acoid_jax import checkpoint, optim


def params_tree():
    return {"a": jnp.array([1.0, -2.0, 3.0]), "b": {"c": jnp.array([[0.5, 0.25]])}}


def test_matches_example_libraries_adam_over_100_steps():
    rng = np.random.default_rng(0)
    params = params_tree()
    grads_seq = [
        jax.tree_util.tree_map(lambda p: jnp.asarray(rng.normal(size=p.shape), jnp.float32), params)
        for _ in range(100)
    ]
    opt = optim.adam(1e-2)
    state = opt.init(params)
    p = params
    r_init, r_update, r_get = ref_opt.adam(1e-2)
    r_state = r_init(params)
    step = jax.jit(opt.update)
    for i, g in enumerate(grads_seq):
        u, state = step(g, state, p)
        p = optim.apply_updates(p, u)
        r_state = r_update(i, g, r_state)
    for x, y in zip(
        jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(r_get(r_state)), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert int(state.count) == 100


def test_first_step_moves_by_lr_sign_g():
    params = params_tree()
    grads = {"a": jnp.array([0.3, -5.0, 1e-3]), "b": {"c": jnp.array([[-2.0, 7.0]])}}
    opt = optim.adam(0.1)
    u, _ = opt.update(grads, opt.init(params), params)
    for ui, gi in zip(jax.tree_util.tree_leaves(u), jax.tree_util.tree_leaves(grads), strict=True):
        np.testing.assert_allclose(ui, -0.1 * np.sign(gi), rtol=1e-4)


def test_weight_decay_is_decoupled():
    params = {"w": jnp.array([2.0])}
    opt = optim.adamw(0.1, weight_decay=0.5)
    u, _ = opt.update({"w": jnp.array([1.0])}, opt.init(params), params)
    np.testing.assert_allclose(u["w"], [-0.1 - 0.1 * 0.5 * 2.0], rtol=1e-5)


def test_clipping_bounds_global_norm():
    g = {"a": jnp.array([3.0, 4.0]), "b": jnp.array([12.0])}
    assert float(optim.global_norm(g)) == pytest.approx(13.0)
    clipped = optim.clip_tree_by_global_norm(g, 1.0)
    assert float(optim.global_norm(clipped)) == pytest.approx(1.0, rel=1e-5)
    same = optim.clip_tree_by_global_norm(g, 100.0)
    np.testing.assert_allclose(same["a"], g["a"])
    tx = optim.clip_by_global_norm(1.0)
    out, state = tx.update(g, tx.init(g))
    assert state == optim.EmptyState()
    for x, y in zip(
        jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(clipped), strict=True
    ):
        np.testing.assert_array_equal(x, y)


def test_clip_inside_adam_changes_moments():
    params = {"w": jnp.zeros(2)}
    opt = optim.adam(0.1, clip_norm=1.0)
    _, state = opt.update({"w": jnp.array([30.0, 40.0])}, opt.init(params), params)
    np.testing.assert_allclose(state.mu["w"], 0.1 * np.array([0.6, 0.8]), rtol=1e-5)


def test_schedules():
    s = optim.warmup_cosine(1.0, warmup_steps=10, total_steps=110, final=0.1)
    np.testing.assert_allclose([float(s(0)), float(s(5)), float(s(10))], [0.0, 0.5, 1.0])
    np.testing.assert_allclose(float(s(60)), 0.1 + 0.45, rtol=1e-5)
    np.testing.assert_allclose([float(s(110)), float(s(500))], [0.1, 0.1], rtol=1e-5)
    assert float(optim.constant(3e-4)(1234)) == pytest.approx(3e-4)
    with pytest.raises(ValueError):
        optim.warmup_cosine(1.0, 10, 5)


def test_minimises_rosenbrock():
    def rosen(p):
        x, y = p["xy"][0], p["xy"][1]
        return (1 - x) ** 2 + 100 * (y - x * x) ** 2

    opt = optim.adam(optim.warmup_cosine(0.1, 100, 5000, final=1e-6))
    params = {"xy": jnp.array([-1.2, 1.0])}

    def body(carry, _):
        p, s = carry
        g = jax.grad(rosen)(p)
        u, s = opt.update(g, s, p)
        return (optim.apply_updates(p, u), s), None

    (params, _), _ = jax.jit(lambda c: jax.lax.scan(body, c, None, length=5000))(
        (params, opt.init(params))
    )
    np.testing.assert_allclose(params["xy"], [1.0, 1.0], atol=1e-3)
    assert float(rosen(params)) < 1e-9


def test_state_is_a_pytree_that_jits():
    params = params_tree()
    opt = optim.adam(1e-3)
    state = opt.init(params)
    leaves = jax.tree_util.tree_leaves(state)
    assert len(leaves) == 1 + 2 * len(jax.tree_util.tree_leaves(params))
    traces = []

    @jax.jit
    def step(p, s, g):
        traces.append(1)
        u, s = opt.update(g, s, p)
        return optim.apply_updates(p, u), s

    for _ in range(3):
        params, state = step(params, state, params)
    assert len(traces) == 1


# ----------------------------------------------------------------------------------
# The old rule, frozen (acoid_jax/optim.py before the transforms), and the new one
# against it.


class _OldState(NamedTuple):
    count: jax.Array
    mu: dict
    nu: dict


def _old_adam(lr, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.0, clip_norm=None):
    schedule = lr if callable(lr) else (lambda step: jnp.asarray(lr, jnp.float32))

    def init(params):
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return _OldState(jnp.zeros((), jnp.int32), zeros, zeros)

    def update(grads, state, params):
        if clip_norm is not None:
            norm = jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(grads)))
            scale = jnp.minimum(1.0, clip_norm / jnp.maximum(norm, 1e-12))
            grads = jax.tree_util.tree_map(lambda x: x * scale.astype(x.dtype), grads)
        count = state.count + 1
        mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, grads)
        nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * g * g, state.nu, grads)
        t = count.astype(jnp.float32)
        mu_scale = 1.0 / (1.0 - b1**t)
        nu_scale = 1.0 / (1.0 - b2**t)
        rate = schedule(state.count)

        def step(m, v, p):
            u = -rate * (m * mu_scale) / (jnp.sqrt(v * nu_scale) + eps)
            if weight_decay:
                u = u - rate * weight_decay * p
            return u.astype(p.dtype)

        return jax.tree_util.tree_map(step, mu, nu, params), _OldState(count, mu, nu)

    return init, update


def _layer_tree(seed=0):
    """A small model-shaped tree: weight matrices, biases, a vector weight, a scalar."""
    rng = np.random.default_rng(seed)

    def arr(*shape):
        return jnp.asarray(rng.normal(size=shape), jnp.float32)

    return {
        "lin": {"w": arr(6, 4), "b": arr(4)},
        "att": {"q": arr(4), "b": arr()},
        "out": {"w": arr(4, 1)},
    }


def _grads_seq(params, n, seed=1, scale=3.0):
    rng = np.random.default_rng(seed)
    return [
        jax.tree_util.tree_map(
            lambda p: jnp.asarray(scale * rng.normal(size=p.shape), jnp.float32), params
        )
        for _ in range(n)
    ]


def _run(update, state, params, grads_seq, apply=optim.apply_updates):
    ups = []
    for g in grads_seq:
        u, state = update(g, state, params)
        params = apply(params, u)
        ups.append(u)
    return params, state, ups


def _assert_trees_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("jit", [False, True])
def test_adam_is_bitwise_the_old_rule_with_decay_clip_and_schedule(jit):
    params = _layer_tree()
    # Clip 1.0 against gradients of norm ~20, so every step is clipped; lr large enough
    # that the params move by more than their ulp (else p + u would hide differences).
    grads_seq = _grads_seq(params, 20)
    sched = optim.warmup_cosine(0.05, 5, 20, final=0.005)
    new = optim.adam(sched, weight_decay=0.1, clip_norm=1.0)
    old_init, old_update = _old_adam(sched, weight_decay=0.1, clip_norm=1.0)
    wrap = jax.jit if jit else (lambda f: f)
    p_new, s_new, u_new = _run(wrap(new.update), new.init(params), params, grads_seq)
    p_old, s_old, u_old = _run(wrap(old_update), old_init(params), params, grads_seq)
    _assert_trees_equal(u_new, u_old)  # every update, not only the sum of them
    _assert_trees_equal(p_new, p_old)
    _assert_trees_equal(tuple(s_new), tuple(s_old))
    assert int(s_new.count) == 20
    moved = jax.tree_util.tree_map(lambda a, b: bool(jnp.any(a != b)), p_new, params)
    assert all(jax.tree_util.tree_leaves(moved))


def test_adam_equals_its_chain_up_to_rounding_and_only_rounding():
    params = _layer_tree()
    grads_seq = _grads_seq(params, 20)
    sched = optim.warmup_cosine(0.05, 5, 20, final=0.005)
    adam = optim.adam(sched, weight_decay=0.1, clip_norm=1.0)
    tx = optim.chain(
        optim.clip_by_global_norm(1.0),
        optim.scale_by_adam(),
        optim.add_decayed_weights(0.1, mask=None),  # adam's default: decay every leaf
        optim.scale_by_learning_rate(sched),
    )
    _, _, u_adam = _run(jax.jit(adam.update), adam.init(params), params, grads_seq)
    _, s_tx, u_tx = _run(jax.jit(tx.update), tx.init(params), params, grads_seq)
    for a, b in zip(
        jax.tree_util.tree_leaves(u_adam), jax.tree_util.tree_leaves(u_tx), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-9)
    # The same rule, rounded in another order: why `adam` is not literally the chain.
    assert any(
        bool(jnp.any(a != b))
        for a, b in zip(
            jax.tree_util.tree_leaves(u_adam), jax.tree_util.tree_leaves(u_tx), strict=True
        )
    )
    assert [type(s).__name__ for s in s_tx] == [
        "EmptyState",
        "AdamState",
        "EmptyState",
        "ScheduleState",
    ]
    assert int(s_tx[1].count) == int(s_tx[3].count) == 20


def test_chain_order_matters():
    params = {"w": jnp.array([[2.0]])}
    grads = {"w": jnp.array([[1.0]])}
    lr, wd = 0.1, 0.5

    def first(*transforms):
        tx = optim.chain(*transforms)
        return float(tx.update(grads, tx.init(params), params)[0]["w"][0, 0])

    # Decoupled (AdamW): Adam's first step is ~sign(g) = 1, then + wd * p = 1: -lr * 2.
    decoupled = first(
        optim.scale_by_adam(), optim.add_decayed_weights(wd), optim.scale_by_learning_rate(lr)
    )
    # L2: the decay goes through the moments, g + wd * p = 2, whose first step is ~1.
    l2 = first(
        optim.add_decayed_weights(wd), optim.scale_by_adam(), optim.scale_by_learning_rate(lr)
    )
    assert decoupled == pytest.approx(-lr * 2.0, rel=1e-5)  # f32 bias correction
    assert l2 == pytest.approx(-lr * 1.0, rel=1e-5)

    # Clip before Adam is undone by Adam's normalisation; clip after it bounds the step.
    g4 = {"w": jnp.full((4,), 30.0)}
    p4 = {"w": jnp.zeros(4)}

    def step4(*transforms):
        tx = optim.chain(*transforms)
        return tx.update(g4, tx.init(p4), p4)[0]["w"]

    before = step4(optim.clip_by_global_norm(1.0), optim.scale_by_adam())
    after = step4(optim.scale_by_adam(), optim.clip_by_global_norm(1.0))
    np.testing.assert_allclose(before, np.ones(4), rtol=1e-5)
    np.testing.assert_allclose(after, np.full(4, 0.5), rtol=1e-5)


def test_masked_weight_decay_leaves_masked_leaves_untouched():
    params = _layer_tree()
    ups = _grads_seq(params, 1)[0]
    tx = optim.add_decayed_weights(0.3)  # default mask: weight matrices only
    out, _ = tx.update(ups, tx.init(params), params)
    for path, u in jax.tree_util.tree_flatten_with_path(out)[0]:
        name = jax.tree_util.keystr(path)
        up = _get(ups, path)
        if name.endswith("['w']"):
            np.testing.assert_array_equal(u, up + 0.3 * _get(params, path))
        else:  # biases, the vector weight, the scalar: the very same array back
            assert u is up, name

    # An explicit tree and None (every leaf).
    mask = {"lin": {"w": False, "b": True}, "att": {"q": False, "b": False}, "out": {"w": False}}
    out, _ = optim.add_decayed_weights(0.3, mask=mask).update(ups, None, params)
    np.testing.assert_array_equal(out["lin"]["b"], ups["lin"]["b"] + 0.3 * params["lin"]["b"])
    assert out["lin"]["w"] is ups["lin"]["w"]
    out, _ = optim.add_decayed_weights(0.3, mask=None).update(ups, None, params)
    np.testing.assert_array_equal(out["att"]["b"], ups["att"]["b"] + 0.3 * params["att"]["b"])

    # Through adam: masked leaves get exactly the update adam gives without decay.
    grads_seq = _grads_seq(params, 5)
    plain = optim.adam(0.05, clip_norm=1.0)
    masked = optim.adam(0.05, weight_decay=0.1, clip_norm=1.0, decay_mask=optim.weight_matrices)
    full = optim.adam(0.05, weight_decay=0.1, clip_norm=1.0)
    _, _, u_plain = _run(plain.update, plain.init(params), params, grads_seq)
    _, _, u_mask = _run(masked.update, masked.init(params), params, grads_seq)
    _, _, u_full = _run(full.update, full.init(params), params, grads_seq)
    # Same params at every step (the updates are not applied), so the decay-free leaves
    # match bitwise and the matrices differ by exactly the decay term.
    for a, b, c in zip(u_plain, u_mask, u_full, strict=True):
        _assert_trees_equal([a["lin"]["b"], a["att"]], [b["lin"]["b"], b["att"]])
        np.testing.assert_array_equal(b["lin"]["w"], c["lin"]["w"])
        assert bool(jnp.all(b["lin"]["w"] != a["lin"]["w"]))

    with pytest.raises(TypeError, match="Python bools"):
        optim.add_decayed_weights(0.3, mask=jax.tree_util.tree_map(lambda p: p > 0, params)).update(
            ups, None, params
        )


def _get(tree, path):
    for k in path:
        tree = tree[k.key]
    return tree


def test_transforms_jit_once_and_match_eager():
    params = _layer_tree()
    grads_seq = _grads_seq(params, 4)
    tx = optim.chain(
        optim.clip_by_global_norm(1.0),
        optim.scale_by_adam(),
        optim.add_decayed_weights(1e-2),
        optim.scale_by_learning_rate(optim.warmup_cosine(1e-2, 2, 10)),
    )
    state = tx.init(params)
    leaves = jax.tree_util.tree_leaves(state)
    assert all(isinstance(x, jax.Array) for x in leaves)
    assert len(leaves) == 2 + 2 * len(jax.tree_util.tree_leaves(params))  # 2 counters
    shapes = jax.eval_shape(tx.update, grads_seq[0], state, params)
    assert jax.tree_util.tree_structure(shapes[1]) == jax.tree_util.tree_structure(state)
    traces = []

    @jax.jit
    def step(p, s, g):
        traces.append(1)
        u, s = tx.update(g, s, p)
        return optim.apply_updates(p, u), s

    p_jit, s_jit = params, state
    for g in grads_seq:
        p_jit, s_jit = step(p_jit, s_jit, g)
    assert len(traces) == 1
    p_eager, s_eager, _ = _run(tx.update, state, params, grads_seq)
    for a, b in zip(
        jax.tree_util.tree_leaves(p_jit), jax.tree_util.tree_leaves(p_eager), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_scale_by_schedule_reads_the_count_before_each_update():
    sched = optim.warmup_cosine(1.0, warmup_steps=4, total_steps=12, final=0.25)
    ones = {"x": jnp.ones(())}
    for tx, sign in (
        (optim.scale_by_schedule(sched), 1.0),
        (optim.scale_by_learning_rate(sched), -1.0),
    ):
        state = tx.init(ones)
        got = []
        for _ in range(14):
            u, state = tx.update(ones, state)
            got.append(float(u["x"]))
        want = [sign * float(sched(i)) for i in range(14)]
        np.testing.assert_array_equal(got, want)
        assert got[:5] == pytest.approx([0.0, 0.25 * sign, 0.5 * sign, 0.75 * sign, sign])
        assert got[-1] == pytest.approx(0.25 * sign)
        assert int(state.count) == 14
    u, _ = optim.scale_by_learning_rate(3e-4).update(ones, optim.ScheduleState(jnp.int32(7)))
    assert float(u["x"]) == pytest.approx(-3e-4)
    bf = {"x": jnp.ones((), jnp.bfloat16)}
    tx = optim.scale_by_learning_rate(0.5)
    assert tx.update(bf, tx.init(bf))[0]["x"].dtype == jnp.bfloat16


def test_old_checkpoints_restore_into_the_new_state_and_resume_bitwise(tmp_path):
    params = _layer_tree()
    grads_seq = _grads_seq(params, 10)
    old_init, old_update = _old_adam(1e-2, weight_decay=0.1, clip_norm=1.0)
    p_old, s_old, _ = _run(old_update, old_init(params), params, grads_seq[:5])
    path = checkpoint.save(
        tmp_path / "old.npz",
        {"params": p_old, "opt_state": s_old},
        {"step": 5, "config": {}},
    )
    new = optim.adam(1e-2, weight_decay=0.1, clip_norm=1.0)
    trees, _ = checkpoint.restore(path, {"params": params, "opt_state": new.init(params)})
    assert isinstance(trees["opt_state"], optim.AdamState)
    p_new, s_new, _ = _run(new.update, trees["opt_state"], trees["params"], grads_seq[5:])
    p_ref, s_ref, _ = _run(old_update, s_old, p_old, grads_seq[5:])
    _assert_trees_equal(p_new, p_ref)
    _assert_trees_equal(tuple(s_new), tuple(s_ref))
