"""Bandwidth sweeps, dynamic traces and the sweep/evaluate CLIs (acoid_jax.sweep)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import _sweep_cli as sweep_cli
from acoid_jax import evaluate
from acoid_jax.metrics import PairCounts, pair_counts, summarize
from acoid_jax.sharing import budgets_from_bandwidth, share
from acoid_jax.sweep import make_sweep_fn, make_trace_fn, sweep_embeddings
from acoid_jax.sweep_inputs import ARRAY_NAMES, embeddings_from_arrays


def _random_arrays(seed, p=6, o=6, d=4, n_obj=8):
    """Random normalised embeddings; object ids drawn from a small pool so that some are
    shared; about a quarter of the slots padded."""
    rng = np.random.default_rng(seed)
    out = {}
    for s in ("ego", "col"):
        m = rng.normal(size=(p, o, d)).astype(np.float32)
        out[f"{s}_m"] = m / np.linalg.norm(m, axis=-1, keepdims=True)
        out[f"{s}_mask"] = rng.random((p, o)) < 0.75
        out[f"{s}_z"] = rng.normal(size=(p, d)).astype(np.float32)
        out[f"{s}_obj"] = np.stack([rng.permutation(n_obj)[:o] for _ in range(p)])
    return out


def _oracle_arrays(seed, p=24, o=16, n_covis=4, n_private=8, d=64):
    """One-hot embeddings of the object id (an oracle encoder); each vehicle sees n_covis
    shared objects and n_private distractors the other does not see, in random slots."""
    rng = np.random.default_rng(seed)
    out = {f"{s}_{f}": [] for s in ("ego", "col") for f in ("m", "mask", "z", "obj")}
    for _ in range(p):
        ids = rng.permutation(d)
        shared, priv_e, priv_c = (
            ids[:n_covis],
            ids[n_covis : n_covis + n_private],
            ids[n_covis + n_private : n_covis + 2 * n_private],
        )
        for s, priv in (("ego", priv_e), ("col", priv_c)):
            objs = rng.permutation(np.concatenate([shared, priv]))
            obj = np.full(o, -1)
            obj[: len(objs)] = objs
            slots = rng.permutation(o)
            obj = obj[slots]
            mask = obj >= 0
            m = np.zeros((o, d), np.float32)
            m[mask, obj[mask]] = 1.0
            z = m.sum(0) / np.linalg.norm(m.sum(0))
            for f, v in (("m", m), ("mask", mask), ("z", z), ("obj", obj)):
                out[f"{s}_{f}"].append(v)
    return {k: np.stack(v) for k, v in out.items()}


def _loop_reference(pairs, budgets, rounds, policy, key, tau, **kw):
    """A Python loop over budgets (and pairs) using the per-round library functions."""
    keys = jax.random.split(key, pairs.ego.m.shape[0])

    @jax.jit
    def one(pair, b, k):
        res = share(pair, b, policy=policy, key=k)
        return pair_counts(pair, res, tau, **kw)

    out, totals = [], []
    for k in budgets:
        b = jnp.full((rounds,), k, jnp.int32)
        per = [one(jax.tree.map(lambda x, i=i: x[i], pairs), b, keys[i]) for i in range(len(keys))]
        counts = PairCounts(*(jnp.stack(f) for f in zip(*per, strict=True)))
        out.append(summarize(counts))
        totals.append(jax.tree.map(lambda x: x.sum(0), counts))
    stack = lambda t: jax.tree.map(lambda *x: jnp.stack(x), *t)  # noqa: E731
    return stack(out), stack(totals)


@pytest.mark.parametrize(
    "policy,kw",
    [("ours", {}), ("ours_ne", {}), ("random", {}), ("ours", {"method": "sinkhorn"})],
)
def test_vmapped_sweep_equals_python_loop(policy, kw):
    pairs = embeddings_from_arrays(**_random_arrays(0))
    budgets, rounds, key = [0, 1, 2, 3, 7], 4, jax.random.key(5)
    res = jax.jit(lambda p, b, k: sweep_embeddings(p, b, rounds, policy, k, 0.2, **kw))(
        pairs, jnp.asarray(budgets), key
    )
    ref, ref_totals = _loop_reference(pairs, budgets, rounds, policy, key, 0.2, **kw)
    # every count (selections, matches, bytes) is identical ...
    for name, a, b in zip(res.totals._fields, res.totals, ref_totals, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    # ... and the ratios built from them differ at most by float32 rounding of the division
    # (XLA may compute a / b as a * (1 / b) inside a fused program)
    got = res.metrics
    for name, a, b in zip(got._fields, got, ref, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-7, err_msg=name)
    # and the sweep is not trivially constant: more budget, more nodes and predictions
    assert float(got.sent_per_pair[-1, -1, 2]) > float(got.sent_per_pair[1, 0, 2])
    assert int(res.totals.pred.sum()) > 0


def test_pair_batched_map_equals_vmap():
    pairs = embeddings_from_arrays(**_random_arrays(1))
    # compiled (op by op, the vmapped sweep dispatches hundreds of small programs)
    sweep = jax.jit(sweep_embeddings, static_argnums=(2, 3), static_argnames=("pair_batch",))
    a = sweep(pairs, jnp.asarray([1, 2]), 3, "random", jax.random.key(0), 0.2)
    b = sweep(pairs, jnp.asarray([1, 2]), 3, "random", jax.random.key(0), 0.2, pair_batch=4)
    for x, y in zip(a.totals, b.totals, strict=True):  # the same counts: the same decisions
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(a.metrics, b.metrics, strict=True):  # their ratios, fused otherwise
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)


def _fewest_nodes_for_full_recall(res):
    """Fewest nodes the collaborator sent (per pair, mean) at a point with col->ego recall 1."""
    rec = np.asarray(res.metrics.recall[..., 0])
    sent = np.asarray(res.metrics.sent_per_pair[..., 0])
    return sent[rec >= 1.0].min() if (rec >= 1.0).any() else np.inf


def test_oracle_ours_reaches_full_recall_with_fewer_nodes_than_random():
    pairs = embeddings_from_arrays(**_oracle_arrays(0))
    fn_ours = make_sweep_fn(6, "ours")
    fn_rand = make_sweep_fn(6, "random")
    budgets, key = jnp.arange(1, 13), jax.random.key(0)
    ours = fn_ours(pairs, budgets, key, jnp.float32(0.1))
    rand = fn_rand(pairs, budgets, key, jnp.float32(0.1))
    n_ours, n_rand = _fewest_nodes_for_full_recall(ours), _fewest_nodes_for_full_recall(rand)
    # the covisible nodes are nearest the other side's z: ours sends exactly those 4
    assert n_ours == pytest.approx(4.0)
    assert n_rand > 2 * n_ours
    assert float(ours.metrics.precision[3, 0, 0]) == 1.0  # k = 4, one round


def test_compiled_sweep_traces_once_across_budgets():
    pairs = embeddings_from_arrays(**_random_arrays(2))
    fn = make_sweep_fn(3, "random")
    for budgets, tau, seed in [([1, 2, 3], 0.1, 0), ([6, 0, 2], 0.3, 1), ([4, 4, 4], 0.5, 2)]:
        fn(pairs, jnp.asarray(budgets, jnp.int32), jax.random.key(seed), jnp.float32(tau))
    assert fn.n_traces() == 1
    fn(pairs, jnp.asarray([1, 2], jnp.int32), jax.random.key(0), jnp.float32(0.1))
    assert fn.n_traces() == 2  # a new number of budgets is a new shape


def test_dynamic_trace_follows_the_budget():
    arrays = _oracle_arrays(1, p=30)
    pairs = embeddings_from_arrays(**arrays)
    bps = np.r_[np.full(10, 10 * 256 * 20.0), np.zeros(10), np.full(10, 10 * 256 * 11.0)]
    tr = budgets_from_bandwidth(bps, fps=10, dim=64, rounds=3, k_max=16)
    res = make_trace_fn("ours", window=5)(pairs, tr.budgets, jax.random.key(0), 0.1)
    budget, sent = np.asarray(res.budget), np.asarray(res.sent)
    assert budget.tolist() == tr.budgets.sum(1).tolist()
    assert (sent <= budget).all() and (sent[10:20] == 0).all()
    f1 = np.asarray(res.f1[:, 2])
    assert f1[5:10].min() > 0.5 and f1[15:20].max() == 0.0  # the outage shows in F1


def _write(tmp_path, arrays, name="e.npz"):
    path = tmp_path / name
    np.savez(path, **arrays)
    return str(path)


def test_sweep_cli_writes_csv_json(tmp_path):
    emb = _write(tmp_path, _random_arrays(3))
    out = tmp_path / "out"
    args = ["--embeddings", emb, "--budgets", "1:3", "--rounds", "2", "--out", str(out)]
    rc = sweep_cli.main([*args, "--policy", "ours,random", "--no-plot"])
    assert rc == 0
    rows = (out / "sweep.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3 * 2 * 3  # header + policies x budgets x rounds x directions
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["config"]["budgets"] == "1:3" and len(doc["rows"]) == 36


def test_sweep_cli_trace_and_plots(tmp_path):
    pytest.importorskip("matplotlib")
    emb = _write(tmp_path, _random_arrays(4, p=12))
    out = tmp_path / "o"
    base = ["--embeddings", emb, "--rounds", "2", "--out", str(out)]
    assert sweep_cli.main([*base, "--budgets", "1:2", "--policy", "all"]) == 0
    assert (out / "fig4_heatmap.png").stat().st_size > 0
    trace = ["--trace", "synthetic", "--window", "3", "--policy", "ours", "--tau", "0.1"]
    assert sweep_cli.main([*base, *trace]) == 0
    assert (out / "trace.png").stat().st_size > 0
    assert len((out / "trace.csv").read_text().splitlines()) == 13


def test_validation_threshold_via_cli(tmp_path, capsys):
    emb = _write(tmp_path, _oracle_arrays(2, p=8))
    out = tmp_path / "m.json"
    args = ["--embeddings", emb, "--val-embeddings", emb, "--policy", "ours", "--out", str(out)]
    assert evaluate.main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["tau_source"] == "val" and 0.0 < doc["tau"] < 1.0
    assert doc["policies"]["ours"]["col_to_ego"]["precision"] == 1.0
    assert "| ours |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "mutate,extra,msg",
    [
        (None, ["--embeddings", "/nonexistent.npz"], "not found"),
        ("drop", [], "lacks arrays"),
        ("shape", [], "must have shape"),
        (None, ["--budgets", "3:1"], "bad budget spec"),
        (None, ["--policy", "greedy"], "unknown policy"),
        (None, ["--trace", "/no/trace.csv"], "trace file not found"),
        ("corrupt", [], "cannot read"),
    ],
)
def test_cli_bad_input_one_message_exit_2(tmp_path, capsys, mutate, extra, msg):
    arrays = _random_arrays(5)
    path = tmp_path / "e.npz"
    if mutate == "drop":
        arrays.pop("col_z")
    if mutate == "shape":
        arrays["ego_mask"] = arrays["ego_mask"][:, :3]
    np.savez(path, **arrays)
    if mutate == "corrupt":
        path.write_bytes(b"PK\x03\x04 not really a zip")
    args = ["--embeddings", str(path), "--out", str(tmp_path / "o"), "--no-plot", *extra]
    assert sweep_cli.main(args) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_evaluate_bad_budget_list(tmp_path, capsys):
    emb = _write(tmp_path, _random_arrays(6))
    assert evaluate.main(["--embeddings", emb, "--budget", "4,4", "--rounds", "3"]) == 2
    assert "rounds" in capsys.readouterr().err


def test_array_names():
    assert set(ARRAY_NAMES) == set(_random_arrays(0))
