"""One training step and one training loop for every method (ours and the baselines).

A method is an *objective*: ``objective(params, pairs, key) -> (loss, aux)`` with
`pairs` a `graph.Pair` of [B, ...] arrays, `loss` the [] scalar gradient target (a mean
over the batch) and `aux` a pytree of [] batch sums (counts for a training metric) or
``()``. From it `make_stepper` builds the jitted train step (micro-batching, the batch
axis sharded over a `Mesh`, a trace counter) and `fit` runs it: deterministic batches,
a NaN stop that keeps the last good parameters, a retrace guard, periodic evaluation,
metrics.jsonl rows, checkpoints and resume. `train.py` (ours) and `baselines.common.fit`
(GCN-GM, DGMC, BDGM) both train through it, so Table I compares methods trained by the
same loop.

The key is folded from the run's key and the step number (``fold_in(key, step)``), so a
resumed run draws the same dropout / noise as an uninterrupted one.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from acoid_jax import checkpoint, optim, progress, tracing
from acoid_jax.graph import Pair

CHECKPOINT = "checkpoint.npz"
METRICS = "metrics.jsonl"

Objective = Callable[[Any, Pair, jax.Array], tuple[jax.Array, Any]]


def data_mesh() -> Mesh:
    """A one-axis mesh ("data") over every device."""
    return Mesh(np.array(jax.devices()), ("data",))


def chunks(n: int, batch: int) -> int:
    """How many micro-batches a batch of `batch` pairs is split into (1 = none)."""
    return batch // n if 0 < n < batch and batch % n == 0 else 1


def batch_gradient(objective: Objective, params, pairs: Pair, key, microbatch: int = 0):
    """(grads, loss, aux) of `objective` over a batch, in micro-batches of `microbatch`.

    With `microbatch` = n dividing B (n < B), the batch is cut into B/n strided chunks
    (chunk c = pairs c, c + B/n, ...: on a sharded batch axis every chunk keeps pairs on
    every device) whose gradients a `lax.scan` adds up, one chunk's activations alive at
    a time. Gradients and loss are the chunks' mean (the batch mean for a per-pair-mean
    loss), `aux` their sum. Every chunk gets the same `key`.
    """
    grad_fn = jax.value_and_grad(objective, has_aux=True)
    b = jax.tree_util.tree_leaves(pairs)[0].shape[0]
    c = chunks(microbatch, b)
    if c == 1:
        (loss, aux), grads = grad_fn(params, pairs, key)
        return grads, loss, aux
    split = jax.tree_util.tree_map(
        lambda a: a.reshape(b // c, c, *a.shape[1:]).swapaxes(0, 1), pairs
    )

    def body(acc, chunk):
        (loss, aux), g = grad_fn(params, chunk, key)
        return jax.tree_util.tree_map(jnp.add, acc, (g, loss, aux)), None

    first = jax.tree_util.tree_map(lambda a: a[0], split)
    (loss0, aux0), g0 = jax.eval_shape(lambda p, ch: grad_fn(p, ch, key), params, first)
    init = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), (g0, loss0, aux0))
    (grads, loss, aux), _ = jax.lax.scan(body, init, split)
    return jax.tree_util.tree_map(lambda g: g / c, grads), loss / c, aux


_STEPPERS = itertools.count()  # numbers the steppers' trace keys


class Stepper(NamedTuple):
    step: Any  # jitted (params, state, pairs[, key]) -> (params, state, loss, aux)
    trace_key: tuple  # its key in the `tracing` registry: ("stepper", n), one per stepper
    batch_sharding: NamedSharding
    replicated: NamedSharding
    keyed: bool  # the step takes a key (else the objective is called with key=None)

    def n_traces(self) -> int:
        """Traces of the step function so far (1 after the first call: no retrace)."""
        return tracing.traces(self.trace_key)


def make_stepper(
    opt: optim.Optimizer,
    objective: Objective,
    *,
    microbatch: int = 0,
    mesh: Mesh | None = None,
    keyed: bool = True,
) -> Stepper:
    """The jitted train step of `objective`, the batch axis sharded on `mesh`. An
    objective that draws nothing (ours) takes keyed=False: the step is then
    (params, state, pairs) and the objective gets key=None."""
    mesh = mesh or data_mesh()
    batch_sh, repl = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    trace_key = ("stepper", next(_STEPPERS))

    def step(params, state, pairs, key=None):
        tracing.count(trace_key)
        grads, loss, aux = batch_gradient(objective, params, pairs, key, microbatch)
        updates, state = opt.update(grads, state, params)
        return optim.apply_updates(params, updates), state, loss, aux

    # No buffer donation: after a non-finite loss the previous params must survive.
    shardings = (repl, repl, batch_sh, repl) if keyed else (repl, repl, batch_sh)
    fn = step if keyed else (lambda params, state, pairs: step(params, state, pairs))
    step_jit = jax.jit(fn, in_shardings=shardings, out_shardings=repl)
    return Stepper(step_jit, trace_key, batch_sh, repl, keyed)


# ----------------------------------------------------------------------------------
# Run folders: metrics.jsonl and checkpoints.


def keep_metrics(path: Path, step: int) -> None:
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


def _append_jsonl(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


class Run(NamedTuple):
    """Where and how often a training run writes (None: nowhere, e.g. a baseline in a sweep).

    meta: step -> the checkpoint's metadata dict (config, feature size ...).
    """

    out: Path
    meta: Callable[[int], dict]
    checkpoint_every: int = 500


class FitResult(NamedTuple):
    params: Any
    opt_state: Any
    step: int  # steps done (the last good one after a NaN stop)
    history: list  # one row per step: {"step", "loss", ...}
    stopped: str  # "done", "time", "nan"


def fit(
    stepper: Stepper,
    params,
    opt_state,
    batch_at: Callable[[int], Pair],
    *,
    steps: int,
    start: int = 0,
    key: jax.Array | None = None,
    summarize: Callable[[Any], dict] | None = None,
    evaluate: Callable[[Any], dict] | None = None,
    eval_every: int = 0,
    run: Run | None = None,
    max_minutes: float = 0.0,
    desc: str = "train",
    quiet: bool = True,
    max_traces: int = 1,
) -> FitResult:
    """Steps `start` .. `steps` - 1 of `stepper` on batches `batch_at(step)` (host arrays).

    Each step's loss is checked on the host: a non-finite one stops the run with the
    previous parameters (and checkpoint) kept. A second trace of the step is an error
    (past `max_traces`: one per batch shape, for batches of a few slot capacities).
    summarize(aux) -> extra row entries; evaluate(params) -> validation entries (prefixed
    "val_", with "time_s": wall seconds since this call began), every `eval_every` steps
    and at the last one. With `run`, process 0 appends
    every row to run.out/metrics.jsonl and checkpoints every `run.checkpoint_every` steps,
    at the end and on a time stop. `max_minutes` > 0 stops on the wall clock (off by
    default: results must not depend on the machine).
    """
    key = jax.random.key(0) if key is None else key
    params, opt_state = jax.device_put((params, opt_state), stepper.replicated)
    writer = run is not None and jax.process_index() == 0
    if writer:
        run.out.mkdir(parents=True, exist_ok=True)
        keep_metrics(run.out / METRICS, start)  # steps after `start` are redone
    bar = progress.bar(steps, desc, initial=start, disable=quiet)
    t_start, stopped, done = time.perf_counter(), "done", start
    seen, t_window, history = 0, time.perf_counter(), []
    for step in range(start, steps):
        pairs = jax.device_put(batch_at(step), stepper.batch_sharding)
        args = (params, opt_state, pairs)
        if stepper.keyed:
            args += (jax.device_put(jax.random.fold_in(key, step), stepper.replicated),)
        new_params, new_state, loss, aux = stepper.step(*args)
        value = float(loss)  # waits for the step (forced host devices need it)
        if not math.isfinite(value):
            stopped = "nan"
            where = f" The last good checkpoint is kept at {run.out / CHECKPOINT}." if run else ""
            print(f"error: loss is {value} at step {step + 1}; stopping.{where}", file=sys.stderr)
            break
        params, opt_state = new_params, new_state
        if stepper.n_traces() > max_traces:
            raise RuntimeError(
                f"train step retraced ({stepper.n_traces()} traces, at most {max_traces})"
            )
        done = step + 1
        seen += int(jax.tree_util.tree_leaves(pairs)[0].shape[0])
        row = {"step": done, "loss": value} | (summarize(aux) if summarize else {})
        if done % 10 == 0 or done == steps:
            now = time.perf_counter()
            row["pairs_per_s"] = seen / max(now - t_window, 1e-9)
            seen, t_window = 0, now
            bar.set_postfix({"loss": f"{value:.3f}", "pairs/s": f"{row['pairs_per_s']:.0f}"})
        if evaluate is not None and eval_every > 0 and (done % eval_every == 0 or done == steps):
            row |= {f"val_{k}": v for k, v in evaluate(params).items()}
            row["time_s"] = time.perf_counter() - t_start  # wall so far, evaluations included
        history.append(row)
        if writer:
            _append_jsonl(run.out / METRICS, row)
        bar.update(1)
        timed_out = max_minutes > 0 and time.perf_counter() - t_start > 60 * max_minutes
        if jax.process_count() > 1:  # every process stops at the same step: process 0's clock
            timed_out = bool(multihost_utils.broadcast_one_to_all(np.bool_(timed_out)))
        if writer and (done % run.checkpoint_every == 0 or done == steps or timed_out):
            trees = {"params": params, "opt_state": opt_state}
            checkpoint.save(run.out / CHECKPOINT, trees, run.meta(done))
        if timed_out:
            stopped = "time"
            break
    bar.close()
    return FitResult(params, opt_state, done, history, stopped)


def resume(out: Path, params, opt_state) -> tuple[Any, Any, dict]:
    """(params, opt_state, meta) restored from out/checkpoint.npz into the given trees'
    structure (`checkpoint.CheckpointError` naming the file when it does not fit)."""
    trees, meta = checkpoint.restore(
        Path(out) / CHECKPOINT, {"params": params, "opt_state": opt_state}
    )
    return trees["params"], trees["opt_state"], meta
