"""``evaluate --mcap``: the evaluation as a Foxglove scene (issue 14 part 4).

The log is read back with the ``mcap`` reader; every message is checked against its
channel's schema, which must be the official ``@foxglove/schemas`` 2.1.0 document
(pinned by hash of its structure, descriptions left out; compared key for key with the
npm package's own JSON when ``FOXGLOVE_SCHEMAS_JSON`` names a folder of its files, e.g.
``node -e 'const s=require("@foxglove/schemas/jsonschema"); ...'``).
"""

from __future__ import annotations

import hashlib
import json
import os

import jax
import numpy as np
import pytest
from _schema_check import check
from mcap.reader import make_reader

from acoid_jax import checkpoint, config, data, evaluate, model
from acoid_jax.io import coid_scene
from acoid_jax.io import foxglove as fx

MODEL = config.ModelConfig(in_proj=16, width=16, heads=2, layers=1)
DATA = config.DataConfig(features="appearance")  # synthetic features are all appearance
CFG = config.Config(data=DATA, model=MODEL, sharing=config.SharingConfig(budget=2, rounds=3))
# sha256 of json.dumps(official schema less description/$comment, sort_keys=True)
OFFICIAL = {
    "foxglove.SceneUpdate": "e7ba44e5519164a023a3b7eec3930c4549b851d404c7c5c3560ff70929d053c1",
    "foxglove.FrameTransforms": "9562e1a1e7ea27dffe22fca45865038be38af806c59a892195160d266524b2de",
}


def _strip(s):
    if isinstance(s, dict):
        return {k: _strip(v) for k, v in s.items() if k not in ("description", "$comment")}
    if isinstance(s, list):
        return [_strip(x) for x in s]
    return s


