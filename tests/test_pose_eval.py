"""Pose and fusion metrics of the evaluation (acoid_jax.pose_eval, issue 15 item 4).

A synthetic dataset with known global poses, whose detections are the true positions in
each vehicle's frame; the embeddings are made perfect (m = one-hot of the object id), so
every shared covisible object is matched to the right ego node and the pose is exact.
"""

import importlib.util
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import checkpoint, config, data, evaluate, model, plots, pose_eval
from acoid_jax.graph import STGraph
from acoid_jax.pose import apply, relative_pose
from acoid_jax.pose_eval import PoseOptions
from acoid_jax.sharing import Embeddings, PairEmbeddings

P, O, N_OBJ, T, F = 6, 6, 12, 2, 8
MATCH = dict(method="softmax", scale=10.0)  # one-hot m: the right node gets ≈ 1, others 0
TAU = 0.5  # a received object the ego does not see has 1/n <= 1/4 everywhere: unmatched


def _to_local(pose, g):
    """A vehicle at global (x, y, z, yaw) sees g at R(-yaw)(g - (x, y)) (sim.sensor)."""
    c, s = np.cos(pose[3]), np.sin(pose[3])
    d = g[:, :2] - pose[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], g[:, 2]], 1)


def _dataset(n=P, seed=0) -> data.PairData:
    """Pairs with poses; ego and collaborator each see O of N_OBJ objects, >= 4 shared."""
    rng = np.random.default_rng(seed)
    latent = rng.normal(size=(N_OBJ, F)).astype(np.float32)
    sides = {"ego": [], "col": []}
    poses = {"ego": [], "col": []}
    for _ in range(n):
        # far from the origin (as a real map): positions stay exact only relative to the ego
        ego_pose = np.r_[rng.uniform(2000, 3000, 2), 0.0, rng.uniform(-np.pi, np.pi)]
        world = np.c_[ego_pose[:2] + rng.uniform(-30, 30, (N_OBJ, 2)), np.zeros(N_OBJ)]
        col_pose = ego_pose + np.r_[rng.uniform(-20, 20, 2), 0.0, rng.uniform(-np.pi, np.pi)]
        perm = rng.permutation(N_OBJ)
        shared = perm[:4]
        seen = {
            "ego": np.r_[shared, perm[4:6]][rng.permutation(O)],
            "col": np.r_[shared, perm[6:7]][rng.permutation(5)],  # 5 of 6 slots: padding
        }
        for k, pose in (("ego", ego_pose), ("col", col_pose)):
            ids = seen[k]
            pos = np.zeros((O, 3), np.float32)
            pos[: len(ids)] = _to_local(pose, world[ids])
            feat = np.zeros((O, F), np.float32)
            feat[: len(ids)] = latent[ids]
            obj = np.full(O, -1, np.int32)
            obj[: len(ids)] = ids
            mask = obj >= 0
            rep = lambda x: np.repeat(x[None], T, 0)  # noqa: E731
            sides[k].append((rep(feat), rep(pos), rep(mask), rep(obj)))
            poses[k].append(pose)
    graph = {k: STGraph(*(np.stack(f) for f in zip(*v, strict=True))) for k, v in sides.items()}
    return data.PairData(
        graph["ego"],
        graph["col"],
        np.zeros(n, np.int32),
        np.arange(n, dtype=np.int32),
        np.array(poses["ego"]),
        np.array(poses["col"]),
    )


def _perfect(d: data.PairData) -> PairEmbeddings:
    """m = one-hot of the object id (0 on padding), z = the normalised sum of m."""

    def side(g):
        mask, obj = jnp.asarray(g.mask[:, -1]), jnp.asarray(g.obj[:, -1])
        m = jax.nn.one_hot(jnp.where(mask, obj, -1), N_OBJ)
        z = m.sum(1) / jnp.linalg.norm(m.sum(1), axis=-1, keepdims=True)
        return Embeddings(m=m, mask=mask, z=z, obj=jnp.where(mask, obj, -1))

    return PairEmbeddings(ego=side(d.ego), col=side(d.collab))


@pytest.fixture(scope="module")
def ds():
    d = _dataset()
    return d, _perfect(d)


