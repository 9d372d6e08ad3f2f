"""Shared pieces of the graph-matching baselines (GCN-GM, DGMC, BDGM).

* the current frame t = T-1 of a window as a plain node set (the baselines use no
  temporal cue);
* (re-exported from `spline`) the dense, masked SplineCNN and the initialisers;
* masked column distributions and the negative log-likelihood of the true matches;
* `fit`: training through `acoid_jax.stepper`, the loop ours uses (our Adam,
  deterministic batches, checkpoints).

Conventions of every baseline: for one pair, the ego is the receiver (rows, its valid
current-frame nodes) and the collaborator the sender (columns); `probs[i, j]` is the
probability that received collaborator node j is ego node i. Written for one pair;
batching is `jax.vmap` at the call site, and nothing here jits itself except `fit`, the
training loop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from acoid_jax import nn, optim, stepper

# The SplineCNN and initialisers live in `spline`; re-exported for the baselines.
from acoid_jax.baselines.spline import (  # noqa: F401
    INITS,
    PSEUDO,
    Geometry,
    dense_init,
    dropout_masks,
    geometry,
    linear_init,
    n_basis,
    normal,
    pseudo_dim,
    spline_conv,
    spline_conv_init,
    spline_net,
    spline_net_init,
    spline_net_sites,
    torch_linear_init,
    uniform,
)
from acoid_jax.graph import Pair, STGraph

# ----------------------------------------------------------------------------------
# The current frame.


class Frame(NamedTuple):
    """The current frame of one vehicle as a node set; invalid slots zeroed.

    feat: [O, F] float node features
    pos:  [O, 2] float planar position (x fwd, y left) in the vehicle's own frame
    mask: [O]    bool valid slots
    """

    feat: Array
    pos: Array
    mask: Array


def current_frame(g: STGraph) -> Frame:
    """Frame t = T-1 of `g`, with whatever the padded slots hold replaced by zeros."""
    mask = g.mask[-1]
    feat = jnp.where(mask[:, None], g.feat[-1], 0.0)
    pos = jnp.where(mask[:, None], g.pos[-1, :, :2], 0.0)
    return Frame(feat, pos, mask)


def swap(pair: Pair) -> Pair:
    """The same pair seen from the other side (the collaborator receives)."""
    return Pair(pair.collab, pair.ego)


def true_matches(pair: Pair) -> Array:
    """Ground truth of the current frame, [O_ego, O_col] bool (labels only)."""
    from acoid_jax.graph import correspondence

    return correspondence(pair)


# ----------------------------------------------------------------------------------
# Distributions and the matching loss.


def column_log_probs(logits: Array, ego_mask: Array) -> Array:
    """log-softmax of [O_ego, O_col] logits over the valid ego nodes (axis 0);
    finfo.min at invalid rows (never -inf)."""
    low = jnp.finfo(logits.dtype).min
    x = jnp.where(ego_mask[:, None], logits, low)
    return jnp.where(ego_mask[:, None], jax.nn.log_softmax(x, axis=0), low)


def column_probs(logits: Array, ego_mask: Array, received: Array) -> Array:
    """Softmax over valid ego nodes for each received column; exact 0 elsewhere."""
    p = nn.masked_softmax(logits, ego_mask[:, None], axis=0)
    return jnp.where(received[None, :], p, 0.0)


def match_nll(log_p: Array, corr: Array) -> Array:
    """Mean negative log-likelihood of the true matches (DGMC's loss), 0 with none.

    log_p: [O_ego, O_col] column log-probabilities; corr: [O_ego, O_col] bool truth.
    """
    n = jnp.sum(corr)
    total = -jnp.sum(jnp.where(corr, log_p, 0.0))
    return total / jnp.maximum(n, 1).astype(log_p.dtype)


def two_way_nll(logits: Array, pair: Pair) -> Array:
    """Mean of the NLL of both directions from ONE logit matrix [O_ego, O_col]: the ego
    receiving (softmax over ego rows) and the collaborator receiving (over its columns).
    The embeddings are computed once for both."""
    corr = true_matches(pair)
    ego_mask, col_mask = pair.ego.mask[-1], pair.collab.mask[-1]
    to_ego = match_nll(column_log_probs(logits, ego_mask), corr)
    to_col = match_nll(column_log_probs(logits.T, col_mask), corr.T)
    return 0.5 * (to_ego + to_col)


def default_key(key: Array | None) -> Array:
    """`key`, or a fixed key when the caller gives none (deterministic evaluation)."""
    return jax.random.key(0) if key is None else key


# ----------------------------------------------------------------------------------
# Training.


FitResult = stepper.FitResult


def batch_order(n: int, batch: int, steps: int, seed: int) -> np.ndarray:
    """[steps, batch] int pair indices: consecutive chunks of a chain of seeded
    permutations of range(n), so every batch is full and every epoch sees every pair."""
    if n <= 0 or batch <= 0 or steps < 0:
        raise ValueError(f"need n > 0, batch > 0, steps >= 0; got {n}, {batch}, {steps}")
    rng = np.random.default_rng(seed)
    need = steps * batch
    chunks, have = [], 0
    while have < need:
        chunks.append(rng.permutation(n))
        have += n
    flat = np.concatenate(chunks)[:need] if chunks else np.zeros(0, np.int64)
    return flat.reshape(steps, batch)


def objective(module, cfg) -> stepper.Objective:
    """`module`'s training loss over a batch as a `stepper` objective (no aux), one key
    per pair split from the step's key. A module with `loss_parts` (DGMC) is weighted as
    published: the NLL averaged over every true match of the batch (sum of per-pair sums /
    sum of per-pair counts), not per pair; any other module: the mean of `module.loss`."""

    def batch_loss(p, pairs: Pair, key):
        keys = jax.random.split(key, pairs.ego.mask.shape[0])
        if hasattr(module, "loss_parts"):
            parts = jax.vmap(lambda pr, k: module.loss_parts(p, pr, cfg, key=k))(pairs, keys)
            tot = jnp.sum(parts, axis=0)
            return tot[0] / jnp.maximum(tot[1], 1.0), ()
        per_pair = jax.vmap(lambda pr, k: module.loss(p, pr, cfg, key=k))(pairs, keys)
        return jnp.mean(per_pair), ()

    return batch_loss


def fit(
    module,
    cfg,
    train_data,
    *,
    steps: int,
    batch: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    clip_norm: float | None = 10.0,
    params=None,
    microbatch: int = 0,
    evaluate=None,
    eval_every: int = 0,
    run: stepper.Run | None = None,
    resume: bool = False,
    quiet: bool = True,
) -> FitResult:
    """Train `module` (gcn_gm, dgmc or bdgm) on `train_data` (a `data.PairData`) through
    `stepper.fit`, the loop ours trains with: one compiled step (micro-batching, sharded
    batch axis, retrace guard), NaN stop, optional validation `evaluate(params) -> dict`
    every `eval_every` steps, and with `run` metrics.jsonl, checkpoints and `resume`.

    Batches are deterministic given `seed` (`batch_order`), always full; the step's key
    is fold_in(k_train, step). `params` continues from given params instead of init.
    """
    feat_dim = int(train_data.ego.feat.shape[-1])
    opt = optim.adam(lr, clip_norm=clip_norm)

    def start(key, given):
        k_init, k_train = jax.random.split(key)
        p = module.init(k_init, cfg, feat_dim) if given is None else given
        return p, opt.init(p), k_train

    # one program for the start: eager, every small op of an init compiles alone
    params, state, k_train = jax.jit(start)(jax.random.key(seed), params)
    first = 0
    if resume:
        if run is None:
            raise ValueError("resume needs a run folder (run=stepper.Run(...))")
        params, state, meta = stepper.resume(run.out, params, state)
        first = int(meta["step"])
    order = batch_order(train_data.size, batch, steps, seed)
    ego = STGraph(*(np.asarray(a) for a in train_data.ego))
    col = STGraph(*(np.asarray(a) for a in train_data.collab))

    def batch_at(step: int) -> Pair:
        idx = order[step]
        return Pair(STGraph(*(a[idx] for a in ego)), STGraph(*(a[idx] for a in col)))

    return stepper.fit(
        stepper.make_stepper(opt, objective(module, cfg), microbatch=microbatch),
        params,
        state,
        batch_at,
        steps=steps,
        start=first,
        key=k_train,
        evaluate=evaluate,
        eval_every=eval_every,
        run=run,
        desc=getattr(module, "__name__", "baseline").rsplit(".", 1)[-1],
        quiet=quiet,
    )


def losses(res: FitResult) -> np.ndarray:
    """[steps] float32 training loss per step of a fit."""
    return np.asarray([r["loss"] for r in res.history], np.float32)


def batched_probs(module, params, cfg, pairs: Pair, received: Array, *, key=None) -> Array:
    """`module.probs` over a batch (vmap, no jit): pairs with leading axis B,
    received [B, O_col] -> [B, O_ego, O_col]. One key per pair, split from `key`."""
    b = received.shape[0]
    keys = jax.random.split(default_key(key), b)
    return jax.vmap(lambda p, r, k: module.probs(params, p, r, cfg, key=k))(pairs, received, keys)
