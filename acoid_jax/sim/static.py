"""Static street objects placed from the road network: pure NumPy on a plain net description.

The network is a ``NetGeom`` dict (see ``network.extract_network``, or build one by hand):
  {"edges": [{"id", "from", "to", "lanes": [{"shape": [[x, y], ...], "width", "ped_only"}]}],
   "tls_edges": [edge id, ...] (edges ending at a traffic light), "focus": (x, y)}
with lanes in SUMO's order (index 0 = rightmost, the sidewalk when there is one).

Placed objects: a traffic-light pole at the stop line of every incoming edge of a
signalised junction, street lamps along the sidewalks, signs before junctions, parked
cars half on the kerb, and a denser set of lamps / bollards and parked cars within
``focus_radius`` of the focus intersection (the crowd scenario uses it).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from acoid_jax.sim.sensor import CLASS_SIZE, CLS


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    lamp_spacing: float = 35.0  # metres between street lamps along a sidewalk (0 = none)
    sign_prob: float = 0.5  # probability of a sign before each junction approach
    park_prob: float = 0.12  # probability that a 7-m kerb slot holds a parked car
    focus_radius: float = 0.0  # metres around the focus with the denser set below
    focus_lamp_spacing: float = 12.0
    focus_park_prob: float = 0.4
    end_margin: float = 10.0  # keep kerb objects this far from the junctions


class StaticObjects(NamedTuple):
    """S static objects, global frame."""

    name: list  # [S] str, e.g. "static:tl:B1:0"
    cls: np.ndarray  # int64[S]
    xy: np.ndarray  # float64[S,2]
    yaw: np.ndarray  # float64[S]
    size: np.ndarray  # float64[S,3]


def _along(shape: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points [m,2] and unit directions [m,2] at arc lengths ``s`` [m] of polyline [p,2]."""
    seg = np.diff(shape, axis=0)
    seg_len = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[i]) / seg_len[i]
    d = seg[i] / seg_len[i, None]
    return shape[i] + t[:, None] * seg[i], d


def _length(shape: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(shape, axis=0).T)))


def _right(d: np.ndarray) -> np.ndarray:
    return np.stack([d[:, 1], -d[:, 0]], axis=1)


def place_static(net: dict, cfg: StaticConfig, seed: int) -> StaticObjects:
    """Static objects of ``net`` (deterministic in ``seed``); see the module docstring."""
    rng = np.random.default_rng([int(seed), 0x57A7])
    out: list[tuple[str, int, np.ndarray, float]] = []
    focus = np.asarray(net.get("focus", (0.0, 0.0)), dtype=float)
    tls_edges = set(net.get("tls_edges", ()))
    for e in net["edges"]:
        lanes = e["lanes"]
        if not lanes:
            continue
        kerb = lanes[0]
        shape = np.asarray(kerb["shape"], dtype=float)
        if len(shape) < 2:
            continue
        length = _length(shape)
        # Outer edge of the sidewalk (or of the road when there is none).
        off_lamp = kerb["width"] / 2.0 - 0.3 if kerb["ped_only"] else kerb["width"] / 2.0 + 0.5
        road = lanes[1] if kerb["ped_only"] and len(lanes) > 1 else kerb
        road_shape = np.asarray(road["shape"], dtype=float)
        off_park = road["width"] / 2.0 + 0.8  # half on the kerb

        if e["id"] in tls_edges:
            p, d = _along(shape, np.array([max(length - 0.5, 0.0)]))
            xy = p + _right(d) * (off_lamp + 0.1)
            out.append((f"static:tl:{e['id']}", CLS["traffic_light"], xy[0], 0.0))
        if rng.random() < cfg.sign_prob and length > 2 * cfg.end_margin:
            p, d = _along(shape, np.array([length - cfg.end_margin]))
            xy = p + _right(d) * off_lamp
            yaw = float(np.arctan2(d[0, 1], d[0, 0]))
            out.append((f"static:sign:{e['id']}", CLS["sign"], xy[0], yaw))

        usable = length - 2 * cfg.end_margin
        if usable <= 0:
            continue
        mid = _along(shape, np.array([length / 2.0]))[0][0]
        near_focus = (
            cfg.focus_radius > 0 and np.hypot(*(mid - focus)) < cfg.focus_radius + length / 2
        )
        spacing = cfg.focus_lamp_spacing if near_focus else cfg.lamp_spacing
        if spacing > 0:
            s = cfg.end_margin + np.arange(rng.uniform(0, spacing), usable, spacing)
            p, d = _along(shape, s)
            xy = p + _right(d) * off_lamp
            if near_focus:  # the dense set only within the radius
                xy = xy[np.hypot(*(xy - focus).T) < cfg.focus_radius] if len(xy) else xy
            for j, q in enumerate(xy):
                out.append((f"static:pole:{e['id']}:{j}", CLS["pole"], q, 0.0))
        slots = cfg.end_margin + np.arange(3.5, usable - 3.0, 7.0)
        if len(slots):
            rl = _length(road_shape)
            sp = np.clip(slots * rl / max(length, 1e-9), 0.0, rl)
            p, d = _along(road_shape, sp)
            xy = p + _right(d) * off_park
            prob = np.where(
                np.hypot(*(xy - focus).T) < cfg.focus_radius, cfg.focus_park_prob, cfg.park_prob
            )
            park = rng.random(len(xy)) < prob
            yaws = np.arctan2(d[:, 1], d[:, 0])
            for j in np.flatnonzero(park):
                out.append((f"static:parked:{e['id']}:{j}", CLS["car"], xy[j], float(yaws[j])))

    if not out:
        return StaticObjects(
            [], np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3))
        )
    names, cls, xy, yaw = zip(*out, strict=True)
    cls_a = np.asarray(cls, dtype=np.int64)
    size = CLASS_SIZE[cls_a] * rng.uniform(0.9, 1.1, (len(cls_a), 3))
    return StaticObjects(list(names), cls_a, np.asarray(xy), np.asarray(yaw), size)
