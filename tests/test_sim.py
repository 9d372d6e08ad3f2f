"""Real SUMO runs end to end: log content, schemas, determinism, faults, CLI, crowd density,
the two-process pipeline (SUMO in a child) against the in-process run."""

import hashlib
import json
import multiprocessing
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from _schema_check import check
from _tiny import TINY_SCENE

from acoid_jax.io import LogError, iter_frames, iter_messages, read_metadata, read_summary
from acoid_jax.io.schemas import decode_f32
from acoid_jax.sim import SCENARIOS, SimError, run_scenario
from acoid_jax.sim.sensor import CLASS_NAMES

TINY = TINY_SCENE


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    return run_scenario(TINY, 3.0, 7, str(out)), out


def _sha(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _detection_bytes(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [
            (c.topic, m.log_time, m.data)
            for _s, c, m in make_reader(f).iter_messages()
            if c.topic.endswith("/detections")
        ]


def test_log_matches_summary(run):
    s, out = run
    path = s["path"]
    assert os.path.isfile(path) and not os.path.exists(path + ".tmp")
    with open(out / "tiny_s7.summary.json") as f:
        assert json.load(f)["detections"] == s["detections"]
    stored = read_summary(path)
    assert {k: stored[k] for k in ("frames", "detections", "covisible_pairs")} == {
        k: s[k] for k in ("frames", "detections", "covisible_pairs")
    }
    meta = read_metadata(path)
    assert meta["seed"] == 7 and meta["scenario"] == "tiny" and meta["hz"] == 10.0
    assert meta["sumo_version"].startswith("1.") and meta["class_names"] == list(CLASS_NAMES)
    assert meta["equipped"] == ["ego0", "ego1", "ego2"] and meta["sensor"]["name"] == "camera"
    frames = list(iter_frames(path))
    assert len(frames) == s["frames"] == 30
    assert [f.step for f in frames] == list(range(30))
    np.testing.assert_allclose(np.diff([f.time for f in frames]), 0.1, atol=1e-6)
    n_det = n_fp = 0
    for f in frames:
        assert set(f.vehicles) <= set(meta["equipped"])
        for vid, v in f.vehicles.items():
            n = len(v.track_id)
            n_det += n
            n_fp += int(np.sum(v.object_id < 0))
            assert v.vid == vid and v.pose.shape == (4,)
            assert v.pos.shape == (n, 3) and v.pos.dtype == np.float32
            assert v.size.shape == (n, 3) and v.yaw.shape == (n,)
            assert v.appearance.shape == (n, meta["appearance_dim"])
            assert v.cls.dtype == np.int64 and np.all((v.cls >= 0) & (v.cls < len(CLASS_NAMES)))
            assert len(set(v.track_id.tolist())) == n  # one track per detection
            assert np.all(np.linalg.norm(v.pos[:, :2], axis=1) <= meta["sensor"]["range_m"] + 3)
    assert n_det == s["detections"] and n_fp == s["false_positives"] and n_det > 0
    counts = {}
    for topic, _ns, _m in iter_messages(path):
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == s["messages"]


def test_plain_mcap_reader_validates_every_message(run):
    from mcap.reader import make_reader

    s, _ = run
    topics = set()
    with open(s["path"], "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            check(json.loads(message.data), json.loads(schema.data), channel.topic)
            topics.add((channel.topic, schema.name))
    assert ("/scene", "foxglove.SceneUpdate") in topics
    assert ("/metadata", "acoid.Metadata") in topics


def test_detections_agree_with_ground_truth_in_the_vehicle_frame(run):
    s, _ = run
    gt, static = {}, None
    for topic, _ns, m in iter_messages(
        s["path"], {"/ground_truth/objects", "/ground_truth/static"}
    ):
        if topic == "/ground_truth/static":
            static = dict(zip(m["object_id"], m["pos"], strict=True))
        else:
            pose = decode_f32(m["pose"], (len(m["object_id"]), 4))
            gt[m["step"]] = {
                **static,
                **dict(zip(m["object_id"], pose[:, :3].tolist(), strict=True)),
            }
    checked = 0
    for f in iter_frames(s["path"]):
        for v in f.vehicles.values():
            x, y, _z, yaw = v.pose
            for oid, p in zip(v.object_id.tolist(), v.pos, strict=True):
                if oid < 0:
                    continue
                gx, gy, _ = gt[f.step][oid]
                dx, dy = gx - x, gy - y
                local = np.array(
                    [np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy]
                )
                err = np.hypot(*(local - p[:2]))
                assert err < 0.6 + 0.05 * np.hypot(*local), (oid, local, p)
                assert local[0] > 0  # in front of a forward camera
                checked += 1
    assert checked > 50


def _position_errors(path) -> np.ndarray:
    """Metres between each detection of a moving object and its ground-truth box centre,
    in the detecting vehicle's frame."""
    gt = {}
    for _t, _ns, m in iter_messages(path, {"/ground_truth/objects"}):
        pose = decode_f32(m["pose"], (len(m["object_id"]), 4))
        gt[m["step"]] = dict(zip(m["object_id"], pose[:, :2].tolist(), strict=True))
    err = []
    for f in iter_frames(path):
        for v in f.vehicles.values():
            x, y, _z, yaw = v.pose
            for oid, p in zip(v.object_id.tolist(), v.pos, strict=True):
                if oid in gt.get(f.step, {}):  # moving objects (static ones: own channel)
                    dx, dy = gt[f.step][oid][0] - x, gt[f.step][oid][1] - y
                    c, s_ = np.cos(yaw), np.sin(yaw)
                    err.append(np.hypot(c * dx + s_ * dy - p[0], -s_ * dx + c * dy - p[1]))
    return np.array(err)


def test_noise_levels_keep_the_traffic_and_scale_the_detections(run, tmp_path):
    """sim.pose_noise = 0: the same SUMO traffic, detections at the ground truth (up to
    the float32 log); the log is named by its levels, the presets' own noise keeps the
    old name."""
    from acoid_jax import config, data
    from acoid_jax.sim.sensor import SENSOR_PRESETS, with_noise

    s, _ = run
    camera = SENSOR_PRESETS["camera"]
    exact = run_scenario(TINY, 3.0, 7, str(tmp_path), sensor=with_noise(camera, pose=0.0))

    def poses(path):
        return {(f.step, k): v.pose for f in iter_frames(path) for k, v in f.vehicles.items()}

    a, b = poses(s["path"]), poses(exact["path"])
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    noisy, clean = _position_errors(s["path"]), _position_errors(exact["path"])
    assert clean.size > 10 and noisy.size > 10
    assert clean.max() < 0.01 and np.median(noisy) > 0.1  # sigma 0.1 m + 1 % of the range
    over = ["--sim.pose_noise", "0", "--sim.detection_noise", "2.5"]
    cfg = config.apply_overrides(config.Config(), over)
    assert data.log_path(cfg, 7).name == "normal-1-s7-60s-camera-10hz-pn0-dn2.5.mcap"
    assert data.log_path(config.Config(), 7).name == "normal-1-s7-60s-camera-10hz.mcap"


def test_same_seed_identical_different_seed_differs(run, tmp_path):
    s, _ = run
    again = run_scenario(TINY, 3.0, 7, str(tmp_path / "a"))
    other = run_scenario(TINY, 3.0, 8, str(tmp_path / "b"))
    assert _detection_bytes(again["path"]) == _detection_bytes(s["path"])
    digest = [hashlib.sha256(open(p, "rb").read()).hexdigest() for p in (s["path"], again["path"])]
    assert digest[0] == digest[1]  # the whole log, not just the detections
    assert _detection_bytes(other["path"]) != _detection_bytes(s["path"])


def test_truncated_and_flipped_real_logs(run, tmp_path):
    s, _ = run
    data = open(s["path"], "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match="cut.mcap"):
        list(iter_frames(cut))
    assert len(list(iter_frames(cut, allow_partial=True))) < s["frames"]
    bad = bytearray(data)
    bad[len(data) // 3] ^= 0x5A
    flip = tmp_path / "flip.mcap"
    flip.write_bytes(bytes(bad))
    with pytest.raises(LogError, match="flip.mcap"):
        list(iter_frames(flip))


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "acoid_jax.simulate", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--scenario", "no-such-place"], "unknown scenario"),
        (["--net", "missing.net.xml"], "not found"),
        (["--net", "BAD"], "not a SUMO network"),
        (["--net", "TRUNC"], "no demand could be generated"),
        (["--scenario", "crowd", "--seeds", "1,x"], "--seeds"),
    ],
)
def test_cli_bad_input(tmp_path, args, needle):
    (tmp_path / "bad.net.xml").write_text("hello")
    (tmp_path / "trunc.net.xml").write_text(
        '<?xml version="1.0"?>\n<net version="1.20"><edge id="a"'
    )
    args = [{"BAD": "bad.net.xml", "TRUNC": "trunc.net.xml"}.get(a, a) for a in args]
    r = _cli(*args, "--out", str(tmp_path / "out"), "--seconds", "1", "--no-progress", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_unwritable_out(tmp_path):
    (tmp_path / "afile").write_text("x")
    r = _cli("--scenario", "crowd", "--out", str(tmp_path / "afile" / "sub"), "--no-progress")
    assert r.returncode == 2 and "cannot write to output folder" in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_parallel_workers(tmp_path):
    r = _cli(
        "--scenario",
        "crowd",
        "--seconds",
        "0.5",
        "--warmup",
        "3",
        "--equipped",
        "2",
        "--seeds",
        "1,2",
        "--workers",
        "2",
        "--out",
        str(tmp_path),
        "--no-progress",
    )
    assert r.returncode == 0, r.stderr
    runs = json.load(open(tmp_path / "summary.json"))["runs"]
    assert sorted(x["seed"] for x in runs) == [1, 2]
    from acoid_jax.sim.sumo_proc import default_pipeline

    for x in runs:
        assert os.path.isfile(x["path"]) and read_summary(x["path"])["frames"] == 5
        assert x["pipeline"] is default_pipeline(2)  # 2 workers: a child only on >= 4 cores


def test_library_runs_in_process_by_default(run, tmp_path):
    """run_scenario never spawns unless asked: an unguarded caller must not re-run."""
    s = run_scenario(TINY, 1.0, 7, str(tmp_path))
    assert s["pipeline"] is False


def test_crowd_density():
    """The crowd scenario: > 20 current-frame objects near the intersection, T=5 > 50 nodes."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        s = run_scenario("crowd", 6.0, 0, d, equipped=6, scene_hz=0)
    near = s["object_count_near_focus"]
    assert near["n"] > 50 and near["median"] > 20, near
    assert s["window_nodes"]["median"] > 50
    assert s["covisible_pairs"] > 0.3 * s["pairs_in_range"]
    assert set(SCENARIOS) == {"normal-1", "normal-2", "normal-3", "crowd"}


def test_pipeline_and_in_process_write_identical_logs(run, tmp_path):
    s, _ = run
    piped = run_scenario(TINY, 3.0, 7, str(tmp_path / "p"), pipeline=True)
    local = run_scenario(TINY, 3.0, 7, str(tmp_path / "l"), pipeline=False)
    assert piped["pipeline"] is True and local["pipeline"] is False
    assert _sha(piped["path"]) == _sha(local["path"]) == _sha(s["path"])
    assert {"setup_s", "sumo_s", "wait_s", "sense_s", "record_s"} <= set(piped["timing"])
    assert "wait_s" not in local["timing"]
    assert local["timing"]["record_s"] >= 0 and piped["timing"]["record_s"] >= 0


def _trunc_net(tmp_path):
    p = tmp_path / "trunc.net.xml"
    p.write_text('<?xml version="1.0"?>\n<net version="1.20"><edge id="a"')
    return str(p)


def test_pipeline_child_failure_is_the_same_sim_error(tmp_path):
    """A malformed network passes the parent's early check and fails in the child's
    demand generation: the parent raises the in-process run's SimError, leaves no log."""
    net = _trunc_net(tmp_path)
    msgs = []
    for pipe in (True, False):
        with pytest.raises(SimError, match="no demand could be generated") as err:
            run_scenario(net, 1.0, 0, str(tmp_path / str(pipe)), pipeline=pipe)
        msgs.append(str(err.value))
        assert not [f for f in os.listdir(tmp_path / str(pipe)) if ".mcap" in f]
    assert msgs[0] == msgs[1]
    assert not [p for p in multiprocessing.active_children() if p.name == "acoid-sumo"]


def _sumo_child():
    kids = [p for p in multiprocessing.active_children() if p.name == "acoid-sumo"]
    assert len(kids) == 1
    return kids[0]


def test_pipeline_child_death_aborts_the_log(tmp_path):
    killed = []

    def kill_child(_k):
        if not killed:
            kid = _sumo_child()
            os.kill(kid.pid, signal.SIGKILL)
            killed.append(kid.pid)

    with pytest.raises(SimError, match=r"SUMO process died \(killed by SIGKILL\)"):
        run_scenario(TINY, 60.0, 7, str(tmp_path), pipeline=True, progress=kill_child)
    assert killed
    assert os.path.isfile(tmp_path / "tiny_s7.mcap.tmp")  # aborted, not finished
    assert not os.path.exists(tmp_path / "tiny_s7.mcap")


def test_pipeline_parent_failure_stops_the_child(tmp_path):
    pids = []

    def fail(_k):
        pids.append(_sumo_child().pid)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_scenario(TINY, 60.0, 7, str(tmp_path), pipeline=True, progress=fail)
    assert pids
    with pytest.raises(ProcessLookupError):
        os.kill(pids[0], 0)  # stopped and reaped
    assert not [p for p in multiprocessing.active_children() if p.name == "acoid-sumo"]
    assert not os.path.exists(tmp_path / "tiny_s7.mcap")


def test_pipeline_falls_back_in_a_daemonic_pool_worker(run, tmp_path):
    """multiprocessing.Pool workers are daemonic and may not have children: the run goes
    in-process there (same log), instead of failing."""
    from acoid_jax.sim.batch import _job

    s, _ = run
    job = dict(name_or_spec=TINY, seconds=3.0, seed=7, out_dir=str(tmp_path), pipeline=True)
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        (res,) = pool.map(_job, [job])
    assert "error" not in res, res
    assert res["pipeline"] is False
    assert _sha(res["path"]) == _sha(s["path"])
