"""The evaluation report of a trained model: `report(cfg, params, splits)`.

The JSON document that `python -m acoid_jax.evaluate` writes and `python -m
acoid_jax.train` prints: per-policy metrics on the evaluated split (every direction,
every round, bytes), the τ used (chosen on the validation split unless configured), the
budget-free diagnostics, and the learning-free references scored by the same protocol.
The embeddings come from `pipeline.embed` (the one path from a method to embeddings);
the metrics of the embeddings from `coid_eval.report_from_pairs`. `pipeline.score` gives
the same numbers as one `Score` (tested); this module is the long-form, JSON view.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax import diagnostics, pipeline, pose_eval
from acoid_jax.coid_eval import report_from_pairs
from acoid_jax.report_tables import comparison_table
from acoid_jax.sharing import POLICIES, PairEmbeddings


def tau_split(cfg: config_lib.Config, splits: Mapping[str, data_lib.PairData]) -> str | None:
    """The split τ is chosen on: None with `eval.tau`, else "val" (or "train" when no
    val split is given); a clear error when there is neither."""
    if cfg.eval.tau is not None:
        return None
    name = next((s for s in ("val", "train") if s in splits and splits[s].size), None)
    if name is None:
        raise ValueError("no val (or train) split to choose tau on; set eval.tau")
    return name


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
    val = tau_split(cfg, splits)
    kw = dict(budgets=budgets, seed=seed, scale=scale, dustbin=dustbin)
    doc = _report(pipeline.Ours(params, cfg.model), cfg, splits, split, val, policies, batch, kw)
    if references:
        doc["references"] = {
            kind: reference_report(cfg, splits, kind, split, val, **kw)
            for kind in diagnostics.REFERENCES
        }
        doc["comparison"] = comparison_table(doc)
        doc["table"] += "\n\n" + doc["comparison"]
    return doc


def _report(method, cfg, splits, split, val, policies, batch, kw) -> dict:
    """The report of an embedding method; τ on `val` (None: eval.tau). Embedding the
    evaluated split once when it is also the τ split (in-sample)."""
    emb = pipeline.embed(method, cfg, splits, [s for s in (val, split) if s], batch=batch)
    pairs = emb.pairs[split]
    doc = report_from_pairs(
        cfg,
        pairs,
        val_pairs=emb.pairs.get(val) if val else None,
        val_name=val or "val",
        policies=policies,
        **kw,
    )
    doc["diagnostics"] = diagnostics.diagnose(pairs)
    return doc


def reference_report(cfg, splits, kind: str, split: str, val_name: str | None, **kw) -> dict:
    """A learning-free reference (`diagnostics.REFERENCES`) scored like the model: τ on
    `val_name` (unless cfg.eval.tau), the policy cfg.sharing.policy, diagnostics on `split`."""
    if cfg.eval.tau is not None:
        val_name = None
    method = pipeline.Reference(kind)
    r = _report(method, cfg, splits, split, val_name, [cfg.sharing.policy], 64, kw)
    keep = ("tau", "tau_source", "tau_f1", "policies", "diagnostics")
    return {k: r[k] for k in keep}


def report_pose(
    cfg,
    pairs: PairEmbeddings,
    data: data_lib.PairData | pose_eval.PoseInputs,
    doc: Mapping,
    *,
    policies: Sequence[str] | None = None,
    seed: int = 0,
    options: pose_eval.PoseOptions = pose_eval.PoseOptions(),
    **match_kw,
) -> dict:
    """{policy: `pose_metrics`} at an `evaluate.report` `doc`'s operating point (its
    budgets and τ; `cfg.sharing` k_max and λ; every policy of the doc by default) for the
    embeddings `pairs` of the evaluated split `data`; match_kw as `evaluate.match_options`
    gives them for the report's matcher."""
    inputs = data if isinstance(data, pose_eval.PoseInputs) else pose_eval.pose_inputs(data)
    common = dict(seed=seed, k_max=cfg.sharing.k_max, lam=cfg.sharing.lam, options=options)
    return {
        pol: pose_eval.pose_metrics(
            inputs, pairs, doc["budgets"], pol, float(doc["tau"]), **common, **match_kw
        )
        for pol in (policies or list(doc["policies"]))
    }
