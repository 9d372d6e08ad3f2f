"""Learning-free references and diagnostics: known answers, by-hand AUCs, and a trained
model that must beat the current-frame reference by a margin."""

import numpy as np
import pytest

from acoid_jax import config as C
from acoid_jax import data, diagnostics, train
from acoid_jax.graph import STGraph
from acoid_jax.sharing import Embeddings, PairEmbeddings


def _window(frames_feat, obj):
    """One window: frames_feat [T, O, F] all valid, obj [O] the same in every frame."""
    feat = np.asarray(frames_feat, np.float32)
    t, o, _ = feat.shape
    return STGraph(
        feat=feat[None],
        pos=np.zeros((1, t, o, 3), np.float32),
        mask=np.ones((1, t, o), bool),
        obj=np.broadcast_to(np.asarray(obj, np.int32), (1, t, o)).copy(),
    )


def two_object_pair():
    """Objects a = (1, 0), b = (0, 1). The ego sees both exactly in all 3 frames; the
    collaborator sees them exactly in frames 0-1, but in the current frame a looks more
    like b and b more like a. So the current frame matches both wrong, while the temporal
    mean ((2.4, 0.6) / 3 for a) matches both right."""
    a, b = [1.0, 0.0], [0.0, 1.0]
    ego = _window([[a, b]] * 3, [10, 11])
    col = _window([[a, b], [a, b], [[0.4, 0.6], [0.6, 0.4]]], [10, 11])
    return data.PairData(ego, col, np.zeros(1, np.int32), np.zeros(1, np.int32))


def test_temporal_mean_is_exactly_right_where_the_current_frame_is_wrong():
    pair = two_object_pair()
    cur = diagnostics.reference_embeddings(pair, "appearance", "appearance")
    mean = diagnostics.reference_embeddings(pair, "appearance_mean", "appearance")
    assert diagnostics.node_accuracy(cur) == 0.0
    assert diagnostics.node_accuracy(mean) == 1.0
    np.testing.assert_allclose(np.linalg.norm(np.asarray(mean.col.m), axis=-1), 1.0, rtol=1e-6)
    expect = np.array([2.4, 0.6]) / np.linalg.norm([2.4, 0.6])
    np.testing.assert_allclose(np.asarray(mean.col.m)[0, 0], expect, rtol=1e-6)
    # z is the normalised mean of the valid m
    np.testing.assert_allclose(np.asarray(cur.ego.z)[0], [2**-0.5, 2**-0.5], rtol=1e-6)


def test_reference_uses_only_the_appearance_part_and_valid_frames():
    pair = two_object_pair()
    from acoid_jax.sim.sensor import CLASS_NAMES

    extra = len(CLASS_NAMES) + 3

    def junk(g):
        return g._replace(
            feat=np.concatenate([g.feat, 50 * np.ones(g.feat.shape[:-1] + (extra,))], -1)
        )

    wide = pair._replace(ego=junk(pair.ego), collab=junk(pair.collab))
    a = diagnostics.reference_embeddings(pair, "appearance_mean", "appearance")
    b = diagnostics.reference_embeddings(wide, "appearance_mean", "appearance+class+size")
    np.testing.assert_allclose(np.asarray(a.col.m), np.asarray(b.col.m), rtol=1e-6)
    # a masked frame of garbage does not enter the mean
    col = pair.collab
    feat, mask = col.feat.copy(), col.mask.copy()
    feat[0, 0], mask[0, 0] = 1e4, False
    masked = pair._replace(collab=col._replace(feat=feat, mask=mask))
    m = np.asarray(diagnostics.reference_embeddings(masked, "appearance_mean", "appearance").col.m)
    expect = np.array([1.4, 0.6]) / np.linalg.norm([1.4, 0.6])
    np.testing.assert_allclose(m[0, 0], expect, rtol=1e-6)
    with pytest.raises(ValueError, match="unknown reference"):
        diagnostics.reference_embeddings(pair, "colour", "appearance")


def test_auc_by_hand():
    # pairs (pos, neg): (0.35 > 0.1), (0.35 < 0.4), (0.8 > 0.1), (0.8 > 0.4) -> 3 / 4
    assert diagnostics.auc([0.1, 0.4, 0.35, 0.8], [False, False, True, True]) == 0.75
    assert diagnostics.auc([0.5, 0.5], [True, False]) == 0.5  # a tie counts one half
    assert diagnostics.auc([0.2, 0.5, 0.5, 0.9], [False, True, False, True]) == 0.875
    assert np.isnan(diagnostics.auc([0.1, 0.2], [True, True]))


