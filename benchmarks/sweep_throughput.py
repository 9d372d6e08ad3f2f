"""End-to-end CoID throughput and full bandwidth-sweep time.

    python benchmarks/sweep_throughput.py [--embed none|model|auto] [--quick]

1. CoID pairs/s: R = 3 rounds of k = 4 (ours), final matching both directions, counts; at
   batch 1 (latency, ms) and batches 256 / 1024. The per-pair embeddings come from an
   `embed_fn(batch) -> PairEmbeddings`: random normalised embeddings (D = 128, O = 32) by
   default, or the model (`acoid_jax.model.init/embed` on random T = 5, O = 32, F = 64
   graphs) with `--embed model` (`auto`: the model if it imports).
2. A full sweep: 32 budgets × 8 rounds over 1,000 pairs after compilation (embeddings are
   budget-independent: computed once, timed apart when the model is used).

Compile time is reported apart; steady state is timed with `block_until_ready`.
Targets on a 2-core CPU: latency <= 5 ms, >= 300 pairs/s batched, full sweep <= 6 s.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp

from acoid_jax.metrics import pair_counts
from acoid_jax.sharing import Embeddings, PairEmbeddings, share
from acoid_jax.sweep import make_sweep_fn
from benchmarks import machine_info

O, D, T, F = 32, 128, 5, 64


def random_embeddings(key, batch: int) -> PairEmbeddings:
    """`batch` pairs of random L2-normalised embeddings, ~75% valid slots, shared ids."""

    def side(k):
        km, kmask, kz, ko = jax.random.split(k, 4)
        m = jax.random.normal(km, (batch, O, D))
        z = jax.random.normal(kz, (batch, D))
        mask = jax.random.uniform(kmask, (batch, O)) < 0.75
        obj = jnp.argsort(jax.random.uniform(ko, (batch, 2 * O)), axis=1)[:, :O].astype(jnp.int32)
        return Embeddings(
            m / jnp.linalg.norm(m, axis=-1, keepdims=True),
            mask,
            z / jnp.linalg.norm(z, axis=-1, keepdims=True),
            jnp.where(mask, obj, -1),
        )

    ke, kc = jax.random.split(key)
    return PairEmbeddings(ego=side(ke), col=side(kc))


def model_embed_fn():
    """(embed_fn(graphs) -> PairEmbeddings, make_graphs(key, batch)) from acoid_jax.model."""
    from acoid_jax import config as config_lib
    from acoid_jax import model
    from acoid_jax.graph import STGraph

    cfg = config_lib.ModelConfig()
    params = model.init(jax.random.key(0), cfg, feat_dim=F)

    def graphs(key, batch):
        def one(k):
            kf, kp, km, ko = jax.random.split(k, 4)
            mask = jax.random.uniform(km, (batch, T, O)) < 0.75
            obj = jnp.broadcast_to(jnp.arange(O, dtype=jnp.int32), (batch, T, O))
            return STGraph(
                jax.random.normal(kf, (batch, T, O, F)),
                20.0 * jax.random.normal(kp, (batch, T, O, 3)),
                mask,
                jnp.where(mask, obj, -1),
            )

        ke, kc = jax.random.split(key)
        return one(ke), one(kc)

    def side(g):
        m, z, _ = model.embed(params, g, cfg)
        return Embeddings(m[-1], g.mask[-1], z, g.obj[-1])  # the current frame t = T - 1

    def embed_fn(ego_g, col_g):
        return PairEmbeddings(ego=jax.vmap(side)(ego_g), col=jax.vmap(side)(col_g))

    return embed_fn, graphs


def _coid_one(pair, key):
    """One pair: 3 rounds of k = 4 (ours), matching both directions, counts per round."""
    res = share(pair, jnp.full((3,), 4, jnp.int32), policy="ours", key=key)  # k_max = O
    return pair_counts(pair, res, 0.1)


def _time(fn, *args, reps: int) -> tuple[float, float]:
    """(compile+first call seconds, steady-state seconds per call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / reps


def bench_coid(batches, embed, reps_scale: float) -> list[dict]:
    rows = []
    for b in batches:
        key = jax.random.key(b)
        reps = max(3, int(reps_scale * (200 if b == 1 else 2000 / b)))
        if embed is None:
            pairs = random_embeddings(key, b)
            fn = jax.jit(lambda p, k, b=b: jax.vmap(_coid_one)(p, jax.random.split(k, b)))
            first, dt = _time(fn, pairs, key, reps=reps)
        else:
            embed_fn, graphs = embed
            g = graphs(key, b)

            def full(ge, gc, k, embed_fn=embed_fn, b=b):
                return jax.vmap(_coid_one)(embed_fn(ge, gc), jax.random.split(k, b))

            first, dt = _time(jax.jit(full), *g, key, reps=reps)
        rows.append(
            dict(batch=b, compile_s=first, ms_per_batch=1e3 * dt, pairs_per_s=b / dt, reps=reps)
        )
        print(
            f"coid batch {b:5d}: {1e3 * dt:9.3f} ms/batch  {b / dt:9.1f} pairs/s  "
            f"(first call {first:.2f} s)"
        )
    return rows


def bench_sweep(n_pairs: int, n_budgets: int, rounds: int, embed, pair_batch) -> dict:
    key = jax.random.key(1)
    embed_s = 0.0
    if embed is None:
        pairs = random_embeddings(key, n_pairs)
    else:
        embed_fn, graphs = embed
        g = graphs(key, n_pairs)
        efn = jax.jit(embed_fn)
        jax.block_until_ready(efn(*g))
        t0 = time.perf_counter()
        pairs = jax.block_until_ready(efn(*g))
        embed_s = time.perf_counter() - t0
    fn = make_sweep_fn(rounds, "ours", pair_batch=pair_batch)
    budgets = jnp.arange(1, n_budgets + 1, dtype=jnp.int32)
    first, dt = _time(fn, pairs, budgets, key, jnp.float32(0.1), reps=3)
    print(
        f"sweep {n_budgets} budgets x {rounds} rounds x {n_pairs} pairs: {dt:.3f} s "
        f"(compile+first {first:.2f} s; embeddings {embed_s:.3f} s; pair_batch {pair_batch})"
    )
    return dict(
        pairs=n_pairs,
        budgets=n_budgets,
        rounds=rounds,
        sweep_s=dt,
        compile_s=first,
        embed_s=embed_s,
        total_s=dt + embed_s,
        pair_batch=pair_batch,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--embed", choices=("none", "model", "auto"), default="none")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--pair-batch", type=int, default=None)
    ap.add_argument("--out", default="benchmarks/results/sweep_throughput.json")
    args = ap.parse_args(argv)
    embed = None
    if args.embed in ("model", "auto"):
        try:
            embed = model_embed_fn()
        except (ImportError, AttributeError, TypeError) as e:
            if args.embed == "model":
                raise
            print(f"model unavailable ({e}); timing on random embeddings")
    # load_avg_1m among them: a shared machine's timings scale with its load
    info = machine_info(embeddings="model" if embed else "random")
    print(json.dumps(info))
    scale = 0.3 if args.quick else 1.0
    coid_rows = bench_coid((1, 256, 1024), embed, scale)
    sweep_row = bench_sweep(1000, 32, 8, embed, args.pair_batch)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(info=info, coid=coid_rows, sweep=sweep_row), indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
