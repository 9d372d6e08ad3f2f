"""The CoID metrics of an evaluation at one operating point (budget per round × rounds).

* `report_from_pairs(cfg, pairs)` -> a JSON-able dict: per-policy metrics of embeddings
  on the evaluated split, the τ used (chosen on validation embeddings unless
  configured) and a Markdown `table` (`acoid_jax.eval_report.report` builds the whole
  report of a trained model, references included, on top of it);
* `choose_tau`, `sweep_metrics` (with `evaluate_pairs`, its JSON form): the two jitted
  steps under them (`sweep.py`'s programs, cached per option set so every call with the
  same shapes reuses one compilation), which `acoid_jax.pipeline` scores every
  embedding method with;
* `match_options`, `round_budgets`: the matcher options and the per-round budgets of an
  operating point, as every command spells them.

`evaluate --pose` adds the pose metrics of `acoid_jax.pose_eval`; the tables are
`acoid_jax.report_tables`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import config as config_lib
from acoid_jax.matching import ThresholdChoice
from acoid_jax.metrics import DIRECTIONS, Metrics
from acoid_jax.report_tables import table
from acoid_jax.sharing import LAMBDA, POLICIES, PairEmbeddings, budgets_from_list
from acoid_jax.sweep import make_sweep_fn, validation_threshold
from acoid_jax.sweep_inputs import parse_budgets

FIELDS = ("precision", "recall", "f1", "bis", "covis_precision", "covis_recall", "sent_per_pair")
DEFAULT_TAU = 0.1  # --embeddings without validation data and without --tau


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


def json_number(x) -> float | None:
    """A float for JSON; None for NaN (BIS where no pair defines it)."""
    x = float(x)
    return x if math.isfinite(x) else None


@functools.lru_cache(maxsize=32)
def _sweep_program(
    rounds: int, policy: str, k_max, lam: float, match_items: tuple, pair_batch: int | None = None
):
    kw = dict(match_items)
    return make_sweep_fn(rounds, policy, k_max=k_max, lam=lam, pair_batch=pair_batch, **kw)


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


def sweep_metrics(
    pairs: PairEmbeddings,
    budgets,
    policy: str,
    tau: float,
    *,
    seed: int = 0,
    k_max: int | None = None,
    lam: float = LAMBDA,
    pair_batch: int | None = None,
    **match_kw,
) -> Metrics:
    """`sweep.sweep_embeddings` jitted (cached per option set) at every row of `budgets
    [K, R]`: Metrics as NumPy, fields [K, R, 3] after 1..R rounds (bytes_per_pair [K, R]);
    the random policies' key is `key(seed)`."""
    b = jnp.asarray(budgets, jnp.int32)
    items = tuple(sorted(match_kw.items()))
    fn = _sweep_program(int(b.shape[1]), policy, k_max, float(lam), items, pair_batch)
    res = fn(pairs, b, jax.random.key(seed), jnp.float32(tau))
    return jax.tree.map(np.asarray, res.metrics)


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
        m = sweep_metrics(pairs, b[None], pol, tau, seed=seed, k_max=k_max, lam=lam, **match_kw)
        m = jax.tree.map(lambda x: x[0], m)  # [R, 3]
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
