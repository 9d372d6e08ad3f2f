"""Pose and fusion metrics of an evaluation (issue 15, item 4): how well the ego places
the collaborator, and its objects, from the correspondences of the final CoID.

Per pair, at an operating point (per-round budgets, policy, τ, matcher): the sharing
rounds (`sharing.share_from_geometry`, the same per-pair keys as `evaluate`, so the sent
sets are the evaluation's) -> after every round the collaborator -> ego match
(`matching.match`) -> `pose.correspondences_from_match` on the current-frame positions ->
`pose.ransac_2d` (one key per pair) -> `pose.pose_error` against `pose.relative_pose` of
the logged global poses, and the fused list (`fusion.fuse`, `fusion.fusion_quality`).
All of it is one `jit(vmap(vmap(...)))` program over pairs and budgets (the round axis
from the protocol's scan), compiled once per shape and option set; budgets and τ are
traced. The host then reduces over the pairs (`pose_tally`).

A library module (host side): `pose_inputs` reads a `data.PairData`; `pose_metrics` is
one operating point (`eval_report.report_pose`: what `evaluate --pose` adds to the
report); `pose_grid` is the budget × rounds grid of a Fig. 4-style heat map
(`plots.plot_pose_grid`); docs/pose.md.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import data as data_lib
from acoid_jax import tracing
from acoid_jax.fusion import FusionQuality, fuse, fusion_quality
from acoid_jax.matching import match
from acoid_jax.pose import (
    apply,
    correspondences_from_match,
    pose_error,
    ransac_2d,
    relative_pose,
)
from acoid_jax.pose_tally import (
    PoseGrid,
    grid_from_outputs,
    metrics_from_grid,
    round_budgets,
)
from acoid_jax.sharing import LAMBDA, POLICIES, PairEmbeddings, pair_geometry, share_from_geometry


class PoseOptions(NamedTuple):
    """The pose solve and its success test (hashable: part of the program's cache key)."""

    iters: int = 64  # RANSAC hypotheses (static)
    # RANSAC inlier threshold, metres: 3 m, chosen on the validation runs of all four
    # scenarios (experiments/pose_ransac.py; 1 m before session 19)
    inlier_m: float = 3.0
    min_inliers: int = 3  # fewer inliers: no estimate
    t_thresh: float = 1.0  # success: translation error below this (metres) ...
    yaw_thresh_deg: float = 5.0  # ... and yaw error below this (degrees)
    gain_m: float = 1.0  # an added object counts as gained within this of its true place
    inliers_only: bool = True  # fuse merges only RANSAC's inliers (others are added)
    # RANSAC's putative correspondences: "matched", CoID's matches (prob >= τ); or
    # "received", every received node with its best own node, τ or not (RANSAC rejects
    # the wrong ones by geometry; the fused list still merges only CoID's matches).
    # "received" since session 24, chosen on the validation runs of all four scenarios
    # at the operating point k = 4; ahead at k = 2 too, and at k = 8 but on crowd
    # (experiments/README.md)
    putative: str = "received"


PUTATIVE = ("matched", "received")


class PoseInputs(NamedTuple):
    """What the pose needs beside the embeddings, per pair (from `pose_inputs`)."""

    ego_pos: jax.Array  # [P, O, 2] float32 ego current-frame positions (own frame)
    col_pos: jax.Array  # [P, O, 2] float32 collaborator current-frame positions (own frame)
    ego_pose: jax.Array  # [P, 3] float32 (x, y, yaw) of the ego, x, y relative to itself (0)
    col_pose: jax.Array  # [P, 3] float32 (x, y, yaw) of the collaborator, x, y relative to the ego


class PairPose(NamedTuple):
    """Device outputs per pair (leading axes [P, B_k, R] from the program)."""

    t_err: jax.Array  # [] float metres, ‖t_est − t_true‖ (meaningful where ok)
    yaw_err: jax.Array  # [] float radians in [0, π]
    ok: jax.Array  # [] bool an estimate exists
    n_corr: jax.Array  # [] int32 correspondences RANSAC saw (`PoseOptions.putative`)
    n_inliers: jax.Array  # [] int32 RANSAC's best inlier count
    fusion: FusionQuality  # of the fused list with the estimated pose


def pose_inputs(data: data_lib.PairData) -> PoseInputs:
    """Current-frame positions and the ground-truth poses of every pair of `data`.

    The global poses are made relative to the ego's position in float64 before the cast
    to float32 (global coordinates of a few km would lose centimetres). Raises
    `data.DataError` when the dataset has no poses (built before they were saved).
    """
    if data.ego_pose is None or data.col_pose is None:
        raise data_lib.DataError(
            "pose metrics need the vehicles' ground-truth poses (ego_pose, col_pose), and "
            "this dataset has none (built before they were saved): delete its folder and "
            "build it again"
        )
    e = np.asarray(data.ego_pose, np.float64)[:, [0, 1, 3]]
    c = np.asarray(data.col_pose, np.float64)[:, [0, 1, 3]]
    c[:, :2] -= e[:, :2]
    e[:, :2] = 0.0
    return PoseInputs(
        ego_pos=jnp.asarray(np.asarray(data.ego.pos)[:, -1, :, :2], jnp.float32),
        col_pos=jnp.asarray(np.asarray(data.collab.pos)[:, -1, :, :2], jnp.float32),
        ego_pose=jnp.asarray(e, jnp.float32),
        col_pose=jnp.asarray(c, jnp.float32),
    )


# --------------------------------------------------------------------------- device


def _pair_round(pair, inp, received, key, tau, opts: PoseOptions, match_kw) -> PairPose:
    """One pair after one round: received [O] the collaborator nodes the ego holds."""
    m = match(pair.ego.m, pair.ego.mask, pair.col.m, received, tau, **match_kw)  # col -> ego
    return pose_from_match(pair, inp, received, m, key, opts)


def putative(m, received, opts: PoseOptions):
    """`m` with `matched` the correspondences RANSAC sees (`opts.putative`): CoID's
    matches, or every `received [O']` node that has a best own node (prob > 0)."""
    if opts.putative not in PUTATIVE:
        raise ValueError(f"unknown putative {opts.putative!r}; choose one of {PUTATIVE}")
    if opts.putative == "matched":
        return m
    return m._replace(matched=jnp.asarray(received, bool) & (m.prob > 0))


def solve_pose(inp: PoseInputs, m, key, opts: PoseOptions, received=None):
    """The pose solve of one pair's match `m`: (correspondences, RANSAC estimate).
    `received [O']`: the held collaborator nodes (needed by `putative="received"`)."""
    if opts.putative != "matched" and received is None:
        raise ValueError(f"putative {opts.putative!r} needs the received nodes")
    corr = correspondences_from_match(inp.ego_pos, inp.col_pos, putative(m, received, opts))
    est = ransac_2d(
        corr.src,
        corr.dst,
        corr.valid,
        key,
        iters=opts.iters,
        inlier_m=opts.inlier_m,
        min_inliers=opts.min_inliers,
    )
    return corr, est


def pose_from_match(
    emb: PairEmbeddings, inp: PoseInputs, received, m, key, opts: PoseOptions
) -> PairPose:
    """One pair, one round, from a collaborator -> ego match `m` of the `received [O]`
    nodes by any matcher (ours, a baseline): correspondences (`putative`), RANSAC, pose
    error, fused list (CoID's matches among RANSAC's inliers merged) and quality.
    `emb`: masks and ids only; `inp`: one pair's `PoseInputs`."""
    corr, est = solve_pose(inp, m, key, opts, received)
    true = relative_pose(inp.ego_pose, inp.col_pose)
    t_err, yaw_err = pose_error(est.pose, true)
    m_fuse = m._replace(matched=m.matched & est.inliers) if opts.inliers_only else m
    fused = fuse(inp.ego_pos, emb.ego.mask, inp.col_pos, received, m_fuse, est.pose)
    ref, obj = apply(true, inp.col_pos), (emb.ego.obj, emb.col.obj)
    q = fusion_quality(fused, inp.ego_pos, *obj, col_ref=ref, gain_m=opts.gain_m)
    n_corr = corr.valid.sum(dtype=jnp.int32)
    return PairPose(t_err, yaw_err, est.ok, n_corr, est.n_inliers, q)


def _pair_grid(pair, inp, budgets, key, tau, cfg) -> PairPose:
    """PairPose [B_k, R] of one pair: the same sharing key as `sweep` (per pair, every
    budget), the RANSAC key folded from it (common random numbers across budgets)."""
    geom = pair_geometry(pair)
    rkey = jax.random.fold_in(key, 1)

    def one_budget(b):
        res = share_from_geometry(
            geom, b, policy=cfg["policy"], key=key, k_max=cfg["k_max"], lam=cfg["lam"]
        )
        return jax.vmap(
            lambda recv: _pair_round(pair, inp, recv, rkey, tau, cfg["opts"], cfg["match_kw"])
        )(res.sent_col)

    return jax.vmap(one_budget)(budgets)


def pose_embeddings(
    pairs: PairEmbeddings,
    inputs: PoseInputs,
    budgets: jax.Array,
    policy: str,
    key: jax.Array,
    tau: float | jax.Array,
    *,
    k_max: int | None = None,
    lam: float = LAMBDA,
    options: PoseOptions = PoseOptions(),
    pair_batch: int | None = None,
    **match_kw,
) -> PairPose:
    """PairPose with leading axes [P, B_k, R] for budgets [B_k, R] (not jitted here).

    key: one PRNG key, split per pair as `sweep.sweep_embeddings` does. pair_batch: map
    over pairs in chunks of this size (memory: RANSAC holds [iters, O] per cell)."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {POLICIES}")
    cfg = dict(policy=policy, k_max=k_max, lam=lam, opts=options, match_kw=match_kw)
    b = jnp.asarray(budgets, jnp.int32)
    keys = jax.random.split(key, pairs.ego.m.shape[0])
    per_pair = lambda x: _pair_grid(x[0], x[1], b, x[2], tau, cfg)  # noqa: E731
    if pair_batch is None:
        return jax.vmap(per_pair)((pairs, inputs, keys))
    return jax.lax.map(per_pair, (pairs, inputs, keys), batch_size=pair_batch)


def split_ransac(options: PoseOptions) -> tuple[PoseOptions, jax.Array, jax.Array]:
    """(`options` with RANSAC's inlier threshold and minimum inlier count at the defaults,
    the two as traced scalars): a program keyed by the first serves every setting (a
    validation study sweeps them; `ransac_2d` takes both as arrays)."""
    default = PoseOptions()
    static = options._replace(inlier_m=default.inlier_m, min_inliers=default.min_inliers)
    return static, jnp.float32(options.inlier_m), jnp.int32(options.min_inliers)


def with_ransac(static: PoseOptions, inlier_m, min_inliers) -> PoseOptions:
    """`static` with the (traced) RANSAC settings put back, inside a program."""
    return static._replace(inlier_m=inlier_m, min_inliers=min_inliers)


@functools.lru_cache(maxsize=32)
def _program(policy: str, k_max, lam: float, options: PoseOptions, pair_batch, match_items):
    """jit of `pose_embeddings`: fn(pairs, inputs, budgets, key, tau, inlier_m, min_inliers),
    `options` (RANSAC's two settings aside, `split_ransac`) closed over."""
    kw = dict(match_items)

    def run(pairs, inputs, budgets, key, tau, inlier_m, min_inliers):
        tracing.count(("pose", policy, options))
        return pose_embeddings(
            pairs,
            inputs,
            budgets,
            policy,
            key,
            tau,
            k_max=k_max,
            lam=lam,
            options=with_ransac(options, inlier_m, min_inliers),
            pair_batch=pair_batch,
            **kw,
        )

    return jax.jit(run)


def n_traces() -> int:
    """How often a pose program was traced, all option sets together (tests)."""
    return tracing.total("pose")


# --------------------------------------------------------------------------- host


def _check(pairs: PairEmbeddings, inputs: PoseInputs) -> None:
    p, o = pairs.col.m.shape[:2]
    if inputs.col_pos.shape[:2] != (p, o) or inputs.ego_pos.shape[:2] != pairs.ego.m.shape[:2]:
        raise ValueError(
            f"embeddings ({p} pairs, {o} slots) and pose inputs "
            f"{tuple(inputs.col_pos.shape[:2])} are not of the same pairs"
        )


def pose_grid(
    data: data_lib.PairData | PoseInputs,
    pairs: PairEmbeddings,
    budgets,
    rounds: int,
    policy: str,
    tau: float,
    *,
    seed: int = 0,
    k_max: int | None = None,
    lam: float = LAMBDA,
    options: PoseOptions = PoseOptions(),
    pair_batch: int | None = None,
    **match_kw,
) -> PoseGrid:
    """Pose success and fusion over every (budget, interaction count 1..R).

    data: the PairData the embeddings `pairs` were computed from (or its `pose_inputs`);
    budgets: [B_k] k per round or [B_k, R]; the random policies use `key(seed)` split per
    pair, as `evaluate` does. One compiled program per shape (budgets, τ and RANSAC's
    inlier threshold and minimum count traced).
    """
    inputs = data if isinstance(data, PoseInputs) else pose_inputs(data)
    _check(pairs, inputs)
    b = round_budgets(budgets, rounds)
    static, inlier_m, min_inliers = split_ransac(options)
    fn = _program(policy, k_max, float(lam), static, pair_batch, tuple(sorted(match_kw.items())))
    out = fn(pairs, inputs, jnp.asarray(b), jax.random.key(seed), jnp.float32(tau), inlier_m,
             min_inliers)  # fmt: skip
    return grid_from_outputs(jax.tree.map(np.asarray, out), b, options)  # out: [P, B_k, R]


def pose_metrics(
    data: data_lib.PairData | PoseInputs,
    pairs: PairEmbeddings,
    budgets,
    policy: str,
    tau: float,
    *,
    seed: int = 0,
    k_max: int | None = None,
    lam: float = LAMBDA,
    options: PoseOptions = PoseOptions(),
    **match_kw,
) -> dict:
    """JSON-able pose and fusion metrics after the last of R = len(budgets) rounds.

    Keys: pairs, success_rate, no_estimate_rate, median_t_err_m, median_yaw_err_deg
    (over the pairs with an estimate; None when none has one), t_thresh_m,
    yaw_thresh_deg, success_by_rounds [R], correspondences_per_pair, inliers_per_pair,
    and fusion {n_fused, n_added, duplicates, gained, n_merged, n_merged_correct,
    n_merged_rows: sums over pairs; merged_err_m: the mean position error of merged rows}
    for the collaborator -> ego direction.
    """
    b = np.asarray(budgets, np.int32).reshape(1, -1)
    g = pose_grid(
        data,
        pairs,
        b,
        b.shape[1],
        policy,
        tau,
        seed=seed,
        k_max=k_max,
        lam=lam,
        options=options,
        **match_kw,
    )
    return metrics_from_grid(g, options)
