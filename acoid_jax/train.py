"""``python -m acoid_jax.train``: simulate, build the dataset, train, evaluate.

With no arguments it runs the embedded default: simulate the default scenario (cached
under data/logs), build the pair dataset (cached under data/cache), train for a few
minutes on a CPU, evaluate on the held-out test runs and print the metrics table.

One jitted train step over a vmapped batch of pairs; the batch axis is sharded over a
``jax.sharding.Mesh`` of all devices (params and optimizer state replicated; the
compiler inserts the gradient all-reduce), so one device and many run the same code.
The step is traced once: a retrace after the first step is an error.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from acoid_jax import checkpoint, cli, losses, model, optim, progress
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax import graph as graph_lib

CHECKPOINT = "checkpoint.npz"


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
    )
    hits, count = losses.node_match_accuracy(m_e[-1], mask_e, m_c[-1], mask_c, corr)
    return StepOut(loss, hits, count)


def batch_objective(params, pairs: graph_lib.Pair, mcfg, tcfg) -> tuple[jax.Array, StepOut]:
    """Mean loss over a batch [B, ...] (the gradient target) and summed counts."""
    out = jax.vmap(pair_objective, in_axes=(None, 0, None, None))(params, pairs, mcfg, tcfg)
    summed = StepOut(jnp.mean(out.loss), jnp.sum(out.hits), jnp.sum(out.count))
    return summed.loss, summed


def chunks(n: int, batch: int) -> int:
    """How many micro-batches a batch of `batch` pairs is split into (1 = none)."""
    return batch // n if 0 < n < batch and batch % n == 0 else 1


def batch_gradient(params, pairs: graph_lib.Pair, mcfg, tcfg) -> tuple[Any, StepOut]:
    """Gradient of the mean batch loss and the summed counts, over micro-batches.

    pairs: Pair of [B, ...] arrays. With `tcfg.microbatch` = n dividing B (n < B), the
    batch is cut into B/n strided chunks (chunk c = pairs c, c + B/n, ...: on a sharded
    batch axis every chunk keeps pairs on every device) whose gradients a `lax.scan`
    sums: the same mean gradient, with one chunk's activations alive at a time.
    """
    grad_fn = jax.value_and_grad(batch_objective, has_aux=True)
    b = jax.tree_util.tree_leaves(pairs)[0].shape[0]
    c = chunks(tcfg.microbatch, b)
    if c == 1:
        (_, out), grads = grad_fn(params, pairs, mcfg, tcfg)
        return grads, out
    split = jax.tree_util.tree_map(
        lambda a: a.reshape(b // c, c, *a.shape[1:]).swapaxes(0, 1), pairs
    )

    def body(acc, chunk):
        (_, out), g = grad_fn(params, chunk, mcfg, tcfg)
        return jax.tree_util.tree_map(jnp.add, acc, (g, out)), None

    first = jax.tree_util.tree_map(lambda a: a[0], split)
    (_, out0), g0 = jax.eval_shape(lambda p, ch: grad_fn(p, ch, mcfg, tcfg), params, first)
    init = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), (g0, out0))
    (grads, out), _ = jax.lax.scan(body, init, split)
    grads = jax.tree_util.tree_map(lambda g: g / c, grads)
    return grads, out._replace(loss=out.loss / c)


def make_optimizer(tcfg) -> optim.Optimizer:
    lr = (
        optim.warmup_cosine(tcfg.lr, tcfg.warmup, tcfg.steps, final=0.1 * tcfg.lr)
        if tcfg.warmup > 0 and tcfg.steps > tcfg.warmup
        else tcfg.lr
    )
    return optim.adam(lr, weight_decay=tcfg.weight_decay, clip_norm=tcfg.clip_norm or None)


def data_mesh() -> Mesh:
    """A one-axis mesh ("data") over every device."""
    return Mesh(np.array(jax.devices()), ("data",))


class Stepper(NamedTuple):
    step: Any  # jitted (params, state, pairs) -> (params, state, StepOut)
    evaluate: Any  # jitted (params, pairs, weight [B]) -> StepOut of weighted sums
    traces: dict  # {"step": n} traces of the step function so far
    batch_sharding: NamedSharding
    replicated: NamedSharding


def make_stepper(opt: optim.Optimizer, mcfg, tcfg, mesh: Mesh | None = None) -> Stepper:
    """The jitted train step and evaluation, with the batch axis sharded on `mesh`."""
    mesh = mesh or data_mesh()
    batch_sh, repl = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    traces = {"step": 0}

    def step(params, state, pairs):
        traces["step"] += 1
        grads, out = batch_gradient(params, pairs, mcfg, tcfg)
        updates, state = opt.update(grads, state, params)
        return optim.apply_updates(params, updates), state, out

    def evaluate(params, pairs, weight):
        out = jax.vmap(pair_objective, in_axes=(None, 0, None, None))(params, pairs, mcfg, tcfg)
        return StepOut(*(jnp.sum(x * weight) for x in out))

    # No buffer donation: after a non-finite loss the previous params must survive.
    step_jit = jax.jit(step, in_shardings=(repl, repl, batch_sh), out_shardings=repl)
    eval_jit = jax.jit(evaluate, in_shardings=(repl, batch_sh, batch_sh), out_shardings=repl)
    return Stepper(step_jit, eval_jit, traces, batch_sh, repl)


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
    pair = graph_lib.Pair(d.ego, d.collab)
    return jax.device_put(pair, sharding) if sharding is not None else pair


def evaluate_split(
    stepper: Stepper, params, d: data_lib.PairData, batch: int, mcfg=None, diagnose=True
) -> dict:
    """Mean loss, node accuracy and (with `mcfg` and `diagnose`) the covisibility
    retrieval AUC (`diagnostics.retrieval_auc`) over a whole split (fixed batch shape)."""
    diagnose = diagnose and mcfg is not None
    tot = np.zeros(3)
    for start in range(0, d.size, batch):
        idx = np.arange(start, start + batch)
        weight = (idx < d.size).astype(np.float32)
        chunk = d.take(np.minimum(idx, d.size - 1))
        pairs = as_pairs(chunk, stepper.batch_sharding)
        w = jax.device_put(weight, stepper.batch_sharding)
        tot += np.array([float(x) for x in stepper.evaluate(params, pairs, w)])
    out = {"loss": tot[0] / max(d.size, 1), "node_acc": tot[1] / max(tot[2], 1)}
    if diagnose:
        from acoid_jax import diagnostics, evaluate

        out["retrieval_auc"] = diagnostics.retrieval_auc(
            evaluate.embed_split(params, mcfg, d, batch)
        )
    return out


# ----------------------------------------------------------------------------------
# The loop.


class TrainResult(NamedTuple):
    params: Any
    opt_state: Any
    step: int
    history: list
    stopped: str  # "done", "time", "nan"


def _meta(cfg: config_lib.Config, step: int, manifest_hash: str, feat_dim: int) -> dict:
    return {
        "step": step,
        "config": config_lib.to_dict(cfg),
        "manifest_hash": manifest_hash,
        "feat_dim": feat_dim,
        "format": 1,
    }


def _keep_metrics(path: Path, step: int) -> None:
    """Drop the rows of `path` (metrics.jsonl) after `step`, atomically (temp + rename):
    a resumed run redoes those steps, a fresh one (step 0) starts a new file."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            row_step = json.loads(line)["step"]
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line of a killed run
        if isinstance(row_step, int) and row_step <= step:
            keep.append(line + "\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(keep))
    os.replace(tmp, path)


def check_resume(cfg: config_lib.Config, out: Path, feat_dim: int | None = None) -> dict:
    """The meta of `out`/checkpoint.npz if it can resume `cfg` (same [model] config and,
    when given, `feat_dim`); raises CheckpointError / ConfigError before anything is
    written."""
    ckpt = Path(out) / CHECKPOINT
    _, meta = checkpoint.read(ckpt)
    if meta.get("config", {}).get("model") != config_lib.to_dict(cfg)["model"]:
        raise config_lib.ConfigError(f"{ckpt} was trained with another [model] config")
    if feat_dim is not None and meta.get("feat_dim", feat_dim) != feat_dim:
        raise checkpoint.CheckpointError(
            f"{ckpt} was trained on {meta['feat_dim']} features per node, this dataset has "
            f"{feat_dim} (another data.features or log format?)"
        )
    return meta


def _append_jsonl(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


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
) -> TrainResult:
    """Train from scratch (or resume from `out`/checkpoint.npz) up to cfg.train.steps."""
    tcfg, mcfg = cfg.train, cfg.model
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mesh = mesh or data_mesh()
    if tcfg.batch % mesh.size:
        raise config_lib.ConfigError(
            f"train.batch ({tcfg.batch}) must be a multiple of the device count ({mesh.size})"
        )
    feat_dim = int(train_data.ego.feat.shape[-1])
    opt = make_optimizer(tcfg)
    params = model.init(jax.random.key(tcfg.seed), mcfg, feat_dim)
    state = opt.init(params)
    start, history = 0, []
    ckpt = out / CHECKPOINT
    if resume:
        trees, meta = checkpoint.restore(ckpt, {"params": params, "opt_state": state})
        if meta["config"]["model"] != config_lib.to_dict(cfg)["model"]:
            raise config_lib.ConfigError(f"{ckpt} was trained with another [model] config")
        params, state, start = trees["params"], trees["opt_state"], int(meta["step"])
    writer = jax.process_index() == 0  # multi-process: process 0 writes the run folder
    if writer:
        _keep_metrics(out / "metrics.jsonl", start)  # steps after `start` are redone
    stepper = make_stepper(opt, mcfg, tcfg, mesh)
    params, state = jax.device_put((params, state), stepper.replicated)
    total = tcfg.steps if steps is None else steps
    bar = progress.bar(total, "train", initial=start, disable=quiet)
    metrics_path = out / "metrics.jsonl"
    t_start, stopped, step = time.perf_counter(), "done", start
    seen_pairs, t_window = 0, time.perf_counter()
    for step in range(start, total):
        idx = batch_indices(train_data.size, tcfg.batch, step, tcfg.seed)
        pairs = as_pairs(train_data.take(idx), stepper.batch_sharding)
        new_params, new_state, res = stepper.step(params, state, pairs)
        loss = float(res.loss)  # waits for the step (forced host devices need it)
        if not math.isfinite(loss):
            stopped = "nan"
            print(
                f"error: loss is {loss} at step {step + 1}; stopping. The last good "
                f"checkpoint is kept at {ckpt} (if one was written).",
                file=sys.stderr,
            )
            break
        params, state = new_params, new_state
        if stepper.traces["step"] > 1:
            raise RuntimeError(f"train step retraced ({stepper.traces['step']} traces)")
        seen_pairs += tcfg.batch
        done = step + 1
        row = {
            "step": done,
            "loss": loss,
            "train_node_acc": float(res.hits) / max(float(res.count), 1),
        }
        if done % 10 == 0 or done == total:
            now = time.perf_counter()
            row["pairs_per_s"] = seen_pairs / max(now - t_window, 1e-9)
            seen_pairs, t_window = 0, now
            bar.set_postfix({"loss": f"{loss:.3f}", "pairs/s": f"{row['pairs_per_s']:.0f}"})
        if (
            val_data is not None
            and val_data.size
            and (done % tcfg.eval_every == 0 or done == total)
        ):
            val = evaluate_split(stepper, params, val_data, tcfg.batch, mcfg)
            row |= {f"val_{k}": v for k, v in val.items()}
        history.append(row)
        if writer:
            _append_jsonl(metrics_path, row)
        bar.update(1)
        timed_out = tcfg.max_minutes > 0 and time.perf_counter() - t_start > 60 * tcfg.max_minutes
        if jax.process_count() > 1:  # every process stops at the same step: process 0's clock
            timed_out = bool(multihost_utils.broadcast_one_to_all(np.bool_(timed_out)))
        if writer and (done % tcfg.checkpoint_every == 0 or done == total or timed_out):
            checkpoint.save(
                ckpt,
                {"params": params, "opt_state": state},
                _meta(cfg, done, manifest_hash, feat_dim),
            )
        step = done
        if timed_out:
            stopped = "time"
            break
    bar.close()
    return TrainResult(params, state, step, history, stopped)


# ----------------------------------------------------------------------------------
# CLI.


def load_dataset(cfg: config_lib.Config, data_dir: str | None, log=print):
    """(folder, manifest, {split: PairData}), simulating and building when needed."""
    if data_dir:
        folder = Path(data_dir)
        manifest = data_lib.read_manifest(folder)
    else:
        from acoid_jax import dataset

        folder, manifest = dataset.build(cfg, None, log=log)
    splits = {s: data_lib.load_split(folder / f) for s, f in manifest["splits"].items()}
    return folder, manifest, splits


def _table(rows: dict[str, dict[str, float]]) -> str:
    keys = list(next(iter(rows.values())))
    lines = ["| split | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.4f}" for k in keys) + " |")
    return "\n".join(lines)


