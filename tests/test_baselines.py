"""Baselines (GCN-GM, DGMC, BDGM): masking, permutation, learning, compile-once, DGMC L=0."""

from __future__ import annotations

import dataclasses
import json
import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import data
from acoid_jax.baselines import BASELINES, bdgm, common, dgmc, fit, gcn_gm
from acoid_jax.graph import Pair, STGraph

T, O, F_SIG, F_NUIS = 2, 6, 8, 4
_PSI1 = gcn_gm.Config(width=8, layers=2, kernel_size=3, radius=60.0, dropout=0.0)
CFGS = {
    "gcn_gm": _PSI1,
    "dgmc": dgmc.Config(
        psi1=_PSI1, rnd_dim=4, psi2_layers=1, train_steps=1, test_steps=2, both_directions=False
    ),
    "bdgm": bdgm.Config(width=8, kernel_size=3, dropout=0.2, mc_samples=3, reject_threshold=0.95),
}
NAMES = list(BASELINES)


def _pairs(n: int, seed: int, nuisance: int = F_NUIS, slots: int = O) -> data.PairData:
    return data.synthetic_pairs(
        n, window=T, slots=slots, feat_dim=F_SIG, seed=seed, nuisance=nuisance
    )


def _one(d: data.PairData, i: int) -> Pair:
    return Pair(
        STGraph(*(np.asarray(a[i]) for a in d.ego)),
        STGraph(*(np.asarray(a[i]) for a in d.collab)),
    )


@pytest.fixture(scope="module")
def sample():
    d = _pairs(3, seed=5)
    return [_one(d, i) for i in range(d.size)]


def _init(mod, cfg, seed: int):
    """Params, init jitted (eagerly every small random op would compile on its own)."""
    return jax.jit(mod.init, static_argnums=(1, 2))(jax.random.key(seed), cfg, F_SIG + F_NUIS)


def _received(pair: Pair, seed: int) -> np.ndarray:
    """A random subset of the collaborator's valid current nodes (at least one)."""
    mask = np.asarray(pair.collab.mask[-1])
    rng = np.random.default_rng(seed)
    rec = mask & (rng.random(mask.shape) < 0.6)
    rec[np.flatnonzero(mask)[0]] = True
    return rec


def _noise(seed: int, cfg, steps: int | None = None, o: int = O):
    steps = cfg.test_steps if steps is None else steps
    return np.random.default_rng(seed).normal(size=(steps, o, cfg.rnd_dim)).astype(np.float32)


def _probs_fn(name: str):
    """probs with every random draw explicit, so slots can be permuted/padded with it."""
    mod, cfg = BASELINES[name], CFGS[name]
    if name == "dgmc":
        return lambda params, pair, rec, noise: mod.probs_given_noise(params, pair, rec, cfg, noise)
    return lambda params, pair, rec, noise: mod.probs(params, pair, rec, cfg, key=jax.random.key(3))


def _garbage(g: STGraph, rng) -> STGraph:
    """Random values in every invalid cell (feat, pos); valid cells untouched."""
    m = np.asarray(g.mask)
    feat = np.where(m[..., None], g.feat, rng.normal(scale=50.0, size=g.feat.shape))
    pos = np.where(m[..., None], g.pos, rng.normal(scale=50.0, size=g.pos.shape))
    return g._replace(feat=feat.astype(np.float32), pos=pos.astype(np.float32))


def _pad(g: STGraph, extra: int, rng) -> STGraph:
    t, o, f = g.feat.shape
    feat = np.concatenate([g.feat, rng.normal(scale=50.0, size=(t, extra, f))], 1)
    pos = np.concatenate([g.pos, rng.normal(scale=50.0, size=(t, extra, 3))], 1)
    mask = np.concatenate([g.mask, np.zeros((t, extra), bool)], 1)
    obj = np.concatenate([g.obj, np.full((t, extra), -1, np.int32)], 1)
    return STGraph(feat.astype(np.float32), pos.astype(np.float32), mask, obj)


def _permute(g: STGraph, perm: np.ndarray) -> STGraph:
    return STGraph(*(a[:, perm] for a in g))


# ----------------------------------------------------------------------------------
# Building blocks.


_geometry = jax.jit(common.geometry, static_argnames=("pseudo", "radius", "kernel_size"))


