"""Training ours: the objective of one pair, its batch version, and the run.

`objective(mcfg, tcfg)` is ours as an `acoid_jax.stepper` objective; `train` runs it
through `stepper.fit` (the loop every method shares): one jitted train step over a
vmapped batch of pairs, the batch axis sharded over a `jax.sharding.Mesh` of all devices
(params and optimizer state replicated; the compiler inserts the gradient all-reduce),
so one device and many run the same code. The step is traced once: a retrace after the
first step is an error. Batches are a pure function of (seed, step), so a resumed run
sees the same batches. The command is `acoid_jax.train`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from acoid_jax import buckets, checkpoint, losses, migrate, model, optim
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax import graph as graph_lib
from acoid_jax import stepper as stepper_lib
from acoid_jax.batching import padded_chunks

CHECKPOINT = stepper_lib.CHECKPOINT


class StepOut(NamedTuple):
    loss: jax.Array  # [] mean loss over the batch
    hits: jax.Array  # [] collaborator covisible nodes matched right (argmax)
    count: jax.Array  # [] collaborator covisible nodes


# ----------------------------------------------------------------------------------
# The objective for one pair, and its batch version.


def pair_objective(params, pair: graph_lib.Pair, mcfg, tcfg) -> StepOut:
    """Training loss (`tcfg.loss`) and argmax node-matching counts of one pair (current frame)."""
    # One vmap over the stacked pair: the network is compiled once, not twice.
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), pair.ego, pair.collab)
    m, z, _ = jax.vmap(model.embed, in_axes=(None, 0, None))(params, both, mcfg)
    (m_e, m_c), (z_e, z_c) = m, z
    corr = graph_lib.correspondence(pair)
    cov_e, cov_c = graph_lib.covisible(pair)
    mask_e, mask_c = pair.ego.mask[-1], pair.collab.mask[-1]
    loss = losses.pair_loss(
        tcfg.loss,
        m_e[-1],
        mask_e,
        z_e,
        m_c[-1],
        mask_c,
        z_c,
        corr,
        cov_e,
        cov_c,
        gamma=tcfg.gamma,
        delta_p=tcfg.delta_p,
        delta_n=tcfg.delta_n,
        temperature=tcfg.temperature,
        covis_weight=tcfg.covis_weight,
        spread_weight=tcfg.spread_weight,
    )
    hits, count = losses.node_match_accuracy(m_e[-1], mask_e, m_c[-1], mask_c, corr)
    return StepOut(loss, hits, count)


class Counts(NamedTuple):
    hits: jax.Array  # [] collaborator covisible nodes matched right (argmax), batch sum
    count: jax.Array  # [] collaborator covisible nodes, batch sum


def batch_objective(params, pairs: graph_lib.Pair, mcfg, tcfg) -> tuple[jax.Array, Counts]:
    """Mean loss over a batch [B, ...] (the gradient target) and summed counts."""
    out = jax.vmap(pair_objective, in_axes=(None, 0, None, None))(params, pairs, mcfg, tcfg)
    return jnp.mean(out.loss), Counts(jnp.sum(out.hits), jnp.sum(out.count))


def objective(mcfg, tcfg) -> stepper_lib.Objective:
    """Ours as a `stepper` objective (it draws nothing: the key is ignored)."""
    return lambda params, pairs, key=None: batch_objective(params, pairs, mcfg, tcfg)


def batch_gradient(params, pairs: graph_lib.Pair, mcfg, tcfg) -> tuple[Any, StepOut]:
    """Gradient of the mean batch loss and the summed counts, in micro-batches of
    `tcfg.microbatch` (`stepper.batch_gradient`)."""
    grads, loss, counts = stepper_lib.batch_gradient(
        objective(mcfg, tcfg), params, pairs, None, tcfg.microbatch
    )
    return grads, StepOut(loss, *counts)


chunks = stepper_lib.chunks
data_mesh = stepper_lib.data_mesh


def make_optimizer(tcfg) -> optim.Optimizer:
    lr = (
        optim.warmup_cosine(tcfg.lr, tcfg.warmup, tcfg.steps, final=0.1 * tcfg.lr)
        if tcfg.warmup > 0 and tcfg.steps > tcfg.warmup
        else tcfg.lr
    )
    return optim.adam(lr, weight_decay=tcfg.weight_decay, clip_norm=tcfg.clip_norm or None)


def make_stepper(opt: optim.Optimizer, mcfg, tcfg, mesh: Mesh | None = None):
    """Ours' jitted train step (params, state, pairs) -> (params, state, loss, Counts)."""
    return stepper_lib.make_stepper(
        opt, objective(mcfg, tcfg), microbatch=tcfg.microbatch, mesh=mesh, keyed=False
    )


