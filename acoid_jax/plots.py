"""Figures for the sweeps: the paper's Fig. 4 heat map and a bandwidth-trace plot.

matplotlib is optional (the `plot` extra) and is imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display needed
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImportError(
            "plotting needs matplotlib: pip install 'acoid_jax[plot]' (CSV/JSON were written)"
        ) from None
    return plt


def plot_sweep_heatmaps(
    f1: np.ndarray, budgets: np.ndarray, policies: Sequence[str], path, label: str = "F1"
) -> Path:
    """Fig. 4: F1 over bandwidth (nodes per round) × interactions, one panel per policy.

    f1: [n_policies, B_k, R] (or another score, named by `label`: e.g. pose success);
    budgets: [B_k]. Returns the written path.
    """
    plt = _pyplot()
    f1 = np.asarray(f1)
    n, _, rounds = f1.shape
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n + 0.8, 4.0), squeeze=False)
    vmax = max(float(f1.max()), 1e-6)
    for ax, pol, grid in zip(axes[0], policies, f1, strict=True):
        im = ax.imshow(
            grid,
            origin="lower",
            aspect="auto",
            vmin=0.0,
            vmax=vmax,
            extent=(0.5, rounds + 0.5, -0.5, len(budgets) - 0.5),
        )
        ax.set_title(pol)
        ax.set_xlabel("interactions")
        ax.set_xticks(range(1, rounds + 1))
        step = max(1, len(budgets) // 8)
        ax.set_yticks(range(0, len(budgets), step), [str(b) for b in budgets[::step]])
    axes[0, 0].set_ylabel("bandwidth (nodes per round)")
    fig.colorbar(im, ax=axes[0].tolist(), label=label)
    return _save(fig, plt, path)


def plot_trace(budget: np.ndarray, f1: np.ndarray, policies: Sequence[str], path) -> Path:
    """Budget (nodes per frame) and F1 over time; budget [T], f1 [n_policies, T]."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 3.6))
    t = np.arange(len(budget))
    ax.fill_between(t, budget, step="mid", alpha=0.25, color="grey", label="budget")
    ax.set_xlabel("frame")
    ax.set_ylabel("nodes per frame")
    ax2 = ax.twinx()
    for pol, y in zip(policies, np.atleast_2d(f1), strict=True):
        ax2.plot(t, y, label=f"F1 {pol}")
    ax2.set_ylabel("F1 (trailing window)")
    ax2.set_ylim(0.0, 1.0)
    ax2.legend(loc="upper right", fontsize="small")
    return _save(fig, plt, path)


def _save(fig, plt, path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_learning_curve(history: Sequence[dict], path, references: dict | None = None) -> Path:
    """Training loss, validation node accuracy and retrieval AUC against the step.

    history: the rows of a run's metrics.jsonl ({"step", "loss", "val_node_acc",
    "val_retrieval_auc", ...}); references: optional {title: {"node_acc", "retrieval_auc"}}
    drawn as horizontal lines (the learning-free levels the model must clear).
    """
    plt = _pyplot()
    panels = [("node_acc", "validation node accuracy")]
    if any("val_retrieval_auc" in r for r in history):  # a baseline has no retrieval
        panels.append(("retrieval_auc", "validation retrieval AUC"))
    fig, axes = plt.subplots(1, 1 + len(panels), figsize=(4.0 * (1 + len(panels)), 3.6))
    steps = [r["step"] for r in history]
    axes[0].plot(steps, [r["loss"] for r in history], lw=0.8)
    axes[0].set(title="training loss", xlabel="step")
    for ax, (key, title) in zip(axes[1:], panels, strict=True):
        rows = [r for r in history if f"val_{key}" in r]
        ax.plot([r["step"] for r in rows], [r[f"val_{key}"] for r in rows], "o-", label="model")
        for i, (name, ref) in enumerate((references or {}).items()):
            if ref.get(key) is not None:
                ax.axhline(ref[key], ls="--", color=f"C{i + 1}", label=name)
        ax.set(title=title, xlabel="step")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, plt, path)


def plot_pose_grid(grids: Mapping, path):
    """Fig. 4-style heat map of pose success over budget (nodes per round) × rounds, one
    panel per policy ({policy: `pose_eval.PoseGrid`} of one budget list)."""
    first = next(iter(grids.values()))
    success = np.stack([g.success_rate for g in grids.values()])
    return plot_sweep_heatmaps(
        success, first.budgets[:, 0], list(grids), path, label="pose success"
    )
