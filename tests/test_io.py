"""MCAP writer / reader on synthetic logs: round trip, schemas, truncation, corruption."""

import json
import os
import shutil

import numpy as np
import pytest
from _schema_check import check

from acoid_jax.io import (
    LogError,
    LogWriter,
    foxglove,
    iter_frames,
    read_metadata,
    read_summary,
)
from acoid_jax.io.schemas import (
    LOG_FORMAT,
    decode_f16,
    detections_topic,
    encode_f16,
    schema_for_topic,
)

A = 8


def test_checker_rejects_bad_messages():
    _, schema = schema_for_topic("/ground_truth/poses")
    good = {"step": 0, "time": 0.1, "vehicle": ["a"], "pose": [[0, 0, 0, 0]]}
    check(good, schema)
    for bad in (
        {**good, "step": 1.5},
        {**good, "pose": [[0, 0, 0]]},
        {k: v for k, v in good.items() if k != "time"},
        {**good, "extra": 1},
    ):
        with pytest.raises(AssertionError):
            check(bad, schema)


def write_log(path, frames=40, vids=("ego0", "ego1"), chunk_size=4096):
    """A synthetic log with the same layout as a simulation run."""
    rng = np.random.default_rng(0)
    w = LogWriter(str(path), chunk_size=chunk_size)
    meta = {
        "format": LOG_FORMAT,
        "scenario": "synthetic",
        "seed": 0,
        "appearance_dim": A,
        "equipped": list(vids),
        "class_names": ["car"],
        "hz": 10.0,
    }
    w.write_metadata(0, meta)
    truth = []
    for k in range(frames):
        ns = (k + 1) * 100_000_000
        st = {"step": k, "time": round((k + 1) * 0.1, 6)}
        present = list(vids) if k % 7 else list(vids[:1])  # a vehicle missing sometimes
        w.write(
            "/ground_truth/poses",
            ns,
            {
                **st,
                "vehicle": present,
                "pose": [[float(k), float(i), 0.0, 0.5] for i, _ in enumerate(present)],
            },
        )
        frame = {}
        for v in present:
            n = int(rng.integers(0, 5))
            app_ = rng.standard_normal((n, A)).astype(np.float32)
            msg = {
                **st,
                "vehicle": v,
                "track_id": list(range(n)),
                "object_id": [k + i for i in range(n)],
                "cls": [0] * n,
                "pos": rng.uniform(-50, 50, (n, 3)).round(3).tolist(),
                "size": [[4.5, 1.8, 1.5]] * n,
                "yaw": [0.25] * n,
                "appearance": encode_f16(app_),
            }
            w.write(detections_topic(v), ns, msg)
            frame[v] = msg
        truth.append(frame)
    w.finish({"frames": frames})
    return truth


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("io") / "syn.mcap"
    truth = write_log(path)
    return path, truth


def test_round_trip(log):
    path, truth = log
    assert not os.path.exists(str(path) + ".tmp")
    meta = read_metadata(path)
    assert meta["scenario"] == "synthetic" and meta["appearance_dim"] == A
    assert read_summary(path) == {"frames": 40}
    frames = list(iter_frames(path))
    assert [f.step for f in frames] == list(range(40))
    for f, t in zip(frames, truth, strict=True):
        assert set(f.vehicles) == set(t)
        for vid, vf in f.vehicles.items():
            m = t[vid]
            n = len(m["track_id"])
            assert vf.vid == vid and vf.pose.shape == (4,)
            assert vf.track_id.dtype == np.int64 and vf.object_id.tolist() == m["object_id"]
            assert vf.pos.dtype == np.float32 and vf.pos.shape == (n, 3)
            np.testing.assert_allclose(vf.pos, np.asarray(m["pos"]).reshape(n, 3), atol=1e-4)
            assert vf.appearance.shape == (n, A) and vf.appearance.dtype == np.float32
            np.testing.assert_array_equal(vf.appearance, decode_f16(m["appearance"], (n, A)))


def test_plain_mcap_reader_decodes_every_message_against_its_schema(log):
    from mcap.reader import make_reader

    path, _ = log
    count = 0
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic == "/metadata":  # synthetic metadata is partial; test_sim checks it
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            check(json.loads(message.data), json.loads(schema.data), channel.topic)
            count += 1
    assert count > 40


def test_foxglove_scene_update_schema():
    xy = np.array([[0.0, 1.0], [5.0, 2.0]])
    msg = foxglove.scene_update(
        1_500_000_000,
        xy,
        np.zeros(2),
        np.ones((2, 3)),
        np.full((2, 3), 0.5),
        np.array([True, False]),
        ["ego0"],
        np.array([[0.0, 0.0, 0.0, 0.3]]),
        90.0,
        80.0,
    )
    name, schema = schema_for_topic("/scene")
    assert name == "foxglove.SceneUpdate"
    check(msg, schema)
    ent = msg["entities"][0]
    assert ent["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    for key in (
        "metadata",
        "arrows",
        "cubes",
        "spheres",
        "cylinders",
        "lines",
        "triangles",
        "texts",
        "models",
    ):
        assert key in ent
    q = msg["entities"][1]["arrows"][0]["pose"]["orientation"]
    assert q["z"] == pytest.approx(np.sin(0.15), abs=1e-4) and q["w"] == pytest.approx(
        np.cos(0.15), abs=1e-4
    )