def test_retrieval_auc_by_hand():
    """Ego nodes (ids 1, 2, 3) scored against the collaborator's z, collaborator nodes
    (ids 2, 9) against the ego's z; id 2 is the only covisible object."""

    def side(m, obj, z):
        m = np.asarray(m, np.float32)[None]
        return Embeddings(m, np.ones(m.shape[:2], bool), np.asarray(z, np.float32)[None],
                          np.asarray(obj, np.int32)[None])  # fmt: skip

    ego = side([[1, 0], [0, 1], [0.6, 0.8]], [1, 2, 3], [1, 0])
    col = side([[0, 1], [1, 0]], [2, 9], [0, 1])
    # ego vs z_col = (0, 1): scores 0, 1 (pos), 0.8; col vs z_ego = (1, 0): 0 (pos), 1
    # pooled positives {1, 0}, negatives {0, 0.8, 1}: wins 1>0 (1) + 1>0.8 (1) + 1=1 (0.5)
    # + 0=0 (0.5) = 3 of 6
    got = diagnostics.retrieval_auc(PairEmbeddings(ego, col))
    assert got == pytest.approx(3 / 6)


def test_trained_model_beats_current_frame_reference_on_synthetic_data(tmp_path):
    """Nuisance feature dimensions ruin the raw appearance; a short contrastive training
    must learn to ignore them and clear the reference by a wide margin."""
    kw = dict(window=3, slots=6, feat_dim=8, noise=0.3, nuisance=8)
    tr, va = data.synthetic_pairs(320, seed=0, **kw), data.synthetic_pairs(48, seed=1, **kw)
    cfg = C.apply_overrides(
        C.Config(),
        ["--model.in_proj", "16", "--model.width", "16", "--model.heads", "2"]
        + ["--model.layers", "1", "--model.distance_scale", "1", "--train.batch", "8"]
        + ["--train.lr", "1e-2", "--train.steps", "200", "--train.loss", "contrastive"]
        + ["--train.eval_every", "100", "--train.checkpoint_every", "1000"],
    )
    res = train.train(cfg, tr, va, tmp_path, quiet=True)
    last = res.history[-1]
    ref = diagnostics.diagnose(diagnostics.reference_embeddings(va, "appearance", "appearance"))
    assert last["val_node_acc"] > ref["node_acc"] + 0.25, (last, ref)
    # Covisibility is random in this synthetic street (no geometry decides it), so the
    # AUC is only checked to be logged at every evaluation.
    assert all(0.0 < res.history[i]["val_retrieval_auc"] < 1.0 for i in (99, 199))


def test_plateau_step_is_the_first_evaluation_no_later_one_beats():
    rows = [{"step": 0, "loss": 1.0}] + [
        {"step": s, "val_node_acc": a}
        for s, a in ((100, 0.5), (200, 0.70), (300, 0.703), (400, 0.69), (500, 0.704))
    ]
    assert diagnostics.plateau_step(rows) == 200  # later gains <= 0.5 points
    rows.append({"step": 600, "val_node_acc": 0.72})
    assert diagnostics.plateau_step(rows) == 600
    with pytest.raises(ValueError, match="no evaluated rows"):
        diagnostics.plateau_step([{"step": 1, "loss": 0.0}])
    # any evaluated key: here the AUC keeps rising after node accuracy has levelled
    for r, auc in zip(rows[1:], (0.6, 0.7, 0.75, 0.77, 0.772, 0.79), strict=True):
        r["val_retrieval_auc"] = auc
    rows[-1]["val_node_acc"] = 0.70
    assert diagnostics.plateau_step(rows) == 200
    assert diagnostics.plateau_step(rows, "val_retrieval_auc") == 600
    assert diagnostics.plateau_step(rows[:-1], "val_retrieval_auc") == 400
    with pytest.raises(ValueError, match="val_retrieval_auc"):
        diagnostics.plateau_step(rows[:1], "val_retrieval_auc")


def _loop_ceilings(pairs):
    """retrieval_ceilings by a plain loop over pairs and nodes."""
    out = {}
    for kind in diagnostics.RETRIEVAL_QUERIES:
        scores, labels = [], []
        for own, other in ((pairs.col, pairs.ego), (pairs.ego, pairs.col)):
            for p in range(own.m.shape[0]):
                valid = [j for j in range(other.m.shape[1]) if other.mask[p, j]]
                mine = [own.obj[p, i] for i in range(own.m.shape[1]) if own.mask[p, i]]
                cov = [j for j in valid if other.obj[p, j] >= 0 and other.obj[p, j] in mine]
                for i in range(own.m.shape[1]):
                    if not own.mask[p, i]:
                        continue
                    m = np.asarray(own.m[p, i], np.float64)
                    if kind == "z":
                        s = m @ other.z[p]
                    elif kind == "any_node":
                        s = max(m @ other.m[p, j] for j in valid)
                    else:
                        pick = valid if kind == "mean" else cov
                        q = np.zeros(len(m))
                        for j in pick:
                            q += other.m[p, j]
                        s = m @ (q / max(np.linalg.norm(q), 1e-12))
                    hit = own.obj[p, i] >= 0 and own.obj[p, i] in [other.obj[p, j] for j in valid]
                    scores.append(s)
                    labels.append(hit)
        out[kind] = diagnostics.auc(np.array(scores), np.array(labels))
    return out