@pytest.mark.parametrize("pseudo", common.PSEUDO)
def test_basis_is_partition_of_unity_on_edges(pseudo):
    rng = np.random.default_rng(0)
    pos = rng.uniform(-40, 40, (7, 2)).astype(np.float32)
    mask = np.array([1, 1, 1, 0, 1, 1, 1], bool)
    geom = _geometry(pos, mask, pseudo=pseudo, radius=50.0, kernel_size=5)
    d = np.linalg.norm(np.asarray(pos)[None] - np.asarray(pos)[:, None], axis=-1)
    m = np.asarray(mask)
    edge = m[:, None] & m[None] & ~np.eye(7, dtype=bool) & (d <= 50.0)
    total = np.asarray(geom.basis).sum(-1)
    np.testing.assert_allclose(total[edge], 1.0, atol=1e-5)
    assert np.all(total[~edge] == 0)
    assert geom.basis.shape[-1] == common.n_basis(pseudo, 5)
    np.testing.assert_allclose(np.asarray(geom.inv_deg) * edge.sum(1), edge.sum(1) > 0)


def _reference_basis(u: np.ndarray, k: int, closed: np.ndarray) -> np.ndarray:
    """PyG / torch_spline_conv degree-1 basis: knot index floor(v), weights 1-frac, frac."""
    dim = u.shape[0]
    out = np.zeros(k**dim)
    for corner in range(2**dim):
        w, idx = 1.0, 0
        for d in reversed(range(dim)):
            v = u[d] * (k - (0 if closed[d] else 1))
            lo, frac = math.floor(v), v - math.floor(v)
            bit = (corner >> d) & 1
            i = lo + bit
            i = i % k if closed[d] else min(i, k - 1)
            w *= frac if bit else 1 - frac
            idx = idx * k + i
        out[idx] += w
    return out


def test_spline_conv_matches_pointwise_reference():
    rng = np.random.default_rng(1)
    n, c_in, c_out, k, radius = 5, 3, 4, 5, 30.0
    pos = rng.uniform(-20, 20, (n, 2)).astype(np.float32)
    x = rng.normal(size=(n, c_in)).astype(np.float32)
    mask = np.array([1, 1, 0, 1, 1], bool)
    params = {
        "w": jnp.asarray(rng.normal(size=(k * k, c_in, c_out)), jnp.float32),
        "root": jnp.asarray(rng.normal(size=(c_in, c_out)), jnp.float32),
        "b": jnp.asarray(rng.normal(size=c_out), jnp.float32),
    }
    for pseudo in ("cartesian", "polar"):
        geom = _geometry(pos, mask, pseudo=pseudo, radius=radius, kernel_size=k)
        got = np.asarray(jax.jit(common.spline_conv)(params, x, geom))
        w, root, b = (np.asarray(params[a]) for a in ("w", "root", "b"))
        for i in range(n):
            if not mask[i]:
                continue
            msgs = []
            for j in range(n):
                off = pos[j] - pos[i]
                if j == i or not mask[j] or np.hypot(*off) > radius:
                    continue
                if pseudo == "cartesian":
                    u, closed = np.clip(off / (2 * radius) + 0.5, 0, 1), np.array([0, 0], bool)
                else:
                    th = math.atan2(off[1], off[0]) / (2 * math.pi) % 1.0
                    u, closed = np.array([np.hypot(*off) / radius, th]), np.array([0, 1], bool)
                bas = _reference_basis(u, k, closed)
                msgs.append(np.einsum("p,c,pco->o", bas, x[j], w))
            want = x[i] @ root + b + (np.mean(msgs, 0) if msgs else 0.0)
            np.testing.assert_allclose(got[i], want, rtol=1e-4, atol=1e-4)


def test_distance_pseudo_is_rotation_invariant():
    rng = np.random.default_rng(2)
    pos = rng.uniform(-20, 20, (6, 2))
    a = 0.7
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    mask = np.ones(6, bool)
    kw = dict(pseudo="distance", radius=40.0, kernel_size=5)
    g1 = _geometry(pos.astype(np.float32), mask, **kw)
    g2 = _geometry((pos @ rot.T).astype(np.float32), mask, **kw)
    np.testing.assert_allclose(g1.basis, g2.basis, atol=1e-5)


def test_batch_order_is_deterministic_and_full():
    a = common.batch_order(10, 4, 7, seed=3)
    assert a.shape == (7, 4)
    np.testing.assert_array_equal(a, common.batch_order(10, 4, 7, seed=3))
    assert sorted(a.reshape(-1)[:10].tolist()) == list(range(10))  # first epoch: every pair
    assert not np.array_equal(a, common.batch_order(10, 4, 7, seed=4))


# ----------------------------------------------------------------------------------
# Masking and permutation, every baseline (random params: the properties hold for any).


def _stack(pairs: list[Pair]) -> Pair:
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *pairs)


