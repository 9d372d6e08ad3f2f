"""Sensor model of one connected vehicle: pure NumPy, no SUMO.

Global frame: SUMO's net coordinates (x east, y north, z up, metres), yaw in radians
counter-clockwise from +x. Vehicle frame: origin on the ground below the centre of the
vehicle's box, x forward, y left, z up. The sensor sits at the vehicle frame's origin.

A frame is sensed in three steps, each a pure function:
  1. ``visibility``: range, field of view and 2-D angular occlusion by nearer boxes
     (deterministic geometry),
  2. ``observe``: dropout, Gaussian noise, false positives, local tracker ids and the
     appearance descriptor (random, from an explicit ``np.random.Generator``),
  3. ``assign_tracks``: the vehicle's own tracker (ids are local, may switch).
Names of shapes: N objects in the scene, n candidates / detections, A appearance
dimension.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

CLASS_NAMES = (
    "car",
    "truck",
    "bus",
    "bicycle",
    "pedestrian",
    "traffic_light",
    "sign",
    "pole",
)
CLS = {name: i for i, name in enumerate(CLASS_NAMES)}
# Nominal (l, w, h) per class, used for false positives.
CLASS_SIZE = np.array(
    [
        [4.5, 1.8, 1.5],
        [7.1, 2.4, 2.4],
        [12.0, 2.5, 3.4],
        [1.6, 0.65, 1.7],
        [0.25, 0.5, 1.72],
        [0.3, 0.3, 4.0],
        [0.1, 0.7, 2.5],
        [0.25, 0.25, 6.0],
    ]
)


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """Range, field of view, occlusion and noise of one sensor preset."""

    name: str = "camera"
    range_m: float = 80.0  # detections beyond this centre distance are dropped
    fov_deg: float = 90.0  # horizontal field of view, centred on +x
    min_range_m: float = 1.0
    min_visible: float = 0.3  # unoccluded fraction of the angular extent needed
    occluder_height_ratio: float = 0.5  # an occluder must be >= ratio * target height
    angular_res_deg: float = 0.25  # depth-buffer bin width
    pos_sigma_m: float = 0.1  # position noise: sigma + sigma_rel * distance
    pos_sigma_rel: float = 0.01
    size_sigma_rel: float = 0.05
    yaw_sigma_deg: float = 5.0
    dropout: float = 0.05  # base miss probability ...
    dropout_occ: float = 0.3  # ... plus this times the occluded fraction ...
    dropout_far: float = 0.15  # ... plus this times (distance / range)^2
    fp_rate: float = 0.3  # mean false positives per frame (Poisson)
    track_timeout: int = 10  # frames a lost track is kept before a new id is given
    id_switch: float = 0.0  # per-detection probability that the tracker swaps in a new id


SENSOR_PRESETS = {
    "camera": SensorConfig(),
    "lidar360": SensorConfig(
        name="lidar360",
        range_m=60.0,
        fov_deg=360.0,
        pos_sigma_m=0.05,
        pos_sigma_rel=0.003,
        size_sigma_rel=0.03,
        yaw_sigma_deg=3.0,
        fp_rate=0.5,
    ),
}


def with_noise(cfg: SensorConfig, pose: float = 1.0, detection: float = 1.0) -> SensorConfig:
    """The sensor `cfg` with its object-pose noise (position and yaw sigmas) times `pose`
    and its detection noise (the three miss terms and the false-positive rate) times
    `detection`; (1, 1) returns `cfg` itself, so the presets' logs are unchanged.

    Levels of the pose-success noise curve (issue 15): 0 is a perfect sensor on that
    axis. Miss probabilities above 1 simply miss everything they apply to."""
    if pose < 0 or detection < 0:
        raise ValueError(f"noise levels must be >= 0, got pose={pose}, detection={detection}")
    if pose == 1.0 and detection == 1.0:
        return cfg
    return dataclasses.replace(
        cfg,
        pos_sigma_m=cfg.pos_sigma_m * pose,
        pos_sigma_rel=cfg.pos_sigma_rel * pose,
        yaw_sigma_deg=cfg.yaw_sigma_deg * pose,
        dropout=cfg.dropout * detection,
        dropout_occ=cfg.dropout_occ * detection,
        dropout_far=cfg.dropout_far * detection,
        fp_rate=cfg.fp_rate * detection,
    )


def of_config(sim_cfg) -> SensorConfig:
    """The sensor of a [sim] config: its preset `sim.sensor` at `sim.pose_noise` /
    `sim.detection_noise` (`with_noise`)."""
    return with_noise(SENSOR_PRESETS[sim_cfg.sensor], sim_cfg.pose_noise, sim_cfg.detection_noise)


class Scene(NamedTuple):
    """Every object at one time step, global frame (N objects)."""

    oid: np.ndarray  # int64[N] global object id
    cls: np.ndarray  # int64[N]
    xy: np.ndarray  # float64[N,2] box centre
    yaw: np.ndarray  # float64[N] heading, radians CCW from +x
    size: np.ndarray  # float64[N,3] (l, w, h)


class Visible(NamedTuple):
    """Objects that pass range, FOV and occlusion (n of them), nearest first."""

    index: np.ndarray  # int64[n] rows of the Scene
    local: np.ndarray  # float64[n,2] centre in the vehicle frame
    yaw: np.ndarray  # float64[n] heading relative to the vehicle
    dist: np.ndarray  # float64[n] centre distance
    visible: np.ndarray  # float64[n] unoccluded fraction of the angular extent, in (0, 1]


class Detections(NamedTuple):
    """One vehicle's frame (n detections)."""

    track_id: np.ndarray  # int64[n]
    object_id: np.ndarray  # int64[n], -1 for false positives
    cls: np.ndarray  # int64[n]
    pos: np.ndarray  # float32[n,3] vehicle frame
    size: np.ndarray  # float32[n,3]
    yaw: np.ndarray  # float32[n]
    appearance: np.ndarray  # float32[n,A]


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi] (arithmetic only: transcendentals dominate this module's cost)."""
    return a - (2.0 * np.pi) * np.round(a / (2.0 * np.pi))


def to_local(xy: np.ndarray, yaw: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global boxes [n,2], [n] -> vehicle frame of ``pose`` = (x, y, z, yaw)."""
    c, s = np.cos(pose[3]), np.sin(pose[3])
    d = xy - pose[None, :2]
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    return local, wrap(yaw - pose[3])


def box_corners(local: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Oriented 2-D boxes -> corners float64[n,4,2]."""
    hl, hw = size[:, 0:1] / 2.0, size[:, 1:2] / 2.0
    sx = np.array([1.0, 1.0, -1.0, -1.0])
    sy = np.array([1.0, -1.0, -1.0, 1.0])
    cx, cy = sx * hl, sy * hw  # [n,4] in the box's own frame
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([local[:, :1] + c * cx - s * cy, local[:, 1:] + s * cx + c * cy], axis=2)


_HEIGHT_LEVELS = np.array([0.0, 1.6, 2.2, 3.0])  # occluder height classes (metres)


def visibility(scene: Scene, pose: np.ndarray, ego: int, cfg: SensorConfig) -> Visible:
    """``visibility_batch`` for one sensor at ``pose``; scene row ``ego`` is skipped."""
    return visibility_batch(scene, pose[None], np.array([ego]), cfg)[0]


def visibility_batch(
    scene: Scene, poses: np.ndarray, egos: np.ndarray, cfg: SensorConfig
) -> list[Visible]:
    """Range, FOV and angular occlusion for V sensors at poses[V,4] (rows egos[V] skipped).

    Each box subtends an angular interval seen from the sensor. The circle is cut into
    bins of ``angular_res_deg``; a 1-D depth buffer keeps, per bin, the nearest box
    (nearest corner) covering it. A target's bin is visible when nothing nearer and tall
    enough covers it (occluder height >= ``occluder_height_ratio`` x target height,
    quantised to the levels 0, 1.6, 2.2, 3 m) and the bin is inside the FOV; the visible
    fraction of its bins must reach ``min_visible``. All sensors are processed as one
    flat set of (sensor, object) pairs P: NumPy's per-call overhead, not arithmetic,
    dominates at these sizes. The cheap steps (distance, vehicle-frame position, a
    half-plane cull) run on the dense [V, N] grid; the transcendental ones only on the
    pairs that survive them.
    """
    n_v = len(poses)
    reach = cfg.range_m + 8.0  # boxes just beyond range may still occlude
    dx = scene.xy[:, 0][None] - poses[:, 0:1]  # [V,N]
    dy = scene.xy[:, 1][None] - poses[:, 1:2]
    d2 = dx * dx + dy * dy
    c, s_ = np.cos(poses[:, 3:4]), np.sin(poses[:, 3:4])
    lx = c * dx + s_ * dy  # vehicle frame
    ly = -s_ * dx + c * dy
    near_mask = d2 <= reach * reach
    half_fov = np.radians(min(cfg.fov_deg, 360.0)) / 2.0
    narrow = cfg.fov_deg < 360.0
    if narrow:
        rad_o = 0.5 * np.hypot(scene.size[:, 0], scene.size[:, 1])  # bounding circle
        if cfg.fov_deg <= 170.0:
            # Conservative pre-cull: a bounding circle entirely (by 1 cm) behind the sensor
            # or beyond one edge of the FOV wedge fails the exact test below as well.
            ch, sh = np.cos(half_fov), np.sin(half_fov)
            lim = rad_o[None] + 0.01
            near_mask &= (lx >= -lim) & (np.abs(ly) * ch - lx * sh <= lim)
    near_mask[np.arange(n_v), egos] = False
    vi, oi = np.nonzero(near_mask)  # pairs, sorted by sensor
    flat = vi * d2.shape[1] + oi
    lx, ly = lx.ravel()[flat], ly.ravel()[flat]
    dist = np.sqrt(d2.ravel()[flat])
    centre_ang = np.arctan2(ly, lx)
    if narrow:  # exact cull by the bounding circle before any corner math
        pad = np.arcsin(np.clip(rad_o[oi] / np.maximum(dist, 1e-9), 0.0, 1.0))
        view = np.flatnonzero(np.abs(centre_ang) - pad <= half_fov)
        vi, oi, lx, ly, dist, centre_ang = (
            vi[view],
            oi[view],
            lx[view],
            ly[view],
            dist[view],
            centre_ang[view],
        )
    lyaw = wrap(scene.yaw[oi] - poses[vi, 3])
    size = scene.size[oi]
    # Corners as [4, P] (same arithmetic as box_corners), reduced over the corner axis.
    cx = _SX[:, None] * (size[:, 0] / 2.0)
    cy = _SY[:, None] * (size[:, 1] / 2.0)
    cc, sc = np.cos(lyaw), np.sin(lyaw)
    kx = lx + cc * cx - sc * cy
    ky = ly + sc * cx + cc * cy
    off = wrap(np.arctan2(ky, kx) - centre_ang)
    lo = centre_ang + off.min(axis=0)
    hi = centre_ang + off.max(axis=0)
    near = np.minimum(np.sqrt((kx * kx + ky * ky).min(axis=0)), dist)
    res = np.radians(cfg.angular_res_deg)
    n_bins = int(np.ceil(2 * np.pi / res))
    b_lo = np.floor((lo + np.pi) / res).astype(np.int64)
    width = np.maximum(np.floor((hi + np.pi) / res).astype(np.int64) - b_lo + 1, 1)
    n_p = len(vi)
    owner = np.repeat(np.arange(n_p), width)  # one row per (pair, bin)
    start = np.cumsum(width) - width
    bins = ((b_lo - start)[owner] + np.arange(len(owner))) % n_bins
    key = (vi * n_bins)[owner] + bins  # each sensor has its own buffer
    h = size[:, 2]
    z = near[owner]
    need = np.searchsorted(_HEIGHT_LEVELS, cfg.occluder_height_ratio * h, side="right") - 1
    levels = np.unique(need)  # only the height levels some target asks for
    depth = np.full((len(levels), n_v * n_bins), np.inf)
    for j, lvl in enumerate(levels.tolist()):
        th = _HEIGHT_LEVELS[lvl]
        if th <= 0.0 and h.min() >= th:
            np.minimum.at(depth[j], key, z)
        else:
            tall = (h >= th)[owner]
            np.minimum.at(depth[j], key[tall], z[tall])
    lvl_row = np.searchsorted(levels, need)
    ok = depth.ravel()[(lvl_row * (n_v * n_bins))[owner] + key] >= z  # nothing nearer covers it
    if narrow:
        ok &= _fov_bins(n_bins, res, half_fov)[bins]
    vis = np.bincount(owner, weights=ok, minlength=n_p) / width

    keep = np.flatnonzero(
        (vis >= cfg.min_visible) & (dist <= cfg.range_m) & (dist >= cfg.min_range_m)
    )
    sel = keep[np.lexsort((dist[keep], vi[keep]))]  # by sensor, then nearest first
    bounds = np.searchsorted(vi[sel], np.arange(n_v + 1)).tolist()
    local = np.column_stack([lx, ly])
    out = []
    for v in range(n_v):
        p = sel[bounds[v] : bounds[v + 1]]
        out.append(Visible(oi[p], local[p], lyaw[p], dist[p], vis[p]))
    return out


_SX = np.array([1.0, 1.0, -1.0, -1.0])
_SY = np.array([1.0, -1.0, -1.0, 1.0])


@functools.lru_cache(maxsize=8)
def _fov_bins(n_bins: int, res: float, half_fov: float) -> np.ndarray:
    """bool[n_bins]: depth-buffer bins whose centre is inside the FOV."""
    return np.abs(wrap((np.arange(n_bins) + 0.5) * res - np.pi)) <= half_fov + 1e-9


class TrackerState(NamedTuple):
    """A vehicle's tracker memory: object id -> (track id, last frame seen)."""

    next_id: int
    tracks: dict  # {int object id: (int track id, int frame)}


def new_tracker() -> TrackerState:
    return TrackerState(0, {})


def assign_tracks(
    state: TrackerState, oids: np.ndarray, n_fp: int, frame: int, cfg: SensorConfig, rng
) -> tuple[np.ndarray, TrackerState]:
    """Local track ids for the detected objects ``oids`` [n] plus ``n_fp`` false positives.

    An object keeps its id while it is re-detected within ``track_timeout`` frames (so
    dropout gaps do not break tracks); otherwise, or with probability ``id_switch``, it
    gets a fresh id, as a real tracker would. False positives get one-frame ids.
    """
    tracks = {o: v for o, v in state.tracks.items() if frame - v[1] <= cfg.track_timeout}
    nxt = state.next_id
    switch = rng.random(len(oids)) < cfg.id_switch
    out = np.empty(len(oids) + n_fp, dtype=np.int64)
    for i, o in enumerate(oids.tolist()):
        old = tracks.get(o)
        if old is None or switch[i]:
            tid, nxt = nxt, nxt + 1
        else:
            tid = old[0]
        tracks[o] = (tid, frame)
        out[i] = tid
    out[len(oids) :] = np.arange(nxt, nxt + n_fp)
    return out, TrackerState(nxt + n_fp, tracks)


def drop_and_perturb(vis: Visible, scene: Scene, cfg: SensorConfig, rng) -> tuple[np.ndarray, ...]:
    """Dropout, then noisy (pos[n,3], size[n,3], yaw[n]) of the kept rows; returns keep mask too.

    Misses grow with occlusion and distance; position noise grows with distance (a
    depth camera's error is roughly proportional to range).
    """
    n = len(vis.index)
    frac = vis.dist / cfg.range_m
    p_miss = cfg.dropout + cfg.dropout_occ * (1.0 - vis.visible) + cfg.dropout_far * frac**2
    keep = rng.random(n) >= p_miss
    size = scene.size[vis.index]
    sigma = cfg.pos_sigma_m + cfg.pos_sigma_rel * vis.dist
    noise = rng.standard_normal((n, 3)) * sigma[:, None]
    pos = np.column_stack([vis.local, size[:, 2] / 2.0]) + noise * np.array([1.0, 1.0, 0.3])
    size_n = size * np.clip(1.0 + cfg.size_sigma_rel * rng.standard_normal((n, 3)), 0.3, None)
    yaw = wrap(vis.yaw + np.radians(cfg.yaw_sigma_deg) * rng.standard_normal(n))
    return keep, pos[keep], size_n[keep], yaw[keep]


def false_positives(cfg: SensorConfig, rng, n_sensors: int = 1) -> tuple[np.ndarray, ...]:
    """Ghost detections of ``n_sensors`` sensors, uniform in range and FOV:
    (owner[m], cls[m], pos[m,3], size[m,3], yaw[m], dist[m]); owner = sensor index."""
    counts = rng.poisson(cfg.fp_rate, n_sensors)
    owner = np.repeat(np.arange(n_sensors), counts)
    m = len(owner)
    cls = rng.choice(np.array([CLS["car"], CLS["pedestrian"], CLS["sign"], CLS["pole"]]), m)
    dist = rng.uniform(5.0, cfg.range_m, m)
    bearing = rng.uniform(-0.5, 0.5, m) * np.radians(min(cfg.fov_deg, 360.0))
    size = CLASS_SIZE[cls] * rng.uniform(0.7, 1.3, (m, 3))
    pos = np.column_stack([dist * np.cos(bearing), dist * np.sin(bearing), size[:, 2] / 2.0])
    yaw = rng.uniform(-np.pi, np.pi, m)
    return owner, cls.astype(np.int64), pos, size, yaw, dist
