"""`acoid_jax.pipeline`: every method scored by one `score` into one `Score`, τ on val.

A tiny synthetic dataset, our model and GCN-GM at their initial params (the numbers are
meaningless; what is tested is where τ comes from and that every method goes through the
same path). Shapes are those of tests/test_evaluate.py (budgets 2 x 2 rounds).
"""

import dataclasses

import jax
import numpy as np
import pytest

from acoid_jax import (
    coid_eval,
    config,
    data,
    diagnostics,
    eval_inputs,
    eval_report,
    model,
    pipeline,
)
from acoid_jax.baselines import gcn_gm, protocol
from acoid_jax.embedding import embed_split

MODEL = config.ModelConfig(in_proj=16, width=16, heads=2, layers=1)
DATA = config.DataConfig(features="appearance", window=3)  # as the synthetic pairs below
CFG = config.Config(
    data=DATA,
    model=MODEL,
    sharing=config.SharingConfig(budget=2, rounds=2),
    train=config.TrainConfig(steps=1, batch=4, eval_every=1, checkpoint_every=1),
)


@pytest.fixture(scope="module")
def setup():
    splits = {
        name: data.synthetic_pairs(24, window=3, slots=6, feat_dim=8, seed=s)
        for s, name in enumerate(("train", "val", "test"))
    }
    ours = pipeline.Ours(model.init(jax.random.key(0), MODEL, 8), MODEL)
    gcfg = gcn_gm.Config()
    base = pipeline.Baseline("gcn_gm", gcn_gm, gcfg, gcn_gm.init(jax.random.key(1), gcfg, 8))
    methods = [ours, pipeline.Reference("appearance"), pipeline.Reference("appearance_mean"), base]
    return dict(splits=splits, methods=methods)


def _same(a: pipeline.Score, b: pipeline.Score) -> bool:
    return all(
        np.array_equal(x, y, equal_nan=True)
        for x, y in zip(jax.tree.leaves(a.metrics), jax.tree.leaves(b.metrics), strict=True)
    )


def _row_is(want: dict, got: dict) -> bool:
    """A report's direction entry (None = NaN) against a Score row."""
    return all(
        (want[k] is None and np.isnan(got[k])) or want[k] == got[k] for k in pipeline.METRICS
    )


def test_every_method_is_one_score(setup):
    splits = setup["splits"]
    got = {}
    for m in setup["methods"]:
        s = pipeline.score(m, CFG, splits, seed=0)
        assert isinstance(s, pipeline.Score) and isinstance(s.tau, pipeline.Tau)
        assert s.split == "test" and s.tau.source == "val"
        assert s.budgets.tolist() == [2, 2]
        assert s.metrics.f1.shape == (2, 3) and s.metrics.bytes_per_pair.shape == (2,)
        row = s.row()
        assert list(row)[:5] == [*pipeline.METRICS, "tau"] and row["tau"] == s.tau.value
        got[s.method] = s
    assert list(got) == ["ours", "ref_appearance", "ref_appearance_mean", "gcn_gm"]
    assert got["gcn_gm"].policy == "random" and list(got["gcn_gm"].diagnostics) == ["node_acc"]
    base, test = setup["methods"][3], splits["test"]
    want = protocol.node_accuracy(base.module, base.params, base.cfg, test.pair)
    assert got["gcn_gm"].diagnostics["node_acc"] == want
    assert got["ours"].policy == CFG.sharing.policy
    for name in ("ours", "ref_appearance", "ref_appearance_mean"):
        assert set(got[name].diagnostics) == {"node_acc", "retrieval_auc"}
        assert got[name].tau.f1 is not None


