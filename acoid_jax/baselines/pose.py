"""Pose and fusion of the baselines under the bandwidth protocol (issue 15, item 5).

The baselines' counterpart of `acoid_jax.pose_eval`: per pair, the protocol's random
query nodes (`sharing.share` with ``policy="random"``, the keys of
`protocol.pair_counts`, so the held sets are those `protocol.evaluate` scores) -> after
every round the baseline's collaborator -> ego match (`module.probs` of the received
nodes, `protocol._match` at τ) -> `pose.correspondences_from_match` ->
`pose.ransac_2d` -> `pose.pose_error` against the true `pose.relative_pose`, and the fused
list (`fusion.fuse` with the estimated pose, merging only RANSAC's inliers by default,
and `fusion.fusion_quality`), exactly as `pose_eval` does for ours.

One cached, jitted, vmapped program per (module, module config, k_max, PoseOptions),
as `protocol._program`: params, pairs, pose inputs, keys, budgets `[B_k, R]`, τ, a
rejecting module's rejection threshold and RANSAC's inlier threshold and minimum count
are its arguments, so budgets, τ, thresholds, RANSAC settings and trained params of one
shape share a compiled program
(`n_traces()` counts traces). The host reduces with ours' code (`pose_tally`:
`pose_grid` -> `PoseGrid`, `pose_metrics` -> the dict of `pose_eval.pose_metrics`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import data as data_lib
from acoid_jax import sharing, tracing
from acoid_jax.baselines.protocol import (
    _match,
    _static_key,
    _stub_embeddings,
    _tau,
    split_threshold,
    with_threshold,
)
from acoid_jax.batching import padded_chunks
from acoid_jax.graph import Pair
from acoid_jax.pose_eval import (
    PairPose,
    PoseInputs,
    PoseOptions,
    pose_from_match,
    pose_inputs,
    split_ransac,
    with_ransac,
)
from acoid_jax.pose_tally import (
    PoseGrid,
    grid_from_outputs,
    metrics_from_grid,
    round_budgets,
)

# --------------------------------------------------------------------------- device


def pair_pose(
    module, params, cfg, pair: Pair, inp: PoseInputs, budgets, key, tau, k_max: int, opts
) -> PairPose:
    """PairPose `[R]` of one pair after every round for per-round budgets `[R]`, random
    query nodes. Keys: (share, probs) = split(key), as `protocol.pair_counts`; RANSAC
    uses fold_in(key, 1), the same for every budget and round (common random numbers)."""
    emb = _stub_embeddings(pair)
    k_share, k_prob = jax.random.split(key)
    rkey = jax.random.fold_in(key, 1)
    res = sharing.share(emb, budgets, policy="random", key=k_share, k_max=k_max)

    def one(sc):
        m = _match(module.probs(params, pair, sc, cfg, key=k_prob), sc, tau)
        return pose_from_match(emb, inp, sc, m, rkey, opts)

    return jax.vmap(one)(res.sent_col)


_PROGRAMS: dict = {}


def _program(module, cfg, k_max: int, opts: PoseOptions) -> Callable:
    """`fn(params, pairs [P], inputs [P], keys [P], budgets [B_k, R], tau) -> PairPose
    [P, B_k, R]`, jitted; module, cfg (but its rejection threshold, an argument as in
    `protocol._program`), k_max and the options are closed over (static)."""
    static, threshold = split_threshold(cfg)
    opts, inlier_m, min_inliers = split_ransac(opts)
    cache_key = (_static_key(module), _static_key(static), k_max, opts)
    if cache_key not in _PROGRAMS:

        def one(cfg, opts, params, pair, inp, key, budgets, tau):
            def per_budget(b):
                return pair_pose(module, params, cfg, pair, inp, b, key, tau, k_max, opts)

            return jax.vmap(per_budget)(budgets)

        def run(params, pairs, inputs, keys, budgets, tau, threshold, ransac):
            tracing.count(("baseline_pose", *cache_key[2:]))  # once per trace, not per call
            per_pair = functools.partial(
                one, with_threshold(static, threshold), with_ransac(opts, *ransac)
            )
            axes = (None, 0, 0, 0, None, None)
            return jax.vmap(per_pair, in_axes=axes)(params, pairs, inputs, keys, budgets, tau)

        _PROGRAMS[cache_key] = (jax.jit(run), module, static)  # module, cfg: pinned for ids
    fn = _PROGRAMS[cache_key][0]
    return lambda params, pairs, inputs, keys, budgets, tau: fn(
        params, pairs, inputs, keys, budgets, tau, threshold, (inlier_m, min_inliers)
    )


def n_traces() -> int:
    """How often a baseline pose program was traced, all programs together (tests)."""
    return tracing.total("baseline_pose")


# --------------------------------------------------------------------------- host


def pose_outputs(
    module,
    params,
    cfg,
    data: data_lib.PairData,
    budgets,
    tau: float,
    *,
    seed: int = 0,
    k_max: int = 32,
    options: PoseOptions = PoseOptions(),
    batch: int = 64,
    inputs: PoseInputs | None = None,
) -> PairPose:
    """NumPy PairPose `[P, B_k, R]` of the pairs of `data` for budgets `[B_k, R]`, in
    chunks of `batch` pairs (one shape: the last chunk is padded, then cut). The pair
    keys are `split(key(seed), P)`, as `protocol.evaluate`'s."""
    inputs = pose_inputs(data) if inputs is None else inputs
    pairs = data.pair
    n = int(np.asarray(data.ego.mask).shape[0])
    if inputs.col_pos.shape[0] != n:
        raise ValueError(f"pose inputs of {inputs.col_pos.shape[0]} pairs for {n} pairs")
    b = jnp.asarray(np.asarray(budgets, np.int32))
    if b.ndim != 2:
        raise ValueError(f"budgets must be [B_k, R], got shape {tuple(b.shape)}")
    fn = _program(module, cfg, k_max, options)
    batch = max(1, min(batch, n))  # a small split: no chunk bigger than itself
    keys = jax.random.split(jax.random.key(seed), n)
    t, parts = _tau(tau), []
    for c in padded_chunks(n, batch):
        pair, inp = jax.tree.map(lambda a, i=c.index: a[i], (pairs, inputs))
        out = fn(params, pair, inp, keys[c.index], b, t)
        keep = int(c.real.sum())  # the padding is at the end of the last chunk
        parts.append(jax.tree.map(lambda a, m=keep: np.asarray(a[:m]), out))
    return jax.tree.map(lambda *a: np.concatenate(a), *parts)


