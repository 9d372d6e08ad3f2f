"""Sensor model on hand-built scenes: geometry, occlusion, noise, tracker, appearance."""

import dataclasses

import numpy as np
import pytest

from acoid_jax.sim import appearance as app
from acoid_jax.sim.perception import sense
from acoid_jax.sim.sensor import (
    CLS,
    SENSOR_PRESETS,
    Scene,
    assign_tracks,
    new_tracker,
    of_config,
    to_local,
    visibility,
    with_noise,
)

CAMERA = SENSOR_PRESETS["camera"]
LIDAR = SENSOR_PRESETS["lidar360"]
CAR = (4.5, 1.8, 1.5)
EGO = np.array([0.0, 0.0, 0.0, 0.0])


def scene(*objs):
    """objs: (x, y, yaw, (l, w, h), cls); row 0 is the ego vehicle at the origin."""
    rows = [(0.0, 0.0, 0.0, CAR, CLS["car"]), *objs]
    return Scene(
        oid=np.arange(len(rows), dtype=np.int64),
        cls=np.array([r[4] for r in rows], dtype=np.int64),
        xy=np.array([[r[0], r[1]] for r in rows], dtype=float),
        yaw=np.array([r[2] for r in rows], dtype=float),
        size=np.array([r[3] for r in rows], dtype=float),
    )


def visible_ids(sc, cfg=CAMERA, pose=EGO):
    return set(sc.oid[visibility(sc, pose, 0, cfg).index].tolist())


def test_box_behind_larger_nearer_box_is_occluded():
    bus = (12.0, 2.5, 3.4)
    sc = scene((15.0, 0.0, np.pi / 2, bus, CLS["bus"]), (30.0, 0.0, 0.0, CAR, CLS["car"]))
    assert visible_ids(sc) == {1}


def test_partly_visible_box_is_kept():
    # The far car sticks out past the nearer one by about half its angular width.
    sc = scene((15.0, 0.0, np.pi / 2, CAR, CLS["car"]), (30.0, 5.0, np.pi / 2, CAR, CLS["car"]))
    v = visibility(sc, EGO, 0, CAMERA)
    assert set(v.index.tolist()) == {1, 2}
    frac = dict(zip(v.index.tolist(), v.visible.tolist(), strict=True))
    assert 0.3 <= frac[2] < 0.9 and frac[1] == 1.0


def test_short_occluder_does_not_hide_tall_target():
    pole = (0.25, 0.25, 6.0)
    sc = scene((10.0, 0.0, np.pi / 2, CAR, CLS["car"]), (25.0, 0.0, 0.0, pole, CLS["pole"]))
    assert visible_ids(sc) == {1, 2}


def test_range_and_fov():
    sc = scene(
        (50.0, 0.0, 0.0, CAR, CLS["car"]),  # in range, ahead
        (90.0, 0.0, 0.0, CAR, CLS["car"]),  # beyond the camera's 80 m
        (0.0, 30.0, 0.0, CAR, CLS["car"]),  # 90 deg left: outside a 90-deg FOV
        (-30.0, 0.0, 0.0, CAR, CLS["car"]),  # behind
    )
    assert visible_ids(sc, CAMERA) == {1}
    assert visible_ids(sc, LIDAR) == {1, 3, 4}  # lidar: 360 deg but 60 m


def test_fov_edge_truncates_visibility():
    # Centre just outside the 45-deg half FOV, box reaching into it: partly visible.
    sc = scene((20.0, 21.0, 0.0, (8.0, 1.8, 1.5), CLS["truck"]))
    v = visibility(sc, EGO, 0, CAMERA)
    assert len(v.index) == 1 and v.visible[0] < 0.9


def test_local_frame_transform_known_poses():
    pose = np.array([10.0, 5.0, 0.0, np.pi / 2])  # facing north
    xy = np.array([[10.0, 15.0], [0.0, 5.0]])  # 10 m ahead; 10 m to the left (west)
    local, yaw = to_local(xy, np.array([np.pi / 2, 0.0]), pose)
    np.testing.assert_allclose(local, [[10.0, 0.0], [0.0, 10.0]], atol=1e-9)
    np.testing.assert_allclose(yaw, [0.0, -np.pi / 2], atol=1e-9)
    pose = np.array([0.0, 0.0, 0.0, np.radians(30)])
    local, _ = to_local(
        np.array([[np.cos(np.radians(30)) * 7, np.sin(np.radians(30)) * 7]]), np.zeros(1), pose
    )
    np.testing.assert_allclose(local, [[7.0, 0.0]], atol=1e-9)