def test_tau_is_chosen_on_validation_never_on_the_scored_split(setup):
    """Another test split changes the metrics, never τ; τ is the validation choice of
    the method's own protocol, and choosing on another split is said in `source`."""
    splits = setup["splits"]
    other = splits | {"test": data.synthetic_pairs(24, window=3, slots=6, feat_dim=8, seed=9)}
    for m in setup["methods"]:
        a = pipeline.score(m, CFG, splits, seed=0)
        b = pipeline.score(m, CFG, other, seed=0)
        assert a.tau == b.tau
        assert not _same(a, b)
        on_train = pipeline.score(m, CFG, splits, seed=0, val="train")
        assert on_train.tau.source == "train"
        assert on_train.tau == pipeline.choose_tau(m, CFG, splits, val="train", seed=0)
    # the validation choice, by the underlying protocols
    ours, ref, base = setup["methods"][0], setup["methods"][1], setup["methods"][3]
    kw = dict(k_max=CFG.sharing.k_max, lam=CFG.sharing.lam, method="softmax", scale=10.0)
    point = [2, 2]
    val = embed_split(ours.params, MODEL, splits["val"])
    want = coid_eval.choose_tau(val, point, "ours", seed=0, **kw)
    assert pipeline.score(ours, CFG, splits).tau == (float(want.tau), "val", float(want.f1))
    val = diagnostics.reference_embeddings(splits["val"], ref.kind, DATA.features)
    want = coid_eval.choose_tau(val, point, "ours", seed=0, **kw)
    assert pipeline.score(ref, CFG, splits).tau.value == float(want.tau)
    vp = splits["val"].pair
    want = protocol.choose_tau(base.module, base.params, base.cfg, vp, point, seed=1, k_max=32)
    assert pipeline.score(base, CFG, splits).tau.value == want


def test_ours_and_references_score_as_the_evaluation_report(setup):
    """pipeline.score gives the numbers of `eval_report.report` (evaluate's command)."""
    splits, ours = setup["splits"], setup["methods"][0]
    doc = eval_report.report(CFG, ours.params, splits, policies=("ours", "ours_ne"), seed=3)
    emb = pipeline.embed(ours, CFG, splits, ["val", "test"])
    tau = pipeline.choose_tau(emb, CFG, seed=3)
    assert (tau.value, tau.source, tau.f1) == (doc["tau"], doc["tau_source"], doc["tau_f1"])
    for pol in ("ours", "ours_ne"):
        s = pipeline.score(emb, CFG, policy=pol, seed=3, tau=tau)
        again = pipeline.score(ours, CFG, splits, policy=pol, seed=3)  # embeds once more
        assert _same(s, again) and s.tau == again.tau and s.policy == pol
        assert _row_is(doc["policies"][pol]["col_to_ego"], s.row())
        assert s.diagnostics == doc["diagnostics"]
    for kind, entry in doc["references"].items():
        s = pipeline.score(pipeline.Reference(kind), CFG, splits, seed=3)
        assert s.tau.value == entry["tau"] and s.diagnostics == entry["diagnostics"]
        assert _row_is(entry["policies"][CFG.sharing.policy]["col_to_ego"], s.row())


def test_a_baseline_scores_as_its_protocol(setup):
    splits, base = setup["splits"], setup["methods"][3]
    s = pipeline.score(base, CFG, splits, seed=4)
    test = splits["test"].pair
    met, _ = protocol.evaluate(
        base.module, base.params, base.cfg, test, [2, 2], s.tau.value, seed=4, k_max=32
    )
    for x, y in zip(jax.tree.leaves(met), jax.tree.leaves(s.metrics), strict=True):
        np.testing.assert_array_equal(np.asarray(x), y)
    with pytest.raises(ValueError, match="random query nodes"):
        pipeline.score(base, CFG, splits, policy="ours")


def test_a_grid_is_scored_with_the_operating_points_tau(setup):
    """Every row of a budget grid is the point score at those budgets, with one τ."""
    splits = setup["splits"]
    grid = pipeline.budget_grid([1, 2, 3], 2)
    assert grid.tolist() == [[1, 1], [2, 2], [3, 3]]
    for m in (setup["methods"][0], setup["methods"][3]):
        g = pipeline.score(m, CFG, splits, grid=grid, seed=0)
        p = pipeline.score(m, CFG, splits, seed=0)
        assert g.metrics.f1.shape == (3, 2, 3) and g.tau == p.tau
        row = jax.tree.map(lambda x: x[1], g.metrics)
        assert _same(p, p._replace(metrics=row))
        with pytest.raises(ValueError, match="grid"):
            g.row()


def test_config_tau_and_missing_validation(setup):
    splits = setup["splits"]
    fixed = config.update(CFG, "eval", "tau", 0.25)
    no_val = {"train": splits["train"], "test": splits["test"]}
    for m in setup["methods"]:
        s = pipeline.score(m, fixed, no_val)  # the config's τ needs no validation split
        assert s.tau == (0.25, "config", None)
        with pytest.raises(ValueError, match="no 'val' split"):
            pipeline.score(m, CFG, no_val)


