"""`python -m acoid_jax.evaluate`: CoID metrics at one operating point (budget, rounds).

From a trained checkpoint and a built dataset (the model config comes from the
checkpoint's metadata; τ is chosen on the validation split unless given):

    python -m acoid_jax.evaluate --checkpoint runs/default --data data/cache/normal-1-<hash> \\
        [--policy ours|ours_ne|random|all] [--budget 4] [--rounds 3] [--tau T] [--out m.json]

or from precomputed per-pair embeddings (arrays as in `acoid_jax.sweep`):

    python -m acoid_jax.evaluate --embeddings E.npz [--val-embeddings V.npz] --budget 4

`--pose` adds the relative pose and fusion metrics (`acoid_jax.pose_eval`, docs/pose.md).

This module is the command. The library it runs on: `acoid_jax.embedding`
(`embed_split`), `acoid_jax.eval_inputs` (`load_checkpoint`, `load_eval_splits`),
`acoid_jax.coid_eval` (`report`, `choose_tau`, ...) and `acoid_jax.report_tables`. Their
names stay importable from here for the callers that import them from `evaluate`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from acoid_jax import cli, eval_report, pose_eval
from acoid_jax import config as config_lib
from acoid_jax.cli import UserError
from acoid_jax.coid_eval import (  # noqa: F401 (the rest: re-exported for old callers)
    DEFAULT_TAU,
    FIELDS,
    choose_tau,
    evaluate_pairs,
    json_number,
    match_options,
    report_from_pairs,
    round_budgets,
)
from acoid_jax.embedding import embed_split, embed_traces  # noqa: F401 (re-export)
from acoid_jax.eval_inputs import (  # noqa: F401 (CHECKPOINT_NAME, load_splits: re-export)
    CHECKPOINT_NAME,
    load_checkpoint,
    load_eval_splits,
    load_splits,
)
from acoid_jax.eval_report import reference_report, report  # noqa: F401 (re-export)
from acoid_jax.report_tables import (  # noqa: F401 (all but pose_table: old callers)
    COMPARED,
    _fmt,
    _tau_note,
    comparison_table,
    pose_table,
    table,
)
from acoid_jax.sweep_inputs import load_embeddings, parse_policies


def _parser() -> argparse.ArgumentParser:
    ap = cli.parser("python -m acoid_jax.evaluate", "CoID metrics at one operating point.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint.npz or a training run folder")
    src.add_argument("--embeddings", help="npz with ego_/col_ m, mask, z, obj (precomputed)")
    ap.add_argument("--data", help="dataset folder (manifest.json); with --checkpoint")
    ap.add_argument("--val-embeddings", help="npz to choose tau on; with --embeddings")
    ap.add_argument("--split", choices=("train", "val", "test"), help="default: eval.split")
    ap.add_argument("--policy", default="all", help="ours, ours_ne, random, comma list or all")
    ap.add_argument("--budget", help="k per round, or a per-round list '4,4,2' (sharing.budget)")
    ap.add_argument("--rounds", type=int, help="interactions (default: sharing.rounds)")
    ap.add_argument("--tau", type=float, help="match threshold (default: best F1 on val)")
    ap.add_argument("--method", "--matcher", dest="method", choices=("softmax", "sinkhorn"))
    ap.add_argument(
        "--scale", type=float, default=None, help="inverse temperature on A (default: eval.scale)"
    )
    ap.add_argument("--dustbin", type=float, default=1.0, help="Sinkhorn dustbin score")
    ap.add_argument("--seed", type=int, default=0, help="random policies' key")
    ap.add_argument("--batch", type=int, default=64, help="pairs per embedding chunk")
    ap.add_argument("--out", help="JSON file (default: beside the checkpoint, or runs/eval)")
    ap.add_argument("--mcap", metavar="FILE", help="also write the scene for Foxglove (sharing.md)")
    ap.add_argument("--pose", action="store_true", help="also relative pose + fusion (pose.md)")
    return ap


def _apply_flags(cfg: config_lib.Config, args) -> tuple[config_lib.Config, np.ndarray]:
    """Fold the explicit flags into the config; the per-round budgets `[R]`."""
    if args.rounds is not None:
        if args.rounds < 1:
            raise UserError("--rounds must be >= 1")
        cfg = config_lib.update(cfg, "sharing", "rounds", args.rounds)
    for key, value in (("split", args.split), ("tau", args.tau), ("matcher", args.method)):
        if value is not None:
            cfg = config_lib.update(cfg, "eval", key, value)
    spec = args.budget if args.budget is not None else str(cfg.sharing.budget)
    budgets = round_budgets(spec, cfg.sharing.rounds, cfg.sharing.k_max)
    if len(set(budgets.tolist())) == 1:
        cfg = config_lib.update(cfg, "sharing", "budget", int(budgets[0]))
    return config_lib.check(cfg), budgets


def _from_checkpoint(args, rest) -> tuple[dict, Path]:
    if not args.data:
        raise UserError("--checkpoint needs --data DATASET_FOLDER")
    params, ck_cfg, meta = load_checkpoint(args.checkpoint)
    cfg = config_lib.resolve(args.config, rest, ck_cfg)
    if cfg.model != ck_cfg.model:
        print("note: the model config comes from the checkpoint; ignoring [model]", file=sys.stderr)
        cfg = dataclasses.replace(cfg, model=ck_cfg.model)
    try:
        cfg, budgets = _apply_flags(cfg, args)
        policies = parse_policies(args.policy)
    except ValueError as e:
        raise UserError(str(e)) from None
    names = [cfg.eval.split] + (["val"] if cfg.eval.tau is None else [])
    splits, _ = load_eval_splits(args.data, names, meta, args.checkpoint)
    if args.pose:  # no poses in the dataset: say so before the evaluation runs
        pose_eval.pose_inputs(splits[cfg.eval.split])
    doc = report(
        cfg,
        params,
        splits,
        budgets=budgets,
        policies=policies,
        seed=args.seed,
        batch=args.batch,
        scale=args.scale,
        dustbin=args.dustbin,
    )
    if args.mcap:
        from acoid_jax.io import coid_scene

        coid_scene.write_evaluation(
            args.mcap,
            cfg,
            params,
            splits[cfg.eval.split],
            doc,
            budgets=budgets,
            seed=args.seed,
            batch=args.batch,
            scale=args.scale,
            dustbin=args.dustbin,
        )
    if args.pose:
        test = splits[cfg.eval.split]
        scale = cfg.eval.scale if args.scale is None else args.scale
        kw = match_options(cfg.eval.matcher, scale, args.dustbin)
        from acoid_jax.training import capacities

        pairs = embed_split(params, cfg.model, test, args.batch, capacities(cfg.train, test))
        doc["pose"] = eval_report.report_pose(cfg, pairs, test, doc, seed=args.seed, **kw)
        doc["table"] += "\n\n" + pose_table(doc)
    doc["checkpoint"] = {"path": str(args.checkpoint), "step": meta.get("step")}
    doc["data"] = str(args.data)
    ck = Path(args.checkpoint)
    default = (ck if ck.is_dir() else ck.parent) / f"evaluate-{cfg.eval.split}.json"
    return doc, Path(args.out) if args.out else default


def _from_embeddings(args, rest) -> tuple[dict, Path]:
    cfg = config_lib.resolve(args.config, rest)
    if args.data:
        raise UserError("--data goes with --checkpoint, not --embeddings")
    if args.pose:
        raise UserError("--pose needs --checkpoint and --data (positions and poses)")
    try:
        pairs = load_embeddings(args.embeddings)
        cfg, budgets = _apply_flags(cfg, args)
        val = load_embeddings(args.val_embeddings) if args.val_embeddings else None
        policies = parse_policies(args.policy)
    except ValueError as e:
        raise UserError(str(e)) from None
    doc = report_from_pairs(
        cfg,
        pairs,
        val_pairs=val,
        split=Path(args.embeddings).name,
        budgets=budgets,
        policies=policies,
        seed=args.seed,
        scale=args.scale,
        dustbin=args.dustbin,
    )
    doc["embeddings"] = str(args.embeddings)
    return doc, Path(args.out or "runs/eval/metrics.json")


@cli.entry
def main(argv: Sequence[str] | None = None) -> int:
    try:
        args, rest = _parser().parse_known_args(argv)
    except SystemExit as e:  # argparse printed its message (or --help); return, don't exit
        return int(e.code or 0)
    if args.batch < 1:
        raise UserError("--batch must be >= 1")
    cli.enable_compile_cache()
    run = _from_checkpoint if args.checkpoint else _from_embeddings
    doc, path = run(args, rest)
    print(doc["table"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
