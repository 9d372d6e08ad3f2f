"""Training and embedding throughput at the paper's size and a small size, with a profile.

    python benchmarks/train_throughput.py [--batches 1 64 256 1024] [--sizes paper small]
                                          [--profile-batch 256] [--min-time 2]

For each size and batch B it reports, measured in one process side by side:
- embed: graphs/s of jit(vmap(model.embed)) on B graphs,
- train: pairs/s of the real train step (``train.make_stepper``: the default
  loss on both windows of B pairs, forward + backward + Adam with clipping), and its
  compile time (lower + compile, cold: the persistent cache is not used here),
- MFLOP per graph / per pair from XLA's cost analysis and the achieved fraction of this
  machine's f32 matmul peak, measured beside every point (2048^2 jnp matmul).

The profile (at --profile-batch, each size) splits one train step into phases timed as
separate jitted programs on the same pairs: embed forward, objective forward (embed +
loss), objective forward + backward, the full step (+ clipping and Adam); and the
forward network into its parts (projection + spatial attention, temporal attention,
semantic weights, pooling) by timing prefixes of the network. Each row has its share of
the step and its FLOPs, so "which ops dominate" is a measured answer.

Data: ``data.synthetic_pairs`` at T=5, O=32, F=64 (16-32 objects per street, each
vehicle seeing 16-32); throughput depends on shapes, not values.
Results: benchmarks/results/train_throughput.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp

from acoid_jax import data, model, nn, optim, train
from acoid_jax import graph as graph_lib
from acoid_jax.config import ModelConfig, TrainConfig
from benchmarks import machine_info
from benchmarks.embed_throughput import SIZES, _flops, _timeit, matmul_peak

T, O, F = 5, 32, 64


def pairs_batch(batch: int, seed: int = 0) -> graph_lib.Pair:
    """B synthetic pairs at the benchmark shape, as device arrays [B, ...]."""
    d = data.synthetic_pairs(batch, window=T, slots=O, feat_dim=F, seed=seed, p_detect=0.85)
    return jax.tree_util.tree_map(jnp.asarray, train.as_pairs(d))


def _compile(fn, *args):
    """(compiled, seconds) for a jitted fn: trace + lower + XLA compile."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def _point(fn, args, count: int, min_time: float) -> dict:
    """Compile fn(*args) cold, time it warm; rates per `count` items (graphs or pairs)."""
    compiled, compile_s = _compile(fn, *args)
    flops = _flops(compiled)
    wall, cpu = _timeit(compiled, *args, min_time=min_time)
    return {
        "compile_s": compile_s,
        "wall_s": wall,
        "per_s": count / wall,
        "per_cpu_s": count / cpu,
        "mflop_per_item": flops / count / 1e6,
        "gflop_per_s": flops / wall / 1e9,
    }


