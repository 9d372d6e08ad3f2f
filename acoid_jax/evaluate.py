"""`python -m acoid_jax.evaluate`: CoID metrics at one operating point (budget, rounds).

From a trained checkpoint and a built dataset (the model config comes from the
checkpoint's metadata; τ is chosen on the validation split unless given):

    python -m acoid_jax.evaluate --checkpoint runs/default --data data/cache/normal-1-<hash> \\
        [--policy ours|ours_ne|random|all] [--budget 4] [--rounds 3] [--tau T] [--out m.json]

or from precomputed per-pair embeddings (arrays as in `acoid_jax.sweep`):

    python -m acoid_jax.evaluate --embeddings E.npz [--val-embeddings V.npz] --budget 4

`--pose` adds the relative pose and fusion metrics (`acoid_jax.pose_eval`, docs/pose.md).

Library side, used by `train.py` at the end of training:

* `embed_split(params, model_cfg, data)` -> PairEmbeddings of the current frame, one
  `jit(vmap(embed))` over fixed-size chunks (the last one padded), compiled once;
* `report(cfg, params, splits)` -> dict with per-policy metrics, the τ used and a
  Markdown `table`.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import checkpoint as ckpt_lib
from acoid_jax import cli, diagnostics, model, pose_eval
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax.cli import UserError
from acoid_jax.matching import ThresholdChoice
from acoid_jax.metrics import DIRECTIONS
from acoid_jax.report_tables import (  # noqa: F401 (COMPARED, _fmt, _tau_note: old callers)
    COMPARED,
    _fmt,
    _tau_note,
    comparison_table,
    pose_table,
    table,
)
from acoid_jax.sharing import LAMBDA, POLICIES, Embeddings, PairEmbeddings, budgets_from_list
from acoid_jax.sweep import make_sweep_fn, validation_threshold
from acoid_jax.sweep_inputs import load_embeddings, parse_budgets, parse_policies

FIELDS = ("precision", "recall", "f1", "bis", "covis_precision", "covis_recall", "sent_per_pair")
DEFAULT_TAU = 0.1  # --embeddings without validation data and without --tau
CHECKPOINT_NAME = "checkpoint.npz"  # inside a training run folder

# --------------------------------------------------------------------------- embeddings

_TRACES: collections.Counter = collections.Counter()


@functools.lru_cache(maxsize=8)
def _embed_program(model_cfg):
    """jit(vmap(embed)) for both sides of a chunk of pairs; one per (hashable) model config."""

    def side(params, g):
        m, z, _ = model.embed(params, g, model_cfg)
        mask = g.mask[-1]  # the current frame t = T-1 holds the shareable nodes
        obj = jnp.where(mask, g.obj[-1], -1).astype(jnp.int32)
        return Embeddings(m=m[-1], mask=mask, z=z, obj=obj)

    def run(params, ego, col):
        _TRACES[model_cfg] += 1  # Python side effect: counts traces, not calls
        f = jax.vmap(side, in_axes=(None, 0))
        return PairEmbeddings(ego=f(params, ego), col=f(params, col))

    return jax.jit(run)


def embed_traces(model_cfg) -> int:
    """How often `embed_split`'s program for `model_cfg` was traced (tests: compiled once)."""
    return _TRACES[model_cfg]


def _check_feat_dim(params, data: data_lib.PairData, what: str = "the data") -> None:
    f_model = int(np.shape(params["proj"]["w"])[0])
    f_data = int(data.ego.feat.shape[-1])
    if f_data != f_model:
        raise ValueError(
            f"feature size mismatch: the model expects F={f_model} node features, {what} has "
            f"F={f_data} (a dataset built with other data.features?)"
        )


def embed_split(params, model_cfg, data: data_lib.PairData, batch: int = 64) -> PairEmbeddings:
    """Current-frame embeddings of every pair of `data` (PairData with P pairs).

    Chunks of a fixed size min(batch, next power of two >= P), the last one padded by
    repeating the last pair, so one program serves every chunk (and every split of at
    least `batch` pairs). Returns PairEmbeddings with m [P, O, D], mask [P, O], z [P, D],
    obj [P, O] (-1 on invalid slots).
    """
    n = data.size
    if n == 0:
        raise ValueError("no pairs to embed (empty split)")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    _check_feat_dim(params, data)
    chunk = min(int(batch), 1 << (n - 1).bit_length())
    fn = _embed_program(model_cfg)
    outs = []
    for start in range(0, n, chunk):
        idx = np.minimum(np.arange(start, start + chunk), n - 1)
        part = data.take(idx)
        outs.append(fn(params, part.ego, part.collab))  # dispatched async; gathered below
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:n], *outs)


