"""From one MCAP log to vehicle pairs: node features, slotted windows, the pairs' counts.

`pairs_from_log(path, cfg, run)` streams a log's frames, keeps each vehicle's last T
detections, and at every `stride`-th frame emits, for every two equipped vehicles within
`comm_range` that share at least one covisible object in the current frame, both
vehicles' windows slotted into static [T, O] grids (:func:`acoid_jax.graph.slot_window`).
`Counts` tallies what the dataset summary reports (pairs, objects, covisible objects,
overflow drops). `acoid_jax.data` stacks the pairs of every log of a split into a cached
dataset.
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path

import numpy as np

from acoid_jax.config import DataConfig
from acoid_jax.graph import Detections, slot_window

# ----------------------------------------------------------------------------------
# Features.


def num_classes(meta: dict) -> int:
    classes = meta.get("classes") or meta.get("class_names")
    if classes:
        return len(classes)
    from acoid_jax.sim.sensor import CLASS_NAMES

    return len(CLASS_NAMES)


def feature_dim(kind: str, appearance_dim: int, n_classes: int) -> int:
    return appearance_dim + (n_classes + 3 if kind == "appearance+class+size" else 0)


def node_features(vf, kind: str, n_classes: int) -> np.ndarray:
    """Model input per detection: appearance (+ class one-hot + log size).

    Positions are deliberately absent: each vehicle's frame is its own, so raw
    coordinates are not comparable across vehicles; geometry reaches the model through
    the edge attributes only.
    returns: [n, F] float32
    """
    parts = [np.asarray(vf.appearance, np.float32)]
    if kind == "appearance+class+size":
        onehot = np.eye(n_classes, dtype=np.float32)[np.asarray(vf.cls, np.int64)]
        parts += [onehot, np.log1p(np.asarray(vf.size, np.float32))]
    return np.concatenate(parts, axis=-1) if parts[0].size or len(parts) > 1 else parts[0]


def _detections(vf, kind: str, n_classes: int) -> Detections:
    feat = node_features(vf, kind, n_classes)
    return Detections(np.asarray(vf.track_id), feat, np.asarray(vf.pos), np.asarray(vf.object_id))


# ----------------------------------------------------------------------------------
# One log -> pairs.


@dataclasses.dataclass
class Counts:
    pairs: int = 0
    windows: int = 0
    objects: int = 0  # valid current-frame nodes, summed over windows
    covisible: int = 0  # covisible current-frame nodes, summed over windows
    dropped_tracks: int = 0
    dropped_nodes: int = 0

    def add(self, other: Counts) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def _covisible_count(a: np.ndarray, b: np.ndarray) -> int:
    a = set(int(x) for x in a if x >= 0)
    return len(a.intersection(int(x) for x in b if x >= 0))


def pairs_from_log(
    path: str | Path, cfg: DataConfig, run: int, *, poses: bool = False
) -> tuple[list, Counts]:
    """All pairs of one log, streaming its frames.

    returns: (list of (ego STGraph, collab STGraph, run, step) NumPy tuples, counts);
    with `poses`, each tuple also ends in both vehicles' ground-truth poses [4].
    """
    from acoid_jax.io import iter_frames, read_metadata

    meta = read_metadata(path)
    n_classes = num_classes(meta)
    history: dict[str, collections.deque] = {}
    out, counts = [], Counts()
    for frame in iter_frames(path):
        for vid, vf in frame.vehicles.items():
            dq = history.setdefault(vid, collections.deque(maxlen=cfg.window))
            dq.append(_detections(vf, cfg.features, n_classes))
        for vid in list(history):
            if vid not in frame.vehicles:
                del history[vid]  # a vehicle that left: its track history is gone
        if frame.step % cfg.stride:
            continue
        vids = sorted(frame.vehicles)
        for i, a in enumerate(vids):
            for b in vids[i + 1 :]:
                va, vb = frame.vehicles[a], frame.vehicles[b]
                if np.hypot(*(va.pose[:2] - vb.pose[:2])) > cfg.comm_range:
                    continue
                if _covisible_count(va.object_id, vb.object_id) == 0:
                    continue
                sa = slot_window(list(history[a]), cfg.window, cfg.slots)
                sb = slot_window(list(history[b]), cfg.window, cfg.slots)
                cov = _covisible_count(sa.graph.obj[-1][sa.graph.mask[-1]], sb.graph.obj[-1])
                if cov == 0:  # every covisible object was an overflow drop
                    continue
                item = (sa.graph, sb.graph, run, frame.step)
                out.append((*item, va.pose, vb.pose) if poses else item)
                c = Counts(
                    1,
                    2,
                    0,
                    2 * cov,
                    sa.dropped_tracks + sb.dropped_tracks,
                    sa.dropped_nodes + sb.dropped_nodes,
                )
                c.objects = int(sa.graph.mask[-1].sum() + sb.graph.mask[-1].sum())
                counts.add(c)
    return out, counts
