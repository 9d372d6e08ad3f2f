"""Relative pose of the collaborator in the ego frame, from matched objects (issue 15).

Frames are the vehicles' own: x forward, y left, metres, yaw counter-clockwise in radians.
A `Pose2D` (yaw θ, translation t) maps a point p of the *collaborator's* frame into the
*ego's* frame: ``apply(pose, p) = R(θ) p + t``. So t is the collaborator's position and θ
its heading, both seen from the ego.

* `kabsch_2d`: weighted least squares (Umeyama without scale) in closed form, the angle
  from atan2 of the weighted cross-covariance.
* `ransac_2d`: a fixed number of 2-point hypotheses drawn uniformly among the valid
  correspondences with a seeded key (all hypotheses as one vectorised batch), scored by inlier count
  (ties: the smaller residual sum), then a weighted Kabsch refit on the best inlier set.
* `correspondences_from_match`: the matcher's output (`matching.Match`) as padded
  src / dst / valid arrays.
* host-side NumPy metrics: `pose_success`, `pose_summary`.

Every device function is written for one pair, takes masks with its padded arrays, has
static shapes and never jits itself: batch with `jax.vmap`, jit at the call site. See
docs/pose.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax.graph import _safe_norm  # ‖x‖ with a finite gradient at 0
from acoid_jax.matching import Match

MIN_SPREAD_M = 1e-3  # RMS distance of the sources from their centroid below which no fit


class Pose2D(NamedTuple):
    """A 2-D rigid transform collaborator frame -> ego frame (p_ego = R(yaw) p_col + t)."""

    yaw: jax.Array  # [] float radians, counter-clockwise
    t: jax.Array  # [2] float metres
    ok: jax.Array  # [] bool whether the transform is defined (enough points, not degenerate)


class PoseEstimate(NamedTuple):
    """The result of `ransac_2d` for one pair."""

    pose: Pose2D  # the refit on the best inlier set (identity with ok False when no estimate)
    inliers: jax.Array  # [N] bool the best hypothesis' inlier set (the one that was refit)
    n_inliers: jax.Array  # [] int32 its size
    ok: jax.Array  # [] bool n_inliers >= min_inliers and the refit is defined


class Correspondences(NamedTuple):
    """Padded point correspondences src (collaborator frame) -> dst (ego frame)."""

    src: jax.Array  # [N, 2] float collaborator-frame positions (0 where not valid)
    dst: jax.Array  # [N, 2] float ego-frame positions (0 where not valid)
    valid: jax.Array  # [N] bool


class PoseSummary(NamedTuple):
    """Batch summary of pose estimates (host floats)."""

    n_pairs: int
    success_rate: float  # over all pairs; a pair with no estimate is a failure
    no_estimate_rate: float
    median_t_err: float  # metres, over pairs with an estimate (nan when none)
    median_yaw_err_deg: float  # degrees, over pairs with an estimate (nan when none)


# --------------------------------------------------------------------------- transforms


def _rot(yaw: jax.Array) -> jax.Array:
    """[2, 2] rotation by yaw."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle(s) wrapped to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def identity() -> Pose2D:
    return Pose2D(jnp.zeros(()), jnp.zeros(2), jnp.ones((), bool))


def apply(pose: Pose2D, pts: jax.Array) -> jax.Array:
    """Collaborator-frame points `[N, 2]` -> ego-frame points `[N, 2]`."""
    return pts @ _rot(pose.yaw).T + pose.t[None, :]


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """a ∘ b: `apply(compose(a, b), p) == apply(a, apply(b, p))`."""
    return Pose2D(wrap_angle(a.yaw + b.yaw), _rot(a.yaw) @ b.t + a.t, a.ok & b.ok)


def invert(p: Pose2D) -> Pose2D:
    """The inverse transform (ego frame -> collaborator frame)."""
    return Pose2D(-p.yaw, -(_rot(-p.yaw) @ p.t), p.ok)


def relative_pose(ego_pose_global: jax.Array, col_pose_global: jax.Array) -> Pose2D:
    """Ground truth collaborator -> ego from global poses `[3]` = (x, y, yaw).

    A vehicle at global (x, y, yaw) sees a global point g at R(-yaw) (g - (x, y)) (as
    `sim.sensor.to_local`). The logs hold (x, y, z, yaw): pass `pose[[0, 1, 3]]`.
    """
    e = jnp.asarray(ego_pose_global, jnp.float32)
    c = jnp.asarray(col_pose_global, jnp.float32)
    # = compose(invert(E), C), written so the large global coordinates cancel first
    return Pose2D(wrap_angle(c[2] - e[2]), _rot(-e[2]) @ (c[:2] - e[:2]), jnp.ones((), bool))