def test_visibility_rotated_ego_sees_object_ahead():
    pose = np.array([0.0, 0.0, 0.0, np.pi])  # facing west
    sc = scene((-20.0, 0.0, 0.0, CAR, CLS["car"]), (20.0, 0.0, 0.0, CAR, CLS["car"]))
    v = visibility(sc, pose, 0, CAMERA)
    assert v.index.tolist() == [1]
    np.testing.assert_allclose(v.local[0], [20.0, 0.0], atol=1e-9)


def noiseless(cfg):
    return dataclasses.replace(
        cfg,
        pos_sigma_m=0.0,
        pos_sigma_rel=0.0,
        size_sigma_rel=0.0,
        yaw_sigma_deg=0.0,
        dropout=0.0,
        dropout_occ=0.0,
        dropout_far=0.0,
        fp_rate=0.0,
    )


def test_sense_noiseless_matches_geometry():
    cfg = noiseless(CAMERA)
    sc = scene(
        (20.0, 2.0, 0.3, CAR, CLS["car"]), (40.0, -5.0, 0.0, (0.25, 0.5, 1.72), CLS["pedestrian"])
    )
    table = app.AppearanceTable(app.AppearanceConfig(), seed=0)
    table.ensure(sc.oid, sc.cls)
    det, _ = sense(sc, EGO, 0, cfg, table, new_tracker(), 0, np.random.default_rng(0))
    assert det.object_id.tolist() == [1, 2]
    np.testing.assert_allclose(det.pos[:, :2], [[20.0, 2.0], [40.0, -5.0]], atol=1e-5)
    np.testing.assert_allclose(det.pos[:, 2], [0.75, 0.86], atol=1e-5)
    np.testing.assert_allclose(det.yaw, [0.3, 0.0], atol=1e-6)
    assert det.appearance.shape == (2, 32) and det.appearance.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(det.appearance, axis=1), 1.0, atol=1e-5)


def test_with_noise_scales_the_pose_and_the_detection_terms():
    assert with_noise(CAMERA) is CAMERA and with_noise(LIDAR, 1.0, 1.0) is LIDAR
    got = with_noise(CAMERA, pose=2.0, detection=3.0)
    assert (got.pos_sigma_m, got.pos_sigma_rel, got.yaw_sigma_deg) == pytest.approx(
        (2 * CAMERA.pos_sigma_m, 2 * CAMERA.pos_sigma_rel, 2 * CAMERA.yaw_sigma_deg)
    )
    miss = ("dropout", "dropout_occ", "dropout_far", "fp_rate")
    assert [getattr(got, k) for k in miss] == pytest.approx([3 * getattr(CAMERA, k) for k in miss])
    untouched = {f.name for f in dataclasses.fields(CAMERA)} - set(miss)
    untouched -= {"pos_sigma_m", "pos_sigma_rel", "yaw_sigma_deg"}
    assert all(getattr(got, k) == getattr(CAMERA, k) for k in untouched)  # size, range, ...
    with pytest.raises(ValueError, match="noise levels must be >= 0"):
        with_noise(CAMERA, pose=-1.0)
    from acoid_jax import config

    sim = config.apply_overrides(config.Config(), ["--sim.detection_noise", "0"]).sim
    assert of_config(sim).fp_rate == 0.0 and of_config(config.SimConfig()) is CAMERA


def test_zero_noise_on_both_axes_is_exact_and_complete():
    cfg = with_noise(CAMERA, pose=0.0, detection=0.0)
    sc = scene(
        (20.0, 2.0, 0.3, CAR, CLS["car"]), (40.0, -5.0, 0.0, (0.25, 0.5, 1.72), CLS["pedestrian"])
    )
    table = app.AppearanceTable(app.AppearanceConfig(), seed=0)
    table.ensure(sc.oid, sc.cls)
    rng, tr = np.random.default_rng(3), new_tracker()
    for k in range(20):  # no misses, no ghosts, exact positions and headings, every frame
        det, tr = sense(sc, EGO, 0, cfg, table, tr, k, rng)
        assert det.object_id.tolist() == [1, 2]
        np.testing.assert_allclose(det.pos[:, :2], [[20.0, 2.0], [40.0, -5.0]], atol=1e-5)
        np.testing.assert_allclose(det.yaw, [0.3, 0.0], atol=1e-6)


