"""Datasets from real (tiny) SUMO logs: pairs, static shapes, splits by run, cache."""

import json

import numpy as np
import pytest

from acoid_jax import config as C
from acoid_jax import data


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tinysim")
    cfg = C.apply_overrides(
        C.Config(),
        [
            "--sim.seconds",
            "6",
            "--sim.workers",
            "1",
            "--sim.logs",
            str(root / "logs"),
            "--data.cache",
            str(root / "cache"),
            "--data.train_seeds",
            "0",
            "--data.val_seeds",
            "1",
            "--data.test_seeds",
            "2",
            "--data.stride",
            "2",
            "--data.slots",
            "24",
        ],
    )
    logs = data.ensure_logs(cfg, log=lambda *_: None)
    return cfg, logs


def test_logs_are_simulated_once_and_named_by_what_they_depend_on(tiny):
    cfg, logs = tiny
    assert [p.name for p in logs["train"]] == ["normal-1-s0-6s-camera-10hz.mcap"]
    assert all(p.is_file() for ps in logs.values() for p in ps)
    said = []
    again = data.ensure_logs(cfg, log=said.append)
    assert again == logs and said == []  # nothing re-simulated


def test_pairs_from_a_real_log(tiny):
    cfg, logs = tiny
    items, counts = data.pairs_from_log(logs["train"][0], cfg.data, run=0)
    assert items and counts.pairs == len(items)
    t, o = cfg.data.window, cfg.data.slots
    for ego, col, run, step in items:
        assert run == 0 and step % cfg.data.stride == 0
        for g in (ego, col):
            assert g.feat.shape[:2] == (t, o) and g.mask.shape == (t, o)
            assert (g.obj[~g.mask] == -1).all() and not g.feat[~g.mask].any()
        e = set(ego.obj[-1][ego.mask[-1] & (ego.obj[-1] >= 0)].tolist())
        c = set(col.obj[-1][col.mask[-1] & (col.obj[-1] >= 0)].tolist())
        assert e & c, "every pair shares at least one covisible object"
    mean_cov = counts.covisible / counts.windows
    assert mean_cov >= 1 and mean_cov <= counts.objects / counts.windows


def test_a_slot_holds_one_track_across_frames(tiny):
    """Slot = local track: a slot's true object only changes on a tracker id switch."""
    cfg, logs = tiny
    items, _ = data.pairs_from_log(logs["train"][0], cfg.data, run=0)
    changes = total = 0
    for ego, _, _, _ in items:
        for s in range(ego.obj.shape[1]):
            ids = ego.obj[:, s][ego.mask[:, s] & (ego.obj[:, s] >= 0)]
            total += len(ids) > 1
            changes += len(set(ids.tolist())) > 1
    assert total > 0 and changes / total < 0.05


def test_build_splits_by_run_and_caches(tiny):
    cfg, logs = tiny
    folder, manifest = data.build(logs, cfg.data, "tiny", log=lambda *_: None)
    assert set(manifest["splits"]) == {"train", "val", "test"}
    for split, seeds in (("train", {0}), ("val", {1}), ("test", {2})):
        d = data.load_split(folder / manifest["splits"][split])
        assert set(np.unique(d.run).tolist()) == seeds  # never frames of one run in two splits
        assert manifest["counts"][split]["pairs"] == d.size
        assert (
            len(manifest["sources"][split]) == 1
            and len(manifest["sources"][split][0]["sha256"]) == 64
        )
    said = []
    again, _ = data.build(logs, cfg.data, "tiny", log=said.append)
    assert again == folder and "reusing" in said[0]
    other, _ = data.build(
        logs, C.apply_overrides(cfg, ["--data.window", "3"]).data, "tiny", log=lambda *_: None
    )
    assert other != folder  # another config never reuses a stale dataset
    saved = json.loads((folder / "manifest.json").read_text())
    assert saved["config"]["window"] == cfg.data.window


def test_overflow_is_counted(tiny):
    cfg, logs = tiny
    small = C.apply_overrides(cfg, ["--data.slots", "4"]).data
    items, counts = data.pairs_from_log(logs["train"][0], small, run=0)
    assert counts.dropped_tracks > 0 and counts.dropped_nodes >= counts.dropped_tracks
    assert all(ego.mask.shape[1] == 4 for ego, *_ in items)
    assert "overflow drops" in data.summary_line("train", counts)