def pose_error(est: Pose2D, true: Pose2D) -> tuple[jax.Array, jax.Array]:
    """(translation error [] metres, |yaw error| [] radians in [0, pi]).

    The translation error is ‖t_est − t_true‖: the error of the collaborator's position in
    the ego frame. Meaningful only where `est.ok`.
    """
    return _safe_norm(est.t - true.t), jnp.abs(wrap_angle(est.yaw - true.yaw))


# --------------------------------------------------------------------------- solvers


def kabsch_2d(
    src: jax.Array, dst: jax.Array, weight: jax.Array, *, min_spread: float = MIN_SPREAD_M
) -> Pose2D:
    """Weighted least-squares rigid transform with dst ≈ R(yaw) src + t.

    src, dst: [N, 2]; weight: [N] (bool or float, >= 0; 0 = padding). Closed form: with
    centred points s, d, yaw = atan2(Σ w (s_x d_y − s_y d_x), Σ w (s·d)) and
    t = μ_d − R μ_s. `ok` is False with fewer than 2 weighted points or with sources that
    do not spread beyond `min_spread` metres RMS (no rotation is defined); the values are
    then the identity, finite, with finite gradients (double-where throughout).
    """
    w = jnp.maximum(jnp.asarray(weight, src.dtype), 0.0)
    n_pts = jnp.sum(w > 0)
    w_sum = w.sum()
    has_w = (n_pts >= 2) & (w_sum > 0)
    w_safe = jnp.where(has_w, w_sum, 1.0)
    w = jnp.where(has_w, w, 0.0)
    # where(w > 0, ...): garbage (even NaN) in padded rows never reaches the sums
    src = jnp.where(w[:, None] > 0, src, 0.0)
    dst = jnp.where(w[:, None] > 0, dst, 0.0)
    mu_s = (w[:, None] * src).sum(0) / w_safe
    mu_d = (w[:, None] * dst).sum(0) / w_safe
    s = jnp.where(w[:, None] > 0, src - mu_s[None, :], 0.0)
    d = jnp.where(w[:, None] > 0, dst - mu_d[None, :], 0.0)
    cos_t = jnp.sum(w * (s[:, 0] * d[:, 0] + s[:, 1] * d[:, 1]))
    sin_t = jnp.sum(w * (s[:, 0] * d[:, 1] - s[:, 1] * d[:, 0]))
    spread = jnp.sum(w * (s * s).sum(-1)) / w_safe
    ok = has_w & (spread > min_spread**2) & (cos_t * cos_t + sin_t * sin_t > 0)
    yaw = jnp.where(ok, jnp.arctan2(jnp.where(ok, sin_t, 0.0), jnp.where(ok, cos_t, 1.0)), 0.0)
    t = jnp.where(ok, mu_d - _rot(yaw) @ mu_s, 0.0)
    return Pose2D(yaw, t, ok)


def _sample_pairs(key: jax.Array, valid: jax.Array, iters: int) -> jax.Array:
    """`[iters, 2]` int32 indices of 2 distinct entries, uniform among the valid ones.

    Two uniforms per hypothesis pick ranks a != b among the n valid entries (b uniform over
    the other n − 1), mapped to row indices through the running count of valid rows. The
    draws do not depend on N, so padding appended after the valid rows changes nothing.
    With n < 2 the pair repeats a row or includes an invalid one, and its fit is not ok.
    """
    n = valid.sum()
    rank = jnp.cumsum(valid) - 1  # [N] rank of each valid row among the valid ones
    u = jax.random.uniform(key, (iters, 2))
    a = jnp.minimum(jnp.floor(u[:, 0] * n), n - 1).astype(jnp.int32)
    off = jnp.minimum(jnp.floor(u[:, 1] * (n - 1)), n - 2).astype(jnp.int32)
    b = (a + 1 + off) % jnp.maximum(n, 1)
    ab = jnp.stack([a, b], 1)  # [iters, 2] ranks
    hit = valid[None, None, :] & (rank[None, None, :] == ab[:, :, None])  # [iters, 2, N]
    return jnp.argmax(hit, axis=-1).astype(jnp.int32)


def _residuals(pose: Pose2D, src: jax.Array, dst: jax.Array) -> jax.Array:
    """`[N]` ‖apply(pose, src) − dst‖."""
    return _safe_norm(apply(pose, src) - dst)