def test_dropout_and_false_positives():
    cfg = dataclasses.replace(CAMERA, dropout=0.5, fp_rate=3.0)
    sc = scene(*[(10.0 + 6 * i, (-1) ** i * 6.0, 0.0, CAR, CLS["car"]) for i in range(8)])
    table = app.AppearanceTable(app.AppearanceConfig(), seed=0)
    table.ensure(sc.oid, sc.cls)
    rng = np.random.default_rng(1)
    real, fps, tr = [], [], new_tracker()
    for k in range(200):
        d, tr = sense(sc, EGO, 0, cfg, table, tr, k, rng)
        real.append(int(np.sum(d.object_id >= 0)))
        fps.append(int(np.sum(d.object_id < 0)))
    n_vis = len(visibility(sc, EGO, 0, cfg).index)
    assert 0.3 * n_vis < np.mean(real) < 0.6 * n_vis
    assert 2.5 < np.mean(fps) < 3.5


def test_tracker_keeps_ids_across_gaps_and_forgets_after_timeout():
    cfg = CAMERA
    rng = np.random.default_rng(0)
    st = new_tracker()
    t0, st = assign_tracks(st, np.array([5, 7]), 1, 0, cfg, rng)
    t1, st = assign_tracks(st, np.array([7]), 0, 3, cfg, rng)  # 5 missed: a gap
    t2, st = assign_tracks(st, np.array([5, 7]), 0, 5, cfg, rng)
    assert t1[0] == t0[1] and t2.tolist() == t0[:2].tolist()
    assert len(set(t0.tolist())) == 3  # the false positive has its own id
    t3, st = assign_tracks(st, np.array([5]), 0, 5 + cfg.track_timeout + 1, cfg, rng)
    assert t3[0] not in t0.tolist()


def test_id_switches():
    cfg = dataclasses.replace(CAMERA, id_switch=0.5)
    rng = np.random.default_rng(0)
    st, seen = new_tracker(), set()
    for k in range(50):
        t, st = assign_tracks(st, np.array([1]), 0, k, cfg, rng)
        seen.add(int(t[0]))
    assert 10 < len(seen) < 45


@pytest.mark.parametrize("seed", [0, 1])
def test_appearance_lookalikes_and_view_change(seed):
    cfg = app.AppearanceConfig()
    table = app.AppearanceTable(cfg, seed)
    oids = np.arange(400)
    cls = np.full(400, CLS["car"])
    table.ensure(oids, cls)
    pal = table.palette_id
    same = np.flatnonzero(pal == pal[pal >= 0][0])
    assert len(same) >= 2 and np.dot(table.z[same[0]], table.z[same[1]]) > 0.95
    rng = np.random.default_rng(seed)
    one = np.zeros(2, dtype=np.int64)
    obs = app.observe(table, one, cls[:2], np.array([0.0, np.pi]), np.zeros(2), np.zeros(2), rng)
    near = app.observe(table, one, cls[:2], np.array([0.0, 0.1]), np.zeros(2), np.zeros(2), rng)
    assert np.dot(obs[0], obs[1]) < np.dot(near[0], near[1])  # viewpoint changes the look


def test_calibration_matcher():
    from acoid_jax.sim.calibration import best_f1, mutual_nn

    rng = np.random.default_rng(0)
    a = app._unit(rng.standard_normal((10, 16)))
    i, j, s = mutual_nn(a, a[::-1])
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == [(k, 9 - k) for k in range(10)]
    np.testing.assert_allclose(s, 1.0)
    res = best_f1(np.array([0.9, 0.8, 0.7, 0.2]), np.array([True, True, False, True]), 4)
    assert res == {"precision": 0.75, "recall": 0.75, "f1": 0.75, "threshold": 0.2}
    assert mutual_nn(a[:0], a)[0].size == 0
