"""Memory-mapped splits: the same values as in RAM, old caches still load, damage is a
DataError, training through the mapped split is bitwise the same."""

import json
import warnings

import jax
import numpy as np
import pytest

from acoid_jax import config as C
from acoid_jax import data, dataset, npzmap, train


def _fields(d: data.PairData):
    return [*d.ego, *d.collab, d.run, d.step, d.ego_pose, d.col_pose]


def assert_same(a: data.PairData, b: data.PairData):
    for x, y in zip(_fields(a), _fields(b), strict=True):
        assert (x is None) == (y is None)
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def with_poses(d: data.PairData, seed=0) -> data.PairData:
    rng = np.random.default_rng(seed)
    return d._replace(ego_pose=rng.normal(size=(d.size, 4)), col_pose=rng.normal(size=(d.size, 4)))


def old_save_split(path, d: data.PairData):
    """A split as the caches before 2026-12-15 hold it: np.savez_compressed."""
    arrays = {f"ego_{k}": v for k, v in zip(data._FIELDS, d.ego, strict=True)}
    arrays |= {f"col_{k}": v for k, v in zip(data._FIELDS, d.collab, strict=True)}
    arrays |= {"run": d.run, "step": d.step}
    if d.ego_pose is not None:
        arrays |= {"ego_pose": d.ego_pose, "col_pose": d.col_pose}
    np.savez_compressed(path, **arrays)


@pytest.fixture
def syn():
    return with_poses(data.synthetic_pairs(40, window=3, slots=6, feat_dim=5, seed=3))


def test_written_splits_map_and_equal_ram(syn, tmp_path):
    manifest = data.write_dataset(tmp_path, {"train": syn}, C.DataConfig(), "syn")
    path = tmp_path / manifest["splits"]["train"]
    assert manifest["splits"] == {"train": "train.npz"} and npzmap.is_stored(path)
    mapped, ram = data.load_split(path), data.load_split(path, mmap=False)
    assert all(isinstance(a, np.memmap) and not a.flags.writeable for a in _fields(mapped))
    assert all(a.flags.aligned and a.offset % npzmap.ALIGN == 0 for a in _fields(mapped))
    assert not any(isinstance(a, np.memmap) for a in _fields(ram))
    assert_same(mapped, syn)
    assert_same(ram, syn)
    assert_same(data.load_split(path, verify=False), syn)
    rng = np.random.default_rng(0)
    for idx in (rng.integers(0, syn.size, 32), np.arange(5), slice(3, 9), 7):
        got = mapped.take(idx)
        assert_same(got, ram.take(idx))
    batch = mapped.take(rng.integers(0, syn.size, 8))
    assert not any(isinstance(a, np.memmap) for a in _fields(batch))  # a copy, in RAM
    with np.load(path) as z:  # still an ordinary .npz
        np.testing.assert_array_equal(z["ego_feat"], syn.ego.feat)


def test_old_compressed_cache_loads_and_uncompresses_with_the_same_manifest(syn, tmp_path):
    manifest = data.write_dataset(tmp_path, {"train": syn, "val": syn.take(np.arange(9))},
                                  C.DataConfig(), "syn", key="abc")  # fmt: skip
    for split in ("train", "val"):  # make it an old cache: compressed splits
        d = data.load_split(tmp_path / f"{split}.npz", mmap=False)
        old_save_split(tmp_path / f"{split}.npz", d)
    assert not npzmap.is_stored(tmp_path / "train.npz")
    with pytest.warns(data.CompressedSplitWarning, match="read into RAM.*--uncompress"):
        old = data.load_split(tmp_path / "train.npz")
    assert not any(isinstance(a, np.memmap) for a in _fields(old))  # read into RAM
    with warnings.catch_warnings():
        warnings.simplefilter("error", data.CompressedSplitWarning)
        data.load_split(tmp_path / "train.npz", mmap=False)  # asked for RAM: no warning
    assert_same(old, syn)
    text = (tmp_path / "manifest.json").read_text()
    said = []
    assert dataset.uncompress(tmp_path, log=said.append) == ["train", "val"] and len(said) == 2
    assert (tmp_path / "manifest.json").read_text() == text  # key and manifest hash kept
    assert data.manifest_hash(data.read_manifest(tmp_path)) == data.manifest_hash(manifest)
    with warnings.catch_warnings():
        warnings.simplefilter("error", data.CompressedSplitWarning)
        new = data.load_split(tmp_path / "train.npz")
    assert isinstance(new.ego.feat, np.memmap)
    assert_same(new, syn)
    assert dataset.uncompress(tmp_path) == []  # nothing left to do
    assert not list(tmp_path.glob("*.tmp"))