@pytest.mark.parametrize("name", NAMES)
def test_probs_masks_padding_and_permutation(name, sample):
    mod, cfg = BASELINES[name], CFGS[name]
    params = _init(mod, cfg, 1)
    fn = jax.jit(jax.vmap(_probs_fn(name), in_axes=(None, 0, 0, 0)))
    n, extra = len(sample), 3
    rng = np.random.default_rng(11)
    rec = np.stack([_received(p, k) for k, p in enumerate(sample)])
    noise = np.stack([_noise(7 + k, cfg) for k in range(n)]) if name == "dgmc" else rec

    y = np.asarray(fn(params, _stack(sample), rec, noise))
    ego_m = np.stack([p.ego.mask[-1] for p in sample])
    r = np.asarray(rec)
    assert y.shape == (n, O, O)
    assert np.all(np.where(~r[:, None, :], y, 0) == 0)  # non-received columns exactly 0
    assert np.all(np.where(~ego_m[:, :, None], y, 0) == 0)  # invalid ego rows exactly 0
    assert y.min() >= 0
    sums = y.sum(1)[r]
    kept = sums > 0
    np.testing.assert_allclose(sums[kept], 1.0, atol=1e-5)
    if name != "bdgm":  # only BDGM may reject a received column
        assert kept.all()

    # garbage in every invalid cell, plus `extra` padded slots flagged "received"
    pad = _stack(
        [
            Pair(_pad(_garbage(p.ego, rng), extra, rng), _pad(_garbage(p.collab, rng), extra, rng))
            for p in sample
        ]
    )
    rec_pad = np.concatenate([rec, np.ones((n, extra), bool)], 1)
    noise_pad = rec_pad
    if name == "dgmc":
        junk = 100.0 * rng.normal(size=(n, cfg.test_steps, extra, cfg.rnd_dim))
        noise_pad = np.concatenate([noise, junk.astype(np.float32)], axis=2)
    y_pad = np.asarray(fn(params, pad, rec_pad, noise_pad))
    assert np.all(np.isfinite(y_pad))
    np.testing.assert_allclose(y_pad[:, :O, :O], y, rtol=1e-5, atol=1e-6)
    assert np.all(y_pad[:, O:] == 0) and np.all(y_pad[:, :, O:] == 0)

    # permuting the slots of both sides permutes rows and columns
    pe = [rng.permutation(O) for _ in range(n)]
    pc = [rng.permutation(O) for _ in range(n)]
    perm = _stack(
        [Pair(_permute(p.ego, pe[k]), _permute(p.collab, pc[k])) for k, p in enumerate(sample)]
    )
    rec_perm = np.stack([rec[k][pc[k]] for k in range(n)])
    noise_perm = np.stack([noise[k][:, pc[k]] for k in range(n)]) if name == "dgmc" else rec_perm
    y_perm = np.asarray(fn(params, perm, rec_perm, noise_perm))
    for k in range(n):
        np.testing.assert_allclose(y_perm[k], y[k][pe[k]][:, pc[k]], rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------------
# DGMC: zero consensus iterations is its ψ1 matching; iterations change it.


def test_dgmc_zero_iterations_equals_psi1(sample):
    cfg = CFGS["dgmc"]
    params = _init(dgmc, cfg, 3)
    cfg0 = dataclasses.replace(cfg, test_steps=0)
    pairs = _stack(sample)
    rec = np.stack([_received(p, k) for k, p in enumerate(sample)])
    empty = np.zeros((len(sample), 0, O, cfg.rnd_dim), np.float32)

    @jax.jit
    @jax.vmap
    def run(pair, r, nz):
        k = jax.random.key(0)
        y0 = dgmc.probs(params, pair, r, cfg0, key=k)  # L = 0 iterations
        y_psi1 = gcn_gm.probs(params["psi1"], pair, r, cfg.psi1)
        s0, sl = dgmc.scores(params, pair, r, cfg, nz)
        y2 = dgmc.probs(params, pair, r, cfg, key=k)  # cfg.test_steps iterations
        return y0, y_psi1, s0, sl, y2

    y0, y_psi1, s0, sl, y2 = (np.asarray(a) for a in run(pairs, rec, empty))
    np.testing.assert_allclose(y0, y_psi1, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(s0, sl)
    # with iterations the refinement does move the probabilities
    assert np.abs(y2 - y_psi1).max() > 1e-4


# ----------------------------------------------------------------------------------
# BDGM: rejection by uncertainty.


def test_bdgm_rejects_by_uncertainty(sample):
    cfg = CFGS["bdgm"]
    params = _init(bdgm, cfg, 5)
    pair = sample[0]
    rec = _received(pair, 0)
    key = jax.random.key(1)

    @jax.jit
    def run(cut):
        mean, unc = bdgm.predict(params, pair, rec, cfg, key=key)
        return mean, unc, bdgm.probs(params, pair, rec, cfg, key=key, threshold=cut)

    mean, unc, y_all = (np.asarray(a) for a in run(np.float32(1.0)))
    np.testing.assert_allclose(y_all, mean, rtol=1e-6, atol=1e-7)  # threshold 1: none rejected
    assert np.all((unc >= 0) & (unc <= 1)) and np.all(unc[~rec] == 0) and unc[rec].max() > 0
    cut = np.float32(np.median(unc[rec]))
    y_cut = np.asarray(run(cut)[2])
    assert np.any(unc > cut) and np.all(y_cut[:, unc > cut] == 0)
    np.testing.assert_allclose(y_cut[:, unc <= cut], mean[:, unc <= cut], rtol=1e-6, atol=1e-7)
    # without dropout every pass is the same network: no epistemic uncertainty
    det = dataclasses.replace(cfg, dropout=0.0, uncertainty="mutual_info")
    _, mi = jax.jit(lambda: bdgm.predict(params, pair, rec, det, key=key))()
    np.testing.assert_allclose(mi, 0.0, atol=1e-5)


# ----------------------------------------------------------------------------------
# Learning on a tiny dataset where raw features are uninformative (nuisance dims).


def _counting(mod):
    calls = {"n": 0}

    def counted_loss(params, pair, cfg, *, key):
        calls["n"] += 1  # runs once per trace, never per step
        return mod.loss(params, pair, cfg, key=key)

    return types.SimpleNamespace(init=mod.init, loss=counted_loss), calls


def _truth(d: data.PairData) -> np.ndarray:
    """[B, O_ego, O_col] bool ground truth (host side, as graph.correspondence)."""
    e_obj, e_ok = d.ego.obj[:, -1], d.ego.mask[:, -1] & (d.ego.obj[:, -1] >= 0)
    c_obj, c_ok = d.collab.obj[:, -1], d.collab.mask[:, -1] & (d.collab.obj[:, -1] >= 0)
    return (e_obj[:, :, None] == c_obj[:, None, :]) & e_ok[:, :, None] & c_ok[:, None, :]


def _accuracy_of(y: np.ndarray, d: data.PairData) -> tuple[float, float]:
    """argmax accuracy of probs y [B, O_ego, O_col] over covisible collaborator nodes,
    and the chance level 1 / #valid ego nodes."""
    corr = _truth(d)
    best = np.argmax(y, axis=1)
    cov = corr.any(1)
    hit = np.take_along_axis(corr, best[:, None, :], axis=1)[:, 0]
    n_ego = d.ego.mask[:, -1].sum(-1)
    chance = np.broadcast_to((1.0 / n_ego)[:, None], cov.shape)
    return float((hit & cov).sum() / cov.sum()), float(chance[cov].mean())


def _accuracy(mod, cfg, params, d: data.PairData) -> tuple[float, float]:
    """Accuracy with every valid collaborator node received."""
    run = jax.jit(lambda pairs, rec: common.batched_probs(mod, params, cfg, pairs, rec))
    return _accuracy_of(np.asarray(run(d.pair, d.collab.mask[:, -1])), d)


def _garbage_data(d: data.PairData, seed: int) -> data.PairData:
    """Random values in every invalid cell of a dataset (host side)."""
    rng = np.random.default_rng(seed)

    def junk(g):
        m = g.mask[..., None]
        feat = np.where(m, g.feat, rng.normal(scale=50.0, size=g.feat.shape))
        pos = np.where(m, g.pos, rng.normal(scale=50.0, size=g.pos.shape))
        return g._replace(feat=feat.astype(np.float32), pos=pos.astype(np.float32))

    return d._replace(ego=junk(d.ego), collab=junk(d.collab))


@pytest.fixture(scope="module")
def tiny_sets():
    train = _garbage_data(_pairs(96, seed=21, nuisance=8), seed=0)
    return train, _pairs(32, seed=22, nuisance=8)


@pytest.mark.parametrize("name", NAMES)
def test_fit_learns_and_compiles_once(name, tiny_sets):
    train, held_out = tiny_sets
    mod, cfg = BASELINES[name], CFGS[name]
    counted, calls = _counting(mod)
    res = fit(counted, cfg, train, steps=60, batch=8, lr=1e-2, seed=0)
    assert calls["n"] == 1, f"loss traced {calls['n']} times over 60 steps"
    hist = common.losses(res)
    assert hist.shape == (60,) and np.all(np.isfinite(hist)) and res.stopped == "done"
    assert all(np.all(np.isfinite(a)) for a in jax.tree_util.tree_leaves(res.params))
    assert hist[-10:].mean() < 0.5 * hist[:10].mean()
    if name != "bdgm":
        acc, chance = _accuracy(mod, cfg, res.params, held_out)
    else:  # accuracy of the mean MC prediction before rejection, and its uncertainty
        rec = held_out.collab.mask[:, -1]
        predict = jax.jit(jax.vmap(lambda p, r: bdgm.predict(res.params, p, r, cfg)))
        mean, unc = (np.asarray(a) for a in predict(held_out.pair, rec))
        acc, chance = _accuracy_of(mean, held_out)
        cov = _truth(held_out).any(1)
        # trained uncertainty is higher on non-covisible query nodes
        assert unc[rec & ~cov].mean() > unc[rec & cov].mean()
    assert acc > 2 * chance, f"{name}: held-out accuracy {acc:.2f}, chance {chance:.2f}"


def test_fit_weights_a_module_with_loss_parts_over_the_batch(tiny_sets):
    """DGMC's published loss averages the NLL over every true match of the batch; `fit`
    uses a module's `loss_parts` (per-pair sum, count) for that, not a per-pair mean."""
    train, _ = tiny_sets

    def parts(params, pair, cfg, *, key):
        n_ego = jnp.sum(pair.ego.mask[-1]).astype(jnp.float32)
        n_col = jnp.sum(pair.collab.mask[-1]).astype(jnp.float32)
        return jnp.stack([params["w"] * n_ego, n_col])

    mod = types.SimpleNamespace(
        init=lambda key, cfg, f: {"w": jnp.float32(1.0)},
        loss=lambda *a, **k: pytest.fail("loss used instead of loss_parts"),
        loss_parts=parts,
    )
    res = fit(mod, None, train, steps=1, batch=8, lr=1e-2, seed=3)
    idx = common.batch_order(train.size, 8, 1, 3)[0]
    n_ego = train.ego.mask[idx, -1].sum(-1)
    n_col = train.collab.mask[idx, -1].sum(-1)
    loss = common.losses(res)[0]
    assert loss == pytest.approx(n_ego.sum() / n_col.sum(), rel=1e-6)
    assert abs(loss - np.mean(n_ego / n_col)) > 1e-3  # the two weightings differ


def _leaves(tree):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(tree)]


@pytest.mark.parametrize("name", ["gcn_gm", "dgmc"])
def test_fit_resumes_bitwise_and_writes_the_run_folder(name, tiny_sets, tmp_path):
    """A baseline trains through the loop ours uses: metrics.jsonl, checkpoints, and a run
    stopped at step 4 and resumed to 8 ends bitwise where an uninterrupted run ends
    (batches and keys are functions of (seed, step)); micro-batches give the same loss."""
    from acoid_jax import stepper

    train, _ = tiny_sets
    mod, cfg = BASELINES[name], CFGS[name]
    kw = dict(steps=8, batch=8, lr=1e-2, seed=1)
    meta = lambda step: {"step": step, "config": {name: dataclasses.asdict(cfg)}}  # noqa: E731
    straight = fit(mod, cfg, train, **kw)
    run = stepper.Run(tmp_path, meta, checkpoint_every=2)
    fit(mod, cfg, train, **{**kw, "steps": 4}, run=run)
    resumed = fit(mod, cfg, train, **kw, run=run, resume=True)
    assert resumed.step == 8 and len(resumed.history) == 4
    for a, b in zip(_leaves(straight.params), _leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(a, b)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 9))
    np.testing.assert_array_equal([r["loss"] for r in rows], common.losses(straight))
    if name == "gcn_gm":  # per-pair-mean loss: micro-batches average to the batch loss
        chunked = fit(mod, cfg, train, **kw, microbatch=4)
        np.testing.assert_allclose(common.losses(chunked)[0], common.losses(straight)[0], rtol=1e-5)


def test_fit_stops_on_a_non_finite_loss_keeping_the_last_good_params(tiny_sets):
    train, _ = tiny_sets
    mod = types.SimpleNamespace(
        init=lambda key, cfg, f: {"w": jnp.float32(1.0)},
        # finite for w > 0.95: the first step (lr 0.1, Adam moves w by ~0.1) makes it NaN
        loss=lambda p, pair, cfg, *, key: jnp.where(p["w"] > 0.95, p["w"], jnp.nan),
    )
    res = fit(mod, None, train, steps=5, batch=8, lr=0.1, seed=0)
    assert res.stopped == "nan" and res.step == 1
    assert float(res.params["w"]) == pytest.approx(0.9, abs=1e-3)