def check_official(value, schema, where="$"):
    """`_schema_check.check` (types, required, items) plus what the official documents
    also use: oneOf/const enums, minimum/maximum (unsigned time, nsec < 1e9)."""
    check(value, schema, where)
    if "oneOf" in schema:
        hits = [o for o in schema["oneOf"] if value == o["const"] and type(value) is int]
        assert len(hits) == 1, f"{where}: {value!r} is none of {schema['oneOf']}"
    if "minimum" in schema:
        assert value >= schema["minimum"], f"{where}: {value} < {schema['minimum']}"
    if "maximum" in schema:
        assert value <= schema["maximum"], f"{where}: {value} > {schema['maximum']}"
    if isinstance(value, dict):
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                check_official(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            check_official(item, schema["items"], f"{where}[{i}]")


def _with_poses(d: data.PairData, seed: int) -> data.PairData:
    rng = np.random.default_rng(seed)
    pose = lambda: np.column_stack(  # noqa: E731
        [rng.uniform(-50, 50, (d.size, 2)), np.zeros(d.size), rng.uniform(-3, 3, d.size)]
    )
    return d._replace(ego_pose=pose(), col_pose=pose())


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    splits = {
        name: _with_poses(data.synthetic_pairs(12, window=3, slots=6, feat_dim=8, seed=s), s)
        for s, name in enumerate(("train", "val", "test"))
    }
    data.write_dataset(root / "ds", splits, DATA, "synthetic")
    old = {k: v._replace(ego_pose=None, col_pose=None) for k, v in splits.items()}
    data.write_dataset(root / "old", old, DATA, "old")  # as built before poses were saved
    params = model.init(jax.random.key(0), MODEL, 8)
    meta = {"config": config.to_dict(CFG), "feat_dim": 8, "step": 0, "manifest_hash": ""}
    checkpoint.save(root / "ck.npz", {"params": params}, meta)
    argv = ["--checkpoint", str(root / "ck.npz"), "--data", str(root / "ds"), "--batch", "8"]
    argv += ["--policy", "ours", "--mcap", str(root / "scene.mcap"), "--out", str(root / "m.json")]
    assert evaluate.main(argv) == 0
    return dict(
        root=root, splits=splits, params=params, doc=json.loads((root / "m.json").read_text())
    )


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        f.seek(0)
        msgs = [(s, c, m) for s, c, m in make_reader(f).iter_messages(log_time_order=True)]
    return msgs, meta


def test_schemas_are_the_official_ones():
    for name, digest in OFFICIAL.items():
        ours = fx.SCHEMAS[name]
        assert ours["title"] == name
        assert hashlib.sha256(json.dumps(ours, sort_keys=True).encode()).hexdigest() == digest
    folder = os.environ.get("FOXGLOVE_SCHEMAS_JSON")
    if folder:  # the npm package's own documents, e.g. written by node
        for name in OFFICIAL:
            with open(os.path.join(folder, name.split(".")[1] + ".json")) as f:
                assert _strip(json.load(f)) == fx.SCHEMAS[name]


def test_every_message_matches_the_official_schema(setup):
    msgs, meta = _messages(setup["root"] / "scene.mcap")
    counts: dict[str, int] = {}
    for schema, channel, message in msgs:
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        assert schema.name == coid_scene.schema_name(channel.topic)
        doc = json.loads(schema.data)
        assert doc == fx.SCHEMAS[schema.name]
        check_official(json.loads(message.data), doc, channel.topic)
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    p = setup["splits"]["test"].size
    assert counts == {
        "/tf": 2 * p,
        "/coid/ego": p,
        "/coid/collaborator": p,
        "/coid/round/1": p,
        "/coid/round/2": p,
        "/coid/round/3": p,
        "/coid/matches/col_to_ego": p,
        "/coid/matches/ego_to_col": p,
        "/coid/info": p,
    }
    info = json.loads(meta["coid"]["json"])
    assert info["policy"] == "ours" and info["budgets"] == [2, 2, 2]
    assert info["tau"] == pytest.approx(setup["doc"]["tau"])


def test_the_scene_is_the_evaluation(setup):
    """Frames, sent nodes by round and right/wrong/missed agree with the report."""
    msgs, _ = _messages(setup["root"] / "scene.mcap")
    test = setup["splits"]["test"]
    by_topic: dict[str, list] = {}
    for _s, channel, message in msgs:
        by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
    tf = by_topic["/tf"][0]["transforms"]
    assert [t["child_frame_id"] for t in tf] == ["ego", "collaborator"]
    x, y, _z, yaw = test.ego_pose[0]
    assert tf[0]["parent_frame_id"] == "world"
    assert tf[0]["translation"]["x"] == pytest.approx(x) and tf[0]["translation"]["y"] == (
        pytest.approx(y)
    )
    assert tf[0]["rotation"]["z"] == pytest.approx(np.sin(yaw / 2), abs=1e-4)
    ego = by_topic["/coid/ego"][0]["entities"][0]
    assert ego["frame_id"] == "ego" and len(ego["cubes"]) == int(test.ego.mask[0, -1].sum())
    # round r: the collaborator in odd rounds, the ego in even ones; at most 2 nodes each
    for r in (1, 2, 3):
        for msg in by_topic[f"/coid/round/{r}"]:
            ent = msg["entities"][0]
            assert ent["frame_id"] == ("collaborator" if r % 2 else "ego")
            assert len(ent["spheres"]) <= 2
    # right / wrong / missed in the scene give the report's precision and recall
    right = wrong = missed = 0
    for msg in by_topic["/coid/matches/col_to_ego"]:
        kv = {m["key"]: int(m["value"]) for m in msg["entities"][0]["metadata"]}
        right, wrong, missed = right + kv["right"], wrong + kv["wrong"], missed + kv["missed"]
    c2e = setup["doc"]["policies"]["ours"]["col_to_ego"]
    assert right + wrong > 0
    assert right / (right + wrong) == pytest.approx(c2e["precision"], abs=1e-6)
    assert right / (right + missed) == pytest.approx(c2e["recall"], abs=1e-6)


def test_datasets_without_poses_still_load_and_mcap_says_why(setup, capsys):
    old = data.load_split(setup["root"] / "old" / "test.npz")
    assert old.ego_pose is None and old.col_pose is None and old.size == 12
    assert old.take(np.arange(3)).ego_pose is None
    new = data.load_split(setup["root"] / "ds" / "test.npz")
    np.testing.assert_array_equal(
        new.take(np.arange(3)).col_pose, setup["splits"]["test"].col_pose[:3]
    )
    out = setup["root"] / "old.mcap"
    argv = ["--checkpoint", str(setup["root"] / "ck.npz"), "--data", str(setup["root"] / "old")]
    argv += ["--batch", "8", "--policy", "ours", "--mcap", str(out)]
    argv += ["--out", str(setup["root"] / "old.json")]
    capsys.readouterr()
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no vehicle poses" in err[0], err
    assert not out.exists() and not os.path.exists(str(out) + ".tmp")