def test_fit_trains_ours_and_a_baseline(setup, tmp_path):
    splits = setup["splits"]
    ours = pipeline.fit("ours", CFG, splits, seed=1, out=tmp_path / "ours")
    assert isinstance(ours, pipeline.Ours) and (tmp_path / "ours" / "checkpoint.npz").is_file()
    base = pipeline.fit("gcn_gm", CFG, splits, seed=1, steps=1)
    assert isinstance(base, pipeline.Baseline) and base.name == "gcn_gm"
    with pytest.raises(ValueError, match="unknown method"):
        pipeline.fit("nope", CFG, splits, seed=0)


def test_a_baseline_run_folder_is_reused_resumed_or_refused(setup, tmp_path):
    splits, out = setup["splits"], tmp_path / "gcn"
    first = pipeline.fit("gcn_gm", CFG, splits, seed=1, steps=3, out=out)
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3 and (out / "checkpoint.npz").is_file()
    again = pipeline.fit("gcn_gm", CFG, splits, seed=1, steps=3, out=out)  # loaded, not trained
    assert (out / "metrics.jsonl").read_text().splitlines() == lines
    for a, b in zip(jax.tree.leaves(first.params), jax.tree.leaves(again.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # fewer steps than the folder holds: another run, refused
    with pytest.raises(ValueError, match=r"holds another run \(steps differ\)"):
        pipeline.fit("gcn_gm", CFG, splits, seed=1, steps=2, out=out)
    # more: continued (a step's batch is a prefix of the same seeded order, constant lr),
    # the same parameters as a run of 5 steps from the start
    longer = pipeline.fit("gcn_gm", CFG, splits, seed=1, steps=5, out=out)
    assert (out / "metrics.jsonl").read_text().splitlines()[:3] == lines
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 5
    fresh = pipeline.fit("gcn_gm", CFG, splits, seed=1, steps=5, out=tmp_path / "fresh")
    for a, b in zip(jax.tree.leaves(longer.params), jax.tree.leaves(fresh.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match=r"\(seed differ\)"):
        pipeline.fit("gcn_gm", CFG, splits, seed=2, steps=5, out=out)
    other = splits["train"]._replace(
        ego=splits["train"].ego._replace(feat=splits["train"].ego.feat + 1)
    )
    with pytest.raises(ValueError, match=r"\(train_sample differ\)"):  # same runs and steps
        pipeline.fit("gcn_gm", CFG, splits | {"train": other}, seed=1, steps=5, out=out)


def test_a_finished_run_of_ours_is_loaded_and_another_retrained(setup, tmp_path):
    from acoid_jax import run_folders

    splits, out = setup["splits"], tmp_path / "ours"
    cfg = config.apply_overrides(CFG, ["--train.steps", "2"])
    assert "no checkpoint" in run_folders.ours_status(out, cfg, splits["train"])
    first = pipeline.fit("ours", cfg, splits, seed=1, out=out)
    lines = (out / "metrics.jsonl").read_text().splitlines()
    seeded = config.update(cfg, "train", "seed", 1)
    assert run_folders.ours_status(out, seeded, splits["train"]) == ""
    again = pipeline.fit("ours", cfg, splits, seed=1, out=out)  # loaded, not trained
    assert (out / "metrics.jsonl").read_text().splitlines() == lines
    for a, b in zip(jax.tree.leaves(first.params), jax.tree.leaves(again.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = splits["train"]._replace(
        ego=splits["train"].ego._replace(feat=splits["train"].ego.feat + 1)
    )
    assert "other data" in run_folders.ours_status(out, seeded, other)
    assert "train.seed differ" in run_folders.ours_status(out, cfg, splits["train"])
    lr = config.update(seeded, "train", "lr", 0.5)
    assert "train.lr differ" in run_folders.ours_status(out, lr, splits["train"])
    assert run_folders.ours_resume_step(out, lr, splits["train"]) is None
    # bookkeeping (when to evaluate / checkpoint) is not another run
    quiet = config.apply_overrides(seeded, ["--train.eval_every", "7", "--train.out", "x"])
    assert run_folders.ours_status(out, quiet, splits["train"]) == ""
    longer = config.update(seeded, "train", "steps", 4)
    assert "train.steps differ" in run_folders.ours_status(out, longer, splits["train"])
    assert run_folders.ours_resume_step(out, longer, splits["train"]) == 2
    assert run_folders.ours_resume_step(out, longer, other) is None  # other data
    extended = pipeline.fit("ours", longer, splits, seed=1, out=out)  # continued from 2
    assert lines == (out / "metrics.jsonl").read_text().splitlines()[:2]
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 4
    fresh = pipeline.fit("ours", longer, splits, seed=1, out=tmp_path / "fresh")
    for a, b in zip(jax.tree.leaves(extended.params), jax.tree.leaves(fresh.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    # with a schedule the step budget shapes the learning rate: not continued
    sched = config.apply_overrides(longer, ["--train.warmup", "1"])
    assert run_folders.ours_resume_step(out, sched, splits["train"]) is None
    pipeline.fit("ours", lr, splits, seed=1, out=out)  # another run: trained over
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 2


def test_fit_takes_baseline_options_and_chooses_bdgm_rejection_on_val(setup):
    splits, small = setup["splits"], {"width": 8, "kernel_size": 3, "mc_samples": 2}
    got = pipeline.fit("bdgm", CFG, splits, seed=1, steps=1, options=small)
    assert got.cfg.width == 8 and got.params["net"]["final"]["w"].shape[-1] == 8
    u, tau, _ = protocol.choose_reject(
        got.module, got.params, dataclasses.replace(got.cfg, reject_threshold=1.0),
        splits["val"].pair, pipeline.operating_point(CFG), seed=2, k_max=32,
    )  # fmt: skip
    assert got.cfg.reject_threshold == u and u in protocol.REJECT_GRID
    assert pipeline.choose_tau(got, CFG, splits, seed=1).value == tau  # the joint choice's τ
    fixed = pipeline.fit(
        "bdgm", CFG, splits, seed=1, steps=1, options=small | {"reject_threshold": 0.7}
    )
    assert fixed.cfg.reject_threshold == 0.7  # set by the caller: not chosen
    no_val = pipeline.fit("bdgm", CFG, {"train": splits["train"]}, seed=1, steps=1, options=small)
    assert no_val.cfg.reject_threshold == 1.0


def test_splits_of_a_built_dataset(setup, tmp_path):
    data.write_dataset(tmp_path / "ds", setup["splits"], DATA, "synthetic")
    got = pipeline.splits(CFG, tmp_path / "ds")
    assert list(got) == ["train", "val", "test"]
    assert got["val"].size == setup["splits"]["val"].size
    assert list(pipeline.splits(CFG, tmp_path / "ds", ["test"])) == ["test"]


def test_splits_take_the_last_frames_of_a_longer_window(setup, tmp_path):
    data.write_dataset(tmp_path / "ds", setup["splits"], DATA, "synthetic")
    have = setup["splits"]["val"].ego.mask.shape[1]
    said = []
    short = config.apply_overrides(CFG, ["--data.window", str(have - 1)])
    got = pipeline.splits(short, tmp_path / "ds", ["val"], log=said.append)["val"]
    assert got.ego.mask.shape[1] == got.collab.feat.shape[1] == have - 1
    np.testing.assert_array_equal(got.ego.feat, setup["splits"]["val"].ego.feat[:, 1:])
    assert "using the last" in said[0]
    long = config.apply_overrides(CFG, ["--data.window", str(have + 1)])
    with pytest.raises(data.DataError, match=f"windows of {have} frames"):
        pipeline.splits(long, tmp_path / "ds", ["val"])


def test_eval_splits_are_cut_to_the_window_the_model_was_trained_on(setup, tmp_path, capsys):
    data.write_dataset(tmp_path / "ds", setup["splits"], DATA, "synthetic")  # windows of 3
    meta = {
        "feat_dim": 8,
        "config": config.to_dict(config.apply_overrides(CFG, ["--data.window", "2"])),
    }
    got, _ = eval_inputs.load_eval_splits(tmp_path / "ds", ["val"], meta)
    assert got["val"].ego.mask.shape[1] == 2 and "using the last 2" in capsys.readouterr().err
    np.testing.assert_array_equal(got["val"].collab.obj, setup["splits"]["val"].collab.obj[:, 1:])
    meta["config"] = config.to_dict(config.apply_overrides(CFG, ["--data.window", "4"]))
    got, _ = eval_inputs.load_eval_splits(tmp_path / "ds", ["val"], meta)
    assert got["val"].ego.mask.shape[1] == 3 and capsys.readouterr().err == ""  # as it is
