"""Host reductions of per-pair pose outputs (issue 15): the budget × rounds `PoseGrid`
and the JSON-able metrics of one budget row, shared by ours (`pose_eval`) and the
baselines (`baselines.pose`), so both are summarised by the same code.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from acoid_jax.pose import pose_summary

FUSION_SUMS = (
    "n_fused",
    "n_added",
    "duplicates",
    "gained",
    "n_merged",
    "n_merged_correct",
    "merged_err_sum",
    "n_merged_rows",
)


class PoseGrid(NamedTuple):
    """Host summary over pairs of every (budget, interaction count): arrays [B_k, R]."""

    budgets: np.ndarray  # [B_k, R] int32 per-round budgets
    success_rate: np.ndarray  # [B_k, R]
    no_estimate_rate: np.ndarray  # [B_k, R]
    median_t_err: np.ndarray  # [B_k, R] metres (nan where no pair has an estimate)
    median_yaw_err_deg: np.ndarray  # [B_k, R]
    fusion: dict  # {FUSION_SUMS name: [B_k, R] sums over pairs}
    n_pairs: int


def round_budgets(budgets, rounds: int) -> np.ndarray:
    """Budgets `[B_k]` (k per round) or `[B_k, R]` as int32 `[B_k, R]` for R = `rounds`."""
    b = np.asarray(budgets, np.int32)
    b = np.broadcast_to(b[:, None], (b.shape[0], rounds)) if b.ndim == 1 else b
    if b.shape[1] != rounds:
        raise ValueError(f"budgets have {b.shape[1]} rounds, expected {rounds}")
    return b


def grid_from_outputs(out, budgets, options) -> PoseGrid:
    """`PoseGrid [B_k, R]` of device outputs `[P, B_k, R]` (a `pose_eval.PairPose`, ours'
    or a baseline's): `pose_summary` per cell over the pairs (a missing estimate is a
    failure) at the success thresholds of `options` (a `pose_eval.PoseOptions`), fusion
    counts summed over the pairs."""
    b = np.asarray(budgets, np.int32)
    stats = np.full((4, *b.shape), np.nan)
    for i in np.ndindex(*b.shape):
        cell = (slice(None), *i)
        s = pose_summary(
            out.t_err[cell],
            out.yaw_err[cell],
            out.ok[cell],
            t_thresh=options.t_thresh,
            yaw_thresh_deg=options.yaw_thresh_deg,
        )
        stats[cell] = (s.success_rate, s.no_estimate_rate, s.median_t_err, s.median_yaw_err_deg)
    fusion = {k: np.asarray(getattr(out.fusion, k)).sum(0) for k in FUSION_SUMS}
    fusion["n_corr"] = np.asarray(out.n_corr).sum(0)
    fusion["n_inliers"] = np.asarray(out.n_inliers).sum(0)
    return PoseGrid(b.copy(), *stats, fusion=fusion, n_pairs=int(np.asarray(out.ok).shape[0]))


def _num(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def metrics_from_grid(g: PoseGrid, options, row: int = 0) -> dict:
    """The JSON-able dict of `pose_eval.pose_metrics` for budget row `row` of a grid, after its
    last round (`success_by_rounds`: after every round)."""
    f = {k: v[row, -1] for k, v in g.fusion.items()}
    n = g.n_pairs
    rows = f["n_merged_rows"]
    return {
        "pairs": n,
        "success_rate": _num(g.success_rate[row, -1]),
        "no_estimate_rate": _num(g.no_estimate_rate[row, -1]),
        "median_t_err_m": _num(g.median_t_err[row, -1]),
        "median_yaw_err_deg": _num(g.median_yaw_err_deg[row, -1]),
        "t_thresh_m": float(options.t_thresh),
        "yaw_thresh_deg": float(options.yaw_thresh_deg),
        "success_by_rounds": [_num(x) for x in g.success_rate[row]],
        "correspondences_per_pair": float(f["n_corr"]) / n,
        "inliers_per_pair": float(f["n_inliers"]) / n,
        "fusion": {k: int(f[k]) for k in FUSION_SUMS if k != "merged_err_sum"}
        | {"merged_err_m": _num(f["merged_err_sum"] / rows) if rows else None},
    }
