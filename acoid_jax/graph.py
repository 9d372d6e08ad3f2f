"""The spatiotemporal graph on a [T, O] grid, and its pairs.

A window of T frames of one vehicle is a grid: slot ``o`` holds one track in every
frame, cell ``(t, o)`` is a node when ``mask[t, o]``. Spatial edges join the valid
nodes of one frame (attribute: Euclidean distance); temporal edges join the valid
nodes of one slot across frames (attribute: t_j - t_i). The grid *is* the graph, so
attention runs over axis O per frame and over axis T per slot, and no N x N matrix
over N = T*O nodes is ever needed.

Everything here is written for one graph (or one pair); batching is ``jax.vmap`` at
the call site. Slotting and padding to static shapes happen on the host, in NumPy
(the functions at the end of this module).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array


class STGraph(NamedTuple):
    """One vehicle's window as a padded grid graph.

    feat: [T, O, F] float32 node features (appearance, class, size, ...)
    pos:  [T, O, 3] float32 position in the vehicle's own frame (x fwd, y left, z up)
    mask: [T, O]    bool, valid cells
    obj:  [T, O]    int32 ground-truth object id, -1 = none (labels only, never an input)
    """

    feat: Array
    pos: Array
    mask: Array
    obj: Array


class Pair(NamedTuple):
    """Ego and collaborator windows at the same time stamp."""

    ego: STGraph
    collab: STGraph


def _safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm with a finite gradient at zero (double-where)."""
    sq = jnp.sum(x * x, axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), sq * 0.0)  # NaN stays NaN


def spatial_mask(g: STGraph) -> Array:
    """Spatial edges (t, i) <- (t, j): both valid and i != j.

    returns: [T, O, O] bool
    """
    o = g.mask.shape[1]
    both = g.mask[:, :, None] & g.mask[:, None, :]
    return both & ~jnp.eye(o, dtype=bool)[None]


def spatial_attr(g: STGraph) -> Array:
    """Distance between slots i and j within each frame, 0 where no edge.

    returns: [T, O, O] float32
    """
    diff = g.pos[:, :, None, :] - g.pos[:, None, :, :]
    return jnp.where(spatial_mask(g), _safe_norm(diff), 0.0).astype(jnp.float32)


def temporal_mask(g: STGraph) -> Array:
    """Temporal edges (i, o) <- (j, o) along one slot: both valid and i != j.

    returns: [O, T, T] bool
    """
    t = g.mask.shape[0]
    valid = g.mask.T  # [O, T]
    both = valid[:, :, None] & valid[:, None, :]
    return both & ~jnp.eye(t, dtype=bool)[None]


def temporal_attr(g: STGraph) -> Array:
    """Frame-index difference t_j - t_i along each slot, 0 where no edge.

    returns: [O, T, T] float32
    """
    t = g.mask.shape[0]
    steps = jnp.arange(t, dtype=jnp.float32)
    dt = steps[None, :] - steps[:, None]  # [i, j] -> t_j - t_i
    return jnp.where(temporal_mask(g), dt[None], 0.0).astype(jnp.float32)


def spatial_degree(g: STGraph) -> Array:
    """Number of spatial neighbours of each node. returns: [T, O] int32"""
    return jnp.sum(spatial_mask(g), axis=-1, dtype=jnp.int32)


def temporal_degree(g: STGraph) -> Array:
    """Number of temporal neighbours of each node. returns: [T, O] int32"""
    return jnp.sum(temporal_mask(g), axis=-1, dtype=jnp.int32).T


def current(g: STGraph) -> STGraph:
    """The current frame t = T-1 as a one-frame graph (the shareable nodes)."""
    return STGraph(g.feat[-1:], g.pos[-1:], g.mask[-1:], g.obj[-1:])


def correspondence(pair: Pair) -> Array:
    """Ground truth: current-frame slots of both vehicles that see the same object.

    returns: [O_ego, O_col] bool
    """
    e, c = pair.ego, pair.collab
    return same_object(e.obj[-1], e.mask[-1], c.obj[-1], c.mask[-1])


def same_object(recv_obj: Array, recv_ok: Array, send_obj: Array, send_ok: Array) -> Array:
    """The ground truth, defined once: slot pairs that see the same real object.

    recv_obj [O], send_obj [O'] int object ids (-1: a false positive, matching nothing);
    recv_ok [O], send_ok [O'] bool valid slots. returns: [O, O'] bool
    """
    recv_ok = recv_ok & (recv_obj >= 0)
    send_ok = send_ok & (send_obj >= 0)
    return (recv_obj[:, None] == send_obj[None, :]) & recv_ok[:, None] & send_ok[None, :]


def covisible(pair: Pair) -> tuple[Array, Array]:
    """Current-frame slots whose object the other vehicle also sees now.

    returns: (ego_cov [O_ego] bool, collab_cov [O_col] bool)
    """
    corr = correspondence(pair)
    return jnp.any(corr, axis=1), jnp.any(corr, axis=0)


# ----------------------------------------------------------------------------------
# Host side (NumPy): slot variable-size windows into the static grid, stack batches.
# Never under jit: shapes here are data-dependent by nature.