def test_ground_truth_matches_the_detections(ds):
    """The dataset is what it claims: the true pose maps col detections onto ego ones."""
    d, _ = ds
    inp = pose_eval.pose_inputs(d)
    true = jax.vmap(relative_pose)(inp.ego_pose, inp.col_pose)
    for p in range(P):
        t = jax.tree.map(lambda x, p=p: x[p], true)
        c_ids, e_ids = d.collab.obj[p, -1], list(d.ego.obj[p, -1])
        for j, i in enumerate(c_ids):
            if i >= 0 and i in e_ids:
                q = apply(t, inp.col_pos[p, j][None])[0]
                np.testing.assert_allclose(q, inp.ego_pos[p, e_ids.index(i)], atol=1e-3)


def test_perfect_embeddings_give_exact_poses_and_no_estimate_without_budget(ds):
    d, pairs = ds
    before = pose_eval.n_traces()
    # CoID's matches as putatives: 4 exact correspondences a pair (the default, every
    # received node, is tested below)
    kw = dict(options=PoseOptions(putative="matched"), **MATCH)
    full = pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", TAU, **kw)
    none = pose_eval.pose_metrics(d, pairs, [0, 0, 0], "ours", 0.3, **kw)
    assert pose_eval.n_traces() - before == 1  # two budgets and two τ: one program
    assert full["success_rate"] == 1.0 and full["no_estimate_rate"] == 0.0
    assert full["median_t_err_m"] < 1e-3 and full["median_yaw_err_deg"] < 1e-2
    assert full["correspondences_per_pair"] == 4.0 == full["inliers_per_pair"]
    assert full["success_by_rounds"] == [1.0, 1.0, 1.0]  # round 1 sends every col node
    f = full["fusion"]
    # every shared object merged into its own row, the col-only one added and gained
    assert f["n_merged"] == f["n_merged_correct"] == 4 * P and f["duplicates"] == 0
    assert f["n_added"] == f["gained"] == P and f["n_fused"] == (O + 1) * P
    assert f["merged_err_m"] < 1e-3
    assert none["success_rate"] == 0.0 and none["no_estimate_rate"] == 1.0
    assert none["median_t_err_m"] is None and none["correspondences_per_pair"] == 0.0
    assert none["fusion"]["n_fused"] == O * P and none["fusion"]["gained"] == 0
    json.dumps(full, allow_nan=False)  # strict JSON


def test_ransac_settings_are_arguments_of_one_program(ds):
    """Every node shared, CoID's matches as putatives: 4 exact correspondences a pair. At
    least 4 inliers: every pose; at least 5: no estimate; a narrower inlier threshold:
    every pose. RANSAC's settings are traced, so the three share one program."""
    d, pairs = ds
    matched = PoseOptions(putative="matched")
    pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", TAU, options=matched, **MATCH)
    before = pose_eval.n_traces()
    got = {
        opts: pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", TAU, options=opts, **MATCH)
        for opts in (matched._replace(min_inliers=4), matched._replace(min_inliers=5),
                     matched._replace(inlier_m=0.5))
    }  # fmt: skip
    assert pose_eval.n_traces() == before
    four, five, narrow = got.values()
    assert four["success_rate"] == 1.0 == narrow["success_rate"]
    assert five["no_estimate_rate"] == 1.0 and five["success_rate"] == 0.0


def test_received_putatives_recover_the_pose_that_tau_rejects(ds):
    """τ above every probability: CoID matches nothing, so the matched putatives give no
    estimate; with every received node as a putative (its best ego node) RANSAC keeps the
    4 shared objects and drops the collaborator-only one (its best ego node is arbitrary),
    and the pose is exact. The fused list merges CoID's matches only: none here."""
    d, pairs = ds
    strict = 1.0 - 1e-6
    narrow = PoseOptions(inlier_m=0.5, putative="matched")
    recv = narrow._replace(putative="received")
    kw = dict(options=narrow, **MATCH)
    matched = pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", strict, **kw)
    got = pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", strict, **{**kw, "options": recv})
    assert matched["no_estimate_rate"] == 1.0 and matched["correspondences_per_pair"] == 0.0
    assert got["success_rate"] == 1.0 and got["median_t_err_m"] < 1e-3
    assert got["correspondences_per_pair"] == 5.0 and got["inliers_per_pair"] == 4.0
    assert got["fusion"]["n_merged"] == 0
    # at the usual τ the same pose, the same merged rows, one more putative a pair
    base = pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", TAU, **kw)
    same = pose_eval.pose_metrics(d, pairs, [O, O, O], "ours", TAU, **{**kw, "options": recv})
    assert same["success_rate"] == base["success_rate"] == 1.0
    assert same["inliers_per_pair"] == base["inliers_per_pair"] == 4.0
    assert same["correspondences_per_pair"] == base["correspondences_per_pair"] + 1
    assert same["fusion"] == base["fusion"]
    with pytest.raises(ValueError, match="unknown putative"):
        pose_eval.pose_metrics(d, pairs, [O], "ours", TAU, options=PoseOptions(putative="all"))


