"""Evaluation and sweeps from a trained checkpoint and a built dataset (phase 2 of issue 5).

A tiny synthetic dataset and a tiny untrained checkpoint (the numbers are meaningless;
the wiring is what is tested). Every program is built at one set of shapes (chunks of 8
pairs, budgets 2 x 2 rounds) so that the module's program caches and the persistent
compile cache keep the suite short.
"""

import importlib.util
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import _sweep_cli as sweep_mod
from acoid_jax import checkpoint, config, data, evaluate, model

MODEL = config.ModelConfig(in_proj=16, width=16, heads=2, layers=1)
DATA = config.DataConfig(features="appearance")  # synthetic features are all appearance
CFG = config.Config(data=DATA, model=MODEL, sharing=config.SharingConfig(budget=2, rounds=2))
BATCH = ["--batch", "8"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    splits = {
        name: data.synthetic_pairs(24, window=3, slots=6, feat_dim=8, seed=s)
        for s, name in enumerate(("train", "val", "test"))
    }
    data.write_dataset(root / "ds", splits, DATA, "synthetic")
    params = model.init(jax.random.key(0), MODEL, 8)
    meta = {"config": config.to_dict(CFG), "feat_dim": 8, "step": 0, "manifest_hash": ""}
    checkpoint.save(root / "plain.npz", {"params": params}, meta)
    # as train.py writes it: a run folder whose checkpoint also holds the optimizer state
    opt_state = {"count": jnp.zeros((), jnp.int32), "mu": params, "nu": params}
    checkpoint.save(
        root / "run" / "checkpoint.npz", {"params": params, "opt_state": opt_state}, meta
    )
    # a dataset with another feature size (F = 10): the checkpoint cannot read it
    odd = data.synthetic_pairs(4, window=3, slots=6, feat_dim=10)
    data.write_dataset(root / "ds10", {"val": odd, "test": odd}, config.DataConfig(), "synthetic")
    return dict(root=root, splits=splits, params=params, ds=str(root / "ds"), run=str(root / "run"))


def _in_unit(x):
    return x is None or 0.0 <= x <= 1.0


def test_load_checkpoint_ignores_opt_state_and_reads_model_config(setup):
    p1, cfg1, _ = evaluate.load_checkpoint(setup["root"] / "plain.npz")
    p2, cfg2, meta = evaluate.load_checkpoint(setup["run"])  # a folder means its checkpoint.npz
    assert cfg1.model == cfg2.model == MODEL and meta["feat_dim"] == 8
    for a, b, c in zip(
        jax.tree.leaves(p1), jax.tree.leaves(p2), jax.tree.leaves(setup["params"]), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_checkpoint_from_before_distance_scale_reads_metres(setup, tmp_path):
    """A config without model.distance_scale was trained on raw metres: scale 1."""
    meta = {"config": config.to_dict(CFG), "feat_dim": 8, "step": 0, "manifest_hash": ""}
    del meta["config"]["model"]["distance_scale"]
    checkpoint.save(tmp_path / "old.npz", {"params": setup["params"]}, meta)
    _, cfg_old, _ = evaluate.load_checkpoint(tmp_path / "old.npz")
    _, cfg_new, _ = evaluate.load_checkpoint(setup["root"] / "plain.npz")
    assert cfg_old.model.distance_scale == 1.0
    assert cfg_new.model.distance_scale == MODEL.distance_scale == 5.0


def test_embed_split_chunks_pad_and_match_the_model(setup):
    params, test = setup["params"], setup["splits"]["test"]
    before = evaluate.embed_traces(MODEL)  # earlier tests in this process may have traced it
    full = evaluate.embed_split(params, MODEL, test, batch=8)  # 3 full chunks
    part = evaluate.embed_split(params, MODEL, test.take(np.arange(20)), batch=8)  # last padded
    assert full.ego.m.shape == (24, 6, 16) and full.col.z.shape == (24, 16)
    assert evaluate.embed_traces(MODEL) - before <= 1  # one program: every chunk, both calls
    for a, b in zip(jax.tree.leaves(part), jax.tree.leaves(full), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[:20], rtol=1e-5, atol=1e-6)
    # the current frame of the model's own output, and object ids only on valid slots
    g = jax.tree.map(lambda x: x[3], test.collab)
    m, z, _ = jax.jit(model.embed, static_argnums=2)(params, g, MODEL)  # eager is slower
    np.testing.assert_allclose(np.asarray(full.col.m[3]), np.asarray(m[-1]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(full.col.z[3]), np.asarray(z), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(full.col.mask[3]), g.mask[-1])
    np.testing.assert_array_equal(np.asarray(full.col.obj[3]), np.where(g.mask[-1], g.obj[-1], -1))
    with pytest.raises(ValueError, match="feature size mismatch"):
        evaluate.embed_split(params, MODEL, data.synthetic_pairs(2, slots=6, feat_dim=10))


def test_report_chooses_tau_on_val_and_reuses_it(setup):
    params, splits = setup["params"], setup["splits"]
    doc = evaluate.report(CFG, params, splits, batch=8)
    assert doc["split"] == "test" and doc["pairs"] == 24 and doc["budgets"] == [2, 2]
    assert doc["tau_source"] == "val" and set(doc["policies"]) == {"ours", "ours_ne", "random"}
    val = evaluate.embed_split(params, MODEL, splits["val"], batch=8)
    ref = evaluate.choose_tau(
        val, [2, 2], "ours", k_max=32, lam=0.9, method="softmax", scale=CFG.eval.scale
    )
    assert doc["tau"] == pytest.approx(float(ref.tau)) and doc["tau_f1"] == pytest.approx(
        float(ref.f1)
    )
    for pol, e in doc["policies"].items():
        for d in ("col_to_ego", "ego_to_col", "both"):
            for f in ("precision", "recall", "f1", "covis_precision", "covis_recall"):
                assert _in_unit(e[d][f]), (pol, d, f, e[d][f])
            assert e[d]["bis"] is None or e[d]["bis"] >= 0.0
        assert 0 < e["both"]["sent_per_pair"] <= 4 and e["bytes_per_pair"] > 0
        assert len(e["f1_by_rounds"]["both"]) == 2
        assert f"| {pol} |" in doc["table"]
    json.dumps(doc, allow_nan=False)  # strict JSON: undefined BIS is null, never NaN
    # the same τ given explicitly gives the same numbers
    fixed = config.update(CFG, "eval", "tau", doc["tau"])
    again = evaluate.report(fixed, params, {"test": splits["test"]}, batch=8)
    assert again["tau_source"] == "config" and again["policies"] == doc["policies"]


def test_report_puts_learning_free_references_beside_the_model(setup):
    from acoid_jax import diagnostics

    params, splits = setup["params"], setup["splits"]
    doc = evaluate.report(CFG, params, splits, batch=8, policies=["ours"])
    assert doc["diagnostics"] == diagnostics.diagnose(
        evaluate.embed_split(params, MODEL, splits["test"], batch=8)
    )
    assert set(doc["references"]) == set(diagnostics.REFERENCES)
    for kind, entry in doc["references"].items():
        test = diagnostics.reference_embeddings(splits["test"], kind, "appearance")
        val = diagnostics.reference_embeddings(splits["val"], kind, "appearance")
        assert entry["diagnostics"] == diagnostics.diagnose(test)
        # scored by the same protocol, its own tau chosen on val
        same = evaluate.report_from_pairs(CFG, test, val_pairs=val, policies=["ours"])
        assert entry["tau"] == same["tau"] and entry["policies"] == same["policies"]
        assert diagnostics.REFERENCE_TITLES[kind] in doc["table"]
    # an untrained model on these features does not beat raw appearance: the report says so
    assert "verdict: the trained model does NOT beat" in doc["table"]
    assert doc["comparison"].endswith(".") and "| trained model |" in doc["comparison"]


def test_evaluate_cli_from_checkpoint(setup, tmp_path, capsys):
    out = tmp_path / "m.json"
    args = ["--checkpoint", setup["run"], "--data", setup["ds"], "--budget", "2", "--rounds", "2"]
    assert evaluate.main([*args, *BATCH, "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["tau_source"] == "val" and doc["config"]["model"]["width"] == 16
    assert doc["checkpoint"]["step"] == 0 and "| random |" in capsys.readouterr().out
    ref = evaluate.report(CFG, setup["params"], setup["splits"], batch=8)
    assert doc["tau"] == pytest.approx(ref["tau"]) and doc["policies"] == json.loads(
        json.dumps(ref["policies"])
    )
    # --tau reuses the chosen τ (no val split needed) and reproduces the metrics
    out2 = tmp_path / "m2.json"
    extra = ["--tau", repr(doc["tau"]), "--policy", "ours", "--out", str(out2)]
    assert evaluate.main([*args, *BATCH, *extra]) == 0
    doc2 = json.loads(out2.read_text())
    assert doc2["tau_source"] == "config" and doc2["policies"]["ours"] == doc["policies"]["ours"]


def test_sweep_cli_from_checkpoint(setup, tmp_path):
    out = tmp_path / "sw"
    args = ["--checkpoint", setup["run"], "--data", setup["ds"], *BATCH, "--out", str(out)]
    rc = sweep_mod.main([*args, "--budgets", "1:2", "--rounds", "2", "--policy", "ours,random"])
    assert rc == 0
    rows = (out / "sweep.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 * 2 * 3  # header + policies x budgets x rounds x directions
    doc = json.loads((out / "sweep.json").read_text())
    ref = evaluate.report(CFG, setup["params"], setup["splits"], batch=8)
    # τ chosen on val at the checkpoint config's operating point: the one evaluate uses
    assert doc["config"]["tau_source"] == "val"
    assert doc["config"]["tau_used"] == pytest.approx(ref["tau"])
    for r in doc["rows"]:
        assert all(_in_unit(r[k]) for k in ("precision", "recall", "f1", "covis_recall"))
    # the sweep's point (k = 2, 2 rounds) equals evaluate's numbers for it
    row = next(
        r
        for r in doc["rows"]
        if (r["policy"], r["budget"], r["rounds"], r["direction"]) == ("ours", 2, 2, "both")
    )
    assert row["f1"] == pytest.approx(ref["policies"]["ours"]["both"]["f1"], abs=1e-6)
    if importlib.util.find_spec("matplotlib"):
        assert (out / "fig4_heatmap.png").stat().st_size > 0


def test_sweep_and_evaluate_with_slot_capacities_give_the_same_numbers(setup, tmp_path):
    """--train.buckets embeds each capacity group on its cut grid (the test split uses 3..6
    of 6 slots): the same sweep rows, and the same embeddings for evaluate
    (`pipeline.embed`), as the full grid."""
    from acoid_jax import buckets, pipeline

    occ = buckets.pair_occupancy(setup["splits"]["test"].pair)
    assert len(set(buckets.capacity_of(occ, (4, 5, 6)).tolist())) == 3
    args = ["--checkpoint", setup["run"], "--data", setup["ds"], *BATCH, "--tau", "0.2"]
    sweep = ["--budgets", "1:2", "--rounds", "2", "--policy", "ours", "--no-plot"]
    rows, traces = [], []
    for extra in ([], ["--train.buckets", "4,5"]):
        out = tmp_path / f"sw{len(extra)}"
        assert sweep_mod.main([*args, *sweep, "--out", str(out), *extra]) == 0
        rows.append(json.loads((out / "sweep.json").read_text())["rows"])
        traces.append(evaluate.embed_traces(MODEL))
    assert traces[1] - traces[0] >= 2  # the cut grids (4 and 5 slots) were embedded
    assert len(rows[0]) == len(rows[1]) > 0
    key = ("policy", "budget", "rounds", "direction")
    for a, b in zip(*rows, strict=True):
        assert [a[k] for k in key] == [b[k] for k in key]
        assert a["f1"] == pytest.approx(b["f1"], abs=1e-6) and a["bis"] == pytest.approx(b["bis"])
    ours = pipeline.Ours(setup["params"], MODEL)
    cut = config.update(CFG, "train", "buckets", "4,5")
    full, parts = (pipeline.embed(ours, c, setup["splits"], ["test"], batch=8).pairs["test"]
                   for c in (CFG, cut))  # fmt: skip
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(parts), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


def test_sweep_cli_trace_from_checkpoint(setup, tmp_path):
    out = tmp_path / "tr"
    args = ["--checkpoint", setup["run"], "--data", setup["ds"], *BATCH, "--out", str(out)]
    extra = ["--trace", "synthetic", "--rounds", "2", "--policy", "ours", "--tau", "0.2"]
    assert sweep_mod.main([*args, *extra, "--window", "4", "--no-plot"]) == 0
    rows = (out / "trace.csv").read_text().splitlines()
    assert len(rows) == 1 + 24
    doc = json.loads((out / "trace.json").read_text())
    assert doc["config"]["tau_used"] == pytest.approx(0.2)
    assert all(r["sent"] <= r["budget"] for r in doc["rows"])


@pytest.mark.parametrize("cli", ["evaluate", "sweep"])
@pytest.mark.parametrize(
    "case,msg",
    [
        ("missing_checkpoint", "checkpoint not found"),
        ("corrupt_checkpoint", "corrupt"),
        ("feat_mismatch", "feature size mismatch"),
        ("missing_data", "no dataset at"),
        ("no_data_flag", "needs --data"),
    ],
)
def test_bad_input_one_message_exit_2(setup, tmp_path, capsys, cli, case, msg):
    ckpt, ds = setup["run"], setup["ds"]
    if case == "missing_checkpoint":
        ckpt = str(tmp_path / "nope.npz")
    if case == "corrupt_checkpoint":
        ckpt = tmp_path / "bad.npz"
        ckpt.write_bytes(b"PK\x03\x04 not a checkpoint")
    if case == "feat_mismatch":
        ds = str(setup["root"] / "ds10")
    if case == "missing_data":
        ds = str(tmp_path / "no_dataset")
    args = ["--checkpoint", str(ckpt), "--out", str(tmp_path / "o")]
    if case != "no_data_flag":
        args += ["--data", ds]
    main = evaluate.main if cli == "evaluate" else sweep_mod.main
    assert main(args) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
