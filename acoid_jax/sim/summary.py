"""Run statistics gathered while recording: counts, object-count distributions, covisibility."""

from __future__ import annotations

from collections import deque

import numpy as np


def distribution(values) -> dict:
    """Median, quartiles, 10/90 percentiles, mean, min, max of a list of counts."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [10, 25, 50, 75, 90])
    return {
        "n": int(v.size),
        "mean": round(float(v.mean()), 2),
        "min": int(v.min()),
        "p10": float(q[0]),
        "p25": float(q[1]),
        "median": float(q[2]),
        "p75": float(q[3]),
        "p90": float(q[4]),
        "max": int(v.max()),
    }


class RunStats:
    """Accumulates per-frame numbers; ``result()`` gives the JSON-able summary part."""

    def __init__(self, focus, comm_range: float, near_focus: float = 50.0, window: int = 5):
        self.focus = np.asarray(focus, dtype=float)
        self.comm_range, self.near_focus, self.window = comm_range, near_focus, window
        self.frames = self.detections = self.false_positives = 0
        self.covisible_pairs = self.pairs_in_range = self.covisible_pairs_any = 0
        self.counts, self.counts_near, self.window_nodes = [], [], []
        self._hist: dict[str, deque] = {}
        self.detected = set()

    def add_frame(self, vids: list, poses: np.ndarray, dets: list) -> None:
        """vids[V], poses[V,4], dets[V] Detections of one frame."""
        self.frames += 1
        n_v = len(vids)
        ns = [len(d.object_id) for d in dets]
        reals = [d.object_id[d.object_id >= 0] for d in dets]
        near = (np.hypot(*(poses[:, :2] - self.focus).T) <= self.near_focus).tolist()
        for vid, n, real, is_near in zip(vids, ns, reals, near, strict=True):
            self.detections += n
            self.false_positives += n - len(real)
            self.counts.append(n)
            if is_near:
                self.counts_near.append(n)
            h = self._hist.setdefault(vid, deque(maxlen=self.window))
            h.append(n)
            if len(h) == self.window:
                self.window_nodes.append(sum(h))
        allreal = np.concatenate(reals) if reals else np.zeros(0, dtype=np.int64)
        self.detected.update(allreal.tolist())
        if n_v > 1:
            i, j = np.triu_indices(n_v, k=1)
            close = np.hypot(*(poses[i, :2] - poses[j, :2]).T) <= self.comm_range
            # Which vehicle pairs share a detected object: a vehicle x object incidence.
            u, inv = np.unique(allreal, return_inverse=True)
            seen = np.zeros((n_v, len(u)), dtype=np.int32)
            seen[np.repeat(np.arange(n_v), [len(r) for r in reals]), inv] = 1
            common = (seen @ seen.T)[i, j] > 0
            self.covisible_pairs_any += int(common.sum())
            self.pairs_in_range += int(close.sum())
            self.covisible_pairs += int((common & close).sum())

    def result(self) -> dict:
        return {
            "frames": self.frames,
            "detections": self.detections,
            "false_positives": self.false_positives,
            "detected_objects": len(self.detected),
            "pairs_in_range": self.pairs_in_range,
            "covisible_pairs": self.covisible_pairs,
            "covisible_pairs_any_range": self.covisible_pairs_any,
            "object_count": distribution(self.counts),
            "object_count_near_focus": distribution(self.counts_near),
            "window_nodes": distribution(self.window_nodes),
        }
