"""Training: it learns, compiles once, resumes exactly, shards, and fails cleanly."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from acoid_jax import checkpoint, data, train
from acoid_jax import config as C

TINY = [
    "--model.in_proj",
    "16",
    "--model.width",
    "16",
    "--model.heads",
    "2",
    "--model.layers",
    "1",
    "--train.batch",
    "8",
    "--train.lr",
    "3e-3",
    "--train.eval_every",
    "1000",
    "--train.checkpoint_every",
    "1000",
    # The synthetic street is geometry-rich and noise-free in position: there raw metres
    # learn faster (loss x0.58 in 200 steps vs x0.69 at the 5 m default; accuracy 0.91
    # vs 0.82), unlike the SUMO scenes the default was chosen on (docs/model.md).
    "--model.distance_scale",
    "1",
]


def tiny_cfg(*extra):
    return C.apply_overrides(C.Config(), TINY + list(extra))


@pytest.fixture(scope="module")
def dataset():
    # nuisance dimensions make raw features uninformative: matching must be learned
    kw = dict(window=3, slots=6, feat_dim=8, noise=0.3, nuisance=8)
    return data.synthetic_pairs(320, seed=0, **kw), data.synthetic_pairs(48, seed=1, **kw)


def shuffled_labels(d, seed=0):
    """Break the correspondence: relabel the collaborator's objects at random per pair."""
    rng = np.random.default_rng(seed)
    obj = d.collab.obj.copy()
    for i in range(obj.shape[0]):
        ids = np.unique(obj[i][obj[i] >= 0])
        lut = dict(zip(ids.tolist(), rng.permutation(ids).tolist(), strict=True))
        obj[i] = [[lut.get(x, -1) for x in row] for row in obj[i].tolist()]
    return d._replace(collab=d.collab._replace(obj=obj))


def test_learns_and_shuffled_control_does_not(dataset, tmp_path):
    tr, va = dataset
    cfg = tiny_cfg("--train.steps", "200", "--train.lr", "1e-2")
    res = train.train(cfg, tr, None, tmp_path / "a", quiet=True)
    first = np.mean([r["loss"] for r in res.history[:10]])
    last = np.mean([r["loss"] for r in res.history[-10:]])
    assert last < 0.6 * first, (first, last)
    acc = train.evaluate_split(res.params, va, 8, cfg.model, cfg.train)["node_acc"]

    ctl = train.train(cfg, shuffled_labels(tr), None, tmp_path / "b", quiet=True)
    ctl_acc = train.evaluate_split(ctl.params, va, 8, cfg.model, cfg.train)["node_acc"]
    chance = 1.0 / np.mean(va.ego.mask[:, -1].sum(-1))
    assert acc > 0.7 and acc > 2.5 * chance and acc > ctl_acc + 0.25, (acc, ctl_acc, chance)


def test_step_compiles_once(dataset):
    tr, _ = dataset
    cfg = tiny_cfg()
    opt = train.make_optimizer(cfg.train)
    stepper = train.make_stepper(opt, cfg.model, cfg.train)
    from acoid_jax import model

    params = model.init(jax.random.key(0), cfg.model, tr.ego.feat.shape[-1])
    # placed as the step's outputs are, so the second call sees the same input types
    params, state = jax.device_put((params, opt.init(params)), stepper.replicated)
    for s in range(4):
        pairs = train.as_pairs(tr.take(train.batch_indices(tr.size, 8, s, 0)))
        params, state, loss, _ = stepper.step(params, state, pairs)
        float(loss)
    assert stepper.n_traces() == 1


def test_microbatched_gradient_equals_whole_batch(dataset):
    """Chunked accumulation is the mean of the chunks' gradients (tight) and the whole
    batch's gradient (loose), with the same loss and counts: 4 chunks of 2 pairs (more
    than one pair a chunk, more than two chunks; each other chunk size is a compile of
    its own, about 30 s on the 2-core machine)."""
    tr, _ = dataset
    n = 2
    whole, chunked = tiny_cfg("--train.microbatch", "0"), tiny_cfg("--train.microbatch", str(n))
    assert train.chunks(n, 8) == 8 // n and train.chunks(0, 8) == 1
    from acoid_jax import model

    params = model.init(jax.random.key(0), whole.model, tr.ego.feat.shape[-1])
    pairs = train.as_pairs(tr.take(np.arange(8)))
    ga, oa = jax.jit(lambda p, b: train.batch_gradient(p, b, whole.model, whole.train))(
        params, pairs
    )
    gb, ob = jax.jit(lambda p, b: train.batch_gradient(p, b, chunked.model, chunked.train))(
        params, pairs
    )
    np.testing.assert_allclose(float(oa.loss), float(ob.loss), rtol=1e-5)
    assert (float(oa.hits), float(oa.count)) == (float(ob.hits), float(ob.count))
    c = 8 // n
    grad = jax.jit(jax.grad(lambda p, b: train.batch_objective(p, b, whole.model, whole.train)[0]))
    per_chunk = [
        grad(params, jax.tree_util.tree_map(lambda a, k=k: a[k::c], pairs)) for k in range(c)
    ]
    mean = jax.tree_util.tree_map(lambda *g: sum(g) / c, *per_chunk)
    leaves = jax.tree_util.tree_leaves
    scale = max(float(np.abs(np.asarray(g)).max()) for g in leaves(ga))
    for x, y, z in zip(leaves(mean), leaves(gb), leaves(ga), strict=True):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=0, atol=1e-6 * scale)
        # Against the whole batch only loosely: ASAP's top-k meets exact ties (one
        # clique, one fitness) and vmap's batch size changes which tied node takes the
        # gradient (the loss is the same; measured 9e-5 of the largest gradient even in
        # float64), so chunking moves the subgradient, not the mean.
        np.testing.assert_allclose(np.asarray(y), np.asarray(z), rtol=0, atol=2e-3 * scale)