def test_missing_file_names_it(tmp_path):
    p = tmp_path / "nope.mcap"
    for fn in (read_metadata, lambda q: list(iter_frames(q))):
        with pytest.raises(LogError, match="nope.mcap"):
            fn(p)


@pytest.mark.parametrize("keep", [0.3, 0.7, 0.99])
def test_truncated_copy_is_refused_then_partially_readable(log, tmp_path, keep):
    path, truth = log
    data = open(path, "rb").read()
    cut = tmp_path / f"cut{keep}.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(LogError, match=f"cut{keep}.mcap"):
        list(iter_frames(cut))
    part = list(iter_frames(cut, allow_partial=True))
    assert len(part) <= len(truth)  # a cut in the summary section loses no frame
    for f in part:  # every frame returned is complete and correct
        assert set(f.vehicles) == set(truth[f.step])
    if keep >= 0.7:
        assert len(part) > 0


def test_unfinished_tmp_log_is_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "run.mcap"
    w = LogWriter(str(path), chunk_size=2048)
    w.write_metadata(0, {"scenario": "x", "appearance_dim": A})
    for k in range(200):
        ns = (k + 1) * 100_000_000
        w.write(
            "/ground_truth/poses",
            ns,
            {"step": k, "time": 0.1 * k, "vehicle": ["a"], "pose": [[0, 0, 0, 0]]},
        )
        w.write(
            detections_topic("a"),
            ns,
            {
                "step": k,
                "time": 0.1 * k,
                "vehicle": "a",
                "track_id": [],
                "object_id": [],
                "cls": [],
                "pos": [],
                "size": [],
                "yaw": [],
                "appearance": "",
            },
        )
    w._f.flush()  # a killed process: chunks on disk, no footer, never renamed
    tmp = str(path) + ".tmp"
    assert not path.exists() and os.path.exists(tmp)
    with pytest.raises(LogError, match="run.mcap.tmp"):
        list(iter_frames(tmp))
    part = list(iter_frames(tmp, allow_partial=True))
    assert 0 < len(part) < 200 and [f.step for f in part] == list(range(len(part)))
    w.abort()


def test_flipped_bytes_give_a_clear_error(log, tmp_path):
    path, _ = log
    data = bytearray(open(path, "rb").read())
    rng = np.random.default_rng(3)
    for trial in range(6):
        bad = bytearray(data)
        pos = int(rng.integers(64, len(data) // 2))  # inside the chunked data section
        bad[pos] ^= 0xFF
        p = tmp_path / f"flip{trial}.mcap"
        p.write_bytes(bytes(bad))
        with pytest.raises(LogError, match=f"flip{trial}.mcap"):
            list(iter_frames(p))


def test_not_an_mcap(tmp_path):
    p = tmp_path / "junk.mcap"
    shutil.copy(__file__, p)
    with pytest.raises(LogError, match="junk.mcap"):
        list(iter_frames(p))


def _dumps(x) -> bytes:
    return json.dumps(x, separators=(",", ":"), allow_nan=False).encode()


@pytest.mark.parametrize("decimals", [None, 1, 2, 3, 4])
def test_jsontext_numbers_are_what_json_writes(decimals):
    from acoid_jax.io import jsontext

    rng = np.random.default_rng(decimals or 0)
    if decimals is None:
        x = np.concatenate([rng.integers(-(10**12), 10**12, 2000), [0, -1, 9, 10, -10, 99]])
    else:
        x = rng.normal(0, 1, 6000) * 10.0 ** rng.integers(-4, 7, 6000)
        x[:6] = [0.0, -0.0, 0.5e-4, -0.4e-4, 1.0, -1.0]
        x = np.round(x, decimals)
    assert b"[" + jsontext.join(jsontext.array_1d(x, decimals)) + b"]" == _dumps(x.tolist())
    m = np.round(rng.normal(0, 50, (7, 3)), 3)
    assert b"[" + jsontext.join(jsontext.array_2d(m, 3)) + b"]" == _dumps(m.tolist())
    assert jsontext.join(jsontext.array_1d(np.zeros(0), 2)) == b""
    assert jsontext.cells(np.array([np.nan]), 2) is None  # callers fall back to json
    assert jsontext.cells(np.array([1e13]), 2) is None
    assert jsontext.cells(np.array([1.0]), 5) is None  # repr would write 1e-05


@pytest.mark.parametrize("n, with_static", [(0, False), (3, True), (400, True), (50, False)])
def test_scene_update_json_is_the_encoded_dict(n, with_static):
    rng = np.random.default_rng(n)
    xy = rng.normal(0, 200, (n, 2))
    args = (
        1_234_500_000_000,
        xy,
        rng.uniform(-4, 4, n),
        rng.uniform(0.1, 12, (n, 3)),
        rng.uniform(0, 1, (n, 3)),
        rng.random(n) < 0.3,
        ["ego0", "ego1"],
        rng.normal(0, 50, (2, 4)),
        90.0,
        80.0,
        (rng.random(n) < 0.5) if with_static else None,
    )
    assert foxglove.scene_update_json(*args) == _dumps(foxglove.scene_update(*args))
    if n:
        xy[0, 0] = 1e13  # beyond the exact range: the plain encoder, same bytes
        assert foxglove.scene_update_json(*args) == _dumps(foxglove.scene_update(*args))
