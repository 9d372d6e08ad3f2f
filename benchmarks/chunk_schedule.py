"""The train step's gradient chunks as a sequential scan (the library) or run concurrently.

    python benchmarks/chunk_schedule.py [--batch 32] [--microbatch 8] [--rounds 5]

`stepper.batch_gradient` adds the chunks' gradients in a `lax.scan`, one chunk's
activations alive at a time. Where a chunk's small ops leave a core idle, XLA's thunk
executor could fill it with the next chunk if the chunks were independent ops. Three
schedules of the same step (ours' objective, `training.make_optimizer`), side by side:
- library: `training.make_stepper` (the scan);
- unrolled: the same scan with `unroll` = the chunk count (one straight-line program);
- independent: every chunk's gradient computed on its own, summed at the end.
All three are timed in alternating rounds after one numerics check (their parameters
after one step against the library's). Results: benchmarks/results/chunk_schedule.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import model, optim, training
from acoid_jax import stepper as stepper_lib
from acoid_jax.config import TrainConfig
from benchmarks import machine_info, write_json
from benchmarks.embed_throughput import SIZES, F, _timeit
from benchmarks.train_throughput import pairs_batch

SCHEDULES = ("library", "unrolled", "independent")


def chunk_gradient(objective, params, pairs, microbatch: int, schedule: str):
    """(grads, loss, aux) as `stepper.batch_gradient`, its chunks run per `schedule`
    ("unrolled" or "independent"); pairs: Pair of [B, ...] arrays."""
    grad_fn = jax.value_and_grad(objective, has_aux=True)
    b = jax.tree_util.tree_leaves(pairs)[0].shape[0]
    c = stepper_lib.chunks(microbatch, b)
    split = jax.tree_util.tree_map(
        lambda a: a.reshape(b // c, c, *a.shape[1:]).swapaxes(0, 1), pairs
    )
    first = jax.tree_util.tree_map(lambda a: a[0], split)
    (loss0, aux0), g0 = jax.eval_shape(lambda p, ch: grad_fn(p, ch, None), params, first)
    acc = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), (g0, loss0, aux0))
    if schedule == "unrolled":

        def body(acc, chunk):
            (loss, aux), g = grad_fn(params, chunk, None)
            return jax.tree_util.tree_map(jnp.add, acc, (g, loss, aux)), None

        acc, _ = jax.lax.scan(body, acc, split, unroll=c)
    elif schedule == "independent":
        chunks = [jax.tree_util.tree_map(lambda a, i=i: a[i], split) for i in range(c)]
        outs = [grad_fn(params, chunk, None) for chunk in chunks]
        for (loss, aux), g in outs:  # the scan's order of additions
            acc = jax.tree_util.tree_map(jnp.add, acc, (g, loss, aux))
    else:
        raise ValueError(f"schedule must be 'unrolled' or 'independent', got {schedule!r}")
    grads, loss, aux = acc
    return jax.tree_util.tree_map(lambda g: g / c, grads), loss / c, aux


def steps(mcfg, tcfg) -> dict:
    """{schedule: jitted (params, state, pairs) -> (params, state, loss, aux)}."""
    opt = training.make_optimizer(tcfg)
    objective = training.objective(mcfg, tcfg)

    def make(schedule):
        def step(params, state, pairs):
            grads, loss, aux = chunk_gradient(objective, params, pairs, tcfg.microbatch, schedule)
            updates, state = opt.update(grads, state, params)
            return optim.apply_updates(params, updates), state, loss, aux

        return jax.jit(step)

    out = {"library": training.make_stepper(opt, mcfg, tcfg).step}
    out.update({s: make(s) for s in SCHEDULES[1:]})
    return out


def max_param_diff(a, b) -> float:
    return max(
        float(jnp.max(jnp.abs(x - y)))
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="paper", choices=list(SIZES))
    ap.add_argument("--batch", type=int, default=32, help="pairs per step")
    ap.add_argument("--microbatch", type=int, default=TrainConfig().microbatch)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds timed per point")
    ap.add_argument("--out", default="benchmarks/results/chunk_schedule.json")
    args = ap.parse_args(argv)
    info = machine_info(
        size=args.size, batch=args.batch, microbatch=args.microbatch, loadavg_start=os.getloadavg()
    )
    print(" ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    mcfg = SIZES[args.size]
    tcfg = TrainConfig(microbatch=args.microbatch)
    params = model.init(jax.random.key(0), mcfg, F)
    state = training.make_optimizer(tcfg).init(params)
    pairs = pairs_batch(args.batch, seed=args.batch)
    compiled, compile_s = {}, {}
    for name, fn in steps(mcfg, tcfg).items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(params, state, pairs).compile()
        compile_s[name] = time.perf_counter() - t0
    ref = compiled["library"](params, state, pairs)[0]
    diff = {n: max_param_diff(f(params, state, pairs)[0], ref) for n, f in compiled.items()}
    print("compile s", {n: round(v, 1) for n, v in compile_s.items()}, flush=True)
    print("max |params - library's| after one step", diff, flush=True)
    rates = {n: [] for n in compiled}
    for i in range(args.rounds):
        for n, f in compiled.items():
            wall, _ = _timeit(f, params, state, pairs, min_time=args.min_time)
            rates[n].append(args.batch / wall)
        print(f"round {i}: " + "  ".join(f"{n} {v[-1]:.1f}" for n, v in rates.items()), flush=True)
    summary = {
        n: {
            "pairs_per_s_median": float(np.median(v)),
            "x_library_per_round": [a / b for a, b in zip(v, rates["library"], strict=True)],
        }
        for n, v in rates.items()
    }
    for n, v in summary.items():
        v["x_library_median"] = float(np.median(v["x_library_per_round"]))
        print(f"{n}: {v['pairs_per_s_median']:.1f} pairs/s, {v['x_library_median']:.3f}x library")
    info["loadavg_end"] = os.getloadavg()
    doc = {**info, "compile_s": compile_s, "max_param_diff": diff, "rates": rates,
           "summary": summary}  # fmt: skip
    out = Path(args.out)
    print(f"wrote {write_json(out.name, doc, out.parent)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