def test_grid_over_budgets_and_rounds(ds, tmp_path):
    """Budget 2 per round: the collaborator has sent 2 nodes after rounds 1-2 (< 3 inliers:
    no estimate) and 4 after round 3; `ours` sends the 4 shared objects first (closest to
    the ego's z), so the pose is exact then."""
    d, pairs = ds
    g = pose_eval.pose_grid(d, pairs, [0, 2, O], 3, "ours", TAU, **MATCH)
    assert g.budgets.shape == (3, 3) and g.success_rate.shape == (3, 3)
    np.testing.assert_array_equal(g.success_rate[0], 0.0)
    np.testing.assert_array_equal(g.no_estimate_rate[0], 1.0)
    np.testing.assert_array_equal(g.success_rate[2], 1.0)
    np.testing.assert_array_equal(g.no_estimate_rate[1, :2], 1.0)
    assert g.success_rate[1, 2] == 1.0 and g.n_pairs == P
    assert (g.fusion["n_corr"][1] <= g.fusion["n_corr"][2]).all()
    # the random policy with a budget that shares everything is exact too
    r = pose_eval.pose_grid(d, pairs, [O], 1, "random", TAU, seed=3, **MATCH)
    assert r.success_rate.tolist() == [[1.0]]
    if importlib.util.find_spec("matplotlib"):  # the Fig. 4-style heat map
        path = plots.plot_pose_grid({"ours": g, "ours again": g}, tmp_path / "pose.png")
        assert path.stat().st_size > 0


def test_dataset_without_poses_is_a_clear_error(ds):
    plain = data.synthetic_pairs(2, window=2, slots=O, feat_dim=F)
    with pytest.raises(data.DataError, match="ground-truth poses.*build it again"):
        pose_eval.pose_inputs(plain)
    d, pairs = ds
    with pytest.raises(ValueError, match="same pairs"):
        pose_eval.pose_metrics(d.take(np.arange(2)), pairs, [O], "ours", TAU)


def test_evaluate_cli_pose_flag(tmp_path, capsys):
    # in_proj 8: not test_evaluate.MODEL, whose embedding program counts its own traces
    model_cfg = config.ModelConfig(in_proj=8, width=16, heads=2, layers=1)
    data_cfg = config.DataConfig(features="appearance")
    cfg = config.Config(
        data=data_cfg, model=model_cfg, sharing=config.SharingConfig(budget=2, rounds=2)
    )
    d = _dataset(8, seed=1)
    data.write_dataset(tmp_path / "ds", {"val": d, "test": d}, data_cfg, "posed")
    data.write_dataset(
        tmp_path / "plain",
        {"test": data.synthetic_pairs(8, window=T, slots=O, feat_dim=F)},
        data_cfg,
        "plain",
    )
    params = model.init(jax.random.key(0), model_cfg, F)
    meta = {"config": config.to_dict(cfg), "feat_dim": F, "step": 0, "manifest_hash": ""}
    checkpoint.save(tmp_path / "ck.npz", {"params": params}, meta)
    out = tmp_path / "e.json"
    args = ["--checkpoint", str(tmp_path / "ck.npz"), "--batch", "8", "--tau", "0.5"]
    pose = ["--pose", "--policy", "ours,random", "--out", str(out)]
    rc = evaluate.main([*args, "--data", str(tmp_path / "ds"), *pose])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert set(doc["pose"]) == {"ours", "random"}
    for e in doc["pose"].values():
        assert 0.0 <= e["success_rate"] <= 1.0 and e["pairs"] == 8
        assert e["success_rate"] + e["no_estimate_rate"] <= 1.0
    printed = capsys.readouterr().out
    assert "| policy | pose success |" in printed and "pose success" in doc["table"]
    rc = evaluate.main([*args, "--data", str(tmp_path / "plain"), "--pose"])
    assert rc == 2 and "ground-truth poses" in capsys.readouterr().err