def test_retrieval_ceilings_match_a_loop_and_know_the_easy_answers():
    rng = np.random.default_rng(4)
    p, o, d = 3, 5, 4

    def side():
        m = rng.normal(size=(p, o, d)).astype(np.float32)
        m /= np.linalg.norm(m, axis=-1, keepdims=True)
        mask = rng.random((p, o)) < 0.8
        obj = np.where(mask, rng.integers(0, 7, (p, o)), -1).astype(np.int32)
        z = rng.normal(size=(p, d)).astype(np.float32)
        return Embeddings(m, mask, z / np.linalg.norm(z, axis=-1, keepdims=True), obj)

    pairs = PairEmbeddings(side(), side())
    got, want = diagnostics.retrieval_ceilings(pairs), _loop_ceilings(pairs)
    assert got.keys() == want.keys()
    for k in got:
        assert got[k] == pytest.approx(want[k], abs=1e-6), k
    assert got["z"] == pytest.approx(diagnostics.retrieval_auc(pairs))
    # one-hot embeddings of the object ids: a node's best match on the other side is
    # itself exactly when it is covisible, so "any_node" and "oracle" are perfect
    eye = np.eye(8, dtype=np.float32)
    ego = Embeddings(eye[[[0, 1, 2, 5]]], np.array([[1, 1, 1, 0]], bool),
                     eye[[3]], np.array([[0, 1, 2, -1]], np.int32))  # fmt: skip
    col = Embeddings(eye[[[1, 2, 3, 4]]], np.ones((1, 4), bool), eye[[0]],
                     np.array([[1, 2, 3, 4]], np.int32))  # fmt: skip
    easy = diagnostics.retrieval_ceilings(PairEmbeddings(ego, col))
    assert easy["any_node"] == 1.0 and easy["oracle"] == 1.0
    assert easy["z"] < 1.0  # z' points at an object the other side does not see


def test_match_contrast_by_hand():
    # ego objects 0, 1; collaborator objects 1, 2 and a padded slot (its garbage ignored)
    ego = Embeddings(np.array([[[1.0, 0.0], [0.6, 0.8]]], np.float32), np.ones((1, 2), bool),
                     np.zeros((1, 2), np.float32), np.array([[0, 1]], np.int32))  # fmt: skip
    col_m = np.array([[[0.6, 0.8], [0.0, 1.0], [9.0, 9.0]]], np.float32)
    col = Embeddings(col_m, np.array([[True, True, False]]), np.zeros((1, 2), np.float32),
                     np.array([[1, 2, -1]], np.int32))  # fmt: skip
    got = diagnostics.match_contrast(PairEmbeddings(ego, col))
    # the match (ego 1, col 0) has cosine 1; the others are 0.6, 0.0 and 0.8
    others = np.array([0.6, 0.0, 0.8])
    assert got["match_mean"] == pytest.approx(1.0)
    assert got["nonmatch_mean"] == pytest.approx(others.mean())
    assert got["nonmatch_std"] == pytest.approx(others.std())
    assert got["contrast"] == pytest.approx(1.0 / others.std())


def test_auc_ceiling_script_scores_a_finished_run(tmp_path, monkeypatch, capsys):
    """experiments/auc_ceiling.py loads a finished run and a dataset's split and writes
    one row per seed (its "z" column is the run's own retrieval AUC) and the reference's."""
    from _scripts import call, rows

    from acoid_jax import eval_inputs
    from acoid_jax.embedding import embed_split

    kw = dict(window=3, slots=6, feat_dim=8, noise=0.3)
    splits = {"train": data.synthetic_pairs(64, seed=0, **kw)}
    splits["test"] = data.synthetic_pairs(24, seed=1, **kw)
    data.write_dataset(tmp_path / "ds", splits, C.DataConfig(window=3), "syn")
    cfg = C.apply_overrides(
        C.Config(),
        ["--model.in_proj", "8", "--model.width", "8", "--model.heads", "2"]
        + ["--model.layers", "1", "--train.batch", "8", "--train.steps", "3"]
        + ["--train.checkpoint_every", "3", "--train.eval_every", "1000"]
        + ["--data.features", "appearance"],
    )
    folder = tmp_path / "w" / "runs" / "tag" / "normal-1-s4"
    train.train(cfg, splits["train"], None, folder, quiet=True)
    out = tmp_path / "r"
    call("auc_ceiling.py", "--data", f"normal-1={tmp_path / 'ds'}", "--runs", "tag",
         "--work", tmp_path / "w", "--out", out, "--scenarios", "normal-1",
         "--seeds", "4", "--tag", "t", monkeypatch=monkeypatch, capsys=capsys)  # fmt: skip
    got = rows(out / "t.csv")
    assert [(r["model"], r["seed"]) for r in got] == [("ref_appearance_mean", ""), ("ours", "4")]
    params, saved, _ = eval_inputs.load_checkpoint(folder)
    want = diagnostics.retrieval_ceilings(embed_split(params, saved.model, splits["test"]))
    for k in diagnostics.RETRIEVAL_QUERIES:
        assert float(got[1][f"auc_{k}"]) == pytest.approx(want[k], abs=1e-6)
    contrast = diagnostics.match_contrast(embed_split(params, saved.model, splits["test"]))
    assert float(got[1]["contrast"]) == pytest.approx(contrast["contrast"], rel=1e-6)
    assert "best single node" in (out / "t.md").read_text()