def test_microbatch_that_does_not_divide_the_batch_is_not_used():
    assert train.chunks(3, 8) == 1 and train.chunks(8, 8) == 1 and train.chunks(16, 8) == 1
    with pytest.raises(C.ConfigError, match="train.microbatch"):
        tiny_cfg("--train.microbatch", "-1")


def test_resume_gives_identical_params(dataset, tmp_path):
    tr, va = dataset
    cfg = tiny_cfg("--train.steps", "40", "--train.checkpoint_every", "20")
    straight = train.train(cfg, tr, va, tmp_path / "straight", quiet=True)
    half = train.train(cfg, tr, va, tmp_path / "split", quiet=True, steps=20)
    assert half.step == 20
    resumed = train.train(cfg, tr, va, tmp_path / "split", quiet=True, resume=True)
    assert resumed.step == 40
    for a, b in zip(
        jax.tree_util.tree_leaves(straight.params),
        jax.tree_util.tree_leaves(resumed.params),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bitwise on CPU


def test_batches_are_a_function_of_step():
    a = train.batch_indices(50, 8, 13, seed=3)
    assert np.array_equal(a, train.batch_indices(50, 8, 13, seed=3))
    epoch = np.concatenate([train.batch_indices(48, 8, s, 0) for s in range(6)])
    assert sorted(epoch) == list(range(48))
    assert len(train.batch_indices(5, 8, 0, 0)) == 8


def test_nan_loss_stops_and_keeps_last_good_checkpoint(dataset, tmp_path, capsys):
    tr, _ = dataset
    cfg = tiny_cfg("--train.steps", "30", "--train.checkpoint_every", "5")
    ok = train.train(cfg, tr, None, tmp_path, quiet=True, steps=10)
    bad_feat = tr.ego.feat.copy()
    bad_feat[:] = np.nan  # valid cells too: the forward pass itself turns NaN
    bad = tr._replace(ego=tr.ego._replace(feat=bad_feat))
    res = train.train(cfg, bad, None, tmp_path, quiet=True, resume=True)
    assert res.stopped == "nan" and res.step == 10
    assert "loss is nan at step 11" in capsys.readouterr().err
    _, meta = checkpoint.read(tmp_path / train.CHECKPOINT)
    assert meta["step"] == 10
    arrays, _ = checkpoint.read(tmp_path / train.CHECKPOINT)
    assert all(np.isfinite(v).all() for v in arrays.values())
    del ok


SHARDED = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    from acoid_jax import data, model, train
    from acoid_jax import config as C
    assert jax.device_count() == 4, jax.devices()
    cfg = C.apply_overrides(C.Config(), sys.argv[1:])
    tr = data.synthetic_pairs(16, window=3, slots=6, feat_dim=8, seed=0)
    batch = train.as_pairs(tr.take(np.arange(8)))
    opt = train.make_optimizer(cfg.train)
    params = model.init(jax.random.key(0), cfg.model, 8)
    loss = lambda p, b: train.batch_objective(p, b, cfg.model, cfg.train)[0]
    outs = []
    for mesh in (train.data_mesh(), jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))):
        st = train.make_stepper(opt, cfg.model, cfg.train, mesh)
        b = jax.device_put(batch, st.batch_sharding)
        p, s, o, _ = st.step(params, opt.init(params), b)
        grad = jax.jit(jax.grad(loss), in_shardings=(st.replicated, st.batch_sharding),
                       out_shardings=st.replicated)(params, b)
        outs.append((jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(grad), float(o)))
    (pa, ga, la), (pb, gb, lb) = outs
    assert abs(la - lb) < 1e-5 * max(1, abs(la)), (la, lb)
    # the all-reduced gradient equals the one-device gradient (to rounding of the largest)
    scale = max(float(np.abs(np.asarray(g)).max()) for g in gb)
    for x, y in zip(ga, gb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5 * scale)
    # Adam's first step is lr * g / (|g| + eps): where g is only reduction-order rounding
    # its sign (so a step of +-lr) is noise; elsewhere parameters agree to 0.1 lr.
    lr = cfg.train.lr
    for x, y, g in zip(pa, pb, gb):
        real = np.abs(np.asarray(g)) > 1e-3 * scale
        d = np.abs(np.asarray(x) - np.asarray(y))
        assert np.all(d[real] <= 0.1 * lr) and np.all(d <= 2.0 * lr + 1e-7), d.max()
    print("sharded ok", la)
    """
)


def test_sharded_step_equals_single_device():
    flags = f"{os.environ.get('ACOID_TEST_XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", SHARDED, *TINY], capture_output=True, text=True, timeout=300, env=env
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "sharded ok" in out.stdout


@pytest.fixture
def main_in_process(monkeypatch, capsys):
    """`python -m acoid_jax.train ARGS` as `train.main` in this process (the exit status
    and stderr a user sees; tests/test_cli_errors.py runs a few in a real process)."""
    monkeypatch.setenv("ACOID_JAX_CACHE", "off")  # leave the suite's compile cache alone

    def run(*args):
        code = train.main(list(args))
        got = capsys.readouterr()
        return subprocess.CompletedProcess(args, code, got.out, got.err)

    return run


def test_cli_bad_key_exits_2(main_in_process):
    out = main_in_process("--train.stepz", "3")
    assert out.returncode == 2 and "unknown key 'train.stepz'" in out.stderr
    assert "Traceback" not in out.stderr


def test_cli_missing_data_exits_2(main_in_process, tmp_path):
    out = main_in_process("--data", str(tmp_path / "nope"), "--quiet")
    assert out.returncode == 2 and "no dataset at" in out.stderr
    assert "Traceback" not in out.stderr


def test_cli_corrupt_cache_exits_2(main_in_process, dataset, tmp_path):
    tr, va = dataset
    folder = tmp_path / "ds"
    data.write_dataset(folder, {"train": tr, "val": va, "test": va}, C.DataConfig(), "synthetic")
    blob = (folder / "train.npz").read_bytes()
    (folder / "train.npz").write_bytes(blob[: len(blob) // 2])
    out = main_in_process("--data", str(folder), "--quiet", "--out", str(tmp_path / "run"))
    assert out.returncode == 2, out.stderr[-2000:]
    assert "train.npz is corrupt" in out.stderr and "Traceback" not in out.stderr
    (folder / "manifest.json").write_text("{not json")
    out = main_in_process("--data", str(folder), "--quiet", "--out", str(tmp_path / "run"))
    assert out.returncode == 2 and "manifest" in out.stderr and "corrupt" in out.stderr


def test_checkpoint_rejects_corrupt_file(tmp_path):
    bad = tmp_path / "c.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.read(bad)
    with pytest.raises(checkpoint.CheckpointError, match="not found"):
        checkpoint.read(tmp_path / "none.npz")
    json.dumps({})


def test_resume_and_evaluation_read_an_old_checkpoint_alike(dataset, tmp_path):
    """A checkpoint written before `model.last_activation` existed was trained with the
    activation on every layer: evaluation and `--resume` both read it so (migrate.config),
    and resuming it under today's default (False) is refused before anything is written."""
    from acoid_jax import checkpoint, eval_inputs

    tr, _ = dataset
    old = tiny_cfg("--train.steps", "2", "--model.last_activation", "true")
    train.train(old, tr, None, tmp_path, quiet=True)
    arrays, meta = checkpoint.read(tmp_path / train.CHECKPOINT)
    del meta["config"]["model"]["last_activation"]
    trees, _ = checkpoint.restore(tmp_path / train.CHECKPOINT, _templates(old, tr))
    checkpoint.save(tmp_path / train.CHECKPOINT, trees, meta)
    _, cfg, _ = eval_inputs.load_checkpoint(tmp_path)
    assert cfg.model.last_activation is True
    train.check_resume(old, tmp_path)  # no error
    res = train.train(
        tiny_cfg("--train.steps", "4", "--model.last_activation", "true"),
        tr,
        None,
        tmp_path,
        quiet=True,
        resume=True,
    )
    assert res.step == 4 and len(res.history) == 2
    with pytest.raises(C.ConfigError, match="another \\[model\\] config"):
        train.check_resume(tiny_cfg("--train.steps", "4"), tmp_path)


def _templates(cfg, tr):
    from acoid_jax import model

    params = model.init(jax.random.key(0), cfg.model, tr.ego.feat.shape[-1])
    return {"params": params, "opt_state": train.make_optimizer(cfg.train).init(params)}