def pose_grid(
    module,
    params,
    cfg,
    data: data_lib.PairData,
    budgets,
    rounds: int,
    tau: float,
    *,
    seed: int = 0,
    k_max: int = 32,
    options: PoseOptions = PoseOptions(),
    batch: int = 64,
) -> PoseGrid:
    """Pose success and fusion of a baseline over every (budget, interaction count 1..R):
    budgets `[B_k]` (k per round) or `[B_k, R]`; random query nodes, key(seed)."""
    b = round_budgets(budgets, rounds)
    out = pose_outputs(
        module, params, cfg, data, b, tau, seed=seed, k_max=k_max, options=options, batch=batch
    )
    return grid_from_outputs(out, b, options)


def pose_metrics(
    module,
    params,
    cfg,
    data: data_lib.PairData,
    budgets,
    tau: float,
    *,
    seed: int = 0,
    k_max: int = 32,
    options: PoseOptions = PoseOptions(),
    batch: int = 64,
) -> dict:
    """`pose_eval.pose_metrics`' dict for a baseline after the last of R = len(budgets)
    rounds (per-round budgets `[R]`), random query nodes, threshold τ."""
    b = np.asarray(budgets, np.int32).reshape(1, -1)
    g = pose_grid(
        module,
        params,
        cfg,
        data,
        b,
        b.shape[1],
        tau,
        seed=seed,
        k_max=k_max,
        options=options,
        batch=batch,
    )
    return metrics_from_grid(g, options)