def test_uncompress_command_and_its_errors(syn, tmp_path, capsys):
    data.write_dataset(tmp_path, {"train": syn}, C.DataConfig(), "syn")
    old_save_split(tmp_path / "train.npz", syn)
    assert dataset.main(["--uncompress", str(tmp_path)]) == 0
    assert "1 split(s) rewritten" in capsys.readouterr().out
    assert npzmap.is_stored(tmp_path / "train.npz")
    (tmp_path / "train.npz").write_bytes(b"junk")
    assert dataset.main(["--uncompress", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train.npz" in err[0]
    assert dataset.main(["--uncompress", str(tmp_path / "none")]) == 2
    assert "missing manifest" in capsys.readouterr().err


def test_damage_is_a_data_error(syn, tmp_path):
    path = tmp_path / "train.npz"
    data.save_split(path, syn)
    blob = path.read_bytes()
    inside = data.load_split(path).ego.feat.offset + 8  # a byte of ego_feat's values
    bad = bytearray(blob)
    bad[inside] ^= 0x10
    path.write_bytes(bytes(bad))
    with pytest.raises(data.DataError, match="train.npz is corrupt"):
        data.load_split(path)  # the CRC, checked while mapping
    with pytest.raises(data.DataError, match="train.npz is corrupt"):
        data.load_split(path, mmap=False)
    assert not np.array_equal(data.load_split(path, verify=False).ego.feat, syn.ego.feat)
    for cut in (len(blob) // 2, len(blob) - 30, 10):
        path.write_bytes(blob[:cut])
        for kw in ({}, {"verify": False}, {"mmap": False}):
            with pytest.raises(data.DataError, match="train.npz is corrupt"):
                data.load_split(path, **kw)


def test_arrays_that_disagree_in_shape_are_a_data_error(syn, tmp_path):
    path = tmp_path / "train.npz"
    for broken in (
        syn._replace(run=syn.run[:-1]),
        syn._replace(collab=syn.collab._replace(mask=syn.collab.mask[:, :, :-1])),
        syn._replace(ego=syn.ego._replace(feat=syn.ego.feat[..., 0])),
        syn._replace(ego_pose=syn.ego_pose[:, :3]),
    ):
        data.save_split(path, broken)
        for kw in ({}, {"mmap": False}):
            with pytest.raises(data.DataError, match="disagree in shape"):
                data.load_split(path, **kw)
    np.savez(path, run=syn.run, ego_feat=np.array(["x"], object))  # a pickle: never read
    with pytest.raises(data.DataError, match="object arrays"):
        data.load_split(path)


def test_training_through_the_mapped_split_is_bitwise_the_same(tmp_path):
    kw = dict(window=3, slots=6, feat_dim=8, nuisance=4)
    splits = {
        "train": data.synthetic_pairs(48, seed=0, **kw),
        "val": data.synthetic_pairs(16, **kw),
    }
    data.write_dataset(tmp_path / "ds", splits, C.DataConfig(), "syn")
    cfg = C.apply_overrides(C.Config(), [
        "--model.in_proj", "8", "--model.width", "8", "--model.heads", "2", "--model.layers",
        "1", "--train.batch", "8", "--train.steps", "4", "--train.eval_every", "2",
        "--train.checkpoint_every", "1000",
    ])  # fmt: skip
    _, manifest, mapped = train.load_dataset(cfg, str(tmp_path / "ds"))  # train's loader
    assert isinstance(mapped["train"].ego.feat, np.memmap)  # the default path maps
    ram = {
        s: data.load_split(tmp_path / "ds" / f, mmap=False) for s, f in manifest["splits"].items()
    }
    runs = [
        train.train(cfg, d["train"], d["val"], tmp_path / name, quiet=True)
        for name, d in (("mapped", mapped), ("ram", ram))
    ]
    leaves = [jax.tree.leaves(r.params) for r in runs]
    assert all(
        np.asarray(a).tobytes() == np.asarray(b).tobytes() for a, b in zip(*leaves, strict=True)
    )
    timed = ("per_s", "time_s")  # wall-clock entries differ run to run
    rows = [
        [{k: v for k, v in r.items() if not any(t in k for t in timed)} for r in run.history]
        for run in runs
    ]
    assert json.dumps(rows[0]) == json.dumps(rows[1]) and "val_loss" in json.dumps(rows[0])