def ransac_2d(
    src: jax.Array,
    dst: jax.Array,
    valid: jax.Array,
    key: jax.Array,
    *,
    iters: int = 64,
    inlier_m: float | jax.Array = 1.0,
    min_inliers: int | jax.Array = 3,
) -> PoseEstimate:
    """Robust rigid transform dst ≈ R src + t from padded correspondences.

    src, dst: [N, 2]; valid: [N] bool; key: a PRNG key. `iters` (static) minimal samples of
    2 valid correspondences give `iters` Kabsch hypotheses, evaluated as one batch; a
    hypothesis' inliers are the valid rows with residual < `inlier_m` metres; the best has
    the most inliers (ties: the smallest residual sum over its inliers, then the first).
    The pose is the Kabsch refit on that inlier set. `ok` is False ("no estimate") when it
    has fewer than `min_inliers` rows; the pose is then the identity with ok False.
    `inlier_m` and `min_inliers` may be traced arrays (one program for a sweep).
    """
    valid = jnp.asarray(valid, bool)
    src = jnp.where(valid[:, None], src, 0.0)
    dst = jnp.where(valid[:, None], dst, 0.0)
    pick = _sample_pairs(key, valid, iters)  # [iters, 2]

    def hypothesis(ij):
        h = kabsch_2d(src[ij], dst[ij], valid[ij])
        r = _residuals(h, src, dst)
        inl = valid & (r < inlier_m) & h.ok
        return inl, jnp.sum(jnp.where(inl, r, 0.0))

    inl, res = jax.vmap(hypothesis)(pick)  # [iters, N], [iters]
    count = inl.sum(1)
    res = jnp.where(count == count.max(), res, jnp.finfo(res.dtype).max)
    best = jnp.argmin(res)
    inliers = inl[best]
    n_inl = count[best].astype(jnp.int32)
    fit = kabsch_2d(src, dst, inliers)
    ok = (n_inl >= min_inliers) & fit.ok
    pose = Pose2D(jnp.where(ok, fit.yaw, 0.0), jnp.where(ok, fit.t, 0.0), ok)
    return PoseEstimate(pose, inliers, n_inl, ok)


def correspondences_from_match(ego_pos: jax.Array, col_pos: jax.Array, m: Match) -> Correspondences:
    """Correspondences from the ego's matches of received collaborator nodes.

    ego_pos: [O, 2] (or [O, 3]; only x, y are used) the ego's current-frame positions;
    col_pos: [O', 2|3] the collaborator's, in its own frame; m: the `col_to_ego` direction
    of `matching.coid` (arrays over collaborator slots; `best[j]` indexes ego slots). Row j
    is collaborator node j -> ego node best[j], valid where `m.matched[j]`: N = O' rows,
    so `PoseEstimate.inliers` is indexed by collaborator slot.
    """
    valid = m.matched
    src = jnp.where(valid[:, None], col_pos[:, :2], 0.0)
    dst = jnp.where(valid[:, None], ego_pos[m.best, :2], 0.0)
    return Correspondences(src, dst, valid)


# --------------------------------------------------------------------------- metrics (host)


def pose_success(t_err, yaw_err, t_thresh: float = 1.0, yaw_thresh_deg: float = 5.0, ok=None):
    """NumPy bool array: t_err < t_thresh metres and yaw_err < yaw_thresh_deg (yaw_err in
    radians), and, when `ok` is given, an estimate exists."""
    t_err, yaw_err = np.asarray(t_err), np.asarray(yaw_err)
    out = (t_err < t_thresh) & (yaw_err < np.radians(yaw_thresh_deg))
    return out if ok is None else out & np.asarray(ok, bool)


def pose_summary(
    t_err, yaw_err, ok, *, t_thresh: float = 1.0, yaw_thresh_deg: float = 5.0
) -> PoseSummary:
    """Summary over a batch `[B]` (host NumPy): success rate over all pairs, no-estimate
    rate, median translation (m) and yaw (deg) errors over the pairs with an estimate."""
    t_err = np.asarray(t_err, np.float64).reshape(-1)
    yaw_err = np.asarray(yaw_err, np.float64).reshape(-1)
    ok = np.asarray(ok, bool).reshape(-1)
    n = ok.size
    if n == 0:
        return PoseSummary(0, float("nan"), float("nan"), float("nan"), float("nan"))
    succ = pose_success(t_err, yaw_err, t_thresh, yaw_thresh_deg, ok)
    has = ok.any()
    return PoseSummary(
        n_pairs=int(n),
        success_rate=float(succ.mean()),
        no_estimate_rate=float(1.0 - ok.mean()),
        median_t_err=float(np.median(t_err[ok])) if has else float("nan"),
        median_yaw_err_deg=float(np.degrees(np.median(yaw_err[ok]))) if has else float("nan"),
    )