class Detections(NamedTuple):
    """One vehicle's detections in one frame, variable size n (NumPy).

    track: [n] int   vehicle-local tracker id (defines the slot)
    feat:  [n, F]    float node features
    pos:   [n, 3]    float position in the vehicle's frame
    obj:   [n] int   ground-truth object id (-1 = false positive)
    """

    track: np.ndarray
    feat: np.ndarray
    pos: np.ndarray
    obj: np.ndarray


class Slotted(NamedTuple):
    """A window slotted into the grid, and what did not fit."""

    graph: STGraph  # NumPy arrays, [T, O, ...]
    dropped_tracks: int  # tracks that did not fit in O slots
    dropped_nodes: int  # their detections


def slot_window(frames: list[Detections], t_max: int, o_max: int) -> Slotted:
    """Give each track seen in the window one slot, the same slot in every frame.

    The last entry of `frames` is the current frame and lands at t = t_max - 1; a
    window shorter than t_max (start of a run) is padded with empty frames in front.
    Overflow policy: when more than `o_max` tracks are seen, keep the `o_max` tracks
    nearest to the vehicle at their latest detection (the current frame first, since
    only its nodes are shared), and count the rest as dropped -- never silently.
    Slots are ordered by that same rank, so the result does not depend on the order of
    detections within a frame.
    """
    if not frames:
        raise ValueError("a window needs at least one frame")
    if len(frames) > t_max:
        raise ValueError(f"window has {len(frames)} frames, more than T={t_max}")
    feat_dim = frames[-1].feat.shape[1] if frames[-1].feat.ndim == 2 else frames[0].feat.shape[1]
    offset = t_max - len(frames)
    last_seen: dict[int, tuple[int, float]] = {}
    for t, det in enumerate(frames):
        dist = np.linalg.norm(np.asarray(det.pos, np.float64), axis=-1)
        for tr, d in zip(np.asarray(det.track).tolist(), dist.tolist(), strict=True):
            last_seen[tr] = (t, d)
    # Latest frame first, then nearest, then track id for a total order.
    ranked = sorted(last_seen, key=lambda tr: (-last_seen[tr][0], last_seen[tr][1], tr))
    kept = {tr: s for s, tr in enumerate(ranked[:o_max])}

    feat = np.zeros((t_max, o_max, feat_dim), np.float32)
    pos = np.zeros((t_max, o_max, 3), np.float32)
    mask = np.zeros((t_max, o_max), bool)
    obj = np.full((t_max, o_max), -1, np.int32)
    dropped_nodes = 0
    for t, det in enumerate(frames):
        for k, tr in enumerate(np.asarray(det.track).tolist()):
            s = kept.get(tr)
            if s is None:
                dropped_nodes += 1
                continue
            feat[offset + t, s] = det.feat[k]
            pos[offset + t, s] = det.pos[k]
            mask[offset + t, s] = True
            obj[offset + t, s] = det.obj[k]
    graph = STGraph(feat, pos, mask, obj)
    return Slotted(graph, len(ranked) - len(kept), dropped_nodes)


def stack_graphs(graphs: list[STGraph]) -> STGraph:
    """Stack same-shape graphs (NumPy) along a new leading batch axis B."""
    if not graphs:
        raise ValueError("nothing to stack")
    shapes = {tuple(a.shape for a in g) for g in graphs}
    if len(shapes) != 1:
        raise ValueError(f"graphs differ in shape: {sorted(shapes)}")
    return STGraph(*(np.stack(field) for field in zip(*graphs, strict=True)))


def last_frames(g: STGraph, t: int) -> STGraph:
    """The window's last `t` frames, of one graph [T, O] or a batch [..., T, O] (NumPy
    or memory-mapped: a view, nothing is copied).

    Exactly what `slot_window` builds from the last `t` frames: slots are ranked by the
    latest frame a track is seen in, so the tracks of the last `t` frames hold the first
    slots in the same order, overflow included, and a slot seen only earlier is left
    fully masked (padding).
    """
    have = g.mask.shape[-2]
    if not 1 <= t <= have:
        raise ValueError(f"cannot take the last {t} frames of a window of {have}")
    axis = g.mask.ndim - 2
    cut = (slice(None),) * axis + (slice(have - t, None),)
    return STGraph(*(a[cut] for a in g))


def pad_graph(g: STGraph, t_max: int, o_max: int) -> STGraph:
    """Pad a (NumPy) graph with masked frames in front and masked slots at the end."""
    t, o = g.mask.shape
    if t > t_max or o > o_max:
        raise ValueError(f"graph [{t}, {o}] does not fit in [{t_max}, {o_max}]")
    widths = ((t_max - t, 0), (0, o_max - o))

    def pad(a, fill):
        extra = ((0, 0),) * (a.ndim - 2)
        return np.pad(np.asarray(a), widths + extra, constant_values=fill)

    return STGraph(pad(g.feat, 0.0), pad(g.pos, 0.0), pad(g.mask, False), pad(g.obj, -1))