# --------------------------------------------------------------------------- inputs


def load_checkpoint(path) -> tuple[Any, config_lib.Config, dict]:
    """(params, config, meta) from a checkpoint file or a training run folder.

    Only the "params" tree is read (an "opt_state" beside it is ignored). The model
    config and the feature size come from the checkpoint's metadata. Raises
    `checkpoint.CheckpointError` with a message naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    arrays, meta = ckpt_lib.read(path)
    try:
        cfg = config_lib.from_dict(meta["config"])
        feat_dim = int(meta["feat_dim"])
        if "distance_scale" not in meta["config"].get("model", {}):
            # Written before the option existed: that model saw distances in metres.
            cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, distance_scale=1.0))
        if "last_activation" not in meta["config"].get("model", {}):
            # Written before the option existed: every layer had the activation.
            cfg = dataclasses.replace(
                cfg, model=dataclasses.replace(cfg.model, last_activation=True)
            )
    except (KeyError, TypeError, ValueError) as err:
        raise ckpt_lib.CheckpointError(
            f"checkpoint {path} has unusable metadata (config/feat_dim): {err}"
        ) from None
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), cfg.model, feat_dim))
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    params = ckpt_lib.unflatten(template, arrays, "params", str(path))
    return jax.tree.map(jnp.asarray, params), cfg, meta


def load_splits(folder, names: Sequence[str]) -> tuple[dict[str, data_lib.PairData], dict]:
    """({name: PairData}, manifest) of a built dataset folder; DataError when missing."""
    folder = Path(folder)
    manifest = data_lib.read_manifest(folder)
    files = manifest.get("splits", {})
    out = {}
    for name in dict.fromkeys(names):
        if name not in files:
            raise data_lib.DataError(
                f"dataset {folder} has no {name!r} split (it has: {', '.join(files) or 'none'})"
            )
        out[name] = data_lib.load_split(folder / files[name])
    return out, manifest


def load_eval_splits(
    data, names: Sequence[str], meta: Mapping, checkpoint: str = "the checkpoint"
) -> tuple[dict[str, data_lib.PairData], dict]:
    """({name: PairData}, manifest) of dataset folder `data`, checked against a checkpoint's
    `meta`: the same node feature size F, no empty split. Every problem is a user error
    (DataError or UserError: one line, exit 2)."""
    splits, manifest = load_splits(data, names)
    feat = int(meta["feat_dim"])
    for name, d in splits.items():
        if d.ego.feat.shape[-1] != feat:
            raise UserError(
                f"feature size mismatch: checkpoint {checkpoint} was trained on F={feat} "
                f"node features, dataset {data} ({name}) has F={d.ego.feat.shape[-1]} "
                "(built with other data.features?)"
            )
        if d.size == 0:
            raise UserError(f"dataset {data}: the {name!r} split has no pairs")
    if meta.get("manifest_hash") and meta["manifest_hash"] != data_lib.manifest_hash(manifest):
        print("note: this dataset is not the one the checkpoint was trained on", file=sys.stderr)
    return splits, manifest


def match_options(matcher: str, scale: float = 1.0, dustbin: float = 1.0) -> dict:
    """Keyword options of `matching.correspondence_probs` for a matcher name."""
    kw: dict[str, Any] = dict(method=matcher, scale=float(scale))
    if matcher == "sinkhorn":
        kw["dustbin"] = float(dustbin)
    return kw


def round_budgets(spec: str | int, rounds: int, k_max: int) -> np.ndarray:
    """`[R]` int32 budgets from 'k' (every round) or a per-round list 'k1,k2,...'."""
    ks = parse_budgets(str(spec))
    if len(ks) == 1:
        ks = ks * rounds
    if len(ks) != rounds:
        raise ValueError(f"--budget lists {len(ks)} rounds but --rounds is {rounds}")
    return budgets_from_list(ks, k_max)


# --------------------------------------------------------------------------- metrics


def json_number(x) -> float | None:
    """A float for JSON; None for NaN (BIS where no pair defines it)."""
    x = float(x)
    return x if math.isfinite(x) else None


@functools.lru_cache(maxsize=32)
def _sweep_program(rounds: int, policy: str, k_max, lam: float, match_items: tuple):
    return make_sweep_fn(rounds, policy, k_max=k_max, lam=lam, **dict(match_items))


@functools.lru_cache(maxsize=16)
def _threshold_program(policy: str, k_max, lam: float, match_items: tuple):
    kw = dict(match_items)
    return jax.jit(
        lambda pairs, budgets, key: validation_threshold(
            pairs, budgets, policy, key, k_max=k_max, lam=lam, **kw
        )
    )


def choose_tau(
    val_pairs: PairEmbeddings,
    budgets,
    policy: str,
    *,
    seed: int = 0,
    k_max: int | None = None,
    lam: float = LAMBDA,
    **match_kw,
) -> ThresholdChoice:
    """`sweep.validation_threshold` jitted (cached per option set): the τ with the best
    pooled F1 on `val_pairs` after the rounds of `budgets [R]`; the random policies' key
    is `key(seed + 1)` (the evaluation itself uses `key(seed)`)."""
    fn = _threshold_program(policy, k_max, float(lam), tuple(sorted(match_kw.items())))
    return fn(val_pairs, jnp.asarray(budgets, jnp.int32), jax.random.key(seed + 1))


def evaluate_pairs(
    pairs: PairEmbeddings,
    budgets,
    policies: Sequence[str],
    tau: float,
    *,
    seed: int = 0,
    k_max: int | None = None,
    lam: float = LAMBDA,
    **match_kw,
) -> dict[str, dict]:
    """{policy: metrics} after the last of R = len(budgets) rounds.

    Per policy: {direction: {precision, recall, f1, bis, covis_precision, covis_recall,
    sent_per_pair}} for DIRECTIONS, "bytes_per_pair", and "f1_by_rounds" {direction:
    [F1 after 1..R rounds]}. NaN (undefined BIS) is None.
    """
    b = jnp.asarray(budgets, jnp.int32)
    out = {}
    for pol in policies:
        fn = _sweep_program(
            int(b.shape[0]), pol, k_max, float(lam), tuple(sorted(match_kw.items()))
        )
        res = fn(pairs, b[None], jax.random.key(seed), jnp.float32(tau))
        m = jax.tree.map(lambda x: np.asarray(x)[0], res.metrics)  # [R, 3]
        entry: dict[str, Any] = {
            d: {f: json_number(getattr(m, f)[-1, i]) for f in FIELDS}
            for i, d in enumerate(DIRECTIONS)
        }
        entry["bytes_per_pair"] = json_number(m.bytes_per_pair[-1])
        entry["f1_by_rounds"] = {
            d: [json_number(v) for v in m.f1[:, i]] for i, d in enumerate(DIRECTIONS)
        }
        out[pol] = entry
    return out


def report_from_pairs(
    cfg: config_lib.Config,
    pairs: PairEmbeddings,
    *,
    val_pairs: PairEmbeddings | None = None,
    val_name: str = "val",
    split: str | None = None,
    budgets=None,
    policies: Sequence[str] = POLICIES,
    seed: int = 0,
    scale: float | None = None,
    dustbin: float = 1.0,
) -> dict:
    """The report of `report` from embeddings already computed (see there)."""
    k_max = cfg.sharing.k_max
    if budgets is None:
        budgets = [cfg.sharing.budget] * cfg.sharing.rounds
    b = budgets_from_list(list(np.asarray(budgets).tolist()), k_max)
    kw = match_options(cfg.eval.matcher, cfg.eval.scale if scale is None else scale, dustbin)
    tau_f1 = None
    if cfg.eval.tau is not None:
        tau, source = float(cfg.eval.tau), "config"
    elif val_pairs is not None:
        ch = choose_tau(
            val_pairs, b, cfg.sharing.policy, seed=seed, k_max=k_max, lam=cfg.sharing.lam, **kw
        )
        tau, source, tau_f1 = float(ch.tau), val_name, float(ch.f1)
    else:
        tau, source = DEFAULT_TAU, "default"
    metrics = evaluate_pairs(
        pairs, b, policies, tau, seed=seed, k_max=k_max, lam=cfg.sharing.lam, **kw
    )
    doc = {
        "split": split or cfg.eval.split,
        "pairs": int(pairs.ego.m.shape[0]),
        "budgets": b.tolist(),
        "rounds": int(b.shape[0]),
        "matcher": cfg.eval.matcher,
        "tau": tau,
        "tau_source": source,
        "tau_f1": tau_f1,
        "tau_policy": cfg.sharing.policy,
        "seed": seed,
        "policies": metrics,
        "config": config_lib.to_dict(cfg),
    }
    doc["table"] = table(doc)
    return doc


def report(
    cfg: config_lib.Config,
    params,
    splits: Mapping[str, data_lib.PairData],
    *,
    budgets=None,
    policies: Sequence[str] = POLICIES,
    seed: int = 0,
    batch: int = 64,
    scale: float | None = None,
    dustbin: float = 1.0,
    references: bool = True,
) -> dict:
    """CoID metrics of a trained model on `splits[cfg.eval.split]` (default "test").

    τ: `cfg.eval.tau`, or (None) the best pooled F1 on the "val" split (the "train" split
    when there is no val split) at the same operating point with `cfg.sharing.policy`;
    that one τ is used for every policy (the matcher is fixed; only the sharing policy
    varies). Operating point: `cfg.sharing.budget` nodes × `cfg.sharing.rounds` rounds, or
    a per-round `budgets` list. Matcher `cfg.eval.matcher`.

    Returns a JSON-able dict: split, pairs, budgets, rounds, matcher, tau, tau_source
    ("val", "train" or "config"), tau_f1, tau_policy, seed, policies {policy: {col_to_ego,
    ego_to_col, both: {precision, recall, f1, bis, covis_precision, covis_recall,
    sent_per_pair}, bytes_per_pair, f1_by_rounds}}, config, "diagnostics" {node_acc,
    retrieval_auc}, and "table" (Markdown). With `references` (default) also "references"
    {kind: {tau, tau_source, tau_f1, policies, diagnostics}} for the learning-free
    references of `acoid_jax.diagnostics` (raw appearance, its temporal mean), scored by
    the same protocol with their own τ, and "comparison" (Markdown, also appended to the
    table) ending in a verdict line.
    """
    split = cfg.eval.split
    if split not in splits:
        raise ValueError(f"evaluation split {split!r} not given (have: {', '.join(splits)})")
    val_pairs, val_name = None, "val"
    if cfg.eval.tau is None:
        val_name = next((s for s in ("val", "train") if s in splits and splits[s].size), None)
        if val_name is None:
            raise ValueError("no val (or train) split to choose tau on; set eval.tau")
        val_pairs = embed_split(params, cfg.model, splits[val_name], batch)
    if val_pairs is not None and val_name == split:
        pairs = val_pairs  # evaluating on the split τ was chosen on (in-sample)
    else:
        pairs = embed_split(params, cfg.model, splits[split], batch)
    kw = dict(budgets=budgets, seed=seed, scale=scale, dustbin=dustbin)
    doc = report_from_pairs(
        cfg, pairs, val_pairs=val_pairs, val_name=val_name, policies=policies, **kw
    )
    doc["diagnostics"] = diagnostics.diagnose(pairs)
    if references:
        doc["references"] = {
            kind: reference_report(cfg, splits, kind, split, val_name, **kw)
            for kind in diagnostics.REFERENCES
        }
        doc["comparison"] = comparison_table(doc)
        doc["table"] += "\n\n" + doc["comparison"]
    return doc


def reference_report(cfg, splits, kind: str, split: str, val_name: str | None, **kw) -> dict:
    """A learning-free reference (`diagnostics.REFERENCES`) scored like the model: τ on
    `val_name` (unless cfg.eval.tau), the policy cfg.sharing.policy, diagnostics on `split`."""
    feats = cfg.data.features
    pairs = diagnostics.reference_embeddings(splits[split], kind, feats)
    val = None
    if cfg.eval.tau is None and val_name is not None:
        val = diagnostics.reference_embeddings(splits[val_name], kind, feats)
    r = report_from_pairs(
        cfg, pairs, val_pairs=val, val_name=val_name or "val", policies=[cfg.sharing.policy], **kw
    )
    keep = ("tau", "tau_source", "tau_f1", "policies")
    return {k: r[k] for k in keep} | {"diagnostics": diagnostics.diagnose(pairs)}


# --------------------------------------------------------------------------- CLI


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
        pairs = embed_split(params, cfg.model, test, args.batch)
        doc["pose"] = pose_eval.report_pose(cfg, pairs, test, doc, seed=args.seed, **kw)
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