@pytest.mark.parametrize("slots", [24, 4])  # 4: with overflow drops
def test_last_frames_of_a_longer_window_equal_a_rebuild(tiny, slots):
    """One dataset at T = 5 serves every shorter window: its last 3 frames are bitwise
    the graphs built at T = 3 (same pairs, slots, overflow)."""
    from acoid_jax.graph import last_frames

    cfg, logs = tiny
    long = C.apply_overrides(cfg, ["--data.slots", str(slots), "--data.window", "5"]).data
    short = C.apply_overrides(cfg, ["--data.slots", str(slots), "--data.window", "3"]).data
    a, _ = data.pairs_from_log(logs["train"][0], long, run=0)
    b, _ = data.pairs_from_log(logs["train"][0], short, run=0)
    assert len(a) == len(b) > 0
    differs = 0
    for (ea, ca, *pa), (eb, cb, *pb) in zip(a, b, strict=True):
        assert pa == pb
        for ga, gb in ((ea, eb), (ca, cb)):
            differs += bool(ga.mask[:2].any())
            for x, y in zip(last_frames(ga, 3), gb, strict=True):
                np.testing.assert_array_equal(x, y)
    assert differs > 0  # the first two frames held something the short window drops
    batch = data.stack_pairs(a)
    assert last_frames(batch.ego, 3).mask.shape == (len(a), 3, slots)
    with pytest.raises(ValueError, match="last 6 frames"):
        last_frames(batch.ego, 6)


def test_overlapping_splits_rejected(tiny):
    cfg, _ = tiny
    bad = C.apply_overrides(cfg, ["--data.val_seeds", "0"])
    with pytest.raises(C.ConfigError, match="must not share simulation runs"):
        data.ensure_logs(bad)


def test_corrupt_or_missing_split(tmp_path):
    d = data.synthetic_pairs(4, window=2, slots=3, feat_dim=2)
    data.write_dataset(tmp_path, {"train": d}, C.DataConfig(), "syn")
    back = data.load_split(tmp_path / "train.npz")
    for a, b in zip(d.ego, back.ego, strict=True):
        np.testing.assert_array_equal(a, b)
    blob = (tmp_path / "train.npz").read_bytes()
    (tmp_path / "train.npz").write_bytes(blob[:100])
    with pytest.raises(data.DataError, match="train.npz is corrupt"):
        data.load_split(tmp_path / "train.npz")
    with pytest.raises(data.DataError, match="not found"):
        data.load_split(tmp_path / "nope.npz")
    with pytest.raises(data.DataError, match="missing manifest"):
        data.read_manifest(tmp_path / "none")


def test_synthetic_pairs_shapes():
    d = data.synthetic_pairs(5, window=3, slots=6, feat_dim=4, nuisance=2)
    assert d.ego.feat.shape == (5, 3, 6, 6) and d.collab.mask.shape == (5, 3, 6)
    assert d.size == 5 and d.take(np.array([1, 3])).size == 2


# ----------------------------------------------------------------- the dataset command


def _flags(cfg):
    return [
        "--sim.seconds", "6", "--sim.workers", "1", "--sim.logs", cfg.sim.logs,
        "--data.cache", cfg.data.cache, "--data.train_seeds", "0", "--data.val_seeds", "1",
        "--data.test_seeds", "2", "--data.stride", "2", "--data.slots", "24",
    ]  # fmt: skip


def test_dataset_command_builds_from_a_scenario_then_reuses_it(tiny, capsys):
    from acoid_jax import dataset

    cfg, logs = tiny
    assert dataset.main(_flags(cfg)) == 0
    out = capsys.readouterr().out
    folder = out.strip().splitlines()[-1].removeprefix("dataset: ")
    expect, _ = data.build(logs, cfg.data, "normal-1", log=lambda *_: None)
    assert folder == str(expect)  # the same folder train and every experiment read
    assert dataset.main([*_flags(cfg), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["folder"] == folder and doc["counts"]["train"]["pairs"] > 0
    assert isinstance(data.load_split(expect / "train.npz").ego.feat, np.memmap)  # mappable
    mtime = (expect / "train.npz").stat().st_mtime_ns
    assert dataset.main(_flags(cfg)) == 0 and "reusing" in capsys.readouterr().out
    assert (expect / "train.npz").stat().st_mtime_ns == mtime  # reused, not rebuilt


def test_dataset_command_from_logs_and_bad_logs(tiny, tmp_path, capsys):
    from acoid_jax import dataset

    cfg, logs = tiny
    cache = ["--data.cache", str(tmp_path / "c"), "--data.stride", "2", "--data.slots", "24"]
    args = ["--train", str(logs["train"][0]), "--test", str(logs["test"][0]), "--name", "mine"]
    assert dataset.main([*args, *cache]) == 0
    folder = capsys.readouterr().out.strip().splitlines()[-1].removeprefix("dataset: ")
    manifest = data.read_manifest(folder)
    assert set(manifest["splits"]) == {"train", "test"} and "mine-" in folder
    before = sorted(p.name for p in (tmp_path / "c").iterdir())
    missing = tmp_path / "nope.mcap"
    assert dataset.main(["--train", str(missing), *cache]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "nope.mcap" in err[0]
    assert dataset.main(["--val", str(logs["val"][0]), *cache]) == 2  # no train split
    assert "--train" in capsys.readouterr().err
    same = str(logs["train"][0])
    assert dataset.main(["--train", same, "--test", same, *cache]) == 2
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == before  # nothing written