def init_distributed(args) -> None:
    """`jax.distributed.initialize` from --distributed and its flags, checked first: a bad
    combination is a user error (exit 2). Flags left out (None) are auto-detected by JAX
    (SLURM, Open MPI, Kubernetes, JAX_COORDINATOR_ADDRESS ...)."""
    n, i, addr = args.num_processes, args.process_id, args.coordinator
    if not args.distributed:
        if (n, i, addr) != (None, None, None):
            raise cli.UserError("--coordinator, --num-processes, --process-id need --distributed")
        return
    if (n is None) != (i is None):
        raise cli.UserError("give --num-processes and --process-id together (or neither)")
    if n is not None and n < 1:
        raise cli.UserError(f"--num-processes must be >= 1, got {n}")
    if n is not None and not 0 <= i < n:
        raise cli.UserError(f"--process-id must be in 0..{n - 1} (--num-processes {n}), got {i}")
    if addr is not None:
        host, _, port = addr.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise cli.UserError(f"--coordinator must be HOST:PORT, got {addr!r}")
    try:
        jax.distributed.initialize(addr, n, i)
    except ValueError as err:  # e.g. nothing to auto-detect the coordinator from
        raise cli.UserError(f"--distributed: {err}") from None


@cli.entry
def main(argv: Sequence[str] | None = None) -> int:
    p = cli.parser("python -m acoid_jax.train", __doc__.split("\n")[0])
    p.add_argument("--data", metavar="DIR", help="a built dataset folder (skips simulation)")
    p.add_argument("--out", metavar="DIR", help="run folder (default: train.out)")
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (multi-host runs)",
    )
    p.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    p.add_argument("--num-processes", type=int, metavar="N", help="processes in all")
    p.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args, cfg = cli.parse(p, argv, base=default_config())
    cli.enable_compile_cache()
    init_distributed(args)
    if args.distributed and jax.process_count() > 1 and not args.data:
        raise cli.UserError("--distributed needs --data DIR: build it once (acoid_jax.dataset)")
    out = cli.check_out_dir(args.out or cfg.train.out)
    if args.resume:
        check_resume(cfg, out)  # before any simulation; nothing written yet
    if not args.data:
        cli.check_sim(cfg)
    print(config_lib.dumps(cfg))
    _, manifest, splits = load_dataset(cfg, args.data)
    if args.resume:
        check_resume(cfg, out, int(splits["train"].ego.feat.shape[-1]))
    try:  # the input is known good: only now is the run folder written
        out.mkdir(parents=True, exist_ok=True)
        if jax.process_index() == 0:
            (out / "config.toml").write_text(config_lib.dumps(cfg))
    except OSError as err:
        raise cli.UserError(f"--out {out}: cannot write the run folder: {err}") from None
    mhash = data_lib.manifest_hash(manifest)
    print(f"devices: {jax.device_count()} x {jax.devices()[0].platform}; run folder: {out}")
    res = train(
        cfg,
        splits["train"],
        splits.get("val"),
        out,
        manifest_hash=mhash,
        resume=args.resume,
        quiet=args.quiet,
    )
    if res.stopped == "nan":
        return 3
    print(f"trained {res.step} steps ({res.stopped}); checkpoint: {out / CHECKPOINT}")
    report = final_report(cfg, res.params, splits)
    print(report["table"])
    if jax.process_index() != 0:
        return 0
    (out / "eval.json").write_text(json.dumps(report, indent=2))
    curve = write_learning_curve(out, cfg, splits.get("val"))
    if curve:
        print(f"learning curve: {curve}")
    return 0


