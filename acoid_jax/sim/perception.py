"""Frames of all connected vehicles at one time: geometry, dropout, noise, false
positives, tracker, appearance. Batched over vehicles (V) because NumPy's per-call
overhead, not arithmetic, dominates at these sizes."""

from __future__ import annotations

import numpy as np

from acoid_jax.sim import appearance as app
from acoid_jax.sim.sensor import (
    Detections,
    Scene,
    SensorConfig,
    TrackerState,
    Visible,
    assign_tracks,
    drop_and_perturb,
    false_positives,
    visibility_batch,
)


def sense_all(
    scene: Scene,
    poses: np.ndarray,
    egos: np.ndarray,
    cfg: SensorConfig,
    table: app.AppearanceTable,
    trackers: list,
    frame: int,
    rng: np.random.Generator,
) -> tuple[list, list]:
    """Detections of the V vehicles at poses[V,4] (x, y, z, yaw; scene rows egos[V]).

    ``table`` must already hold the latent vectors of every scene object; ``trackers[V]``
    are the vehicles' tracker states (new ones are returned). The random draws come from
    ``rng`` in a fixed order, so a seeded generator gives a reproducible frame. In each
    vehicle's list, real detections come nearest first, false positives last.
    """
    n_v = len(poses)
    vis_list = visibility_batch(scene, poses, egos, cfg)
    owner = np.repeat(np.arange(n_v), [len(v.index) for v in vis_list])
    allv = Visible(*(np.concatenate(f) for f in zip(*vis_list, strict=True)))
    allv = allv._replace(local=allv.local.reshape(-1, 2))
    keep, pos, size, yaw = drop_and_perturb(allv, scene, cfg, rng)
    owner = owner[keep]
    idx = allv.index[keep]
    oid, cls = scene.oid[idx], scene.cls[idx]
    f_owner, fcls, fpos, fsize, fyaw, fdist = false_positives(cfg, rng, n_v)

    all_oid = np.concatenate([oid, np.full(len(fcls), -1, dtype=np.int64)])
    all_cls = np.concatenate([cls, fcls])
    theta = np.concatenate(
        [app.view_angle(allv.local[keep], allv.yaw[keep]), rng.uniform(-np.pi, np.pi, len(fcls))]
    )
    dist = np.concatenate([allv.dist[keep], fdist]) / cfg.range_m
    occluded = np.concatenate([1.0 - allv.visible[keep], rng.uniform(0.0, 0.5, len(fcls))])
    look = app.observe(table, all_oid, all_cls, theta, dist, occluded, rng)

    # Group the rows by vehicle, real detections first, false positives last (both already
    # in order, so a stable sort keeps it), then hand out contiguous slices.
    n_real = len(oid)
    by = np.concatenate([owner, f_owner])
    perm = np.lexsort((np.arange(len(by)) >= n_real, by))
    bounds = np.searchsorted(by[perm], np.arange(n_v + 1)).tolist()
    n_fp = np.bincount(f_owner, minlength=n_v).tolist()
    g_oid, g_cls = all_oid[perm], all_cls[perm]
    g_pos = np.concatenate([pos, fpos]).astype(np.float32)[perm]
    g_size = np.concatenate([size, fsize]).astype(np.float32)[perm]
    g_yaw = np.concatenate([yaw, fyaw]).astype(np.float32)[perm]
    g_look = look[perm]
    out, new_trackers = [], []
    for v in range(n_v):
        a, b = bounds[v], bounds[v + 1]
        tid, st = assign_tracks(trackers[v], g_oid[a : b - n_fp[v]], n_fp[v], frame, cfg, rng)
        new_trackers.append(st)
        out.append(
            Detections(
                track_id=tid,
                object_id=g_oid[a:b],
                cls=g_cls[a:b],
                pos=g_pos[a:b],
                size=g_size[a:b],
                yaw=g_yaw[a:b],
                appearance=g_look[a:b],
            )
        )
    return out, new_trackers


def sense(
    scene: Scene,
    pose: np.ndarray,
    ego: int,
    cfg: SensorConfig,
    table: app.AppearanceTable,
    tracker: TrackerState,
    frame: int,
    rng: np.random.Generator,
) -> tuple[Detections, TrackerState]:
    """``sense_all`` for one vehicle."""
    dets, trackers = sense_all(
        scene, pose[None], np.array([ego]), cfg, table, [tracker], frame, rng
    )
    return dets[0], trackers[0]
