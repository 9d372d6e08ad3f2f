"""The ego's fused object list: its own objects plus the collaborator's, placed by the pose.

For one pair (batch with `jax.vmap` at the call site; nothing here jits itself). The
collaborator's received nodes are transformed into the ego frame by the estimated
`pose.Pose2D`; a received node matched to an ego node is merged into it (the mean of the
ego's position and every received position matched to it), an unmatched received node is
added. Static output capacity O + K: row i < O is ego slot i, row O + j is received
collaborator node j (valid only when it was added). With no pose estimate
(`pose.ok` False) nothing received can be placed, and the fused list is the ego's own.

`fusion_quality` scores one fused list against the ground-truth object ids. See
docs/pose.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from acoid_jax.graph import _safe_norm
from acoid_jax.matching import Match
from acoid_jax.pose import Pose2D, apply


class Fused(NamedTuple):
    """The fused object list of one ego, in the ego frame."""

    pos: jax.Array  # [O+K, 2] float positions (0 where not valid)
    mask: jax.Array  # [O+K] bool valid rows (ego slots, then added collaborator nodes)
    n_sources: jax.Array  # [O+K] int32 detections averaged into the row (0 = invalid)
    merged_into: jax.Array  # [K] int32 ego slot each received node was merged into, -1 = none


class FusionQuality(NamedTuple):
    """Quality of one fused list against ground-truth ids (all [] scalars)."""

    n_fused: jax.Array  # int32 valid rows
    n_added: jax.Array  # int32 received nodes added as new rows
    duplicates: jax.Array  # int32 rows whose object id appears in an earlier row
    gained: jax.Array  # int32 distinct ids beyond the ego's view added correctly
    n_merged: jax.Array  # int32 received nodes merged into an ego row
    n_merged_correct: jax.Array  # int32 of those, merged into the row of the same object
    merged_err_sum: jax.Array  # float Σ position error over merged rows with an id
    n_merged_rows: jax.Array  # int32 ego rows with >= 1 merged node and an id >= 0
    merged_err_mean: jax.Array  # float merged_err_sum / n_merged_rows (0 when none)


def fuse(
    ego_pos: jax.Array,
    ego_mask: jax.Array,
    col_pos: jax.Array,
    received: jax.Array,
    m: Match,
    pose: Pose2D,
) -> Fused:
    """Fuse one pair's object lists into the ego frame.

    ego_pos: [O, 2|3] ego-frame positions (x, y used); ego_mask: [O] bool;
    col_pos: [K, 2|3] collaborator-frame positions; received: [K] bool nodes the ego holds
    (e.g. `ShareResult.sent_col[r]`); m: the `col_to_ego` Match (arrays over K, `best`
    indexes ego slots); pose: collaborator -> ego. To merge only the RANSAC inliers, pass
    `m._replace(matched=m.matched & est.inliers)`: rejected matches are then added.
    """
    o = ego_pos.shape[0]
    ego_xy = jnp.where(ego_mask[:, None], ego_pos[:, :2], 0.0)
    use = jnp.asarray(received, bool) & pose.ok
    q = jnp.where(use[:, None], apply(pose, jnp.where(use[:, None], col_pos[:, :2], 0.0)), 0.0)
    merge = use & m.matched & ego_mask[m.best]
    add = use & ~merge
    onehot = merge[:, None] & (m.best[:, None] == jnp.arange(o)[None, :])  # [K, O]
    n_extra = onehot.sum(0).astype(jnp.int32)  # [O]
    merged = (ego_xy + onehot.astype(q.dtype).T @ q) / (1.0 + n_extra)[:, None]
    pos = jnp.concatenate([jnp.where(ego_mask[:, None], merged, 0.0), q * add[:, None]])
    n_src = jnp.concatenate([jnp.where(ego_mask, 1 + n_extra, 0), add.astype(jnp.int32)])
    return Fused(
        pos=pos,
        mask=jnp.concatenate([ego_mask, add]),
        n_sources=n_src.astype(jnp.int32),
        merged_into=jnp.where(merge, m.best, -1).astype(jnp.int32),
    )


def fusion_quality(
    fused: Fused,
    ego_pos: jax.Array,
    ego_obj: jax.Array,
    col_obj: jax.Array,
    *,
    col_ref: jax.Array | None = None,
    gain_m: float | jax.Array = 1.0,
) -> FusionQuality:
    """Score `fused` (from `fuse`) against ground-truth ids.

    ego_pos: [O, 2|3] the ego's own detections (the same array given to `fuse`);
    ego_obj: [O] int32, col_obj: [K] int32 object ids, -1 = none.

    * duplicates: valid rows with an id >= 0 that an earlier valid row already holds
      (an object the merge missed appears twice);
    * gained: distinct ids >= 0 that the ego's own list lacks and an added row brings;
      with `col_ref [K, 2]` (ego-frame reference positions of the collaborator's
      detections, e.g. `apply(relative_pose(...), col_pos)`, the true pose), an added row
      counts only within `gain_m` metres of its reference;
    * merged position error: no ego-frame ground truth position is given, so the reference
      of a merged row is the ego's own detection of that object (the row's ego slot):
      error = ‖fused position − ego detection‖, over merged rows whose ego id is >= 0.
    """
    o = ego_obj.shape[0]
    ego_mask = fused.mask[:o]
    obj = jnp.concatenate([ego_obj, col_obj]).astype(jnp.int32)
    has = fused.mask & (obj >= 0)
    n = obj.shape[0]
    same = (obj[:, None] == obj[None, :]) & has[:, None] & has[None, :]
    earlier = jnp.arange(n)[None, :] < jnp.arange(n)[:, None]  # [r, r'] r' < r
    seen_before = (same & earlier).any(1)  # [O+K]
    duplicates = (has & seen_before).sum()

    in_ego = ((col_obj[:, None] == ego_obj[None, :]) & ego_mask[None, :]).any(1)  # [K]
    added = fused.mask[o:]
    good = added & (col_obj >= 0) & ~in_ego
    if col_ref is not None:
        good = good & (_safe_norm(fused.pos[o:] - col_ref[:, :2]) < gain_m)
    # distinct ids: a good row counts unless an earlier good row has the same id
    k = col_obj.shape[0]
    same_c = (col_obj[:, None] == col_obj[None, :]) & good[:, None] & good[None, :]
    first = ~(same_c & (jnp.arange(k)[None, :] < jnp.arange(k)[:, None])).any(1)
    gained = (good & first).sum()

    mi = fused.merged_into
    merged = mi >= 0
    right = merged & (col_obj == ego_obj[jnp.maximum(mi, 0)]) & (col_obj >= 0)
    rows = ego_mask & (fused.n_sources[:o] > 1) & (ego_obj >= 0)
    ego_xy = jnp.where(ego_mask[:, None], ego_pos[:, :2], 0.0)
    err = jnp.where(rows, _safe_norm(fused.pos[:o] - ego_xy), 0.0)
    n_rows = rows.sum()
    err_sum = err.sum()
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    return FusionQuality(
        n_fused=i32(fused.mask.sum()),
        n_added=i32(added.sum()),
        duplicates=i32(duplicates),
        gained=i32(gained),
        n_merged=i32(merged.sum()),
        n_merged_correct=i32(right.sum()),
        merged_err_sum=err_sum,
        n_merged_rows=i32(n_rows),
        merged_err_mean=jnp.where(n_rows > 0, err_sum / jnp.maximum(n_rows, 1), 0.0),
    )