def write_learning_curve(out: Path, cfg: config_lib.Config, val_data) -> Path | None:
    """learning_curve.png from out/metrics.jsonl, the references' validation levels as
    lines; None (and a note) without the plot extra."""
    from acoid_jax import diagnostics, plots

    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    refs = {}
    if val_data is not None and val_data.size:
        for kind in diagnostics.REFERENCES:
            emb = diagnostics.reference_embeddings(val_data, kind, cfg.data.features)
            refs[diagnostics.REFERENCE_TITLES[kind]] = diagnostics.diagnose(emb)
    try:
        return plots.plot_learning_curve(rows, out / "learning_curve.png", refs)
    except ImportError as err:
        print(f"note: {err}", file=sys.stderr)
        return None


def final_report(cfg: config_lib.Config, params, splits: dict) -> dict:
    """Metrics on the test split: CoID (P/R/F1/BIS) with the sharing protocol."""
    from acoid_jax import evaluate

    return evaluate.report(cfg, params, splits)


def default_config() -> config_lib.Config:
    """The embedded default: normal-1, six 40-s runs (4 train, 1 val, 1 test), a small
    model (width 64, 2 layers, in_proj 64) trained for a fixed number of steps with the
    contrastive loss, so the same command gives the same numbers on every machine and
    finishes within 10 minutes on a 2-core CPU (docs/training.md has the timing). 800
    steps: where the validation node accuracy peaked in 1,200 (docs/model.md).

    What differs from the paper, and why: the model is smaller than the supplement's
    (width 128, 3 layers, in_proj 256: about 8x slower per step on a CPU; reachable with
    --model.width 128 --model.layers 3 --model.in_proj 256); lr 1e-3 instead of 1e-4
    (the paper trains 50 epochs on a GPU); the loss is the library default (contrastive,
    chosen on validation runs; --train.loss paper for Eqs. 14-15).
    """
    return config_lib.apply_overrides(
        config_lib.Config(),
        [
            "--sim.seconds",
            "40",
            "--model.width",
            "64",
            "--model.layers",
            "2",
            "--model.in_proj",
            "64",
            "--train.lr",
            "1e-3",
            "--train.steps",
            "800",
            "--train.eval_every",
            "100",
        ],
    )


if __name__ == "__main__":
    raise SystemExit(main())