def _both(pairs: graph_lib.Pair) -> graph_lib.STGraph:
    """[B] pairs -> [2B] graphs (ego windows then collaborator windows)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), pairs.ego, pairs.collab)


def bench_point(mcfg: ModelConfig, tcfg: TrainConfig, batch: int, min_time: float) -> dict:
    pairs = pairs_batch(batch)
    params = model.init(jax.random.key(0), mcfg, F)
    opt = train.make_optimizer(tcfg)
    state = opt.init(params)
    stepper = train.make_stepper(opt, mcfg, tcfg)
    graphs = _both(pairs)
    embed = jax.jit(jax.vmap(lambda p, g: model.embed(p, g, mcfg), in_axes=(None, 0)))
    emb = _point(embed, (params, graphs), 2 * batch, min_time)
    step = _point(stepper.step, (params, state, pairs), batch, min_time)
    if train.chunks(tcfg.microbatch, batch) > 1:
        # XLA's cost analysis counts a loop body once: count the unchunked step instead
        whole = train.make_stepper(opt, mcfg, dataclasses.replace(tcfg, microbatch=0))
        flops = _flops(whole.step.lower(params, state, pairs).compile())
        step["mflop_per_item"] = flops / batch / 1e6
        step["gflop_per_s"] = flops / step["wall_s"] / 1e9
    # The jitted step (called as training calls it) must not retrace on a new batch.
    jax.block_until_ready(stepper.step(params, state, pairs))
    traces_before = stepper.n_traces()
    jax.block_until_ready(stepper.step(params, state, pairs_batch(batch, seed=1)))
    return {
        "batch": batch,
        "embed_graphs_per_s": emb["per_s"],
        "embed_graphs_per_cpu_s": emb["per_cpu_s"],
        "embed_mflop_per_graph": emb["mflop_per_item"],
        "embed_gflop_per_s": emb["gflop_per_s"],
        "embed_compile_s": emb["compile_s"],
        "train_pairs_per_s": step["per_s"],
        "train_pairs_per_cpu_s": step["per_cpu_s"],
        "train_mflop_per_pair": step["mflop_per_item"],
        "train_gflop_per_s": step["gflop_per_s"],
        "train_compile_s": step["compile_s"],
        "train_retraces_after_first": stepper.n_traces() - traces_before,
    }


# ------------------------------------------------------------------------- profile


def _network_prefix(params, g: graph_lib.STGraph, cfg, stop: str):
    """model.embed's network cut after `stop` (a profile probe, built of model's parts).

    stop: "spatial" (only the spatial attention of every layer), "temporal" (both edge
    types, summed without semantic weights) or "all" (model._layer: the full network
    before pooling).
    """
    act = nn.activation(cfg.activation)
    edges = model.edge_inputs(g, cfg)
    s_attr, s_mask, t_attr, t_mask, _, node_mask = edges
    x = jnp.where(node_mask[..., None], g.feat, 0.0)
    for i, layer in enumerate(params["layers"]):
        proj = params["proj"]["w"] if i == 0 else None
        if stop == "all":
            x, _ = model._layer(layer, x, edges, cfg.heads, act, proj)
            continue
        h = model.edge_attention(layer["spat"], x, s_attr, s_mask, cfg.heads, act, proj)
        if stop == "temporal":
            ht = model.edge_attention(
                layer["temp"], x, t_attr, t_mask, cfg.heads, act, proj, slot_major=True
            )
            h = h + ht
        x = h
    return x


def profile(mcfg: ModelConfig, tcfg: TrainConfig, batch: int, min_time: float) -> list[dict]:
    """Phase times of one train step at `batch` pairs (2*batch graphs), as shares."""
    pairs = pairs_batch(batch)
    graphs = _both(pairs)
    params = model.init(jax.random.key(0), mcfg, F)
    opt = train.make_optimizer(tcfg)
    state = opt.init(params)

    def vm(fn):
        return jax.jit(jax.vmap(fn, in_axes=(None, 0)))

    def objective(p, prs):
        return train.batch_objective(p, prs, mcfg, tcfg)[0]

    probes = {
        "spatial attention only (all layers)": vm(
            lambda p, g: _network_prefix(p, g, mcfg, "spatial")
        ),
        "spatial + temporal attention": vm(lambda p, g: _network_prefix(p, g, mcfg, "temporal")),
        "+ semantic weights (network, no pooling)": vm(
            lambda p, g: _network_prefix(p, g, mcfg, "all")
        ),
        "embed forward (+ pooling)": vm(lambda p, g: model.embed(p, g, mcfg)),
    }
    rows = []
    for name, fn in probes.items():
        r = _point(fn, (params, graphs), 2 * batch, min_time)
        rows.append(
            {"phase": name, "wall_s": r["wall_s"], "mflop_per_pair": 2 * r["mflop_per_item"]}
        )
    phases = {
        "objective forward (embed + loss)": (jax.jit(objective), (params, pairs)),
        "objective forward + backward": (jax.jit(jax.grad(objective)), (params, pairs)),
    }

    def full(p, s, prs):
        g = jax.grad(objective)(p, prs)
        u, s = opt.update(g, s, p)
        return optim.apply_updates(p, u), s

    phases["full step (+ clip + Adam)"] = (jax.jit(full), (params, state, pairs))
    for name, (fn, args) in phases.items():
        r = _point(fn, args, batch, min_time)
        rows.append({"phase": name, "wall_s": r["wall_s"], "mflop_per_pair": r["mflop_per_item"]})
    step_s = rows[-1]["wall_s"]
    for r in rows:
        r["share_of_step"] = r["wall_s"] / step_s
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 64, 256, 1024])
    ap.add_argument("--profile-batch", type=int, default=256, help="0 skips the profile")
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds timed per point")
    ap.add_argument("--out", default="benchmarks/results/train_throughput.json")
    args = ap.parse_args(argv)

    # The library's training defaults (lr 1e-4, clip 1.0, contrastive loss, gradient
    # chunks of train.microbatch pairs); steps only matter to the schedule, constant here.
    tcfg = TrainConfig()
    info = machine_info(platform=platform.platform(), loadavg_start=os.getloadavg())
    print(" ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    rows, profiles = [], {}
    for size in args.sizes:
        for batch in args.batches:
            peak, _ = matmul_peak()  # re-measured beside every point: the load drifts
            row = {"size": size, **bench_point(SIZES[size], tcfg, batch, args.min_time)}
            row["peak_gflop_per_s"] = peak
            row["embed_frac_peak"] = row["embed_gflop_per_s"] / peak
            row["train_frac_peak"] = row["train_gflop_per_s"] / peak
            rows.append(row)
            print(
                f"{size:6s} B={batch:5d} embed {row['embed_graphs_per_s']:7.1f} graphs/s "
                f"({row['embed_mflop_per_graph']:5.1f} MFLOP, "
                f"{100 * row['embed_frac_peak']:4.1f}% of {peak:5.1f} GFLOP/s) | train "
                f"{row['train_pairs_per_s']:6.1f} pairs/s ({row['train_mflop_per_pair']:6.1f} "
                f"MFLOP, {100 * row['train_frac_peak']:4.1f}% of peak) compile "
                f"{row['train_compile_s']:.1f}s retraces {row['train_retraces_after_first']}",
                flush=True,
            )
        if args.profile_batch:
            prof = profile(SIZES[size], tcfg, args.profile_batch, args.min_time)
            profiles[size] = prof
            print(f"profile {size} B={args.profile_batch} pairs:")
            for r in prof:
                print(
                    f"  {r['phase']:42s} {r['wall_s']:8.4f} s  {100 * r['share_of_step']:5.1f}% "
                    f"of step  {r['mflop_per_pair']:7.1f} MFLOP/pair",
                    flush=True,
                )
    info["loadavg_end"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**info, "rows": rows, "profile": profiles}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