@functools.lru_cache(maxsize=8)
def _eval_program(mcfg, tcfg, mesh: Mesh):
    """Jitted (params, pairs, weight [B]) -> StepOut of weighted sums over the batch."""
    batch_sh, repl = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())

    def run(params, pairs, weight):
        out = jax.vmap(pair_objective, in_axes=(None, 0, None, None))(params, pairs, mcfg, tcfg)
        return StepOut(*(jnp.sum(x * weight) for x in out))

    return jax.jit(run, in_shardings=(repl, batch_sh, batch_sh), out_shardings=repl)


# ----------------------------------------------------------------------------------
# Batches: a pure function of (seed, step), so a resumed run sees the same batches.


def batch_indices(n: int, batch: int, step: int, seed: int) -> np.ndarray:
    """Indices of the pairs in batch `step`: epochs of seeded permutations."""
    per_epoch = max(n // batch, 1)
    epoch, i = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    if n < batch:
        perm = np.resize(perm, batch)
    return perm[i * batch : (i + 1) * batch]


def as_pairs(d: data_lib.PairData, sharding=None) -> graph_lib.Pair:
    pair = d.pair
    return jax.device_put(pair, sharding) if sharding is not None else pair


def capacities(tcfg, d: data_lib.PairData) -> tuple[int, ...]:
    """The slot capacities of `tcfg.buckets` for data `d` (its own O the largest)."""
    return buckets.parse(tcfg.buckets, int(d.ego.mask.shape[-1]))


def evaluate_split(
    params, d: data_lib.PairData, batch: int, mcfg, tcfg, diagnose=True, mesh=None
) -> dict:
    """Mean loss, node accuracy and (with `diagnose`) the covisibility retrieval AUC
    (`diagnostics.retrieval_auc`) over a whole split (fixed batch shape; with
    `tcfg.buckets`, one per slot capacity, the pairs grouped by the slots they use)."""
    mesh = mesh or data_mesh()
    program = _eval_program(mcfg, tcfg, mesh)
    batch_sh = NamedSharding(mesh, P("data"))
    caps = capacities(tcfg, d) if d.size else ()
    cap = buckets.capacity_of(buckets.pair_occupancy(d.pair), caps) if len(caps) > 1 else None
    groups = buckets.groups(cap) if cap is not None else [(None, np.arange(d.size))]
    tot = np.zeros(3)
    for slots, idx in groups if d.size else ():
        for chunk in padded_chunks(idx.size, batch):
            pairs = d.take(idx[chunk.index]).pair
            pairs = buckets.cut_pair(pairs, slots) if slots is not None else pairs
            w = jax.device_put(chunk.real.astype(np.float32), batch_sh)
            tot += np.array([float(x) for x in program(params, jax.device_put(pairs, batch_sh), w)])
    out = {"loss": tot[0] / max(d.size, 1), "node_acc": tot[1] / max(tot[2], 1)}
    if diagnose:
        from acoid_jax import diagnostics, embedding

        out["retrieval_auc"] = diagnostics.retrieval_auc(
            embedding.embed_split(params, mcfg, d, batch, caps if len(caps) > 1 else None)
        )
    return out


def batches(tcfg, d: data_lib.PairData) -> tuple[Any, int]:
    """(step -> the host Pair batch of that step, how many batch shapes there are).

    Off: `batch_indices` over the full grid (one shape). With `tcfg.buckets`: batches
    grouped by slot capacity (`buckets.sampler`), each cut to its capacity."""
    caps = capacities(tcfg, d)
    if len(caps) < 2:
        return (lambda step: d.take(batch_indices(d.size, tcfg.batch, step, tcfg.seed)).pair), 1
    sample = buckets.sampler(
        buckets.capacity_of(buckets.pair_occupancy(d.pair), caps), tcfg.batch, tcfg.seed
    )

    def batch_at(step: int) -> graph_lib.Pair:
        b = sample(step)
        return buckets.cut_pair(d.take(b.index).pair, b.capacity)

    return batch_at, len(caps)


# ----------------------------------------------------------------------------------
# The loop.


TrainResult = stepper_lib.FitResult


def _meta(cfg: config_lib.Config, step: int, manifest_hash: str, feat_dim: int) -> dict:
    return {
        "step": step,
        "config": config_lib.to_dict(cfg),
        "manifest_hash": manifest_hash,
        "feat_dim": feat_dim,
        "format": 1,
    }


def check_resume(cfg: config_lib.Config, out: Path, feat_dim: int | None = None) -> dict:
    """The meta of `out`/checkpoint.npz if it can resume `cfg` (same [model] config, old
    checkpoints' configs read as evaluation reads them, `migrate.config`, and, when given,
    `feat_dim`); raises CheckpointError / ConfigError before anything is written."""
    ckpt = Path(out) / CHECKPOINT
    _, meta = checkpoint.read(ckpt)
    try:
        saved = migrate.config(meta["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise checkpoint.CheckpointError(
            f"checkpoint {ckpt} has unusable metadata: {err}"
        ) from None
    if saved.model != cfg.model:
        raise config_lib.ConfigError(f"{ckpt} was trained with another [model] config")
    if feat_dim is not None and meta.get("feat_dim", feat_dim) != feat_dim:
        raise checkpoint.CheckpointError(
            f"{ckpt} was trained on {meta['feat_dim']} features per node, this dataset has "
            f"{feat_dim} (another data.features or log format?)"
        )
    return meta


def train(
    cfg: config_lib.Config,
    train_data: data_lib.PairData,
    val_data: data_lib.PairData | None,
    out: str | Path,
    *,
    manifest_hash: str = "",
    resume: bool = False,
    steps: int | None = None,
    quiet: bool = False,
    mesh: Mesh | None = None,
    meta: dict | None = None,
) -> TrainResult:
    """Train from scratch (or resume from `out`/checkpoint.npz) up to cfg.train.steps,
    through `stepper.fit` (the loop every method shares); `meta`: extra entries of the
    checkpoint's metadata (e.g. `run_folders.data_id` of the training data)."""
    tcfg, mcfg = cfg.train, cfg.model
    out = Path(out)
    mesh = mesh or data_mesh()
    if tcfg.batch % mesh.size:
        raise config_lib.ConfigError(
            f"train.batch ({tcfg.batch}) must be a multiple of the device count ({mesh.size})"
        )
    feat_dim = int(train_data.ego.feat.shape[-1])
    opt = make_optimizer(tcfg)
    params = model.init(jax.random.key(tcfg.seed), mcfg, feat_dim)
    state = opt.init(params)
    start = 0
    if resume:
        check_resume(cfg, out, feat_dim)
        params, state, meta = stepper_lib.resume(out, params, state)
        start = int(meta["step"])
    evaluate = None
    if val_data is not None and val_data.size:
        evaluate = lambda p: evaluate_split(p, val_data, tcfg.batch, mcfg, tcfg, mesh=mesh)  # noqa: E731
    batch_at, shapes = batches(tcfg, train_data)
    return stepper_lib.fit(
        make_stepper(opt, mcfg, tcfg, mesh),
        params,
        state,
        batch_at,
        steps=tcfg.steps if steps is None else steps,
        start=start,
        summarize=lambda c: {"train_node_acc": float(c.hits) / max(float(c.count), 1)},
        evaluate=evaluate,
        eval_every=tcfg.eval_every,
        run=stepper_lib.Run(
            out,
            lambda done: (meta or {}) | _meta(cfg, done, manifest_hash, feat_dim),
            tcfg.checkpoint_every,
        ),
        max_minutes=tcfg.max_minutes,
        quiet=quiet,
        max_traces=shapes,
    )
